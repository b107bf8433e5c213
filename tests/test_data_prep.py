"""data_prep: prepare_kitti (resize, rescaled calibration, resumable), export_gt_depth, download_kitti, CLI.

Downloads are tested offline: the tests build small KITTI-like zips and serve them from the local
file system (``file://``) or from an HTTP server bound to 127.0.0.1 that honours ``Range`` requests.
"""
from __future__ import annotations

import http.server
import json
import os
import runpy
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tiny_kitti import DATE, R_VELO, make_drive, make_tiny_kitti, write_calib, write_image
from vdepth.data.download import (DownloadError, archive_done, archives_for_split, download_file, download_kitti,
                                  read_archive_list, verify_zip)
from vdepth.data.kitti import find_drives, load_gt_depth, read_calib, velodyne_to_depth, write_split
from vdepth.data.prepare import PrepareError, export_gt_depth, load_gt_depths, main, prepare_kitti
from vdepth.data.snippets import SnippetDataset
from vdepth.geometry import scale_intrinsics

KITTI_ROOT = os.environ.get("VDEPTH_KITTI_ROOT")
SPLITS_DIR = os.environ.get("VDEPTH_SPLITS_DIR")
needs_kitti = pytest.mark.skipif(not KITTI_ROOT, reason="VDEPTH_KITTI_ROOT not set (real KITTI subset)")
needs_splits = pytest.mark.skipif(not SPLITS_DIR, reason="VDEPTH_SPLITS_DIR not set (split lists)")
REPO = Path(__file__).resolve().parent.parent
DRIVE = f"{DATE}_drive_0001_sync"


# ------------------------------------------------------------------------------------- prepare_kitti
def outputs(out: Path) -> list[Path]:
    return sorted(out.glob(f"{DATE}/*/image_0*/data/*.png"))


def test_prepare_kitti_resizes_and_rescales_calibration(tmp_path):
    src = make_tiny_kitti(tmp_path / "raw", n_frames=5, height=24, width=40)
    out = tmp_path / "prep"
    stats = prepare_kitti(src, out, height=12, width=20, workers=1, progress=False)
    assert stats["written"] == 10 and stats["existing"] == 0 and stats["snippets"] == 3
    files = outputs(out)
    assert len(files) == 10 and all(cv2.imread(str(f)).shape == (12, 20, 3) for f in files)
    raw, prep = read_calib(src / DATE), read_calib(out / DATE)
    assert prep.image_size_hw == (12, 20)
    for cam in (2, 3):
        K = scale_intrinsics(torch.from_numpy(raw.K(cam)), 0.5, 0.5).numpy()
        np.testing.assert_allclose(prep.K(cam), K, rtol=1e-9, atol=1e-9)
    assert prep.baseline_m == pytest.approx(raw.baseline_m, abs=1e-6)
    np.testing.assert_array_equal(prep.T_cam0_velo, raw.T_cam0_velo)
    # LiDAR projected with the prepared calibration = projected with the raw one onto the smaller grid
    pts = np.concatenate([np.random.default_rng(0).uniform([-3, -1, 4], [3, 1, 30], (400, 3)) @ R_VELO,
                          np.ones((400, 1))], 1).astype(np.float32)
    np.testing.assert_allclose(velodyne_to_depth(pts, prep, convention="pixel_centre"),
                               velodyne_to_depth(pts, raw, (12, 20), convention="pixel_centre"), rtol=1e-5)
    lines = (out / "snippets.txt").read_text().splitlines()
    assert lines[0].split()[:2] == [f"{DATE}/{DRIVE}", "0000000001"]
    assert float(lines[0].split()[2]) == pytest.approx(prep.K_02[0, 0], rel=1e-6)
    info = json.loads((out / "prepare_info.json").read_text())
    assert info["complete"] and (info["height"], info["width"]) == (12, 20)
    # the dataset reads the prepared tree; its frames equal those it resizes from the raw tree
    a, b = SnippetDataset(out, 12, 20)[1], SnippetDataset(src, 12, 20)[1]
    assert torch.equal(a["tgt"], b["tgt"]) and torch.allclose(a["K"], b["K"])


