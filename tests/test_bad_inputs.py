"""Bad and awkward inputs, as a new user gives them, to every command: no lost runs, no silently
wrong depth, one-line errors.

Each case asserts the exit status (2 for a user's error, 143 for SIGTERM), that stderr holds one line
``vdepth <command>: ...`` naming the culprit (the option, field or file), and that nothing was lost
or half-written (the run, the outputs and no temporary file). Commands run in-process
(``vdepth.cli.main``); the signal cases run a real process.
"""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tiny_kitti import BASELINE_M, DATE, FOCAL_FRAC, make_drive, make_tiny_kitti
from vdepth import cli
from vdepth.nets import DepthNet

REPO = Path(__file__).resolve().parents[1]
DRIVE = f"{DATE}_drive_0001_sync"


def vdepth(capsys, *args) -> tuple[int, str, str]:
    """``(exit status, stdout, stderr)`` of ``vdepth ARGS`` run in this process."""
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(err: str, command: str, *needles: str) -> None:
    """stderr's last line is ``vdepth COMMAND: ...`` naming every needle, and it is the only error line."""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines, "no message on stderr"
    last = lines[-1]
    assert last.startswith(f"vdepth {command}: "), last
    assert "Traceback" not in err, err
    for n in needles:
        assert n in last, (n, last)


def messages(err: str) -> list[str]:
    """stderr's lines without tqdm's progress bars (``predict:  0%|...``, redrawn after ``\\r``)."""
    import re

    parts = [p.strip() for line in err.splitlines() for p in line.split("\r")]
    return [p for p in parts if p and not re.match(r"^[\w ]+:\s+\d+%\|", p)]


def digest(folder: Path) -> dict[str, str]:
    """``{relative path: sha1}`` of every file under ``folder``."""
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def no_temporary_files(folder: Path) -> bool:
    return not [p for p in folder.rglob(".*") if p.is_file()]


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def kitti(tmp_path_factory) -> Path:
    return make_tiny_kitti(tmp_path_factory.mktemp("kitti"), drives=("0001",), n_frames=8, height=24, width=40)


