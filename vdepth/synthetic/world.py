"""A whole synthetic world: :func:`make_world` writes ``n_drives`` drives under ``out_root/DATE/``.

Drive ``i`` is ``build_drive(seed, i, ...)``, so each drive depends on its own seed only and drives
can be written in parallel processes with the same bytes. Idempotent: complete drives with the
same settings are skipped, drives made with other settings are refused, incomplete ones redone.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import DataError
from .kitti_layout import DATE, FORMAT_VERSION, drive_is_complete, drive_name, write_calib, write_drive
from .scene import build_drive, intrinsics_for_size


def _check_existing(drive_dir: Path, expected: dict) -> None:
    meta = json.loads((drive_dir / "world.json").read_text())
    got = meta.get("params", {})
    got = {**got, "format_version": meta.get("format_version")}
    diff = {k: (got.get(k), v) for k, v in expected.items() if got.get(k) != v}
    if diff:
        detail = ", ".join(f"{k}: on disk {a!r}, asked {b!r}" for k, (a, b) in diff.items())
        raise DataError(f"{drive_dir / 'world.json'}: this drive was generated with other settings ({detail}); "
                         f"use another out_root or delete the drive to regenerate it")


def _write_one(job: tuple) -> str:
    """Build and write one drive (a top-level function, so worker processes can run it)."""
    seed, index, n_frames, n_moving, drive_dir, height, width, blur_px = job
    write_drive(build_drive(seed, index, n_frames, n_moving), drive_dir, height, width, blur_px)
    return str(drive_dir)


def make_world(out_root: str | os.PathLike, n_drives: int = 2, n_frames: int = 100, height: int = 128,
               width: int = 416, seed: int = 0, n_moving: int = 3, blur_px: float = 1.5,
               progress: bool = False, workers: int = 1) -> list[Path]:
    """Write ``n_drives`` synthetic drives under ``out_root/DATE/`` in the KITTI raw layout; return their paths.

    Drive ``i`` is ``build_drive(seed, i, n_frames, n_moving)``. Idempotent: a drive that is
    already complete with the same settings is skipped; one complete with other settings raises
    ``ValueError`` (never silently mixed); an incomplete one is rewritten. The calibration files
    of the date folder are written when missing, and checked against the image size otherwise.
    ``workers > 1`` writes that many drives at once in separate (spawned) processes, with the
    same files as ``workers=1`` since each drive depends on its own seed only; a calling script
    then needs the usual ``if __name__ == "__main__":`` guard.
    """
    if n_drives < 1:
        raise ValueError(f"n_drives: expected >= 1, got {n_drives}")
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    if height < 2 or width < 2:
        raise ValueError(f"height, width: expected >= 2, got {height} x {width}")
    date_dir = Path(out_root) / DATE
    K = intrinsics_for_size(height, width)
    calib = date_dir / "calib_cam_to_cam.txt"
    if calib.is_file():
        size = next((ln.split(":", 1)[1].split() for ln in calib.read_text().splitlines() if ln.startswith("S_rect_02:")), None)
        if size is None or [round(float(v)) for v in size] != [width, height]:
            raise DataError(f"{calib}: S_rect_02 is {size}, but {width} x {height} images were asked for; "
                             f"use another out_root")
    else:
        write_calib(date_dir, K, (height, width))
    expected = {"seed": seed, "n_frames": n_frames, "height": height, "width": width, "n_moving": n_moving,
                "blur_px": blur_px, "format_version": FORMAT_VERSION}
    paths, jobs = [], []
    for i in range(n_drives):
        drive_dir = date_dir / drive_name(i)
        paths.append(drive_dir)
        if drive_is_complete(drive_dir):
            _check_existing(drive_dir, {**expected, "drive_index": i})
            if drive_is_complete(drive_dir, n_frames):
                if progress:
                    print(f"{drive_dir}: complete, skipped", flush=True)
                continue
        jobs.append((seed, i, n_frames, n_moving, drive_dir, height, width, blur_px))
    if workers == 1 or len(jobs) <= 1:
        done = map(_write_one, jobs)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from ..errors import sigterm_as_interrupt

        # workers unwind on a SIGTERM to the process group (their atomic writes remove their temporary files)
        pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"),
                                   initializer=sigterm_as_interrupt)
        done = pool.map(_write_one, jobs)
    try:
        for drive_dir in done:
            if progress:
                print(f"{drive_dir}: wrote {n_frames} frames", flush=True)
    finally:
        if workers > 1 and len(jobs) > 1:
            pool.shutdown()
    return paths