def test_prepare_kitti_idempotent_resumable_and_parallel(tmp_path):
    src = make_tiny_kitti(tmp_path / "raw", n_frames=6, height=24, width=40)
    out = tmp_path / "prep"
    first = prepare_kitti(src, out, 12, 20, workers=1, progress=False, limit=5)
    assert first["written"] == 5 and not json.loads((out / "prepare_info.json").read_text())["complete"]
    stale = out / DATE / DRIVE / "image_02" / "data" / ".0000000009.png.abc123.tmp"
    stale.write_bytes(b"half a png")
    mtimes = {f: f.stat().st_mtime_ns for f in outputs(out)}
    second = prepare_kitti(src, out, 12, 20, workers=2, progress=False)
    assert second["written"] == 7 and second["existing"] == 5 and not stale.exists()
    assert all(f.stat().st_mtime_ns == m for f, m in mtimes.items())  # existing outputs untouched
    third = prepare_kitti(src, out, 12, 20, workers=2, progress=False)
    assert third["written"] == 0 and third["existing"] == 12
    serial = tmp_path / "serial"
    prepare_kitti(src, serial, 12, 20, workers=1, progress=False)
    for f in outputs(out):
        assert f.read_bytes() == (serial / f.relative_to(out)).read_bytes()
    with pytest.raises(ValueError, match="already holds frames prepared with"):
        prepare_kitti(src, out, 24, 40, workers=1, progress=False)


def test_prepare_kitti_killed_run_leaves_no_half_file(tmp_path):
    src = tmp_path / "raw"
    write_calib(src / DATE, 96, 320)
    make_drive(src, "0001", n_frames=60, height=96, width=320, right=True)
    out = tmp_path / "prep"
    # a fresh interpreter (a forked pytest could inherit OpenCV's thread-pool locks)
    code = f"from vdepth.data.prepare import prepare_kitti; prepare_kitti({str(src)!r}, {str(out)!r}, 48, 160, workers=1, progress=False)"
    child = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
    deadline = time.time() + 60
    while time.time() < deadline and len(outputs(out)) < 6 and child.poll() is None:
        time.sleep(0.01)
    child.send_signal(signal.SIGKILL)
    child.wait()
    done = outputs(out)
    assert 6 <= len(done) < 120, "the run should have been killed part-way"
    for f in done:  # every file under its final name is complete
        img = cv2.imread(str(f))
        assert img is not None and img.shape == (48, 160, 3), f
    stats = prepare_kitti(src, out, 48, 160, workers=1, progress=False)
    assert stats["existing"] == len(done) and stats["written"] == 120 - len(done)
    assert not list(out.rglob("*.tmp")) and len(outputs(out)) == 120


def test_prepare_kitti_reports_every_bad_frame(tmp_path):
    src = make_tiny_kitti(tmp_path / "raw", n_frames=5)
    (src / DATE / DRIVE / "image_02" / "data" / "0000000001.png").write_bytes(b"junk")
    write_image(src / DATE / DRIVE / "image_03" / "data" / "0000000003.png", np.zeros((24, 44, 3), np.uint8))
    with pytest.raises(PrepareError) as err:
        prepare_kitti(src, tmp_path / "prep", 12, 20, workers=1, progress=False)
    msg = str(err.value)
    assert msg.startswith("2 frames could not be prepared") and "8 were written" in msg
    assert "image_02/data/0000000001.png: cannot decode" in msg and "0000000003.png: image is 44x24" in msg
    assert len(outputs(tmp_path / "prep")) == 8


@needs_kitti
def test_prepare_kitti_real_frames(tmp_path):
    stats = prepare_kitti(KITTI_ROOT, tmp_path / "prep", 64, 208, drives=[DRIVE], workers=2, progress=False, limit=6)
    assert stats["written"] == 6
    prep = read_calib(tmp_path / "prep" / DATE)
    raw = read_calib(Path(KITTI_ROOT) / DATE)
    np.testing.assert_allclose(prep.K_02, scale_intrinsics(torch.from_numpy(raw.K_02), 208 / 1242, 64 / 375).numpy(),
                               rtol=1e-9)


