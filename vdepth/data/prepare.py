"""``vdepth prepare``: one-off data steps, each a function here and a thin command.

* :func:`prepare_kitti` (``vdepth prepare kitti``): resize every left/right frame of KITTI-layout
  drives to the training resolution, into a KITTI-layout tree whose calibration files are rescaled to
  match (``S_rect_0x``, ``P_rect_0x``: intrinsics scaled like ``geometry.scale_intrinsics``, the
  baseline unchanged), plus ``snippets.txt`` listing every training snippet with its intrinsics.
  :class:`~vdepth.data.snippets.SnippetDataset` reads the result directly (no resize at load time).
  Parallel over frames (threads: OpenCV releases the GIL) with a progress bar; idempotent and resumable: every file is written to a
  temporary name and renamed, existing outputs are kept, so a killed run leaves no half-written
  file and the next run continues where it stopped.
* :func:`export_gt_depth` (``vdepth prepare gt``): LiDAR (or exact, synthetic) ground-truth depth of
  every entry of an evaluation split into one compressed ``.npz``, which records the pixel convention
  of its LiDAR projection (``vdepth.data.kitti.GT_CONVENTIONS``); :func:`load_gt_depths` refuses a
  file of another convention than the one asked for.
* ``vdepth prepare download``: :func:`vdepth.data.download.download_kitti`.
* ``vdepth prepare synthetic``: :func:`vdepth.synthetic.make_world` (its own arguments, those of
  ``data_prep/make_synthetic.py``).

Taught in ``00_data_tour``.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..errors import DataError, InputError, run_command
from ..image import resize_image
from .kitti import (CAM_TO_CAM, DEFAULT_GT_CONVENTION, GT_CONVENTIONS, VELO_TO_CAM, Drive, atomic_write_bytes,
                    atomic_write_text, check_split, find_drives, frame_id, get_drive, load_gt_depth, parse_calib_file,
                    read_calib, read_image_uint8, read_split)
from .snippets import read_static_frames, snippets_of_drive

__all__ = ["prepare_kitti", "rescale_cam_to_cam", "export_gt_depth", "load_gt_depths", "PrepareError",
           "add_cli_arguments", "run_cli", "main"]

INFO_FILE = "prepare_info.json"
SNIPPETS_FILE = "snippets.txt"
# Files of export_gt_depth written before the convention was recorded used the pixel-centre rule.
LEGACY_GT_CONVENTION = "pixel_centre"


class PrepareError(DataError, RuntimeError):
    """Some frames could not be prepared (the message lists every one)."""


# --------------------------------------------------------------------------------------------
# prepare_kitti
# --------------------------------------------------------------------------------------------

def rescale_cam_to_cam(text_lines: Sequence[str], sizes_hw: dict[str, tuple[int, int]], height: int,
                       width: int) -> str:
    """``calib_cam_to_cam.txt`` content for images resized to ``height x width``.

    ``S_rect_0x`` becomes ``W H``; ``P_rect_0x`` becomes ``S @ P`` with the pixel-centre scaling
    ``S = [[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]]`` (what ``scale_intrinsics`` does
    to ``K``); the projection stays exact and the baseline ``P[0, 3] / P[0, 0]`` moves by
    ``(sx - 1) P[2, 3] / (2 sx fx)`` (about 1e-6 m on KITTI). Other lines are copied.
    """
    out = []
    for line in text_lines:
        key, sep, value = line.partition(":")
        key = key.strip()
        if sep and key.startswith(("S_rect_", "P_rect_")):
            cam = key[-2:]
            H0, W0 = sizes_hw.get(cam, sizes_hw["02"])
            sx, sy = width / W0, height / H0
            if key.startswith("S_rect_"):
                line = f"{key}: {float(width):.6e} {float(height):.6e}"
            else:
                P = np.array([float(v) for v in value.split()]).reshape(3, 4)
                S = np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1.0]])
                line = f"{key}: " + " ".join(f"{v:.12e}" for v in (S @ P).ravel())
        out.append(line.rstrip("\n"))
    return "\n".join(out) + "\n"


def _encode(img_rgb: np.ndarray, ext: str) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext in (".jpg", ".jpeg") else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(ext, cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise PrepareError(f"cannot encode an image as {ext}")
    return buf.tobytes()


def _resize_job(job: tuple[str, str, int, int, str, tuple[int, int]]) -> tuple[str, str | None]:
    """Read, check the size, resize, encode, write atomically; returns ``(dst, error or None)``."""
    src, dst, height, width, ext, expected_hw = job
    try:
        img = read_image_uint8(src)
        if img.shape[:2] != tuple(expected_hw):
            return dst, (f"{src}: image is {img.shape[1]}x{img.shape[0]}, the calibration (S_rect) says "
                         f"{expected_hw[1]}x{expected_hw[0]}")
        atomic_write_bytes(dst, _encode(resize_image(img, height, width), ext))
        return dst, None
    except (OSError, ValueError, PrepareError) as e:
        return dst, str(e)


def _clean_stale_tmp(folder: Path) -> int:
    """Remove temporary files a killed run left (``.NAME.XXXX.tmp``) in ``folder``."""
    n = 0
    if folder.is_dir():
        for entry in os.scandir(folder):
            if entry.name.startswith(".") and entry.name.endswith(".tmp") and entry.is_file():
                os.unlink(entry.path)
                n += 1
    return n


def _select(drives: list[Drive], names: Iterable[str] | None) -> list[Drive]:
    if names is None:
        return drives
    return [get_drive(drives, n) for n in ([names] if isinstance(names, str) else names)]


def prepare_kitti(root: str | os.PathLike, out_root: str | os.PathLike, height: int = 256, width: int = 512,
                  drives: Iterable[str] | None = None, snippet_length: int = 3, static_frames=None,
                  ext: str = ".png", workers: int | None = None, progress: bool = True,
                  limit: int | None = None) -> dict:
    """Resize the drives under ``root`` to ``height x width`` into ``out_root`` (see the module docstring).

    ``workers``: threads (default: the CPU count, at most 8; 1 runs inline). ``limit``
    stops after that many new frames (for benchmarks and tests of resumption). Returns counts:
    ``written``, ``existing``, ``failed``, ``snippets``, ``seconds``. Raises :class:`PrepareError`
    listing every frame that failed, after writing all the others (a rerun retries only those).
    """
    t0 = time.perf_counter()
    for name, value, low in (("height", height, 1), ("width", width, 1), ("snippet_length", snippet_length, 3),
                             ("workers", workers, 1), ("limit", limit, 0)):
        if value is not None and not int(value) >= low:
            raise InputError(f"{name}: expected an integer >= {low}, got {value}")
    ext = ext if ext.startswith(".") else "." + ext
    if ext not in (".png", ".jpg", ".jpeg"):
        raise DataError(f"ext: expected .png or .jpg, got {ext!r}")
    root, out_root = Path(root), Path(out_root)
    if root.resolve() == out_root.resolve():
        raise DataError(f"out_root: must differ from root ({root})")
    selected = _select(find_drives(root), drives)
    info_path = out_root / INFO_FILE
    params = {"height": int(height), "width": int(width), "ext": ext, "source": str(root.resolve())}
    if info_path.is_file():
        old = json.loads(info_path.read_text())
        if any(old.get(k) != v for k, v in params.items() if k != "source"):
            raise DataError(f"{out_root}: already holds frames prepared with "
                             f"{ {k: old.get(k) for k in params if k != 'source'} }; asked for "
                             f"{ {k: v for k, v in params.items() if k != 'source'} }: use another folder")
    out_root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(info_path, json.dumps({**params, "complete": False}, indent=1) + "\n")

    jobs, existing = [], 0
    calibs = {}
    for d in selected:
        if d.date not in calibs:
            calibs[d.date] = calib = read_calib(root / d.date)
            sizes = {"02": calib.image_size_hw, "03": calib.image_size_hw_03 or calib.image_size_hw}
            lines = (root / d.date / CAM_TO_CAM).read_text(encoding="utf-8").splitlines()
            entries = parse_calib_file(root / d.date / CAM_TO_CAM)
            for c in ("00", "01"):
                if f"S_rect_{c}" in entries:
                    w, h = (float(v) for v in entries[f"S_rect_{c}"][1].split())
                    sizes[c] = (int(h), int(w))
            atomic_write_text(out_root / d.date / CAM_TO_CAM, rescale_cam_to_cam(lines, sizes, height, width))
            atomic_write_bytes(out_root / d.date / VELO_TO_CAM, (root / d.date / VELO_TO_CAM).read_bytes())
        calib = calibs[d.date]
        for cam, frames, src_ext, size_hw in (
                (2, d.frames, d.ext_left, calib.image_size_hw),
                (3, d.right_frames, d.ext_right, calib.image_size_hw_03 or calib.image_size_hw)):
            if not frames:
                continue
            src_dir = Path(d.path) / f"image_0{cam}"
            dst_dir = out_root / d.date / d.name / f"image_0{cam}"
            _clean_stale_tmp(dst_dir / "data")
            if (src_dir / "timestamps.txt").is_file():
                atomic_write_bytes(dst_dir / "timestamps.txt", (src_dir / "timestamps.txt").read_bytes())
            for f in frames:
                dst = dst_dir / "data" / (f + ext)
                if dst.is_file():
                    existing += 1
                else:
                    jobs.append((str(src_dir / "data" / (f + src_ext)), str(dst), int(height), int(width), ext,
                                 tuple(size_hw)))
    if limit is not None:
        jobs = jobs[: int(limit)]

    failures = _run_jobs(jobs, workers, progress)
    n_snippets = _write_snippets(out_root, selected, calibs, height, width, snippet_length, static_frames)
    complete = not failures and limit is None
    atomic_write_text(info_path, json.dumps({**params, "complete": complete,
                                             "drives": [d.rel for d in selected]}, indent=1) + "\n")
    stats = {"written": len(jobs) - len(failures), "existing": existing, "failed": len(failures),
             "snippets": n_snippets, "seconds": time.perf_counter() - t0}
    if failures:
        raise PrepareError(f"{len(failures)} frames could not be prepared (the other {stats['written']} were "
                           f"written; rerun to retry):\n  " + "\n  ".join(failures))
    return stats


def _run_jobs(jobs: list, workers: int | None, progress: bool) -> list[str]:
    if workers is None:
        workers = min(8, os.cpu_count() or 1)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(jobs), unit="frame", desc="prepare", file=sys.stderr)
    failures = []

    def record(result):
        if result[1] is not None:
            failures.append(result[1])
        if bar is not None:
            bar.update(1)

    try:
        if workers <= 1 or len(jobs) < 2:
            for job in jobs:
                record(_resize_job(job))
        else:
            # Threads, not processes: imread, resize, imencode and file writes release the GIL, and a
            # forked pool can hang on OpenCV/torch thread-pool locks a parent already holds.
            with ThreadPoolExecutor(max_workers=workers) as pool:
                for result in pool.map(_resize_job, jobs):
                    record(result)
    finally:
        if bar is not None:
            bar.close()
    return failures


def _write_snippets(out_root: Path, drives: list[Drive], calibs, height, width, snippet_length, static_frames) -> int:
    """``snippets.txt``: ``DATE/DRIVE TARGET_ID fx fy cx cy baseline_m`` at the prepared resolution."""
    static = read_static_frames(static_frames) if static_frames is not None else set()
    lines = []
    for d in drives:
        if not d.right_frames:
            continue
        prepared = read_calib(out_root / d.date)
        fx, fy, cx, cy = prepared.K_02[0, 0], prepared.K_02[1, 1], prepared.K_02[0, 2], prepared.K_02[1, 2]
        right = set(d.right_frames)
        for ids in snippets_of_drive(d, snippet_length):
            tgt = ids[len(ids) // 2]
            if tgt in right and (d.name, tgt) not in static:
                lines.append(f"{d.rel} {tgt} {fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f} {prepared.baseline_m:.6f}\n")
    atomic_write_text(out_root / SNIPPETS_FILE, "".join(lines))
    return len(lines)


# --------------------------------------------------------------------------------------------
# export_gt_depth
# --------------------------------------------------------------------------------------------

def export_gt_depth(root: str | os.PathLike, entries, out_path: str | os.PathLike,
                    convention: str = DEFAULT_GT_CONVENTION) -> dict:
    """Ground-truth depth of every split entry (a split file path or entries) into one ``.npz``.

    The file holds ``entries`` (``N`` strings ``'DATE/DRIVE FRAME SIDE'``), ``convention`` (the LiDAR
    pixel rule of :func:`vdepth.data.kitti.velodyne_to_depth`) and ``depth_00000``, ``depth_00001``,
    ... (``H x W`` float32 metres, 0 = none, each at its image's original size; sizes differ between
    dates). Entries lacking an image or ground truth are reported all at once. Read it back with
    :func:`load_gt_depths`.
    """
    if convention not in GT_CONVENTIONS:
        raise DataError(f"convention: expected one of {GT_CONVENTIONS}, got {convention!r}")
    root = Path(root)
    if isinstance(entries, (str, os.PathLike)):
        entries = read_split(entries)
    entries = list(entries)
    if not entries:
        raise DataError("export_gt_depth: the split has no entries")
    check_split(root, entries, require_gt=True)
    drives = {d.rel: d for d in find_drives(root)}
    calibs = {}
    arrays = {"entries": np.array([f"{r} {frame_id(f)} {s}" for r, f, s in entries]), "convention": np.array(convention)}
    n_points, empty = 0, []
    for i, (rel, f, side) in enumerate(entries):
        d = drives[rel.strip("/")]
        if d.date not in calibs:
            calibs[d.date] = read_calib(root / d.date)
        depth = load_gt_depth(d, f, calibs[d.date], cam=2 if side == "l" else 3, convention=convention)
        if not (depth > 0).any():
            empty.append(f"{rel} {frame_id(f)} {side}")
        arrays[f"depth_{i:05d}"] = depth
        n_points += int((depth > 0).sum())
    if empty:  # an all-zero map would pass for ground truth and score nothing; nothing is written
        raise DataError(f"export_gt_depth: {len(empty)} entries have no ground-truth point in the image "
                        f"(an empty or out-of-view scan): {', '.join(empty[:5])}" + (" ..." if len(empty) > 5 else ""))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(out_path, buf.getvalue())
    return {"entries": len(entries), "valid_pixels": n_points, "bytes": len(buf.getvalue()), "convention": convention}


def load_gt_depths(path: str | os.PathLike, convention: str = DEFAULT_GT_CONVENTION,
                   ) -> list[tuple[tuple[str, str, str], np.ndarray]]:
    """``[((drive_rel, frame_id, side), depth H x W float32), ...]`` from an :func:`export_gt_depth` file.

    Raises ``ValueError`` unless the file was written with ``convention`` (a file without the
    record predates it and used ``"pixel_centre"``), so that ground truths of two conventions are
    never mixed unnoticed.
    """
    if convention not in GT_CONVENTIONS:
        raise DataError(f"convention: expected one of {GT_CONVENTIONS}, got {convention!r}")
    with np.load(path, allow_pickle=False) as z:
        if "entries" not in z:
            raise DataError(f"{path}: not a ground-truth file of export_gt_depth (no 'entries' array)")
        written = str(z["convention"]) if "convention" in z else LEGACY_GT_CONVENTION
        if written != convention:
            raise DataError(f"{path}: ground truth written with the {written!r} LiDAR pixel convention, asked for "
                             f"{convention!r}; re-export it (vdepth prepare gt --convention {convention}) or pass "
                             f"convention={written!r}")
        entries = [tuple(str(e).split()) for e in z["entries"]]
        return [(e, z[f"depth_{i:05d}"]) for i, e in enumerate(entries)]


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------

def add_kitti_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, help="KITTI raw root (DATE/DATE_drive_ID_sync/...)")
    p.add_argument("--out", required=True, help="output root (KITTI layout at the training resolution)")
    p.add_argument("--height", type=int, default=256, help="training height in pixels (paper: 256)")
    p.add_argument("--width", type=int, default=512, help="training width in pixels (paper: 512)")
    p.add_argument("--drives", nargs="*", default=None, help="drive names (default: all)")
    p.add_argument("--static-frames", default=None, help="static_frames.txt: their snippets are left out of snippets.txt")
    p.add_argument("--snippet-length", type=int, default=3)
    p.add_argument("--ext", default=".png", choices=[".png", ".jpg"], help="output image format")
    p.add_argument("--workers", type=int, default=None, help="threads (default: CPU count, at most 8)")
    p.add_argument("--no-progress", action="store_true")


def add_gt_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, help="KITTI raw root with velodyne_points (or depth_02) folders")
    p.add_argument("--split", required=True, help="split file, 'DATE/DRIVE FRAME l|r' per line")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--convention", choices=GT_CONVENTIONS, default=DEFAULT_GT_CONVENTION,
                   help="LiDAR pixel rule: monodepth2's generate_depth_map (default) or the nearest pixel centre")


def add_download_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--archives", help="archive list, one URL per line (kitti_archives_to_download.txt)")
    src.add_argument("--split", help="split file: download its dates' calibration and its drives")
    p.add_argument("--out", required=True, help="KITTI raw root to extract into")
    p.add_argument("--base-url", default=None, help="with --split: where the archives live")
    p.add_argument("--keep-zips", action="store_true", help="keep the zips in OUT/.downloads after extracting")
    p.add_argument("--retries", type=int, default=3)
    p.add_argument("--no-progress", action="store_true")


def add_synthetic_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of :func:`vdepth.synthetic.add_cli_arguments` (imported only when this action runs)."""
    from ..synthetic import add_cli_arguments as add_synthetic
    add_synthetic(p)


