"""The scene of one drive: camera rig, trajectory and objects, independent of the image size.

* The rig: KITTI's colour stereo pair (camera height 1.65 m, baseline 0.54 m, the rectified
  intrinsics of 2011_09_26 scaled to the output size). Camera 03 is camera 02 moved by
  ``+baseline`` along its x axis: ``T_cam02_cam03 = [I | (b, 0, 0)]``.
* The trajectory: 0.5-1.2 m per frame (10 Hz) along the right lane of the road
  (:mod:`.road`), with small yaw / pitch / roll wobble and bounce, so poses use all six degrees
  of freedom. Poses are ``T_world_cam02``; the world frame is camera 02 at frame 0 (x right,
  y down, z forward) and the ground is the plane ``y = CAMERA_HEIGHT_M``.
* The objects: buildings (oriented boxes) on both sides, poles and tree trunks (vertical
  cylinders), parked cars (boxes), ``n_moving`` cars driving ahead in the ego lane or in the
  oncoming lane independently of the camera, and a far background cylinder (hills and sky,
  about 120-250 m away), so every ray hits a surface at finite depth.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..geometry import rot_x, rot_y, rot_z
from .road import CURB_W, EGO_LATERAL, HALF_ROAD, LANE_W, SIDEWALK_END, START_S, Centerline, make_centerline
from .textures import noise_table

CAMERA_HEIGHT_M = 1.65  #: KITTI's camera height above the road
BASELINE_M = 0.54  #: KITTI's colour stereo baseline (cameras 02 and 03)

# KITTI 2011_09_26 rectified intrinsics (P_rect_02) at their native 1242 x 375; scaled to the
# output size with the pixel-centre rule of geometry.scale_intrinsics.
_KITTI_SIZE_HW = (375, 1242)
_KITTI_FX, _KITTI_FY, _KITTI_CX, _KITTI_CY = 721.5377, 721.5377, 609.5593, 172.854

# Materials (what a pixel's surface is made of).
SKY, GROUND, BUILDING, CAR, POLE = 0, 1, 2, 3, 4


def intrinsics_for_size(height: int, width: int) -> np.ndarray:
    """``3 x 3`` float64 KITTI-like intrinsics (P_rect_02 of 2011_09_26) scaled to ``height x width``.

    ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5`` (the rule of ``geometry.scale_intrinsics``), so
    fx is about 0.58 W, fy about 1.92 H, cx about W / 2 and cy about 0.46 H.
    """
    if height < 2 or width < 2:
        raise ValueError(f"intrinsics_for_size: need height, width >= 2, got {height} x {width}")
    sy, sx = height / _KITTI_SIZE_HW[0], width / _KITTI_SIZE_HW[1]
    return np.array([[_KITTI_FX * sx, 0.0, (_KITTI_CX + 0.5) * sx - 0.5],
                     [0.0, _KITTI_FY * sy, (_KITTI_CY + 0.5) * sy - 0.5],
                     [0.0, 0.0, 1.0]])


@dataclass
class Boxes:
    """Oriented boxes (yaw about the vertical axis): local x lateral, y down, z along the road."""

    center: np.ndarray  # M x 3 world
    yaw: np.ndarray  # M
    half: np.ndarray  # M x 3 half sizes (x, y, z)
    material: np.ndarray  # M int (BUILDING or CAR)
    style: np.ndarray  # M int (facade style, 0..2)
    color: np.ndarray  # M x 3 albedo
    seed: np.ndarray  # M int (texture phase)
    moving: np.ndarray  # M bool

    @staticmethod
    def concat(parts: Sequence["Boxes"]) -> "Boxes":
        return Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("center", "yaw", "half", "material", "style", "color", "seed", "moving")))

    def __len__(self) -> int:
        return len(self.yaw)


def _boxes(rows: list[dict]) -> Boxes:
    if not rows:
        return Boxes(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64),
                      np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool))
    return Boxes(np.array([r["center"] for r in rows], np.float64), np.array([r["yaw"] for r in rows], np.float64),
                  np.array([r["half"] for r in rows], np.float64), np.array([r["material"] for r in rows], np.int64),
                  np.array([r.get("style", 0) for r in rows], np.int64),
                  np.array([r["color"] for r in rows], np.float64), np.array([r["seed"] for r in rows], np.int64),
                  np.array([r.get("moving", False) for r in rows], bool))


@dataclass(frozen=True)
class _MovingCar:
    lateral: float  # lane offset from the centreline
    s_start: float  # centreline arc length at frame 0
    speed: float  # metres per frame along the centreline (negative: oncoming)
    half: tuple[float, float, float]
    color: tuple[float, float, float]
    seed: int


_FACADE_COLORS = np.array([[0.74, 0.63, 0.50], [0.62, 0.31, 0.22], [0.56, 0.56, 0.58], [0.78, 0.74, 0.63],
                           [0.46, 0.51, 0.59], [0.66, 0.52, 0.40], [0.82, 0.80, 0.76]])
_CAR_COLORS = np.array([[0.70, 0.08, 0.07], [0.10, 0.22, 0.60], [0.88, 0.88, 0.86], [0.62, 0.63, 0.65],
                        [0.09, 0.09, 0.10], [0.12, 0.40, 0.20], [0.90, 0.72, 0.10], [0.45, 0.25, 0.15]])


@dataclass
class DriveScene:
    """Everything about one synthetic drive that does not depend on the image size.

    ``T_world_cam02`` is ``n_frames x 4 x 4`` (frame 0 is the identity); the right camera is
    ``T_world_cam02 @ T_cam02_cam03`` with ``T_cam02_cam03 = [I | (baseline_m, 0, 0)]``.
    """

    seed: int
    drive_index: int
    n_frames: int
    n_moving: int
    centerline: Centerline
    T_world_cam02: np.ndarray
    static_boxes: Boxes
    moving_cars: list[_MovingCar]
    poles: dict  # center_xz P x 2, radius P, height P, color P x 3, seed P
    background: tuple[float, float, float]  # centre x, centre z, radius of the far cylinder
    sun: np.ndarray  # unit vector towards the sun (world)
    noise: np.ndarray  # (n + 1)^2 value-noise lattice in [0, 1], wrapped (textures.noise_table)
    speeds_m_per_frame: np.ndarray
    baseline_m: float = BASELINE_M
    camera_height_m: float = CAMERA_HEIGHT_M

    @property
    def T_cam02_cam03(self) -> np.ndarray:
        T = np.eye(4)
        T[0, 3] = self.baseline_m
        return T

    def T_world_cam(self, frame: int, cam: int) -> np.ndarray:
        """``4 x 4`` pose of camera ``cam`` (2 = left, 3 = right) at ``frame``."""
        if cam not in (2, 3):
            raise ValueError(f"cam: expected 2 (left) or 3 (right), got {cam!r}")
        if not 0 <= frame < self.n_frames:
            raise ValueError(f"frame: expected 0 <= frame < {self.n_frames}, got {frame}")
        T = self.T_world_cam02[frame]
        return T @ self.T_cam02_cam03 if cam == 3 else T.copy()

    def boxes_at(self, frame: int) -> Boxes:
        """Static boxes followed by the moving cars at their frame-``frame`` positions."""
        if not self.moving_cars:
            return self.static_boxes
        s = np.array([c.s_start + c.speed * frame for c in self.moving_cars])
        x, z, psi = self.centerline.pose(s)
        lat = np.array([c.lateral for c in self.moving_cars])
        half = np.array([c.half for c in self.moving_cars])
        center = np.stack([x + lat * np.cos(psi), self.camera_height_m - half[:, 1], z - lat * np.sin(psi)], 1)
        yaw = psi + np.where([c.speed < 0 for c in self.moving_cars], np.pi, 0.0)
        moving = Boxes(center, yaw, half, np.full(len(s), CAR), np.zeros(len(s), np.int64),
                        np.array([c.color for c in self.moving_cars]), np.array([c.seed for c in self.moving_cars]),
                        np.ones(len(s), bool))
        return Boxes.concat([self.static_boxes, moving])

    def describe(self) -> dict:
        """A JSON-able summary (for world.json)."""
        return {
            "seed": self.seed, "drive_index": self.drive_index, "n_frames": self.n_frames,
            "baseline_m": self.baseline_m, "camera_height_m": self.camera_height_m,
            "centerline_pieces": [{"s0_m": float(a), "curvature_per_m": float(k)}
                                  for a, k in zip(self.centerline.s0, self.centerline.kappa)],
            "speed_m_per_frame": {"min": float(self.speeds_m_per_frame.min()),
                                  "max": float(self.speeds_m_per_frame.max())},
            "n_buildings": int((self.static_boxes.material == BUILDING).sum()),
            "n_parked_cars": int((self.static_boxes.material == CAR).sum()),
            "n_poles": int(len(self.poles["radius"])),
            "moving_cars": [{"lane_offset_m": c.lateral, "s_start_m": c.s_start, "speed_m_per_frame": c.speed,
                             "size_m": [2 * h for h in c.half]} for c in self.moving_cars],
            "background_cylinder": {"center_xz_m": list(self.background[:2]), "radius_m": self.background[2]},
        }


def build_drive(seed: int = 0, drive_index: int = 0, n_frames: int = 100, n_moving: int = 3) -> DriveScene:
    """The scene and camera trajectory of one drive; deterministic for ``(seed, drive_index, n_frames, n_moving)``.

    Forward motion 0.5-1.2 m per frame (10 Hz), gentle turns (the centreline's arcs), and small
    pitch / roll / yaw wobble and bounce so the poses use all six degrees of freedom. Nothing here
    depends on the image size, so the same world can be rendered at any resolution.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
    if n_moving < 0:
        raise ValueError(f"n_moving: expected >= 0, got {n_moving}")
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), int(drive_index)]).spawn(8)]
    rng_road, rng_motion, rng_build, rng_poles, rng_parked, rng_moving, rng_tex, rng_sun = streams

    # Camera trajectory along the centreline (metres per frame, smooth speed profile).
    v_mean = rng_motion.uniform(0.7, 1.0)
    v_amp = rng_motion.uniform(0.0, min(v_mean - 0.5, 1.2 - v_mean))
    period = rng_motion.uniform(40.0, 120.0)
    phase = rng_motion.uniform(0, 2 * np.pi)
    i = np.arange(n_frames, dtype=np.float64)
    speeds = v_mean + v_amp * np.sin(2 * np.pi * i / period + phase)
    s_cam = START_S + np.concatenate([[0.0], np.cumsum(speeds[:-1])])
    s_lo, s_hi = START_S - 20.0, s_cam[-1] + 110.0
    centerline = make_centerline(rng_road, s_hi + 30.0)

    wob = rng_motion.uniform(0.5, 1.0, size=4) * np.array([0.004, 0.006, 0.004, 0.015])  # yaw, pitch, roll rad; bounce m
    freq = rng_motion.uniform(0.15, 0.5, size=4)  # rad per frame
    x, z, psi = centerline.pose(s_cam)
    T = np.zeros((n_frames, 4, 4))
    for f in range(n_frames):
        yaw_w, pitch, roll, bounce = wob * np.sin(freq * f)  # zero at frame 0: pose 0 is the identity
        R = rot_y(psi[f] + yaw_w) @ rot_x(pitch) @ rot_z(roll)
        c = np.array([x[f] + EGO_LATERAL * np.cos(psi[f]), bounce, z[f] - EGO_LATERAL * np.sin(psi[f])])
        T[f, :3, :3], T[f, :3, 3], T[f, 3, 3] = R, c, 1.0
    T[0] = np.eye(4)  # exact (the formula gives it up to round-off)

    def place(s_c: float, lateral: float) -> tuple[float, float, float]:
        px, pz, ps = centerline.pose(np.array(s_c))
        return float(px + lateral * np.cos(ps)), float(pz - lateral * np.sin(ps)), float(ps)

    h_g = CAMERA_HEIGHT_M
    rows: list[dict] = []
    for side in (-1.0, 1.0):  # buildings
        s = s_lo - rng_build.uniform(0.0, 10.0)
        while s < s_hi:
            s += rng_build.uniform(10.0, 25.0) if rng_build.random() < 0.12 else rng_build.uniform(0.0, 3.0)
            w, depth, height = rng_build.uniform(6.0, 18.0), rng_build.uniform(8.0, 16.0), rng_build.uniform(5.0, 22.0)
            setback = rng_build.uniform(0.3, 3.0)
            bx, bz, yaw = place(s + w / 2, side * (SIDEWALK_END + setback + depth / 2))
            color = _FACADE_COLORS[rng_build.integers(len(_FACADE_COLORS))] * rng_build.uniform(0.85, 1.1, 3)
            rows.append(dict(center=(bx, h_g - height / 2, bz), yaw=yaw, half=(depth / 2, height / 2, w / 2),
                             material=BUILDING, style=int(rng_build.integers(3)), color=np.clip(color, 0, 1),
                             seed=int(rng_build.integers(1 << 20))))
            s += w
    for side in (-1.0, 1.0):  # parked cars in the parking strips
        s = s_lo + rng_parked.uniform(0.0, 10.0)
        while s < s_hi:
            if rng_parked.random() < 0.6:
                half = (rng_parked.uniform(0.85, 0.95), rng_parked.uniform(0.7, 0.8), rng_parked.uniform(1.9, 2.3))
                bx, bz, yaw = place(s, side * (LANE_W + 1.1))
                rows.append(dict(center=(bx, h_g - half[1], bz), yaw=yaw + (np.pi if rng_parked.random() < 0.3 else 0.0),
                                 half=half, material=CAR, color=_CAR_COLORS[rng_parked.integers(len(_CAR_COLORS))],
                                 seed=int(rng_parked.integers(1 << 20))))
            s += rng_parked.uniform(6.0, 14.0)
    static_boxes = _boxes(rows)

    pole_rows = []
    for side in (-1.0, 1.0):
        s = s_lo + rng_poles.uniform(0.0, 10.0)
        while s < s_hi:
            tree = rng_poles.random() < 0.5
            px, pz, _ = place(s, side * (HALF_ROAD + CURB_W + 0.6))
            radius = rng_poles.uniform(0.18, 0.3) if tree else rng_poles.uniform(0.08, 0.14)
            height = rng_poles.uniform(3.0, 5.0) if tree else rng_poles.uniform(5.0, 8.0)
            color = np.array([0.36, 0.26, 0.17]) if tree else np.array([0.55, 0.56, 0.58])
            pole_rows.append((px, pz, radius, height, *(color * rng_poles.uniform(0.85, 1.15, 3)),
                              int(rng_poles.integers(1 << 20))))
            s += rng_poles.uniform(9.0, 22.0)
    pr = np.array(pole_rows, dtype=np.float64).reshape(-1, 8)
    poles = dict(center_xz=pr[:, 0:2].copy(), radius=pr[:, 2].copy(), height=pr[:, 3].copy(),
                 color=np.clip(pr[:, 4:7], 0, 1), seed=pr[:, 7].astype(np.int64))

    # Moving cars: even ones oncoming (left lane), odd ones ahead in the ego lane; one speed per lane
    # and >= 12 m between cars of a lane, so they never collide; the ego lane keeps an 8 m gap.
    moving: list[_MovingCar] = []
    v_oncoming = rng_moving.uniform(0.5, 1.2)
    v_ahead = rng_moving.uniform(0.6, 1.3)
    ego_advance = s_cam - s_cam[0]
    s_next_oncoming = START_S + rng_moving.uniform(15.0, 60.0)
    gap0 = rng_moving.uniform(10.0, 25.0)
    min_gap = float(np.min(gap0 + v_ahead * i - ego_advance))
    s_next_ahead = START_S + gap0 + max(0.0, 8.0 - min_gap)
    for k in range(n_moving):
        half = (rng_moving.uniform(0.85, 0.95), rng_moving.uniform(0.7, 0.8), rng_moving.uniform(1.9, 2.3))
        color = tuple(_CAR_COLORS[rng_moving.integers(len(_CAR_COLORS))])
        seed_k = int(rng_moving.integers(1 << 20))
        if k % 2 == 0:
            moving.append(_MovingCar(-EGO_LATERAL, float(s_next_oncoming), -v_oncoming, half, color, seed_k))
            s_next_oncoming += rng_moving.uniform(25.0, 70.0)  # spread over the drive
        else:
            moving.append(_MovingCar(EGO_LATERAL, float(s_next_ahead), v_ahead, half, color, seed_k))
            s_next_ahead += rng_moving.uniform(12.0, 25.0)

    cam_xz = T[:, [0, 2], 3]
    centre = cam_xz.mean(axis=0)
    radius = float(np.max(np.hypot(*(cam_xz - centre).T)) + 130.0)
    az = rng_sun.uniform(0, 2 * np.pi)
    elev = rng_sun.uniform(0.5, 1.0)
    sun = np.array([np.cos(elev) * np.sin(az), -np.sin(elev), np.cos(elev) * np.cos(az)])
    noise = noise_table(rng_tex)
    return DriveScene(int(seed), int(drive_index), int(n_frames), int(n_moving), centerline, T, static_boxes,
                      moving, poles, (float(centre[0]), float(centre[1]), radius), sun, noise, speeds)