# ------------------------------------------------------------------------------------- export_gt_depth
def _scan(points_cam: np.ndarray) -> np.ndarray:
    return np.concatenate([points_cam @ R_VELO, np.ones((len(points_cam), 1))], 1).astype(np.float32)


def test_export_gt_depth_roundtrip_and_missing(tmp_path):
    root = make_tiny_kitti(tmp_path / "raw", n_frames=4)
    velo = root / DATE / DRIVE / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    rng = np.random.default_rng(2)
    for i in (0, 2):
        _scan(rng.uniform([-4, -1, 3], [4, 1, 40], (300, 3))).tofile(velo / f"{i:010d}.bin")
    split = tmp_path / "split.txt"
    write_split(split, [(f"{DATE}/{DRIVE}", "0", "l"), (f"{DATE}/{DRIVE}", "2", "r")])
    out = tmp_path / "gt" / "gt_depths.npz"
    info = export_gt_depth(root, split, out)
    assert info["entries"] == 2 and info["valid_pixels"] > 100
    loaded = load_gt_depths(out)
    drive, calib = find_drives(root)[0], read_calib(root / DATE)
    assert [e for e, _ in loaded] == [(f"{DATE}/{DRIVE}", "0000000000", "l"), (f"{DATE}/{DRIVE}", "0000000002", "r")]
    np.testing.assert_array_equal(loaded[0][1], load_gt_depth(drive, 0, calib, cam=2))
    np.testing.assert_array_equal(loaded[1][1], load_gt_depth(drive, 2, calib, cam=3))
    assert not np.array_equal(loaded[1][1], load_gt_depth(drive, 2, calib, cam=2))  # the right camera's view
    assert zipfile.ZipFile(out).infolist()[0].compress_type == zipfile.ZIP_DEFLATED
    write_split(split, [(f"{DATE}/{DRIVE}", "1", "l"), (f"{DATE}/{DRIVE}", "3", "l"), (f"{DATE}/{DRIVE}", "7", "l")])
    with pytest.raises(FileNotFoundError) as err:
        export_gt_depth(root, split, tmp_path / "bad.npz")
    assert str(err.value).startswith("4 split entries") and "0000000001.bin" in str(err.value)
    assert not (tmp_path / "bad.npz").exists()


def test_export_gt_depth_records_its_convention_and_refuses_another(tmp_path):
    root = make_tiny_kitti(tmp_path / "raw", n_frames=2)
    velo = root / DATE / DRIVE / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    _scan(np.random.default_rng(5).uniform([-4, -1, 3], [4, 1, 40], (300, 3))).tofile(velo / "0000000000.bin")
    entries = [(f"{DATE}/{DRIVE}", "0", "l")]
    drive, calib = find_drives(root)[0], read_calib(root / DATE)
    for convention in ("monodepth2", "pixel_centre"):
        out = tmp_path / f"{convention}.npz"
        assert export_gt_depth(root, entries, out, convention=convention)["convention"] == convention
        with np.load(out) as z:
            assert str(z["convention"]) == convention
        np.testing.assert_array_equal(load_gt_depths(out, convention=convention)[0][1],
                                      load_gt_depth(drive, 0, calib, convention=convention))
    np.testing.assert_array_equal(load_gt_depths(tmp_path / "monodepth2.npz")[0][1], load_gt_depth(drive, 0, calib))
    with pytest.raises(ValueError, match="written with the 'pixel_centre' LiDAR pixel convention, asked for 'monodepth2'"):
        load_gt_depths(tmp_path / "pixel_centre.npz")
    # a file of the earlier format (no convention recorded) was written with the pixel-centre rule
    with np.load(tmp_path / "pixel_centre.npz") as z:
        np.savez_compressed(tmp_path / "legacy.npz", **{k: z[k] for k in z.files if k != "convention"})
    with pytest.raises(ValueError, match="'pixel_centre'"):
        load_gt_depths(tmp_path / "legacy.npz")
    assert load_gt_depths(tmp_path / "legacy.npz", convention="pixel_centre")[0][0] == entries[0][:1] + ("0000000000", "l")
    with pytest.raises(ValueError, match="convention"):
        export_gt_depth(root, entries, tmp_path / "x.npz", convention="round")


