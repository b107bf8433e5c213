"""Files: one drive written in the KITTI raw layout, readable by ``vdepth.data.kitti``.

``DATE/calib_*.txt`` hold KITTI's keys and number format for the already rectified synthetic rig;
a drive folder ``DATE/DATE_drive_XXXX_sync`` holds 8-bit PNG images (``image_02``, ``image_03``)
with 10 Hz timestamps, exact float32 depth (``depth_0X/data/*.npy``, metres), moving-car masks,
the KITTI odometry pose files ``poses_0X.txt`` (``T_world_cam``), and ``world.json`` (parameters,
conventions, scene summary). Every file is written atomically and ``world.json`` comes last, so
its presence marks a complete drive.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from ..atomic import atomic_write_bytes
from .render import render_view
from .scene import BASELINE_M, DriveScene, intrinsics_for_size

DATE = "2000_01_01"  #: fake date folder: never collides with a real KITTI date
FORMAT_VERSION = 1  #: bump when the rendered world changes for a given seed


def drive_name(index: int, date: str = DATE) -> str:
    """``DATE_drive_XXXX_sync`` (KITTI's folder name) for drive ``index``."""
    return f"{date}_drive_{index:04d}_sync"


_atomic_write = atomic_write_bytes


def _fmt(values: Iterable[float]) -> str:
    return " ".join(f"{float(v):.6e}" for v in values)


def write_calib(date_dir: str | os.PathLike, K: np.ndarray, image_size_hw: tuple[int, int],
                baseline_m: float = BASELINE_M) -> None:
    """Write ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt`` and ``calib_imu_to_velo.txt``.

    Same keys and number format as KITTI's own files. The synthetic rig is already rectified and
    undistorted: every camera has ``K``, ``D = 0``, ``R = R_rect = I``; cameras 00 and 02 sit at
    the rig origin, 01 and 03 at ``+baseline`` along x, so ``T_0i = (-x_i, 0, 0)`` and
    ``P_rect_0i = K [I | T_0i]`` (``P_rect_03[0, 3] = -fx b``). The Velodyne frame (x forward,
    y left, z up) is placed 0.08 m above and 0.27 m behind camera 00, as on KITTI's car.
    """
    date_dir = Path(date_dir)
    H, W = image_size_hw
    size = _fmt([W, H])
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam, x in ((0, 0.0), (1, baseline_m), (2, 0.0), (3, baseline_m)):
        T = np.array([-x + 0.0, 0.0, 0.0])  # + 0.0: no "-0.000000e+00"
        P = K @ np.concatenate([np.eye(3), T[:, None]], axis=1)
        lines += [f"S_0{cam}: {size}", f"K_0{cam}: {_fmt(K.ravel())}", f"D_0{cam}: {_fmt(np.zeros(5))}",
                  f"R_0{cam}: {_fmt(np.eye(3).ravel())}", f"T_0{cam}: {_fmt(T)}", f"S_rect_0{cam}: {size}",
                  f"R_rect_0{cam}: {_fmt(np.eye(3).ravel())}", f"P_rect_0{cam}: {_fmt(P.ravel())}"]
    _atomic_write(date_dir / "calib_cam_to_cam.txt", ("\n".join(lines) + "\n").encode())
    R_cam_velo = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    velo = ["calib_time: 01-Jan-2000 00:00:00", f"R: {_fmt(R_cam_velo.ravel())}", f"T: {_fmt([0.0, -0.08, -0.27])}",
            f"delta_f: {_fmt([0, 0])}", f"delta_c: {_fmt([0, 0])}"]
    _atomic_write(date_dir / "calib_velo_to_cam.txt", ("\n".join(velo) + "\n").encode())
    imu = ["calib_time: 01-Jan-2000 00:00:00", f"R: {_fmt(np.eye(3).ravel())}", f"T: {_fmt([-0.81, 0.32, -0.80])}"]
    _atomic_write(date_dir / "calib_imu_to_velo.txt", ("\n".join(imu) + "\n").encode())


def write_poses(path: str | os.PathLike, T_world_cam: np.ndarray) -> None:
    """KITTI odometry pose file: one line per frame, the 12 values of ``T[:3, :4]`` row-major."""
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    if T_world_cam.ndim != 3 or T_world_cam.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"write_poses: T_world_cam must be N x 4 x 4, got shape {T_world_cam.shape}")
    text = "".join(" ".join(f"{v:.12e}" for v in T[:3, :4].ravel()) + "\n" for T in T_world_cam)
    _atomic_write(Path(path), text.encode())


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI odometry pose file into ``N x 4 x 4`` float64 (``T_world_cam`` per frame)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise FileNotFoundError(f"{path}: cannot read the pose file ({exc})") from exc
    poses = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            vals = []
        if len(vals) != 12:
            raise ValueError(f"{path}, line {n}: expected 12 numbers (row-major 3 x 4 T_world_cam), got {line!r}")
        T = np.eye(4)
        T[:3, :4] = np.reshape(vals, (3, 4))
        poses.append(T)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def _png_bytes(array: np.ndarray) -> bytes:
    import cv2  # a declared dependency (opencv-python-headless); imported here to keep import light

    if array.ndim == 3:
        array = array[..., ::-1]  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(array))
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode a PNG")
    return buf.tobytes()


def _npy_bytes(array: np.ndarray) -> bytes:
    import io

    bio = io.BytesIO()
    np.save(bio, array, allow_pickle=False)
    return bio.getvalue()


