"""KITTI raw reader: calibration, drive discovery, images, Velodyne scans -> depth.

Layout read here (the official KITTI raw one; the synthetic world of ``vdepth.synthetic`` writes
the same, plus exact depth)::

    ROOT/DATE/calib_cam_to_cam.txt, calib_velo_to_cam.txt
    ROOT/DATE/DATE_drive_ID_sync/image_02/data/<10-digit id>.png|.jpg    left colour camera
                                 image_03/data/...                       right colour camera (optional)
                                 velodyne_points/data/<id>.bin           LiDAR scans (optional)
                                 depth_02/data/<id>.npy, depth_03/...    exact depth (synthetic only)
                                 image_02/timestamps.txt                 (optional)

Any drive ID string is accepted (e.g. ``0001``, ``sfnd``). Dates differ in calibration and image
size (2011_09_26: 1242x375, 2011_09_30: 1226x370); every size and focal length comes from the date
folder's ``S_rect_0x`` / ``P_rect_0x``, and :func:`drive_camera` gives a drive's camera at any image
size. Only the rectified fields are read (``K_0x``, ``D_0x``, ``S_0x`` may be absent). Pixel
coordinates follow ``vdepth.geometry``: the centre of the top-left pixel is ``(0, 0)``.

The LiDAR ground truth of the evaluation (sec. IV-B) comes from :func:`velodyne_to_depth`, by
default with monodepth2's rule (``GT_CONVENTIONS``). Camera trajectories are in :mod:`.poses`.
Split files and frame ids live in :mod:`.splits` (re-exported here). Taught in ``00_data_tour``.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import cv2
import numpy as np
import torch

from ..atomic import atomic_write_bytes, atomic_write_text  # noqa: F401  (re-exported)
from ..errors import DataError
from ..geometry import scale_intrinsics, stereo_baseline
from ..image import truncation_problem
from .splits import (IMAGE_EXTENSIONS, SplitEntry, check_split, frame_id, frame_span_error,  # noqa: F401
                     parse_frame_range, read_split, write_split)

__all__ = [
    "CalibError", "KittiCalib", "read_calib", "parse_calib_file", "Drive", "DriveCamera", "drive_camera",
    "find_drives", "get_drive", "frame_id", "left_path", "right_path", "camera_path", "load_image", "ImageReadError",
    "read_velodyne", "velodyne_to_depth", "load_gt_depth", "GT_CONVENTIONS", "DEFAULT_GT_CONVENTION", "SplitEntry",
    "parse_frame_range", "frame_span_error", "read_split", "write_split", "check_split", "atomic_write_bytes",
    "atomic_write_text",
    "IMAGE_EXTENSIONS", "is_date_folder",
]

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
_DATE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_DRIVE_RE = re.compile(r"^(?P<date>\d{4}_\d{2}_\d{2})_drive_(?P<id>.+)_sync$")


def is_date_folder(path: Path | os.DirEntry) -> bool:
    """Whether ``path`` (a Path or an ``os.scandir`` entry) is a KITTI date folder: a directory named
    ``YYYY_MM_DD``, holding its drives and calibration."""
    return path.is_dir() and bool(_DATE_RE.match(path.name))


# How a projected LiDAR point picks its pixel (see velodyne_to_depth). "monodepth2": the field's
# protocol (monodepth2's generate_depth_map, which the Eigen-split numbers of the literature use);
# "pixel_centre": the nearest pixel centre of vdepth.geometry's convention.
GT_CONVENTIONS = ("monodepth2", "pixel_centre")
DEFAULT_GT_CONVENTION = "monodepth2"


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------

class CalibError(DataError):
    """A calibration file is missing, lacks a key, or has a malformed line."""


@dataclass
class KittiCalib:
    """Calibration of one KITTI date folder (all drives of a day share it).

    ``K_02``/``K_03`` are the rectified intrinsics (left 3x3 block of ``P_rect_02``/``P_rect_03``),
    ``T_cam0_velo`` maps Velodyne points into the *unrectified* camera 0 frame, ``R_rect_00``
    rectifies camera 0, ``baseline_m`` is the 02-03 baseline (about 0.54 m) and ``image_size_hw``
    the rectified image size ``(H, W)`` of camera 02 (``S_rect_02``).
    """

    K_02: np.ndarray
    K_03: np.ndarray
    P_rect_02: np.ndarray
    P_rect_03: np.ndarray
    R_rect_00: np.ndarray
    T_cam0_velo: np.ndarray
    baseline_m: float
    image_size_hw: tuple[int, int]
    image_size_hw_03: tuple[int, int] | None = None
    date_dir: str = ""

    def size_hw(self, cam: int = 2) -> tuple[int, int]:
        """Rectified image size ``(H, W)`` of camera ``cam`` in {2, 3} (``S_rect_02`` / ``S_rect_03``)."""
        if _check_cam(cam) == 3 and self.image_size_hw_03:
            return self.image_size_hw_03
        return self.image_size_hw

    def P_rect(self, cam: int) -> np.ndarray:
        """``P_rect_02`` or ``P_rect_03`` (3x4) for ``cam`` in {2, 3}."""
        return {2: self.P_rect_02, 3: self.P_rect_03}[_check_cam(cam)]

    def K(self, cam: int) -> np.ndarray:
        """``K_02`` or ``K_03`` (3x3) for ``cam`` in {2, 3}."""
        return {2: self.K_02, 3: self.K_03}[_check_cam(cam)]

    def P_velo_to_image(self, cam: int = 2) -> np.ndarray:
        """The 3x4 projection ``P_rect_cam @ R_rect_00 @ T_cam0_velo`` of Velodyne points into camera ``cam``."""
        R = np.eye(4)
        R[:3, :3] = self.R_rect_00
        return self.P_rect(cam) @ R @ self.T_cam0_velo


def _check_cam(cam: int) -> int:
    if cam not in (2, 3):
        raise DataError(f"cam: expected 2 (left colour camera) or 3 (right colour camera), got {cam!r}")
    return cam


def parse_calib_file(path: str | os.PathLike) -> dict[str, tuple[int, str]]:
    """Lines ``KEY: values`` of a KITTI calibration file as ``{key: (line number, value text)}``.

    Blank lines are ignored; a line without ``:`` raises :class:`CalibError` naming file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibError(f"{path}: calibration file not found")
    out: dict[str, tuple[int, str]] = {}
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            key, sep, value = line.partition(":")
            if not sep or not key.strip() or " " in key.strip():
                raise CalibError(f"{path}, line {lineno}: malformed line {line.strip()!r}, expected 'KEY: values'")
            out[key.strip()] = (lineno, value.strip())
    return out


