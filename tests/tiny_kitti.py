"""Tiny KITTI-layout trees for the data tests (generated in tmp_path, never committed as binaries).

``make_tiny_kitti(root, ...)`` writes one date folder with KITTI-format calibration files and
drives whose frames are a smooth random texture shifted ``shift_px`` columns per frame (so the
measured motion of a snippet is known), left and (optionally) right, as .png or .jpg.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

DATE = "2011_09_26"
FOCAL_FRAC = 0.58  # fx / W, about KITTI's
BASELINE_M = 0.54
# Velodyne (x forward, y left, z up) -> camera (x right, y down, z forward)
R_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def fmt(values) -> str:
    return " ".join(f"{float(v):.6e}" for v in np.ravel(values))


def tiny_P(height: int, width: int, cam: int) -> np.ndarray:
    f = FOCAL_FRAC * width
    cx, cy = (width - 1) / 2 + 0.3, (height - 1) / 2 - 0.2
    tx = 0.06 if cam == 2 else 0.06 - BASELINE_M
    return np.array([[f, 0, cx, f * tx], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)


def write_calib(date_dir: Path, height: int, width: int, drop_key: str | None = None) -> None:
    date_dir.mkdir(parents=True, exist_ok=True)
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam in (0, 1, 2, 3):
        P = tiny_P(height, width, 2 if cam in (0, 2) else 3)
        lines += [f"S_0{cam}: {fmt([width + 8, height + 8])}", f"K_0{cam}: {fmt(P[:, :3])}",
                  f"S_rect_0{cam}: {fmt([width, height])}", f"R_rect_0{cam}: {fmt(np.eye(3))}",
                  f"P_rect_0{cam}: {fmt(P)}"]
    lines = [ln for ln in lines if not (drop_key and ln.startswith(drop_key + ":"))]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(R_VELO)}\nT: {fmt([0, 0, 0])}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")


def texture(height: int, width: int, seed: int) -> np.ndarray:
    """Smooth colour noise, uint8 RGB, rich enough for optical flow."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(0, 255, size=(height // 3 + 2, width // 3 + 2, 3)).astype(np.float32)
    big = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(big, (0, 0), 1.0), 0, 255).astype(np.uint8)


def write_image(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def make_drive(root: Path, drive_id: str, n_frames: int = 8, height: int = 24, width: int = 40,
               right: bool = True, ext: str = ".png", shift_px: int = 2, first: int = 0, seed: int = 0,
               date: str = DATE) -> Path:
    """A drive ``DATE_drive_<id>_sync``; frame ``i`` is a texture window starting ``shift_px * i`` columns in."""
    drive = root / date / f"{date}_drive_{drive_id}_sync"
    pad = shift_px * (first + n_frames) + 8
    world = texture(height, width + pad, seed)
    for i in range(first, first + n_frames):
        x0 = shift_px * i
        left = world[:, x0 + 1: x0 + 1 + width]
        write_image(drive / "image_02" / "data" / f"{i:010d}{ext}", left)
        if right:
            # a constant 3 px disparity: left(x) = right(x - 3), as for a rectified pair
            write_image(drive / "image_03" / "data" / f"{i:010d}{ext}", world[:, x0 + 4: x0 + 4 + width])
    return drive


def make_tiny_kitti(root, drives=("0001",), n_frames: int = 8, height: int = 24, width: int = 40, right: bool = True,
                    ext: str = ".png", shift_px: int = 2) -> Path:
    root = Path(root)
    write_calib(root / DATE, height, width)
    for k, d in enumerate(drives):
        make_drive(root, d, n_frames, height, width, right, ext, shift_px, seed=k)
    return root


def add_velodyne(drive: Path, frames, n_points: int = 400, seed: int = 0) -> None:
    """Velodyne scans (KITTI's float32 x, y, z, reflectance) for ``frames`` of ``drive``: points in front
    of the camera, 3-40 m away, spread over the image."""
    velo = Path(drive) / "velodyne_points" / "data"
    velo.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in frames:
        cam = rng.uniform([-6, -1.5, 3], [6, 1.6, 40], (n_points, 3))
        scan = np.concatenate([cam @ R_VELO, np.ones((n_points, 1))], 1).astype(np.float32)
        scan.tofile(velo / f"{int(i):010d}.bin")


def add_odometry_poses(drive: Path, n_frames: int, step_m: float = 1.0) -> None:
    """``odometry_poses.txt``: camera 0 moving ``step_m`` forward (+z) per frame, no rotation."""
    rows = [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, step_m * i] for i in range(n_frames)]
    (Path(drive) / "odometry_poses.txt").write_text("\n".join(fmt(r) for r in rows) + "\n")