def write_config(path: Path, root: Path, **extra) -> Path:
    """A TOML preset of a one-step CPU run on ``root``; ``extra``: ``{"section.key": "TOML value"}``."""
    sections = {"data": {"root": f'"{root}"', "height": "64", "width": "128", "val_fraction": "0.0", "augment": "false"},
                "model": {"base_channels": "4"}, "optim": {"batch_size": "2", "epochs": "1", "max_steps": "1"},
                "runtime": {"num_threads": "1", "progress": "false", "val_at_start": "false", "device": '"cpu"'}}
    for key, value in extra.items():
        section, name = key.split(".")
        sections[section][name] = value
    path.write_text("".join(f"[{s}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()) for s, kv in sections.items()))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, kitti) -> Path:
    """A one-step run on the tiny KITTI tree: its folder holds last.pt (step 1) and train_log.jsonl."""
    folder = tmp_path_factory.mktemp("run")
    cfg = write_config(folder / "a.toml", kitti)
    assert cli.main(["train", "--config", str(cfg), "--out", str(folder / "R")]) == 0
    return folder / "R"


@pytest.fixture()
def old_checkpoint(tmp_path) -> Path:
    """A checkpoint without a stored camera whose config names a relative (synthetic) data root."""
    torch.manual_seed(0)
    net = DepthNet(base_channels=4, n_levels=4)
    cfg = {"data": {"root": "synthetic", "height": 16, "width": 48}, "model": {"base_channels": 4, "n_levels": 4},
           "runtime": {"out_dir": "runs/x"}}
    path = tmp_path / "old.pt"
    torch.save({"config": cfg, "depth_net": net.state_dict(), "pose_net": None}, path)
    return path


def write_image(path: Path, h=30, w=50, seed=0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))
    return path


# ----------------------------------------------------------------------------- 1. runs are never overwritten

def test_train_refuses_a_folder_that_holds_a_run(capsys, tmp_path, trained, kitti):
    before = digest(trained)
    other = write_config(tmp_path / "b.toml", kitti, **{"optim.lr": "2e-4"})
    rc, _, err = vdepth(capsys, "train", "--config", other, "--out", trained)
    assert rc == 2
    one_line_error(err, "train", str(trained), "last.pt at step 1", "--resume", "--overwrite")
    assert digest(trained) == before  # last.pt, train_log.jsonl and config.toml untouched


def test_train_overwrite_replaces_and_resume_continues(capsys, tmp_path, kitti):
    cfg = write_config(tmp_path / "a.toml", kitti)
    out = tmp_path / "R"
    assert vdepth(capsys, "train", "--config", cfg, "--out", out)[0] == 0
    assert vdepth(capsys, "train", "--config", cfg, "--out", out, "--set", "optim.max_steps=2", "--resume")[0] == 0
    assert torch.load(out / "last.pt", weights_only=True)["step"] == 2
    assert vdepth(capsys, "train", "--config", cfg, "--out", out, "--overwrite")[0] == 0
    assert torch.load(out / "last.pt", weights_only=True)["step"] == 1
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", out, "--overwrite", "--resume")
    assert rc == 2
    one_line_error(err, "train", "--resume and --overwrite")


@pytest.mark.parametrize("out, needle", [
    ("", "runtime.out_dir: empty"),
    ("FILE", "is a file"),
    ("FILE/sub", "which is a file"),
    ("x" * 300, "longer than 255"),
])
def test_train_bad_output_folder(capsys, tmp_path, kitti, out, needle, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("not a folder")
    cfg = write_config(tmp_path / "a.toml", kitti)
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", out)
    assert rc == 2
    one_line_error(err, "train", needle)
    assert not (tmp_path / "last.pt").exists() and (tmp_path / "FILE").read_text() == "not a folder"


def test_train_unwritable_output_folder(capsys, tmp_path, kitti, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    if os.geteuid() == 0:  # root writes into read-only folders: play the ordinary user's view of it
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == locked else real_access(p, mode))
    locked.chmod(0o500)
    try:
        rc, _, err = vdepth(capsys, "train", "--config", write_config(tmp_path / "a.toml", kitti), "--out", locked / "R")
    finally:
        locked.chmod(0o700)
    assert rc == 2
    one_line_error(err, "train", str(locked), "not writable")
    assert not (locked / "R").exists()


@pytest.mark.parametrize("out, needle", [("FILE", "FILE"), ("FILE/sub", "FILE/sub"), ("o" * 300, "o" * 300)])
def test_predict_bad_output_folder(capsys, tmp_path, old_checkpoint, out, needle):
    (tmp_path / "FILE").write_text("not a folder")
    img = write_image(tmp_path / "f.png")
    rc, _, err = vdepth(capsys, "predict", img, "--checkpoint", old_checkpoint, "--out", tmp_path / out,
                        "--focal", "30", "--baseline", "0.5")
    assert rc == 2
    one_line_error(err, "predict", needle)
    assert (tmp_path / "FILE").read_text() == "not a folder"


# ----------------------------------------------------------------------------- 2. self-contained checkpoints

def test_checkpoint_stores_the_training_camera_and_predict_uses_it_from_any_folder(capsys, tmp_path, trained,
                                                                                   monkeypatch):
    cam = torch.load(trained / "last.pt", weights_only=True)["camera"]
    assert cam["focal_over_width"] == pytest.approx(FOCAL_FRAC, rel=1e-6)
    assert cam["baseline_m"] == pytest.approx(BASELINE_M, rel=1e-6)
    img = write_image(tmp_path / "in" / "f.png")
    depths = []
    for where in ("a", "b"):
        (tmp_path / where).mkdir()
        monkeypatch.chdir(tmp_path / where)
        rc, out, _ = vdepth(capsys, "predict", img, "--checkpoint", trained / "last.pt", "--out", tmp_path / f"o{where}",
                            "--device", "cpu")
        assert rc == 0 and "camera: checkpoint" in out
        depths.append(np.load(tmp_path / f"o{where}" / "f_depth.npy"))
    assert np.array_equal(depths[0], depths[1])


def test_old_checkpoint_with_a_relative_root_needs_focal_and_baseline(capsys, tmp_path, old_checkpoint):
    img = write_image(tmp_path / "f.png")
    rc, _, err = vdepth(capsys, "predict", img, "--checkpoint", old_checkpoint, "--out", tmp_path / "o")
    assert rc == 2
    one_line_error(err, "predict", "--focal", "--baseline")
    rc, _, _ = vdepth(capsys, "predict", img, "--checkpoint", old_checkpoint, "--out", tmp_path / "o",
                      "--focal", "30", "--baseline", "0.5")
    assert rc == 0 and (tmp_path / "o" / "f_depth.npy").is_file()


# ----------------------------------------------------------------------------- 3. validated values

@pytest.mark.parametrize("args, needle", [
    (["--focal", "0"], "--focal"), (["--focal", "-700"], "--focal"), (["--focal", "nan"], "--focal"),
    (["--focal", "inf"], "--focal"), (["--baseline", "0"], "--baseline"), (["--baseline", "nan"], "--baseline"),
    (["--height", "0"], "--height"), (["--height", "-64"], "--height"), (["--width", "0"], "--width"),
    (["--max-frames", "0"], "--max-frames"), (["--vmax", "nan"], "--vmax"), (["--vmax", "0"], "--vmax"),
    (["--device", "gpu0"], "--device"),
])
def test_predict_impossible_values(capsys, tmp_path, old_checkpoint, args, needle):
    img = write_image(tmp_path / "f.png")
    rc, _, err = vdepth(capsys, "predict", img, "--checkpoint", old_checkpoint, "--out", tmp_path / "o",
                        "--focal", "30", "--baseline", "0.5", *args)
    assert rc == 2
    one_line_error(err, "predict", needle)
    assert not (tmp_path / "o").exists()


def test_predict_checkpoint_with_nan_weights(capsys, tmp_path, old_checkpoint):
    ckpt = torch.load(old_checkpoint, weights_only=True)
    name = next(iter(ckpt["depth_net"]))
    ckpt["depth_net"][name] = torch.full_like(ckpt["depth_net"][name], float("nan"))
    torch.save(ckpt, tmp_path / "nan.pt")
    rc, _, err = vdepth(capsys, "predict", write_image(tmp_path / "f.png"), "--checkpoint", tmp_path / "nan.pt",
                        "--out", tmp_path / "o", "--focal", "30", "--baseline", "0.5")
    assert rc == 2
    one_line_error(err, "predict", "nan.pt", name, "not finite")
    assert not (tmp_path / "o").exists()


def test_checkpoint_of_another_architecture_is_one_line(capsys, tmp_path, old_checkpoint):
    ckpt = torch.load(old_checkpoint, weights_only=True)
    ckpt["depth_net"] = DepthNet(base_channels=8, n_levels=4).state_dict()
    torch.save(ckpt, tmp_path / "other.pt")
    rc, _, err = vdepth(capsys, "predict", write_image(tmp_path / "f.png"), "--checkpoint", tmp_path / "other.pt",
                        "--out", tmp_path / "o", "--focal", "30", "--baseline", "0.5")
    assert rc == 2
    one_line_error(err, "predict", "other.pt", "do not fit", "more")
    assert len(err.strip().splitlines()) == 1


def test_non_finite_network_output_names_the_input(tmp_path):
    from vdepth import predict as P
    from vdepth.errors import InputError
    from vdepth.nets import DepthOutput

    class NanNet(torch.nn.Module):
        def forward(self, img):
            d = torch.full((img.shape[0], 1, *img.shape[-2:]), float("nan"))
            return DepthOutput([d], [d])

    img = write_image(tmp_path / "in" / "f.png")
    with pytest.raises(InputError, match=r"f\.png: the network's disparity is not finite"):
        P.predict_path(NanNet(), img, tmp_path / "o", height=16, width=48, focal_px=30.0, baseline_m=0.5,
                       progress=False)
    assert not list((tmp_path / "o").glob("*"))


def _truncate(path: Path, keep: float = 0.6) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


@pytest.mark.parametrize("ext, needle", [(".jpg", "truncated JPEG"), (".png", "truncated PNG")])
def test_truncated_images_are_reported(capsys, tmp_path, old_checkpoint, ext, needle):
    from vdepth.data.kitti import ImageReadError, read_image_uint8

    img = write_image(tmp_path / f"f{ext}", 120, 160)
    if ext == ".jpg":
        _truncate(img)
        assert cv2.imread(str(img)) is not None  # OpenCV alone decodes it (grey lower part), without a word
    else:
        img.write_bytes(img.read_bytes()[:-12])  # the IEND chunk is lost, the pixels are all there
    with pytest.raises(ImageReadError, match=needle):
        read_image_uint8(img)
    rc, _, err = vdepth(capsys, "predict", img, "--checkpoint", old_checkpoint, "--out", tmp_path / "o",
                        "--focal", "30", "--baseline", "0.5")
    assert rc == 2
    one_line_error(err, "predict", f"f{ext}", needle)


def test_complete_images_with_zero_padding_pass(tmp_path):
    from vdepth.image import truncation_problem

    for ext in (".jpg", ".png"):
        img = write_image(tmp_path / f"f{ext}")
        assert truncation_problem(img) == ""
        img.write_bytes(img.read_bytes() + b"\x00" * 100)
        assert truncation_problem(img) == ""
    (tmp_path / "x.bmp").write_bytes(b"BM" + b"\x00" * 10)
    assert truncation_problem(tmp_path / "x.bmp") == ""  # not a JPEG or PNG: left to the decoder
    (tmp_path / "empty.png").write_bytes(b"")
    assert truncation_problem(tmp_path / "empty.png") == "empty file (0 bytes)"


def test_truncation_check_costs_little(tmp_path):
    from vdepth.image import truncation_problem

    img = write_image(tmp_path / "big.png", 375, 1242)
    t0 = time.perf_counter()
    for _ in range(20):
        cv2.imread(str(img))
    decode = (time.perf_counter() - t0) / 20
    t0 = time.perf_counter()
    for _ in range(20):
        truncation_problem(img)
    check = (time.perf_counter() - t0) / 20
    assert check < 0.2 * decode, (check, decode)


def test_clashing_stems_keep_their_extension(capsys, tmp_path, old_checkpoint):
    write_image(tmp_path / "in" / "a.jpg", seed=1)
    write_image(tmp_path / "in" / "a.png", seed=2)
    write_image(tmp_path / "in" / "b.png", seed=3)
    rc, out, _ = vdepth(capsys, "predict", tmp_path / "in", "--checkpoint", old_checkpoint, "--out", tmp_path / "o",
                        "--focal", "30", "--baseline", "0.5")
    assert rc == 0 and "3 folder frame(s)" in out
    assert sorted(os.listdir(tmp_path / "o")) == ["a.jpg_depth.npy", "a.jpg_disp.png", "a.png_depth.npy",
                                                  "a.png_disp.png", "b_depth.npy", "b_disp.png"]


def test_predict_refuses_to_write_into_its_input_folder(capsys, tmp_path, old_checkpoint):
    write_image(tmp_path / "in" / "a.png")
    before = digest(tmp_path / "in")
    rc, _, err = vdepth(capsys, "predict", tmp_path / "in", "--checkpoint", old_checkpoint, "--out", tmp_path / "in",
                        "--focal", "30", "--baseline", "0.5")
    assert rc == 2
    one_line_error(err, "predict", "input folder", "--out")
    assert digest(tmp_path / "in") == before


@pytest.mark.parametrize("args, needle", [
    (["--height", "0"], "--height"), (["--max-frames", "0"], "--max-frames"), (["--min-depth", "nan"], "--min-depth"),
    (["--max-depth", "inf"], "--max-depth"), (["--min-depth", "90"], "--min-depth, --max-depth"),
])
def test_evaluate_impossible_values(capsys, tmp_path, trained, kitti, args, needle):
    rc, out, err = vdepth(capsys, "evaluate", "--checkpoint", trained / "last.pt", "--data", kitti,
                          "--out", tmp_path / "m.json", *args)
    assert rc == 2
    one_line_error(err, "evaluate", needle)
    assert "abs_rel" not in out and not (tmp_path / "m.json").exists()


def _write_video(path: Path, n: int, h=32, w=48) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    if not writer.isOpened():
        pytest.skip("OpenCV cannot write mp4v here")
    rng = np.random.default_rng(0)
    for _ in range(n):
        writer.write(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    writer.release()
    return path


def test_video_counts_are_the_frames_written_and_the_mp4_is_0644(capsys, tmp_path, old_checkpoint):
    video = _write_video(tmp_path / "v.mp4", 5)
    os.umask(0o022)
    rc, out, _ = vdepth(capsys, "predict", video, "--checkpoint", old_checkpoint, "--out", tmp_path / "o",
                        "--focal", "30", "--baseline", "0.5", "--max-frames", "3")
    assert rc == 0 and "3 video frame(s)" in out
    assert len(list((tmp_path / "o" / "v_depth").glob("*.npy"))) == 3
    assert (tmp_path / "o" / "v_disp.mp4").stat().st_mode & 0o777 == 0o644
    assert no_temporary_files(tmp_path / "o")


# ----------------------------------------------------------------------------- config values

@pytest.mark.parametrize("override, needle", [
    ("optim.time_budget_s=-5", "optim.time_budget_s"), ("optim.time_budget_s=nan", "optim.time_budget_s"),
    ("optim.lr=nan", "optim.lr"), ("optim.lr=inf", "optim.lr"),
    ("loss.lambda_s=-1", "loss.lambda_s"), ("optim.beta1=1.5", "optim.beta1"), ("optim.grad_clip=0", "optim.grad_clip"),
    ("model.max_disp=0", "max_disp"), ("data.height=0", "data.height"), ("data.snippet_length=0", "snippet_length"),
    ("runtime.device=gpu0", "runtime.device"),
])
def test_train_impossible_config_values(capsys, tmp_path, kitti, override, needle):
    cfg = write_config(tmp_path / "a.toml", kitti)
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", tmp_path / "R", "--set", override)
    assert rc == 2
    one_line_error(err, "train", needle)
    assert not (tmp_path / "R").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_train_cuda_without_cuda(capsys, tmp_path, kitti):
    rc, _, err = vdepth(capsys, "train", "--config", write_config(tmp_path / "a.toml", kitti), "--out", tmp_path / "R",
                        "--set", "runtime.device=cuda")
    assert rc == 2
    one_line_error(err, "train", "runtime.device", "cuda")


def test_non_utf8_config(capsys, tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('[runtime]\nout_dir = "caf\xe9"\n'.encode("latin-1"))
    rc, _, err = vdepth(capsys, "train", "--config", bad)
    assert rc == 2
    one_line_error(err, "train", "latin1.toml", "UTF-8")


# ----------------------------------------------------------------------------- 4. one error path

def test_train_data_and_resume_errors_are_one_line(capsys, tmp_path, kitti):
    cfg = write_config(tmp_path / "a.toml", tmp_path / "nowhere")
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", tmp_path / "R")
    assert rc == 2
    one_line_error(err, "train", "nowhere")
    cfg = write_config(tmp_path / "b.toml", kitti)
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", tmp_path / "R2", "--resume", tmp_path / "none.pt")
    assert rc == 2
    one_line_error(err, "train", "none.pt", "not found")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", tmp_path / "R3", "--resume", tmp_path / "junk.pt")
    assert rc == 2
    one_line_error(err, "train", "junk.pt", "not a readable vdepth checkpoint")


def test_resume_with_another_architecture_is_one_line(capsys, tmp_path, trained, kitti):
    cfg = write_config(tmp_path / "a.toml", kitti, **{"model.base_channels": "8"})
    rc, _, err = vdepth(capsys, "train", "--config", cfg, "--out", tmp_path / "R", "--resume", trained / "last.pt")
    assert rc == 2
    one_line_error(err, "train", "last.pt", "do not fit")


@pytest.mark.parametrize("args, needle", [
    (["kitti", "--root", "NOWHERE", "--out", "OUT"], "NOWHERE"),
    (["kitti", "--root", "KITTI", "--out", "OUT", "--snippet-length", "0"], "snippet_length"),
    (["kitti", "--root", "KITTI", "--out", "OUT", "--height", "0"], "height"),
    (["kitti", "--root", "KITTI", "--out", "OUT", "--workers", "0"], "workers"),
    (["kitti", "--root", "KITTI", "--out", "KITTI"], "out_root"),
    (["gt", "--root", "KITTI", "--split", "NOSPLIT.txt", "--out", "OUT/gt.npz"], "NOSPLIT.txt"),
    (["download", "--archives", "NOLIST.txt", "--out", "OUT"], "NOLIST.txt"),
])
def test_prepare_errors_are_one_line(capsys, tmp_path, kitti, args, needle):
    def place(a: str) -> str:
        return (a.replace("NOWHERE", str(tmp_path / "nowhere")).replace("KITTI", str(kitti))
                .replace("OUT", str(tmp_path / "out")).replace("NOSPLIT", str(tmp_path / "nosplit"))
                .replace("NOLIST", str(tmp_path / "nolist")))

    before = digest(kitti)
    rc, _, err = vdepth(capsys, "prepare", *map(place, args))
    assert rc == 2
    one_line_error(err, "prepare", place(needle))
    assert digest(kitti) == before


def test_prepare_kitti_without_a_right_camera_is_an_error(capsys, tmp_path):
    root = make_tiny_kitti(tmp_path / "k", drives=("0001",), right=False)
    rc, _, err = vdepth(capsys, "prepare", "kitti", "--root", root, "--out", tmp_path / "out", "--height", "24",
                        "--width", "40", "--no-progress", "--workers", "1")
    assert rc == 2
    one_line_error(err, "prepare", "0 training snippets", "image_03")
    assert len(list((tmp_path / "out").rglob("*.png"))) == 8  # the frames were written all the same


def test_prepare_gt_refuses_an_empty_scan(capsys, tmp_path):
    root = make_tiny_kitti(tmp_path / "k", drives=("0001",))
    velo = root / DATE / DRIVE / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    (velo / "0000000003.bin").write_bytes(b"")
    split = tmp_path / "split.txt"
    split.write_text(f"{DATE}/{DRIVE} 3 l\n")
    rc, _, err = vdepth(capsys, "prepare", "gt", "--root", root, "--split", split, "--out", tmp_path / "gt.npz")
    assert rc == 2
    one_line_error(err, "prepare", f"{DRIVE} 0000000003 l", "no ground-truth point")
    assert not (tmp_path / "gt.npz").exists()


def test_evaluate_pose_without_poses_fails_before_the_depth_metrics(capsys, tmp_path, trained, kitti):
    rc, out, err = vdepth(capsys, "evaluate", "--checkpoint", trained / "last.pt", "--data", kitti, "--pose",
                          "--device", "cpu")
    assert rc == 2
    one_line_error(err, "evaluate", "--pose", "poses")
    assert "abs_rel" not in out


def test_evaluate_bad_device(capsys, tmp_path, trained, kitti):
    rc, _, err = vdepth(capsys, "evaluate", "--checkpoint", trained / "last.pt", "--data", kitti, "--device", "gpu0")
    assert rc == 2
    one_line_error(err, "evaluate", "--device", "gpu0")


def test_debug_shows_the_traceback(capsys, tmp_path):
    rc = cli.main(["--debug", "train", "--config", str(tmp_path / "missing.toml")])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" in err and err.strip().splitlines()[-1].startswith("vdepth train: ")


def test_a_genuine_bug_keeps_its_traceback(monkeypatch):
    import vdepth.train as train

    def broken(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(train, "run_cli", broken)
    with pytest.raises(ZeroDivisionError):
        cli.main(["train", "--config", "x.toml"])


# ----------------------------------------------------------------------------- signals (real processes)

def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def _wait_for(predicate, proc, timeout=120.0) -> None:
    t0 = time.time()
    while not predicate():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, "timed out"
        time.sleep(0.05)


def test_sigterm_during_a_video_predict_exits_143_and_leaves_no_temporary_file(tmp_path, old_checkpoint):
    video = _write_video(tmp_path / "v.mp4", 400, 64, 96)
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "vdepth.cli", "predict", str(video), "--checkpoint",
                             str(old_checkpoint), "--out", str(out), "--focal", "30", "--baseline", "0.5",
                             "--device", "cpu"], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(lambda: out.is_dir() and list(out.glob(".v_disp.*.mp4")), proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err.decode()
    assert "SIGTERM" in err.decode()
    assert no_temporary_files(out) and not (out / "v_disp.mp4").exists()


def test_sigterm_during_training_exits_143_with_last_pt(tmp_path, kitti):
    cfg = write_config(tmp_path / "a.toml", kitti, **{"optim.max_steps": "100000", "optim.epochs": "100000",
                                                       "runtime.log_every": "1"})
    out = tmp_path / "R"
    proc = subprocess.Popen([sys.executable, "-m", "vdepth.cli", "train", "--config", str(cfg), "--out", str(out)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(lambda: (out / "train_log.jsonl").is_file() and (out / "train_log.jsonl").stat().st_size > 0, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err.decode()
    assert (out / "last.pt").is_file() and no_temporary_files(out)


def test_an_empty_velodyne_scan_is_skipped_and_named(capsys, tmp_path, trained):
    from vdepth.evaluate import evaluate_drives

    root = make_tiny_kitti(tmp_path / "k", drives=("0001",), height=24, width=40)
    velo = root / DATE / DRIVE / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    rng = np.random.default_rng(0)
    # Velodyne x forward, y left, z up: points 5-15 m ahead, inside the camera's view
    pts = np.stack([rng.uniform(5, 15, 400), rng.uniform(-1, 1, 400), rng.uniform(-0.3, 0.3, 400),
                    np.ones(400)], 1).astype("<f4")
    pts.tofile(velo / "0000000003.bin")
    (velo / "0000000004.bin").write_bytes(b"")
    torch.manual_seed(0)
    result = evaluate_drives(DepthNet(base_channels=4, n_levels=4), root, height=64, width=128, crop=None,
                             post_process="none")
    assert result["settings"]["n_frames"] == 1
    assert result["settings"]["skipped"] == [f"{DRIVE} 0000000004"]
    rc, out, _ = vdepth(capsys, "evaluate", "--checkpoint", trained / "last.pt", "--data", root, "--crop", "none",
                        "--device", "cpu")
    assert rc == 0 and f"skipped 1 frame(s) without ground truth: {DRIVE} 0000000004" in out


def test_sigterm_to_the_process_group_leaves_no_temporary_file_from_worker_processes(tmp_path):
    """``timeout`` and ``docker stop`` signal the whole group: the synthetic world's worker processes
    unwind too (their atomic writes remove their temporary files) and the command exits 143."""
    out = tmp_path / "world"
    proc = subprocess.Popen([sys.executable, "-m", "vdepth.cli", "prepare", "synthetic", str(out), "--drives", "2",
                             "--frames", "200", "--height", "64", "--width", "128", "--workers", "2"],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    _wait_for(lambda: len(list(out.rglob("*.png"))) >= 6, proc)
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err.decode()
    assert no_temporary_files(out)



@pytest.mark.parametrize("stage", ["made", "removing"])
def test_a_signal_right_after_the_temporary_file_is_made_or_while_it_is_removed_leaves_nothing(tmp_path, monkeypatch,
                                                                                              stage):
    """The window the group SIGTERM above hits at random under load, made certain: the signal lands
    just after the temporary file was made (before its name reached the code that removes it), or
    just before a failed write's clean-up removes it. The write stops either way, and nothing is left."""
    from vdepth import atomic
    from vdepth.errors import Terminated, sigterm_as_interrupt

    real = {"made": os.open, "removing": os.unlink}[stage]
    fired = []

    def signal_once():
        if not fired:
            fired.append(True)
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):  # bytecodes after the signal: its handler runs in here
                pass

    def open_then_signal(*args, **kwargs):
        fd = real(*args, **kwargs)
        signal_once()
        return fd

    def signal_then_unlink(*args, **kwargs):
        signal_once()
        return real(*args, **kwargs)

    previous = signal.getsignal(signal.SIGTERM)
    sigterm_as_interrupt()
    try:
        if stage == "made":
            monkeypatch.setattr(os, "open", open_then_signal)
            with pytest.raises(Terminated):
                atomic.atomic_write_text(tmp_path / "a.json", "{}")
        else:
            monkeypatch.setattr(os, "unlink", signal_then_unlink)
            with pytest.raises(Terminated):
                with atomic.atomic_path(tmp_path / "a.json") as tmp:
                    tmp.write_text("half")
                    raise OSError("the writer failed")
    finally:
        monkeypatch.undo()
        signal.signal(signal.SIGTERM, previous)
    assert fired
    assert not (tmp_path / "a.json").exists()
    assert no_temporary_files(tmp_path), sorted(p.name for p in tmp_path.iterdir())

# ----------------------------------------------------------------------------- --debug for predict and evaluate

@pytest.mark.parametrize("command, args, needle", [
    ("predict", ["IMG", "--checkpoint", "CKPT", "--out", "OUT", "--focal", "0"], "--focal"),
    ("predict", ["IMG", "--checkpoint", "NONE", "--out", "OUT"], "none.pt"),
    ("evaluate", ["--checkpoint", "NONE", "--data", "KITTI"], "none.pt"),
    ("evaluate", ["--checkpoint", "CKPT", "--data", "KITTI", "--drives", "nope"], "'nope' not found"),
])
def test_debug_shows_the_traceback_of_predict_and_evaluate(capsys, tmp_path, old_checkpoint, kitti, command, args,
                                                          needle):
    args = [{"IMG": str(write_image(tmp_path / "f.png")), "CKPT": str(old_checkpoint), "NONE": str(tmp_path / "none.pt"),
             "OUT": str(tmp_path / "o"), "KITTI": str(kitti)}.get(a, a) for a in args]
    rc, _, err = vdepth(capsys, command, *args)
    assert rc == 2
    one_line_error(err, command, needle)
    assert len(messages(err)) == 1, err
    rc, _, err = vdepth(capsys, "--debug", command, *args)
    assert rc == 2 and "Traceback" in err
    assert err.strip().splitlines()[-1].startswith(f"vdepth {command}: ") and needle in err.strip().splitlines()[-1]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command, target", [("predict", "predict_path"), ("evaluate", "evaluate_drives")])
def test_a_bug_in_predict_or_evaluate_keeps_its_traceback(capsys, tmp_path, trained, kitti, monkeypatch, command,
                                                          target):
    """A plain ValueError from inside (not one of the project's errors) is a bug: not turned into one line."""
    import importlib

    def broken(*a, **k):
        raise ValueError("a bug")

    monkeypatch.setattr(importlib.import_module(f"vdepth.{command}"), target, broken)
    args = ([str(write_image(tmp_path / "f.png")), "--out", str(tmp_path / "o")] if command == "predict"
            else ["--data", str(kitti)])
    with pytest.raises(ValueError, match="a bug"):
        cli.main([command, "--checkpoint", str(trained / "last.pt"), "--device", "cpu", *args])


# ----------------------------------------------------------------------------- --overwrite: demo, ablate, crossval

SYNTHETIC_TINY = ["data.synthetic_drives=2", "data.val_drives=[]", "data.synthetic_frames=8", "data.synthetic_height=64",
                  "data.synthetic_width=128", "data.height=64", "data.width=128", "model.base_channels=4",
                  "optim.max_steps=2", "optim.batch_size=2", "runtime.progress=false", "runtime.num_threads=1",
                  "runtime.val_at_start=false"]
KITTI_TINY = ["data.height=64", "data.width=128", "model.base_channels=4", "optim.max_steps=2", "optim.batch_size=2",
              "data.holdout_frames=4", "runtime.progress=false", "runtime.num_threads=1", "runtime.val_at_start=false",
              "data.augment=false", "loss.hint_weight=0"]


@pytest.fixture()
def no_training(monkeypatch):
    """Bad input must fail before any data is written or any training starts: if it did not, fail at once
    (and not minutes later, after a real demo)."""
    from vdepth import demo, synthetic, train
    from vdepth.synthetic import cli as synthetic_cli

    for module, name in ((train, "fit"), (demo, "prepare_data"), (synthetic, "make_world"),
                         (synthetic_cli, "make_world")):
        monkeypatch.setattr(module, name, lambda *a, _name=name, **k: pytest.fail(f"{_name} was called"))


class FitCalled(Exception):
    """Raised by the stand-in for ``train.fit``: the job got as far as training (no real training in these tests)."""


def _old_run(folder: Path, cfg, step: int = 5) -> None:
    """A run of ``cfg`` at ``step`` in ``folder``, as train_within_budget leaves it (last.pt, log, marker)."""
    import dataclasses

    folder.mkdir(parents=True, exist_ok=True)
    torch.save({"config": dataclasses.asdict(cfg), "depth_net": {}, "step": step, "epoch": 1, "elapsed_s": 3.0},
               folder / "last.pt")
    (folder / "train_log.jsonl").write_text('{"kind": "train", "step": %d}\n' % step)


def _job(command: str, out: Path, kitti_root: Path, monkeypatch) -> tuple[list[str], Path, object]:
    """``(argv, the folder its first training writes to, that training's config with another base_channels)``."""
    import json

    from vdepth import demo, runs

    configs = REPO / "configs"
    if command == "crossval":
        monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(kitti_root))
        d01, d09 = f"{DATE}_drive_0001_sync", f"{DATE}_drive_0009_sync"
        sets = KITTI_TINY + [f"data.train_drives={json.dumps([d09])}", f"data.eval_drives={json.dumps([d01])}",
                             "data.val_drives=[]"]
        folder = out / f"test_{d01}"
        cfg = runs.load_job_config(configs / "kitti_subset_cpu.toml", "kitti", sets + ["model.base_channels=8"], folder)
        return ["crossval", "--data", "kitti", "--out", str(out), "--set", *KITTI_TINY], folder, cfg
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    folder = out / ("train" if command == "demo" else "full")
    cfg = runs.load_job_config(configs / "synthetic_cpu.toml", "synthetic", SYNTHETIC_TINY + ["model.base_channels=8"],
                               folder, synthetic_dir=out / "synthetic_world")
    monkeypatch.setattr(demo, "prepare_data", lambda cfg, kind: {"kind": kind})  # no world: training is never reached
    extra = ["--variants", "full"] if command == "ablate" else []
    return [command, "--data", "synthetic", "--out", str(out), *extra, "--set", *SYNTHETIC_TINY], folder, cfg


@pytest.fixture(scope="module")
def two_stereo_drives(tmp_path_factory) -> Path:
    return make_tiny_kitti(tmp_path_factory.mktemp("kitti2"), drives=("0001", "0009"), n_frames=10, height=64, width=160)


@pytest.mark.parametrize("command", ["demo", "ablate", "crossval"])
def test_a_folder_of_another_config_is_refused_naming_its_step_and_overwrite(capsys, tmp_path, monkeypatch,
                                                                            two_stereo_drives, command):
    from vdepth import train

    out = tmp_path / "R"
    argv, folder, other = _job(command, out, two_stereo_drives, monkeypatch)
    _old_run(folder, other, step=5)
    before = digest(out)
    monkeypatch.setattr(train, "fit", lambda *a, **k: pytest.fail("a folder of another config was trained in"))
    rc, _, err = vdepth(capsys, *argv)
    assert rc == 2
    one_line_error(err, command, "another config", "model.base_channels (8 there, 4 now)", "holds step 5",
                   "--overwrite")
    assert len(messages(err)) == 1, err
    assert digest(out) == before  # nothing of the old run was touched, nothing was added


@pytest.mark.parametrize("command", ["demo", "ablate", "crossval"])
def test_overwrite_deletes_the_previous_run_and_starts_afresh(capsys, tmp_path, monkeypatch, two_stereo_drives,
                                                             command):
    from vdepth import train

    out = tmp_path / "R"
    argv, folder, other = _job(command, out, two_stereo_drives, monkeypatch)
    _old_run(folder, other, step=5)
    (out / "state.json").write_text('{"stages": {}, "invocations": []}')
    (out / "stale_report.md").write_text("the old run's report")
    seen = []

    def fit_spy(cfg, resume=None, **kw):
        seen.append((Path(cfg.runtime.out_dir), resume, sorted(p.name for p in Path(cfg.runtime.out_dir).glob("*"))))
        raise FitCalled

    monkeypatch.setattr(train, "fit", fit_spy)
    with pytest.raises(FitCalled):
        cli.main([*argv, "--overwrite"])
    capsys.readouterr()
    (where, resume, files), = seen[:1]
    assert where == folder and resume is None and "last.pt" not in files  # afresh: no checkpoint to resume
    assert not (out / "stale_report.md").exists() and out.is_dir()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # the old folder, moved aside, is gone


def test_overwrite_refuses_a_folder_that_holds_no_run(capsys, tmp_path, monkeypatch, no_training):
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    mine = tmp_path / "my_photos"
    mine.mkdir()
    (mine / "holiday.jpg").write_bytes(b"precious")
    rc, _, err = vdepth(capsys, "demo", "--data", "synthetic", "--out", mine, "--overwrite", "--set", *SYNTHETIC_TINY)
    assert rc == 2
    one_line_error(err, "demo", str(mine), "holds no vdepth run", "not deleting")
    assert (mine / "holiday.jpg").read_bytes() == b"precious" and sorted(os.listdir(mine)) == ["holiday.jpg"]


def test_overwrite_refuses_the_current_folder(capsys, tmp_path, monkeypatch, no_training):
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    (tmp_path / "state.json").write_text("{}")
    monkeypatch.chdir(tmp_path)
    rc, _, err = vdepth(capsys, "ablate", "--data", "synthetic", "--out", ".", "--overwrite", "--variants", "full",
                        "--set", *SYNTHETIC_TINY)
    assert rc == 2
    one_line_error(err, "ablate", "current folder", "not deleting")
    assert (tmp_path / "state.json").read_text() == "{}"



def test_what_an_interrupted_overwrite_left_aside_goes_at_the_next_start(tmp_path):
    """``--overwrite`` renames the old run to ``.<name>.overwritten.<pid>`` and then deletes it; killed in
    between, the next job in that folder deletes the leftover, unless its process still runs."""
    from vdepth.runs import start_run_folder

    out = tmp_path / "run[1]"  # glob characters in the name are matched literally
    gone, running, other = (tmp_path / ".run[1].overwritten.2147483646", tmp_path / f".run[1].overwritten.{os.getppid()}",
                            tmp_path / ".run2.overwritten.2147483646")
    for folder in (gone, running, other):
        (folder / "train").mkdir(parents=True)
        (folder / "train" / "last.pt").write_bytes(b"old")
    start_run_folder(out, [], overwrite=True)
    assert not gone.exists()
    assert (running / "train" / "last.pt").is_file()  # its process may still be deleting it
    assert (other / "train" / "last.pt").is_file()    # another run's

@pytest.mark.parametrize("examples", ["0", "-1"])
def test_demo_examples_must_be_positive(capsys, tmp_path, monkeypatch, no_training, examples):
    """``--examples`` is the number of frames in the depth figure the report shows: there is always one."""
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    rc, _, err = vdepth(capsys, "demo", "--data", "synthetic", "--out", tmp_path / "o", "--examples", examples)
    assert rc == 2
    one_line_error(err, "demo", "--examples", f"got {examples}")
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- more bad inputs, every command

@pytest.mark.parametrize("args, needle", [
    (["export", "--checkpoint", "CKPT", "--out", "T/e.onnx", "--opset", "3"], "--opset"),
    (["export", "--checkpoint", "CKPT", "--out", "T/e.onnx", "--opset", "99"], "--opset"),
    (["export", "--checkpoint", "CKPT", "--out", "T"], "is a folder"),
    (["export", "--checkpoint", "CKPT", "--out", "T/FILE/e.onnx"], "FILE is a file"),
    (["export", "--checkpoint", "T", "--out", "T/e.onnx"], "is a folder; name the .pt file"),
    (["predict", "IMG", "--checkpoint", "CKPT", "--out", "T/o", "--backend", "onnxruntime", "--onnx", "T/none.onnx"],
     "none.onnx: ONNX file not found"),
    (["predict", "IMG", "--checkpoint", "CKPT", "--out", "T/o", "--backend", "onnxruntime", "--onnx", "T/FILE"],
     "FILE: not a loadable ONNX model"),
    (["predict", "IMG", "--checkpoint", "CKPT", "--out", "T/o", "--onnx", "T/none.onnx"], "--onnx: applies to"),
    (["predict", "T/empty.png", "--checkpoint", "CKPT", "--out", "T/o", "--no-depth"], "empty.png: empty file"),
    (["predict", "IMG", "--checkpoint", "CKPT", "--out", "T/o", "--vmax", "inf"], "--vmax"),
    (["evaluate", "--checkpoint", "CKPT", "--data", "KITTI", "--out", "T/FILE/m.json"], "FILE is a file"),
    (["evaluate", "--checkpoint", "CKPT", "--data", "KITTI", "--out", "T"], "--out: "),
    (["evaluate", "--checkpoint", "CKPT", "--data", "T/FILE"], "FILE: KITTI root folder not found"),
    (["demo", "--data", "synthetic", "--out", "T/o", "--budget-minutes", "inf"], "--budget-minutes"),
    (["demo", "--data", "synthetic", "--out", "T/o", "--budget-minutes", "nan"], "--budget-minutes"),
    (["ablate", "--data", "synthetic", "--out", "T/o", "--budget-minutes", "-2"], "--budget-minutes"),
    (["crossval", "--data", "synthetic", "--out", "T/o", "--budget-minutes", "0"], "--budget-minutes"),
    (["crossval", "--data", "synthetic", "--out", "T/o"], "holds no synthetic world"),
    (["prepare", "synthetic", "T/o", "--drives", "0"], "--drives"),
    (["prepare", "synthetic", "T/o", "--frames", "0"], "--frames"),
    (["prepare", "synthetic", "T/o", "--height", "1"], "--height"),
    (["prepare", "synthetic", "T/o", "--blur-px", "nan"], "--blur-px"),
])
def test_more_bad_inputs_are_one_line_and_write_nothing(capsys, tmp_path, monkeypatch, no_training, old_checkpoint,
                                                        kitti, args, needle):
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    (tmp_path / "FILE").write_text("not a folder, not a model")
    (tmp_path / "empty.png").write_bytes(b"")
    img = write_image(tmp_path / "in" / "f.png")
    before = sorted(os.listdir(tmp_path))

    def place(a: str) -> str:
        a = {"CKPT": str(old_checkpoint), "IMG": str(img), "KITTI": str(kitti)}.get(a, a)
        return str(tmp_path) + a[1:] if a == "T" or a.startswith("T/") else a

    args = [place(a) for a in args]
    rc, _, err = vdepth(capsys, *args)
    assert rc == 2
    one_line_error(err, args[0], place(needle) if needle.startswith("T/") else needle)
    assert len(messages(err)) == 1, err
    assert sorted(os.listdir(tmp_path)) == before and (tmp_path / "FILE").read_text() == "not a folder, not a model"


def test_evaluate_names_the_frame_of_a_non_finite_disparity(tmp_path):
    from tiny_kitti import add_velodyne

    from vdepth.errors import CheckpointError
    from vdepth.evaluate import evaluate_drives
    from vdepth.nets import DepthOutput

    class NanNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))

        def forward(self, img):
            d = torch.full((img.shape[0], 1, *img.shape[-2:]), float("nan"))
            return DepthOutput([d], [d])

    root = make_tiny_kitti(tmp_path / "k", drives=("0001",), height=24, width=40)
    add_velodyne(root / DATE / DRIVE, [2])
    with pytest.raises(CheckpointError, match=rf"{DRIVE} frame 0000000002: the network's disparity is not finite"):
        evaluate_drives(NanNet(), root, height=16, width=32, crop=None, post_process="none")


def test_pose_on_a_drive_shorter_than_a_snippet_is_a_data_error(tmp_path):
    from tiny_kitti import add_odometry_poses

    from vdepth.errors import DataError
    from vdepth.evaluate import evaluate_pose
    from vdepth.nets import PoseMaskNet

    root = make_tiny_kitti(tmp_path / "k", drives=("0001",), n_frames=3, height=24, width=40)
    add_odometry_poses(root / DATE / DRIVE, 3)
    with pytest.raises(DataError, match=r"no 5-frame snippet in \['2011_09_26_drive_0001_sync'\] \(3 frames\)"):
        evaluate_pose(PoseMaskNet(n_frames=5), root, height=16, width=32, snippet_length=5)