def _calib_matrix(path: Path, entries: dict[str, tuple[int, str]], key: str, shape: tuple[int, ...]) -> np.ndarray:
    n = int(np.prod(shape))
    if key not in entries:
        raise CalibError(f"{path}: missing key {key!r} (expected a line '{key}: {n} numbers')")
    lineno, text = entries[key]
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise CalibError(f"{path}, line {lineno}: key {key!r} expected {n} numbers, got {text!r}") from None
    if len(values) != n:
        raise CalibError(f"{path}, line {lineno}: key {key!r} expected {n} numbers, got {len(values)}")
    return np.asarray(values, dtype=np.float64).reshape(shape)


def _calib_size_hw(path: Path, entries: dict[str, tuple[int, str]], key: str) -> tuple[int, int]:
    w, h = _calib_matrix(path, entries, key, (2,))
    if w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise CalibError(f"{path}, line {entries[key][0]}: key {key!r} expected two positive integers 'W H', got {w} {h}")
    return int(h), int(w)


def read_calib(date_dir: str | os.PathLike) -> KittiCalib:
    """Parse ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt`` of a KITTI date folder.

    Needs ``P_rect_02``, ``P_rect_03``, ``R_rect_00``, ``S_rect_02`` (and ``S_rect_03`` if present)
    from the first file and ``R``, ``T`` from the second; nothing else (the unrectified ``K_0x``,
    ``D_0x``, ``S_0x`` may be absent). A missing file or key, or a malformed line,
    raises :class:`CalibError` naming the file, the line and the expected key. Taught in ``00_data_tour``.
    """
    date_dir = Path(date_dir)
    cam_path, velo_path = date_dir / CAM_TO_CAM, date_dir / VELO_TO_CAM
    cam = parse_calib_file(cam_path)
    velo = parse_calib_file(velo_path)
    P2 = _calib_matrix(cam_path, cam, "P_rect_02", (3, 4))
    P3 = _calib_matrix(cam_path, cam, "P_rect_03", (3, 4))
    R_rect_00 = _calib_matrix(cam_path, cam, "R_rect_00", (3, 3))
    size_hw = _calib_size_hw(cam_path, cam, "S_rect_02")
    size_hw_03 = _calib_size_hw(cam_path, cam, "S_rect_03") if "S_rect_03" in cam else None
    R = _calib_matrix(velo_path, velo, "R", (3, 3))
    t = _calib_matrix(velo_path, velo, "T", (3,))
    T_cam0_velo = np.eye(4)
    T_cam0_velo[:3, :3] = R
    T_cam0_velo[:3, 3] = t
    try:
        baseline = stereo_baseline(torch.from_numpy(P2), torch.from_numpy(P3))
    except ValueError as e:
        raise CalibError(f"{cam_path}: P_rect_02 / P_rect_03 give no valid stereo baseline: {e}") from None
    return KittiCalib(
        K_02=P2[:, :3].copy(), K_03=P3[:, :3].copy(), P_rect_02=P2, P_rect_03=P3, R_rect_00=R_rect_00,
        T_cam0_velo=T_cam0_velo, baseline_m=baseline, image_size_hw=size_hw, image_size_hw_03=size_hw_03,
        date_dir=str(date_dir),
    )