def run_kitti(args) -> int:
    stats = prepare_kitti(args.root, args.out, args.height, args.width, drives=args.drives,
                          snippet_length=args.snippet_length, static_frames=args.static_frames, ext=args.ext,
                          workers=args.workers, progress=not args.no_progress)
    print(json.dumps(stats))
    if stats["snippets"] == 0:  # the frames are written; but nothing could train on them
        raise DataError(f"{args.out}: 0 training snippets (a snippet needs {args.snippet_length} consecutive frames "
                        f"whose target has a right camera, image_03); the frames were written and can be "
                        f"evaluated, not trained on")
    return 0


def run_gt(args) -> int:
    print(json.dumps(export_gt_depth(args.root, args.split, args.out, convention=args.convention)))
    return 0


def run_download(args) -> int:
    if args.retries < 0:
        raise InputError(f"--retries: expected an integer >= 0, got {args.retries}")
    from .download import KITTI_BASE_URL, archives_for_split, download_kitti, read_archive_list
    urls = (read_archive_list(args.archives) if args.archives
            else archives_for_split(args.split, args.base_url or KITTI_BASE_URL))
    result = download_kitti(urls, args.out, keep_zips=args.keep_zips, progress=not args.no_progress,
                            retries=args.retries)
    print(json.dumps({k: len(v) for k, v in result.items()}))
    return 0