@needs_kitti
def test_export_gt_depth_real_lidar(tmp_path):
    drive = f"{DATE}/{DATE}_drive_sfnd_sync"
    split = tmp_path / "lidar.txt"
    write_split(split, [(drive, str(i), "l") for i in range(0, 39, 2)])
    info = export_gt_depth(KITTI_ROOT, split, tmp_path / "gt.npz")
    depths = [d for _, d in load_gt_depths(tmp_path / "gt.npz")]
    assert info["entries"] == 20 and all(d.shape == (375, 1242) for d in depths)
    valid = np.concatenate([d[d > 0] for d in depths])
    assert valid.min() > 1.0 and valid.max() < 80.0 and np.median(valid) > 4.0
    assert all((d > 0).sum() > 10_000 for d in depths)


# ------------------------------------------------------------------------------------- download
def _zip_tree(root: Path, members: list[Path], dest: Path, method=zipfile.ZIP_DEFLATED) -> bytes:
    with zipfile.ZipFile(dest, "w", method) as zf:
        for m in members:
            for f in sorted([m] if m.is_file() else m.rglob("*")):
                if f.is_file():
                    zf.write(f, f.relative_to(root).as_posix())
    return dest.read_bytes()


@pytest.fixture
def kitti_zips(tmp_path):
    """``{name: bytes}`` of a calibration zip and a drive zip laid out like KITTI's."""
    src = make_tiny_kitti(tmp_path / "zsrc", n_frames=3)
    zdir = tmp_path / "zips"
    zdir.mkdir()
    calib = _zip_tree(src, [src / DATE / "calib_cam_to_cam.txt", src / DATE / "calib_velo_to_cam.txt"],
                      zdir / f"{DATE}_calib.zip")
    drive = _zip_tree(src, [src / DATE / DRIVE], zdir / f"{DRIVE}.zip", method=zipfile.ZIP_STORED)
    return {f"{DATE}_calib.zip": calib, f"{DRIVE}.zip": drive, "dir": zdir}