# --------------------------------------------------------------------------------------------
# drives
# --------------------------------------------------------------------------------------------

@dataclass
class Drive:
    """One ``DATE/DATE_drive_ID_sync`` folder.

    ``frames``: sorted 10-digit ids of the left images; ``ext_left``/``ext_right``: their file
    extension; ``has_right``: ``image_03/data`` holds images; ``velodyne_frames``: ids with a
    ``.bin`` scan; ``gt_depth_frames``: ids with exact depth ``depth_02/data/<id>.npy`` (synthetic).
    """

    date: str
    name: str
    path: str
    frames: list[str]
    ext_left: str
    has_right: bool
    velodyne_frames: list[str] = field(default_factory=list)
    gt_depth_frames: list[str] = field(default_factory=list)
    ext_right: str | None = None
    right_frames: list[str] = field(default_factory=list)
    drive_id: str = ""

    @property
    def rel(self) -> str:
        """``DATE/DATE_drive_ID_sync``, the drive as split files name it."""
        return f"{self.date}/{self.name}"

    @property
    def has_gt(self) -> bool:
        return bool(self.velodyne_frames or self.gt_depth_frames)

    def __repr__(self) -> str:
        return (f"Drive({self.rel!r}, {len(self.frames)} frames {self.ext_left}, right={self.has_right}, "
                f"velodyne={len(self.velodyne_frames)}, gt_depth={len(self.gt_depth_frames)})")


class DriveCamera(NamedTuple):
    """A drive's rectified camera at one image size (unpacks as ``K, focal_px, baseline_m, image_hw``)."""

    K: np.ndarray             #: 3 x 3 float64 intrinsics in pixels of ``image_hw``
    focal_px: float           #: ``K[0, 0]``, the focal length in pixels of ``image_hw``
    baseline_m: float         #: stereo baseline between cameras 02 and 03, metres (size-independent)
    image_hw: tuple[int, int]  #: ``(H, W)`` the intrinsics belong to


