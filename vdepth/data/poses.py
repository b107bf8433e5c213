"""Ground-truth camera trajectories of KITTI drives: odometry pose files and GPS/IMU (oxts) records.

Every trajectory comes out as ``N x 4 x 4`` float64 ``T_world_cam2``: camera 2 (the left colour
camera, the one the networks see) of each frame into a world frame, which is camera 2 of the
drive's first frame (so the first pose is the identity). ``T_a_b`` maps points from frame ``b``
into frame ``a`` (``X_a = T_a_b @ X_b``), as in :mod:`vdepth.geometry`. The frames involved:

* ``cam0``: rectified camera 0 (x right, y down, z forward). KITTI odometry poses are given in it,
  and ``R_rect_00 @ T_cam0_velo`` maps Velodyne points into it (``T_cam0_velo`` reaches the
  *unrectified* camera 0, ``R_rect_00`` rectifies).
* ``cam2``: rectified camera 2. Rectified cameras share one orientation; ``P_rect_02 = K [I | t]``
  with ``t_x = P_rect_02[0, 3] / P_rect_02[0, 0]``, so ``T_cam2_cam0`` is a pure translation by
  ``(t_x, 0, 0)``: camera 2's centre sits 6 cm to the left of camera 0's. (KITTI's devkit keeps only
  this x offset; the y, z parts of ``K^-1 P_rect_02[:, 3]`` are a few millimetres.)
* ``imu``: the GPS/IMU unit (x forward, y left, z up); ``calib_imu_to_velo.txt`` holds ``T_velo_imu``.
* ``earth``: a local Mercator frame (x east, y north, z up, metres) with the scale of the first
  frame's latitude.

Sources, in the order :func:`drive_poses` looks for them:

1. ``poses_02.txt`` (the synthetic world of :mod:`vdepth.synthetic`): exact ``T_world_cam2``.
2. ``odometry_poses.txt`` (KITTI odometry ``poses/XX.txt``): line ``i`` is ``T_cam0first_cam0i``,
   row-major 3 x 4. Into camera 2: ``T_world_cam2_i = T_cam2_cam0 T_cam0first_cam0i T_cam0_cam2``.
3. ``oxts/data/<id>.txt`` (KITTI raw GPS/IMU; the devkit's ``convertOxtsToPose``): with
   ``s = cos(lat_0 pi / 180)`` from the first frame, ``r = 6378137`` m,
   ``t = (s r lon pi / 180, s r log(tan((90 + lat) pi / 360)), alt)`` and
   ``R = Rz(yaw) Ry(pitch) Rx(roll)``, ``T_earth_imu_i = [R | t]`` and
   ``T_imu0_imui = inv(T_earth_imu_0) T_earth_imu_i``. Into camera 2 with
   ``T_cam2_imu = T_cam2_cam0 R_rect_00 T_cam0_velo T_velo_imu``:
   ``T_world_cam2_i = T_cam2_imu T_imu0_imui inv(T_cam2_imu)``.

The ground truth of ``vdepth.pose_eval.evaluate_pose`` (ATE on snippets, Zhou et al. 2017).
"""
from __future__ import annotations

import os
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..geometry import rot_x, rot_y, rot_z
from ..synthetic import read_poses as read_pose_file
from .kitti import CalibError, Drive, KittiCalib, _calib_matrix, frame_id, parse_calib_file, read_calib

__all__ = [
    "EARTH_RADIUS_M",
    "OXTS_FIELDS",
    "IMU_TO_VELO",
    "SYNTHETIC_POSES",
    "ODOMETRY_POSES",
    "read_pose_file",
    "T_cam2_cam0",
    "odometry_to_cam2",
    "read_imu_to_velo",
    "read_oxts",
    "read_timestamps",
    "oxts_to_imu_poses",
    "imu_poses_to_cam2",
    "pose_source",
    "drive_poses",
]

EARTH_RADIUS_M = 6378137.0  #: the devkit's Earth radius for the Mercator projection
IMU_TO_VELO = "calib_imu_to_velo.txt"
SYNTHETIC_POSES = "poses_02.txt"
ODOMETRY_POSES = "odometry_poses.txt"
#: The 30 values of one oxts record, in file order (the devkit's ``dataformat.txt``).
OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az",
               "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy",
               "navstat", "numsats", "posmode", "velmode", "orimode")