def _timestamps(n_frames: int, date: str) -> str:
    y, m, d = date.split("_")
    lines = []
    for i in range(n_frames):
        ns = i * 100_000_000  # 10 Hz
        sec, frac = divmod(ns, 1_000_000_000)
        lines.append(f"{y}-{m}-{d} 12:00:{sec:02d}.{frac:09d}" if sec < 60 else
                     f"{y}-{m}-{d} 12:{sec // 60:02d}:{sec % 60:02d}.{frac:09d}")
    return "\n".join(lines) + "\n"


def _world_json(scene: DriveScene, height: int, width: int, blur_px: float, K: np.ndarray) -> dict:
    return {
        "format": "vdepth synthetic world",
        "format_version": FORMAT_VERSION,
        "generator": "vdepth.synthetic.make_world",
        "params": {"seed": scene.seed, "drive_index": scene.drive_index, "n_frames": scene.n_frames,
                   "height": height, "width": width, "n_moving": scene.n_moving, "blur_px": blur_px},
        "frames": [f"{i:010d}" for i in range(scene.n_frames)],
        "K": K.tolist(),
        "baseline_m": scene.baseline_m,
        "conventions": {
            "world": "camera 02 at frame 0: x right, y down, z forward (metres); the road is the plane y = camera_height_m",
            "T_a_b": "maps points of frame b into frame a (vdepth.geometry)",
            "right_camera": "T_world_cam03 = T_world_cam02 @ [I | (baseline_m, 0, 0)]",
            "relative_motion": "T_src_tgt = inv(T_world_src) @ T_world_tgt",
            "depth": "z along the optical axis of the camera that sees the pixel, metres, every pixel > 0",
            "pixels": "pixel (u, v) centre at integer coordinates; K is for the stored image size",
        },
        "files": {
            "../calib_cam_to_cam.txt": "KITTI format; P_rect_02 = K [I | 0], P_rect_03 = K [I | (-baseline, 0, 0)] (P_rect_03[0,3] = -fx b)",
            "../calib_velo_to_cam.txt": "KITTI format (no Velodyne scans are written; exact depth replaces them)",
            "image_02/data/<id>.png": "left RGB, 8 bit",
            "image_03/data/<id>.png": "right RGB, 8 bit",
            "image_02/timestamps.txt": "10 Hz, KITTI timestamp format (also image_03)",
            "depth_02/data/<id>.npy": "float32 H x W exact depth of the left camera, metres",
            "depth_03/data/<id>.npy": "float32 H x W exact depth of the right camera, metres",
            "motion_mask_02/data/<id>.png": "uint8 H x W, 255 where the left pixel shows an independently moving car, else 0",
            "motion_mask_03/data/<id>.png": "the same for the right camera",
            "poses_02.txt": "KITTI odometry format: one line per frame, 12 floats, row-major 3 x 4 T_world_cam02",
            "poses_03.txt": "the same for camera 03 (T_world_cam03)",
            "world.json": "this file; written last, so its presence marks a complete drive",
        },
        "scene": scene.describe(),
    }


def drive_is_complete(drive_dir: str | os.PathLike, n_frames: int | None = None) -> bool:
    """True when ``world.json`` (written last) exists and every frame file it lists is present."""
    drive_dir = Path(drive_dir)
    meta_path = drive_dir / "world.json"
    if not meta_path.is_file():
        return False
    try:
        meta = json.loads(meta_path.read_text())
        frames = meta["frames"]
    except (OSError, ValueError, KeyError):
        return False
    if n_frames is not None and len(frames) != n_frames:
        return False
    subdirs = [("image_02", ".png"), ("image_03", ".png"), ("depth_02", ".npy"), ("depth_03", ".npy"),
               ("motion_mask_02", ".png"), ("motion_mask_03", ".png")]
    return (drive_dir / "poses_02.txt").is_file() and all(
        (drive_dir / sub / "data" / f"{f}{ext}").is_file() for sub, ext in subdirs for f in frames)


def write_drive(scene: DriveScene, drive_dir: str | os.PathLike, height: int = 128, width: int = 416,
                blur_px: float = 1.5) -> Path:
    """Render every frame of ``scene`` at ``height x width`` and write it under ``drive_dir`` (KITTI raw layout).

    Frames are rendered and written one at a time (memory stays that of one frame); every file is
    written atomically and ``world.json`` comes last, so an interrupted run leaves no half file
    and :func:`drive_is_complete` tells whether to redo the drive.
    """
    drive_dir = Path(drive_dir)
    K = intrinsics_for_size(height, width)
    for f in range(scene.n_frames):
        fid = f"{f:010d}"
        for cam in (2, 3):
            view = render_view(scene, f, cam, height, width, blur_px)
            rgb8 = np.round(view.image * 255.0).astype(np.uint8)
            _atomic_write(drive_dir / f"image_0{cam}" / "data" / f"{fid}.png", _png_bytes(rgb8))
            _atomic_write(drive_dir / f"depth_0{cam}" / "data" / f"{fid}.npy", _npy_bytes(view.depth))
            _atomic_write(drive_dir / f"motion_mask_0{cam}" / "data" / f"{fid}.png",
                          _png_bytes(view.moving_mask.astype(np.uint8) * 255))
    stamps = _timestamps(scene.n_frames, drive_dir.parent.name if drive_dir.parent.name.count("_") == 2 else DATE)
    for cam in (2, 3):
        _atomic_write(drive_dir / f"image_0{cam}" / "timestamps.txt", stamps.encode())
    write_poses(drive_dir / "poses_02.txt", scene.T_world_cam02)
    write_poses(drive_dir / "poses_03.txt", scene.T_world_cam02 @ scene.T_cam02_cam03)
    meta = _world_json(scene, height, width, blur_px, K)
    _atomic_write(drive_dir / "world.json", (json.dumps(meta, indent=2) + "\n").encode())
    return drive_dir