def run_synthetic(args) -> int:
    from ..synthetic import run_cli as run_synthetic_cli  # lazy: only this action needs the renderer
    return int(run_synthetic_cli(args) or 0)


ACTIONS = {
    "kitti": (add_kitti_arguments, run_kitti, "resize KITTI drives to the training resolution (snippets + intrinsics)"),
    "gt": (add_gt_arguments, run_gt, "export LiDAR ground-truth depth of a split into one .npz"),
    "download": (add_download_arguments, run_download, "download and extract KITTI raw archives (resumable)"),
    "synthetic": (add_synthetic_arguments, run_synthetic, "write the procedural stereo-video world"),
}


def add_cli_arguments(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> None:
    """Sub-actions of ``vdepth prepare``: kitti, gt, download, synthetic.

    Like ``vdepth.cli``, only the action being run gets its arguments built, so ``vdepth prepare
    kitti`` never imports the synthetic renderer (``argv`` defaults to ``sys.argv[1:]``).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    for name, (add, _, help_text) in ACTIONS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name in argv:
            add(p)


def run_cli(args) -> int:
    return ACTIONS[args.action][1](args)


def main(argv: list[str] | None = None, action: str | None = None) -> int:
    """Entry point of the ``data_prep/`` scripts: ``main(sys.argv[1:], action="kitti")``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog=f"vdepth prepare {action}" if action else "vdepth prepare")
    if action is None:
        add_cli_arguments(parser, argv)
        args = parser.parse_args(argv)
    else:
        add, run, help_text = ACTIONS[action]
        parser.description = help_text
        add(parser)
        args = parser.parse_args(argv)
        args.action = action
    return run_command("prepare", lambda: run_cli(args))