class _Server:
    """A threaded HTTP server on 127.0.0.1 serving in-memory files, with optional Range support."""

    def __init__(self, files: dict[str, bytes]):
        self.files, self.requests = files, []
        self.honour_range, self.truncate_next = True, 0
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                rng = self.headers.get("Range")
                server.requests.append((self.path, rng))
                data = server.files.get(self.path)
                if data is None:
                    self.send_error(404)
                    return
                start = int(rng.split("=")[1].split("-")[0]) if rng and server.honour_range else 0
                body = data[start:]
                self.send_response(206 if start else 200)
                if start:
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if server.truncate_next:  # send part of the body and drop the connection
                    server.truncate_next -= 1
                    self.wfile.write(body[: len(body) // 3])
                    self.close_connection = True
                    return
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server(kitti_zips):
    s = _Server({f"/raw_data/{k}": v for k, v in kitti_zips.items() if k != "dir"})
    yield s
    s.close()


def test_download_extract_and_skip_existing(server, tmp_path):
    urls = [f"{server.url}/raw_data/{DATE}_calib.zip", f"{server.url}/raw_data/{DRIVE}.zip"]
    out = tmp_path / "kitti"
    result = download_kitti(urls, out, progress=False, log=None)
    assert result == {"skipped": [], "extracted": urls}
    drives = find_drives(out)
    assert [d.name for d in drives] == [DRIVE] and len(drives[0].frames) == 3 and drives[0].has_right
    assert read_calib(out / DATE).baseline_m == pytest.approx(0.54, rel=1e-5)
    assert not list((out / ".downloads").glob("*.zip"))  # zips removed after extraction
    assert all(archive_done(u, out) for u in urls)
    n = len(server.requests)
    again = download_kitti(urls, out, progress=False, log=None)
    assert again["skipped"] == urls and len(server.requests) == n  # nothing fetched


def test_download_resumes_with_range(server, kitti_zips, tmp_path):
    name = f"{DRIVE}.zip"
    data = kitti_zips[name]
    dest = tmp_path / "dl" / name
    dest.parent.mkdir()
    (tmp_path / "dl" / (name + ".part")).write_bytes(data[:1000])
    download_file(f"{server.url}/raw_data/{name}", dest, progress=False)
    assert dest.read_bytes() == data and server.requests[-1][1] == "bytes=1000-"
    # a connection that drops mid-body: the retry resumes from what arrived
    dest.unlink()
    server.truncate_next = 1
    download_file(f"{server.url}/raw_data/{name}", dest, progress=False, retries=2, backoff_s=0.0)
    assert dest.read_bytes() == data
    assert server.requests[-2][1] is None and server.requests[-1][1] == f"bytes={len(data) // 3}-"
    # a server that ignores Range answers 200: the download restarts instead of appending
    dest.unlink()
    (tmp_path / "dl" / (name + ".part")).write_bytes(b"x" * 500)
    server.honour_range = False
    download_file(f"{server.url}/raw_data/{name}", dest, progress=False)
    assert dest.read_bytes() == data


def test_download_file_url_resume(kitti_zips, tmp_path):
    name = f"{DATE}_calib.zip"
    dest = tmp_path / name
    (tmp_path / (name + ".part")).write_bytes(kitti_zips[name][:50])
    download_file((kitti_zips["dir"] / name).as_uri(), dest, progress=False)
    assert dest.read_bytes() == kitti_zips[name]


def test_corrupt_zip_is_rejected_before_extraction(server, kitti_zips, tmp_path):
    name = f"{DRIVE}.zip"
    bad = bytearray(kitti_zips[name])
    with zipfile.ZipFile(kitti_zips["dir"] / name) as zf:
        info = zf.infolist()[1]
        member = zf.read(info.filename)
    at = bytes(bad).index(member) + len(member) // 2  # inside a stored member's data
    bad[at] ^= 0xFF
    server.files[f"/raw_data/{name}"] = bytes(bad)
    out = tmp_path / "kitti"
    with pytest.raises(DownloadError, match="CRC"):
        download_kitti([f"{server.url}/raw_data/{name}"], out, progress=False, log=None)
    assert not (out / DATE).exists() and not list((out / ".downloads").glob("*.zip"))
    (tmp_path / "trunc.zip").write_bytes(kitti_zips[name][:-30])
    with pytest.raises(DownloadError, match="not a valid zip"):
        verify_zip(tmp_path / "trunc.zip")
    server.files.clear()
    with pytest.raises(DownloadError, match="404"):
        download_file(f"{server.url}/raw_data/{name}", tmp_path / "x.zip", progress=False)


def test_zip_slip_rejected(tmp_path):
    with zipfile.ZipFile(tmp_path / "evil.zip", "w") as zf:
        zf.writestr("../outside.txt", "x")
    with pytest.raises(DownloadError, match="outside"):
        download_kitti([(tmp_path / "evil.zip").as_uri()], tmp_path / "kitti", progress=False, log=None, keep_zips=True)
    assert not (tmp_path / "outside.txt").exists()


def test_archive_lists(tmp_path):
    split = tmp_path / "s.txt"
    write_split(split, [(f"{DATE}/{DRIVE}", "1", "l"), ("2011_10_03/2011_10_03_drive_0042_sync", "5", "r"),
                        (f"{DATE}/{DRIVE}", "2", "r")])
    assert archives_for_split(split, "http://h/raw") == [
        f"http://h/raw/{DATE}_calib.zip", "http://h/raw/2011_10_03_calib.zip",
        f"http://h/raw/{DATE}_drive_0001/{DATE}_drive_0001_sync.zip",
        "http://h/raw/2011_10_03_drive_0042/2011_10_03_drive_0042_sync.zip"]
    (tmp_path / "l.txt").write_text("# comment\nhttp://h/a.zip\n\nnot a url\n")
    with pytest.raises(ValueError, match=r"l\.txt, line 4"):
        read_archive_list(tmp_path / "l.txt")


@needs_splits
def test_real_archive_list():
    urls = read_archive_list(Path(SPLITS_DIR) / "kitti_archives_to_download.txt")
    assert len(urls) == 66 and urls[0].endswith("2011_09_26_calib.zip")
    assert archives_for_split(Path(SPLITS_DIR) / "eigen_test_files.txt")[0].endswith("_calib.zip")


# ------------------------------------------------------------------------------------- command line
def test_cli_prepare_kitti_gt_download(tmp_path, kitti_zips, capsys):
    from vdepth.cli import main as vdepth_main
    src = make_tiny_kitti(tmp_path / "raw", n_frames=4)
    assert vdepth_main(["prepare", "kitti", "--root", str(src), "--out", str(tmp_path / "p"), "--height", "12",
                        "--width", "20", "--workers", "1", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["written"] == 8
    lst = tmp_path / "archives.txt"
    lst.write_text("\n".join((kitti_zips["dir"] / n).as_uri() for n in (f"{DATE}_calib.zip", f"{DRIVE}.zip")) + "\n")
    assert main(["--archives", str(lst), "--out", str(tmp_path / "k"), "--no-progress"], action="download") == 0
    assert [d.name for d in find_drives(tmp_path / "k")] == [DRIVE]
    velo = tmp_path / "k" / DATE / DRIVE / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    _scan(np.array([[0.0, 0.0, 5.0], [1.0, 0.2, 9.0]])).tofile(velo / "0000000001.bin")
    split = tmp_path / "split.txt"
    write_split(split, [(f"{DATE}/{DRIVE}", "1", "l")])
    script = str(REPO / "data_prep" / "export_gt_depth.py")
    argv = sys.argv
    try:
        sys.argv = [script, "--root", str(tmp_path / "k"), "--split", str(split), "--out", str(tmp_path / "gt.npz")]
        with pytest.raises(SystemExit) as code:
            runpy.run_path(script, run_name="__main__")
    finally:
        sys.argv = argv
    assert code.value.code == 0 and load_gt_depths(tmp_path / "gt.npz")[0][1].max() == pytest.approx(9.0)


def test_cli_builds_only_the_action_being_run(monkeypatch):
    import argparse
    from vdepth.data.prepare import add_cli_arguments
    monkeypatch.delitem(sys.modules, "vdepth.synthetic", raising=False)
    parser = argparse.ArgumentParser()
    add_cli_arguments(parser, ["kitti", "--root", "r", "--out", "o"])
    args = parser.parse_args(["kitti", "--root", "r", "--out", "o"])
    assert (args.action, args.height, args.width) == ("kitti", 256, 512)
    assert "vdepth.synthetic" not in sys.modules  # the renderer is imported only for `prepare synthetic`


def test_cli_synthetic_world_reads_back(tmp_path):
    pytest.importorskip("vdepth.synthetic")
    out = tmp_path / "syn"
    assert main([str(out), "--drives", "1", "--frames", "3", "--height", "16", "--width", "48"], action="synthetic") == 0
    (drive,) = find_drives(out)
    assert drive.has_right and drive.gt_depth_frames == drive.frames == [f"{i:010d}" for i in range(3)]
    calib = read_calib(Path(drive.path).parent)
    exact = np.load(Path(drive.path) / "depth_02" / "data" / "0000000001.npy")
    np.testing.assert_array_equal(load_gt_depth(drive, 1, calib), exact)
    assert calib.image_size_hw == (16, 48) and calib.baseline_m == pytest.approx(0.54, rel=1e-4)