def _translation(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def T_cam2_cam0(calib: KittiCalib) -> np.ndarray:
    """``4 x 4`` map from rectified camera 0 into rectified camera 2: a translation by ``(P_rect_02[0, 3] / P_rect_02[0, 0], 0, 0)``."""
    P = calib.P_rect_02
    return _translation([P[0, 3] / P[0, 0], 0.0, 0.0])


def _conjugate(T_a_b: np.ndarray, T_b0_bi: np.ndarray) -> np.ndarray:
    """``T_a0_ai = T_a_b T_b0_bi inv(T_a_b)``: a trajectory of frame b re-expressed for a rigidly attached frame a."""
    return T_a_b @ T_b0_bi @ np.linalg.inv(T_a_b)


def _check_poses(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise DataError(f"{name}: expected N x 4 x 4 poses, got shape {T.shape}")
    return T


def odometry_to_cam2(T_cam0first_cam0: np.ndarray, calib: KittiCalib) -> np.ndarray:
    """KITTI odometry poses (``N x 4 x 4``, camera 0 of frame i -> camera 0 of frame 0) as ``T_world_cam2``.

    The world is camera 2 of frame 0 (module docstring, source 2).
    """
    T = _check_poses(T_cam0first_cam0, "T_cam0first_cam0")
    return _conjugate(T_cam2_cam0(calib), T)


def read_imu_to_velo(date_dir: str | os.PathLike) -> np.ndarray:
    """``4 x 4`` ``T_velo_imu`` (IMU points into the Velodyne frame) from a date's ``calib_imu_to_velo.txt``."""
    path = Path(date_dir) / IMU_TO_VELO
    entries = parse_calib_file(path)
    T = np.eye(4)
    T[:3, :3] = _calib_matrix(path, entries, "R", (3, 3))
    T[:3, 3] = _calib_matrix(path, entries, "T", (3,))
    return T


def read_oxts(drive: Drive, frames=None) -> np.ndarray:
    """``N x 30`` float64 oxts records (:data:`OXTS_FIELDS`) of ``frames`` (default: every left frame).

    A missing or malformed file raises an error naming it and what was expected.
    """
    frames = drive.frames if frames is None else frames
    rows = []
    for f in frames:
        path = Path(drive.path) / "oxts" / "data" / f"{frame_id(f)}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: oxts record not found (one per frame expected)")
        text = path.read_text().split()
        try:
            values = [float(v) for v in text]
        except ValueError:
            raise DataError(f"{path}: expected {len(OXTS_FIELDS)} numbers (lat lon alt roll pitch yaw ...), "
                             f"got {' '.join(text[:8])!r}...") from None
        if len(values) != len(OXTS_FIELDS):
            raise DataError(f"{path}: expected {len(OXTS_FIELDS)} numbers (lat lon alt roll pitch yaw ...), got {len(values)}")
        rows.append(values)
    if not rows:
        raise DataError(f"{drive.path}: no frames to read oxts records for")
    return np.asarray(rows, dtype=np.float64)


def read_timestamps(path: str | os.PathLike) -> np.ndarray:
    """Seconds since the first line of a KITTI raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: timestamps file not found")
    seconds = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            whole, _, frac = line.strip().partition(".")
            t = datetime.strptime(whole, "%Y-%m-%d %H:%M:%S").replace(tzinfo=timezone.utc).timestamp()
            seconds.append(t + (float("0." + frac) if frac else 0.0))
        except ValueError:
            raise DataError(f"{path}, line {lineno}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got {line.strip()!r}") from None
    if not seconds:
        raise DataError(f"{path}: no timestamps")
    s = np.asarray(seconds, dtype=np.float64)
    return s - s[0]


def oxts_to_imu_poses(oxts: np.ndarray) -> np.ndarray:
    """``N x 4 x 4`` ``T_imu0_imui`` (IMU of frame i -> IMU of frame 0) from oxts records (``N x >= 6``).

    Module docstring, source 3: Mercator position with the first frame's scale, attitude
    ``Rz(yaw) Ry(pitch) Rx(roll)`` (roll about x forward, pitch about y left, yaw about z up;
    yaw 0 = east), relative to the first frame.
    """
    oxts = np.asarray(oxts, dtype=np.float64)
    if oxts.ndim != 2 or oxts.shape[1] < 6 or len(oxts) == 0:
        raise DataError(f"oxts: expected N x 30 records (at least lat lon alt roll pitch yaw), got shape {oxts.shape}")
    lat, lon, alt, roll, pitch, yaw = oxts[:, :6].T
    scale = np.cos(lat[0] * np.pi / 180.0)
    tx = scale * EARTH_RADIUS_M * lon * np.pi / 180.0
    ty = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    T_earth_imu = np.tile(np.eye(4), (len(oxts), 1, 1))
    for i in range(len(oxts)):
        T_earth_imu[i, :3, :3] = rot_z(yaw[i]) @ rot_y(pitch[i]) @ rot_x(roll[i])
        T_earth_imu[i, :3, 3] = (tx[i], ty[i], alt[i])
    return np.linalg.inv(T_earth_imu[0]) @ T_earth_imu


def imu_poses_to_cam2(T_imu0_imu: np.ndarray, calib: KittiCalib, T_velo_imu: np.ndarray) -> np.ndarray:
    """IMU trajectory (``N x 4 x 4`` ``T_imu0_imui``) as camera-2 poses ``T_world_cam2`` (world = camera 2 of frame 0).

    ``T_cam2_imu = T_cam2_cam0 R_rect_00 T_cam0_velo T_velo_imu`` (module docstring, source 3).
    """
    T = _check_poses(T_imu0_imu, "T_imu0_imu")
    R_rect = np.eye(4)
    R_rect[:3, :3] = calib.R_rect_00
    T_cam2_imu = T_cam2_cam0(calib) @ R_rect @ calib.T_cam0_velo @ np.asarray(T_velo_imu, dtype=np.float64)
    return _conjugate(T_cam2_imu, T)


def pose_source(drive: Drive) -> str | None:
    """Which ground-truth trajectory ``drive`` has: ``"poses_02.txt"``, ``"odometry_poses.txt"``, ``"oxts"`` or None."""
    path = Path(drive.path)
    for name in (SYNTHETIC_POSES, ODOMETRY_POSES):
        if (path / name).is_file():
            return name
    if (path / "oxts" / "data").is_dir():
        return "oxts"
    return None


def _rows_for_frames(T: np.ndarray, drive: Drive, path: Path) -> np.ndarray:
    """Line ``int(frame)`` of a pose file for each frame of the drive (line i belongs to frame i)."""
    idx = np.array([int(f) for f in drive.frames])
    if len(idx) and idx.max() >= len(T):
        raise DataError(f"{path}: {len(T)} poses, but the drive has frame {drive.frames[int(np.argmax(idx))]} "
                         f"(expected one line per frame, line i for frame i)")
    return T[idx]


def drive_poses(drive: Drive, calib: KittiCalib | None = None) -> np.ndarray | None:
    """Ground-truth ``T_world_cam2`` (``N x 4 x 4`` float64, one per ``drive.frames``) or None if the drive has none.

    Picks the first source of :func:`pose_source` (module docstring) and converts it to camera 2 with
    the drive's date calibration (read from its date folder unless ``calib`` is given). The world is
    camera 2 of the drive's first frame for KITTI sources; the synthetic world's poses are returned as
    written. A drive with oxts but no ``calib_imu_to_velo.txt`` raises :class:`~vdepth.data.kitti.CalibError`.
    """
    source = pose_source(drive)
    if source is None:
        return None
    path = Path(drive.path)
    if source == SYNTHETIC_POSES:
        return _rows_for_frames(read_pose_file(path / source), drive, path / source)
    date_dir = path.parent
    if calib is None:
        calib = read_calib(date_dir)
    if source == ODOMETRY_POSES:
        T = _rows_for_frames(read_pose_file(path / source), drive, path / source)
        T = np.linalg.inv(T[0]) @ T  # frame 0 of the drive as the reference, should the drive start later
        return odometry_to_cam2(T, calib)
    if not (date_dir / IMU_TO_VELO).is_file():
        raise CalibError(f"{date_dir / IMU_TO_VELO}: not found; the oxts poses of {drive.rel} need the IMU-to-Velodyne "
                         f"calibration (keys R, T)")
    return imu_poses_to_cam2(oxts_to_imu_poses(read_oxts(drive)), calib, read_imu_to_velo(date_dir))