def drive_camera(drive: "Drive", height: int | None = None, width: int | None = None,
                 calib: KittiCalib | None = None, cam: int = 2) -> DriveCamera:
    """Camera ``cam`` of ``drive`` at ``height x width`` (default: the calibration's own size).

    The one place callers get a drive's ``K``, focal length and baseline: it reads the drive's own
    date folder (``calib`` may be passed to save the read; a calibration of another date raises
    ``ValueError``) and scales ``K_0cam`` with :func:`vdepth.geometry.scale_intrinsics` (exact for
    images resized with ``cv2.INTER_AREA`` / ``interpolate(align_corners=False)``). Eq. 1 then
    reads ``z = focal_px * baseline_m / d`` with ``d`` in pixels of ``image_hw``.
    """
    if (height is None) != (width is None):
        raise DataError(f"drive_camera: give both height and width or neither, got {height} x {width}")
    date_dir = Path(drive.path).parent
    if calib is None:
        calib = read_calib(date_dir)
    elif calib.date_dir and Path(calib.date_dir).name != drive.date:
        raise DataError(f"drive_camera: calibration of {calib.date_dir} given for drive {drive.rel} "
                         f"(each date has its own calibration)")
    H0, W0 = calib.size_hw(cam)
    H, W = (H0, W0) if height is None else (int(height), int(width))
    if H <= 0 or W <= 0:
        raise DataError(f"drive_camera: expected a positive image size, got {H} x {W}")
    K = scale_intrinsics(torch.from_numpy(calib.K(cam).copy()), W / W0, H / H0).numpy()
    return DriveCamera(K=K, focal_px=float(K[0, 0]), baseline_m=float(calib.baseline_m), image_hw=(H, W))


def _ids_with_ext(folder: Path, exts: Sequence[str]) -> tuple[list[str], str | None]:
    """Ids of files ``<10 digits><ext>`` in ``folder`` and their one extension (error if mixed)."""
    if not folder.is_dir():
        return [], None
    ids, seen_ext = [], set()
    for entry in os.scandir(folder):
        stem, ext = os.path.splitext(entry.name)
        if ext.lower() in exts and stem.isdigit() and len(stem) == 10:
            ids.append(stem)
            seen_ext.add(ext)
    if len(seen_ext) > 1:
        raise DataError(f"{folder}: frames with mixed extensions {sorted(seen_ext)}; expected one of {list(exts)}")
    return sorted(ids), (seen_ext.pop() if seen_ext else None)


def _make_drive(date: str, path: Path, m: re.Match) -> Drive | None:
    frames, ext_left = _ids_with_ext(path / "image_02" / "data", IMAGE_EXTENSIONS)
    if not frames:
        return None
    right_frames, ext_right = _ids_with_ext(path / "image_03" / "data", IMAGE_EXTENSIONS)
    velo, _ = _ids_with_ext(path / "velodyne_points" / "data", (".bin",))
    depth, _ = _ids_with_ext(path / "depth_02" / "data", (".npy",))
    return Drive(date=date, name=path.name, path=str(path), frames=frames, ext_left=ext_left,
                 has_right=bool(right_frames), velodyne_frames=velo, gt_depth_frames=depth,
                 ext_right=ext_right, right_frames=right_frames, drive_id=m.group("id"))


def find_drives(root: str | os.PathLike) -> list[Drive]:
    """All drives under ``root/DATE/DATE_drive_ID_sync/`` that hold left images, sorted by date and name.

    Any ID string is accepted. Raises ``FileNotFoundError`` if ``root`` does not exist and
    ``ValueError`` if it holds no drive at all.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: KITTI root folder not found")
    drives = []
    for date_entry in sorted(os.scandir(root), key=lambda e: e.name):
        if not is_date_folder(date_entry):
            continue
        for drive_entry in sorted(os.scandir(date_entry.path), key=lambda e: e.name):
            m = _DRIVE_RE.match(drive_entry.name)
            if drive_entry.is_dir() and m and m.group("date") == date_entry.name:
                d = _make_drive(date_entry.name, Path(drive_entry.path), m)
                if d is not None:
                    drives.append(d)
    if not drives:
        raise DataError(f"{root}: no drives found (expected DATE/DATE_drive_ID_sync/image_02/data/*.png|.jpg)")
    return drives


def get_drive(drives: Iterable[Drive], name: str) -> Drive:
    """The drive called ``name`` (``DATE_drive_ID_sync``, ``DATE/DATE_drive_ID_sync`` or ``DATE_drive_ID``)."""
    drives = list(drives)
    key = name.strip("/").split("/")[-1]
    for d in drives:
        if key in (d.name, d.name[: -len("_sync")]):
            return d
    raise KeyError(f"drive {name!r} not found; known: {[d.name for d in drives]}")


def camera_path(drive: Drive, frame: str | int, cam: int = 2) -> str:
    """Image path of ``frame`` for camera 2 (left) or 3 (right); the file need not exist."""
    if _check_cam(cam) == 2:
        ext = drive.ext_left
    else:
        ext = drive.ext_right or drive.ext_left
    return os.path.join(drive.path, f"image_0{cam}", "data", frame_id(frame) + ext)


def left_path(drive: Drive, frame: str | int) -> str:
    """Path of the left (camera 02) image of ``frame``."""
    return camera_path(drive, frame, 2)


def right_path(drive: Drive, frame: str | int) -> str:
    """Path of the right (camera 03) image of ``frame``; the file may not exist (see ``drive.has_right``)."""
    return camera_path(drive, frame, 3)


# --------------------------------------------------------------------------------------------
# images and scans
# --------------------------------------------------------------------------------------------

class ImageReadError(DataError):
    """An image file exists but cannot be decoded, or is truncated (:func:`vdepth.image.truncation_problem`)."""


def read_image_uint8(path: str | os.PathLike) -> np.ndarray:
    """``H x W x 3`` uint8 RGB; ``FileNotFoundError`` / :class:`ImageReadError` naming the path."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: image not found")
    if problem := truncation_problem(path):
        raise ImageReadError(f"{path}: {problem}")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ImageReadError(f"{path}: cannot decode image (expected a readable .png or .jpg)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_image(path: str | os.PathLike) -> np.ndarray:
    """``H x W x 3`` float32 RGB in [0, 1]; a clear error naming the path if missing or unreadable."""
    return read_image_uint8(path).astype(np.float32) / 255.0


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """A KITTI Velodyne scan: ``N x 4`` float32 (x, y, z in metres in the Velodyne frame, reflectance)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: Velodyne scan not found")
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise DataError(f"{path}: Velodyne scan holds {raw.size} float32 values, expected a multiple of 4 (x, y, z, r)")
    return raw.reshape(-1, 4).astype(np.float32, copy=False)


def _check_convention(convention: str) -> str:
    if convention not in GT_CONVENTIONS:
        raise DataError(f"convention: expected one of {GT_CONVENTIONS}, got {convention!r}")
    return convention


def _nearest_per_pixel(row: np.ndarray, col: np.ndarray, z: np.ndarray, H: int, W: int) -> np.ndarray:
    """``H x W`` float32 map holding, at each pixel hit, the smallest ``z`` of the points on it (0 elsewhere)."""
    depth = np.zeros((H, W), dtype=np.float32)
    if len(z):
        lin = row * W + col
        order = np.lexsort((z, lin))  # by pixel, then nearest first
        lin, z = lin[order], z[order]
        first = np.ones(len(lin), dtype=bool)
        first[1:] = lin[1:] != lin[:-1]
        depth.reshape(-1)[lin[first]] = z[first]
    return depth


def velodyne_to_depth(points: np.ndarray, calib: KittiCalib, image_size_hw: tuple[int, int] | None = None,
                      cam: int = 2, convention: str = DEFAULT_GT_CONVENTION) -> np.ndarray:
    """Sparse LiDAR depth ``H x W`` float32 in metres for camera ``cam`` (0 = no ground truth).

    Points are projected with ``P_rect_cam @ R_rect_00 @ T_cam0_velo``; depth is the projection's
    third coordinate (the point's z in the rectified camera frame). Where several points fall on
    one pixel the nearest wins. ``convention`` picks the pixel and the points kept:

    * ``"monodepth2"`` (default; monodepth2's ``generate_depth_map``, the ground truth behind the
      Eigen-split numbers of the literature): keep the points with Velodyne ``x >= 0`` (in front of
      the *scanner*), project them all, pixel ``(round(u) - 1, round(v) - 1)`` with numpy's
      round-half-to-even, keep ``0 <= col < W``, ``0 <= row < H``, take the smallest depth on each
      pixel, then zero the pixels whose depth is negative. A point with ``x >= 0`` but behind the
      *camera* (``z < 0``: the scanner sits some 0.3 m behind the camera) is therefore dropped,
      and also blanks a pixel it shares with a valid point -- exactly what monodepth2 does. The -1
      (a MATLAB-indexing heritage) moves every point one pixel up and left of its projection. Defined
      at the calibration's image size only.
    * ``"pixel_centre"``: points with ``z > 0``, pixel ``(floor(u + 0.5), floor(v + 0.5))``: the
      nearest pixel centre of ``vdepth.geometry``. ``image_size_hw`` may differ from the
      calibration's size: the projection is rescaled like ``geometry.scale_intrinsics``.

    ``image_size_hw`` defaults to the calibration's size. Taught in ``00_data_tour``.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise DataError(f"points: expected shape N x 4 (or N x 3), got {' x '.join(map(str, pts.shape))}")
    _check_convention(convention)
    H0, W0 = calib.size_hw(cam)
    H, W = (H0, W0) if image_size_hw is None else (int(image_size_hw[0]), int(image_size_hw[1]))
    P = calib.P_velo_to_image(cam)
    if convention == "monodepth2":
        if (H, W) != (H0, W0):
            raise DataError(f"velodyne_to_depth: convention 'monodepth2' is defined at the calibration's image "
                             f"size {H0} x {W0}, got image_size_hw {H} x {W}; use convention='pixel_centre'")
        pts = pts[pts[:, 0] >= 0]
    xyz1 = np.concatenate([pts[:, :3].astype(np.float64), np.ones((len(pts), 1))], axis=1)
    proj = (P @ xyz1.T).T
    z = proj[:, 2]
    if convention == "monodepth2":
        with np.errstate(divide="ignore", invalid="ignore"):  # z == 0 gives inf/nan: outside the image
            col = np.round(proj[:, 0] / z) - 1
            row = np.round(proj[:, 1] / z) - 1
        inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        depth = _nearest_per_pixel(row[inside].astype(np.int64), col[inside].astype(np.int64), z[inside], H, W)
        depth[depth < 0] = 0.0
        return depth
    front = z > 0
    proj, z = proj[front], z[front]
    u = proj[:, 0] / z
    v = proj[:, 1] / z
    if (H, W) != (H0, W0):
        sx, sy = W / W0, H / H0
        u = (u + 0.5) * sx - 0.5
        v = (v + 0.5) * sy - 0.5
    col = np.floor(u + 0.5).astype(np.int64)
    row = np.floor(v + 0.5).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    return _nearest_per_pixel(row[inside], col[inside], z[inside], H, W)


def load_gt_depth(drive: Drive, frame: str | int, calib: KittiCalib, cam: int = 2,
                  convention: str = DEFAULT_GT_CONVENTION) -> np.ndarray | None:
    """Ground-truth depth ``H x W`` float32 metres (0 = none) of ``frame``, or None if the drive has none.

    The exact depth ``depth_0{cam}/data/<id>.npy`` wins when present (synthetic world; ``convention``
    does not apply to it); otherwise the Velodyne scan is projected with :func:`velodyne_to_depth`
    at the calibration's image size with ``convention`` (default monodepth2's, the field's protocol).
    """
    _check_convention(convention)
    fid = frame_id(frame)
    exact = os.path.join(drive.path, f"depth_0{_check_cam(cam)}", "data", fid + ".npy")
    if os.path.isfile(exact):
        depth = np.load(exact)
        if depth.ndim == 3 and depth.shape[0] == 1:
            depth = depth[0]
        if depth.ndim != 2:
            raise DataError(f"{exact}: expected an H x W depth map, got shape {depth.shape}")
        return depth.astype(np.float32, copy=False)
    scan = os.path.join(drive.path, "velodyne_points", "data", fid + ".bin")
    if os.path.isfile(scan):
        return velodyne_to_depth(read_velodyne(scan), calib, None, cam=cam, convention=convention)
    return None
