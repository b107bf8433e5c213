"""A procedural stereo-video driving world rendered exactly, written in the KITTI raw layout.

Every pixel is one ray (through the pixel centre, ``geometry`` conventions) cast against analytic
primitives, so depth, poses and moving-object masks are exact, and eq. 1-7 can be checked against
truth (tests/test_synthetic.py does: the stereo warp of eq. 2 and the temporal warp of eq. 4-7
reproduce the images at non-occluded pixels). Taught in ``00_data_tour``.

The world of one drive (all lengths in metres):

* a flat road plane at ``CAMERA_HEIGHT_M`` below the camera, following a centreline made of
  straight pieces and circular arcs (radius 60-300 m); two 3.5 m lanes, parking strips,
  curbs, sidewalks and a verge, with lane markings;
* buildings on both sides (oriented boxes, facades with windows, bricks or plaster), poles and
  tree trunks (vertical cylinders), parked cars (boxes), and ``n_moving`` cars driving in the ego
  lane ahead or in the oncoming lane, independently of the camera;
* a far background: a vertical cylinder around the drive (hills and sky painted on it), so every
  ray hits a surface at finite depth (about 120-250 m).

Appearance is Lambertian (one sun, an ambient term, no shadows, no view-dependent effect) and
textures are functions of surface coordinates, so a surface point has the same colour in every
view. Each pixel is the texture box-filtered over the pixel's footprint on the surface (computed
analytically from the ray derivatives): noise octaves finer than the footprint fade out and stripes
are integrated exactly, so the images are band-limited like a real camera's and bilinear warping
reproduces them closely. Depth is ``z`` along the optical axis of the camera that sees it.

Frames: the world frame is camera 02 (left) at frame 0, x right, y down, z forward; the ground
is the plane ``y = CAMERA_HEIGHT_M``. Camera 03 (right) is camera 02 moved by ``+baseline`` along
its x axis: ``T_cam02_cam03 = [I | (b, 0, 0)]``. Poses are ``T_world_cam02`` (maps camera points
into the world), the KITTI odometry convention; relative motion is ``T_src_tgt = inv(T_world_src)
@ T_world_tgt``.

Public entry points: :func:`build_drive` (the scene of one drive), :func:`render_view` (one
camera, one frame, in memory), :func:`render_sequence` (a whole drive in memory),
:func:`write_drive` and :func:`make_world` (files), :func:`read_poses` / :func:`write_poses`.
"""
from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .atomic import atomic_write_bytes

__all__ = [
    "DATE",
    "CAMERA_HEIGHT_M",
    "BASELINE_M",
    "FORMAT_VERSION",
    "intrinsics_for_size",
    "DriveScene",
    "RenderedView",
    "SyntheticSequence",
    "build_drive",
    "render_view",
    "render_sequence",
    "drive_name",
    "write_calib",
    "write_poses",
    "read_poses",
    "write_drive",
    "drive_is_complete",
    "make_world",
    "add_cli_arguments",
    "run_cli",
]

DATE = "2000_01_01"  #: fake date folder: never collides with a real KITTI date
CAMERA_HEIGHT_M = 1.65  #: KITTI's camera height above the road
BASELINE_M = 0.54  #: KITTI's colour stereo baseline (cameras 02 and 03)
FORMAT_VERSION = 1  #: bump when the rendered world changes for a given seed

# KITTI 2011_09_26 rectified intrinsics (P_rect_02) at their native 1242 x 375; scaled to the
# output size with the pixel-centre rule of geometry.scale_intrinsics.
_KITTI_SIZE_HW = (375, 1242)
_KITTI_FX, _KITTI_FY, _KITTI_CX, _KITTI_CY = 721.5377, 721.5377, 609.5593, 172.854

# Road cross-section (lateral offset l from the centreline, positive to the right).
LANE_W = 3.5
HALF_ROAD = 5.7  # 3.5 m lane + 2.2 m parking strip
CURB_W = 0.2
SIDEWALK_END = 8.7
EGO_LATERAL = LANE_W / 2  # the camera drives in the right lane
START_S = 30.0  # centreline arc length at the camera's first position

# Materials (what a pixel's surface is made of).
SKY, GROUND, BUILDING, CAR, POLE = 0, 1, 2, 3, 4
_BG_ID, _GROUND_ID = -2, -1  # primitive ids of the background cylinder and the road plane

_NOISE_SIZE = 256  # value-noise lattice (periodic)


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


# --------------------------------------------------------------------------------------------
# Small geometry helpers (numpy, float64)
# --------------------------------------------------------------------------------------------

def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Centerline:
    """Road centreline in the ground plane: pieces of constant curvature (0 = straight).

    Heading ``psi`` is measured from +z towards +x (a right turn increases it): the tangent is
    ``(sin psi, cos psi)`` in (x, z), the right normal ``(cos psi, -sin psi)``. Piece ``k`` starts
    at arc length ``s0[k]``, point ``(x0[k], z0[k])``, heading ``psi0[k]``, with curvature
    ``kappa[k]`` (1/m, positive turning right). Consecutive pieces join with a common tangent.
    """

    s0: np.ndarray
    x0: np.ndarray
    z0: np.ndarray
    psi0: np.ndarray
    kappa: np.ndarray

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, z, psi)`` at arc lengths ``s`` (beyond the ends the end pieces are extended)."""
        s = np.asarray(s, dtype=np.float64)
        k = np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.s0) - 1)
        sig, kap, psi0 = s - self.s0[k], self.kappa[k], self.psi0[k]
        half = 0.5 * kap * sig
        chord = sig * np.sinc(half / np.pi)  # 2 sin(kappa sig / 2) / kappa, exact for kappa = 0
        return (self.x0[k] + chord * np.sin(psi0 + half), self.z0[k] + chord * np.cos(psi0 + half),
                psi0 + kap * sig)

    def curvilinear(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length ``s``, lateral offset ``l`` (right positive) and heading of ground points.

        Exact for points within the turning radius: a point belongs to the piece whose start
        normal it has passed, and the formula of that piece (line or circle) gives ``(s, l)``.
        """
        k = np.zeros(x.shape, dtype=np.int64)
        for j in range(1, len(self.s0)):
            k += ((x - self.x0[j]) * np.sin(self.psi0[j]) + (z - self.z0[j]) * np.cos(self.psi0[j])) >= 0
        s0, x0, z0, psi0, kap = self.s0[k], self.x0[k], self.z0[k], self.psi0[k], self.kappa[k]
        dx, dz = x - x0, z - z0
        straight = kap == 0
        s_line = s0 + dx * np.sin(psi0) + dz * np.cos(psi0)
        l_line = dx * np.cos(psi0) - dz * np.sin(psi0)
        kap_safe = np.where(straight, 1.0, kap)
        inv_k = 1.0 / kap_safe
        # Centre of curvature: start point + right normal / kappa.
        rx, rz = dx - inv_k * np.cos(psi0), dz + inv_k * np.sin(psi0)
        rad = np.maximum(np.hypot(rx, rz), 1e-9)
        sgn = np.sign(kap_safe)
        nx, nz = -sgn * rx / rad, -sgn * rz / rad  # right normal at the point's station
        psi_arc = psi0 + _wrap_angle(np.arctan2(-nz, nx) - psi0)
        s_arc = s0 + (psi_arc - psi0) * inv_k
        l_arc = inv_k - sgn * rad
        return (np.where(straight, s_line, s_arc), np.where(straight, l_line, l_arc),
                np.where(straight, psi0, psi_arc))


def _make_centerline(rng: np.random.Generator, length: float) -> Centerline:
    """Straight start (the camera starts on it at ``START_S``), then arcs and straights."""
    pieces = [(0.0, START_S + rng.uniform(5.0, 25.0))]  # (kappa, length)
    total = pieces[0][1]
    turn_sign = rng.choice([-1.0, 1.0])
    while total < length:
        if len(pieces) % 2 == 1:
            radius = rng.uniform(60.0, 300.0)
            turn_sign = turn_sign if rng.random() < 0.35 else -turn_sign
            pieces.append((turn_sign / radius, rng.uniform(20.0, 70.0)))
        else:
            pieces.append((0.0, rng.uniform(10.0, 50.0)))
        total += pieces[-1][1]
    s0 = [0.0]
    x0, z0, psi0 = [-EGO_LATERAL], [-START_S], [0.0]
    kappa = [p[0] for p in pieces]
    for kap, length_k in pieces[:-1]:
        half = 0.5 * kap * length_k
        chord = length_k * np.sinc(half / np.pi)
        x0.append(x0[-1] + chord * np.sin(psi0[-1] + half))
        z0.append(z0[-1] + chord * np.cos(psi0[-1] + half))
        psi0.append(psi0[-1] + kap * length_k)
        s0.append(s0[-1] + length_k)
    return Centerline(*(np.asarray(a, dtype=np.float64) for a in (s0, x0, z0, psi0, kappa)))


# --------------------------------------------------------------------------------------------
# The scene of one drive
# --------------------------------------------------------------------------------------------

@dataclass
class _Boxes:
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
    def concat(parts: Sequence["_Boxes"]) -> "_Boxes":
        return _Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("center", "yaw", "half", "material", "style", "color", "seed", "moving")))

    def __len__(self) -> int:
        return len(self.yaw)


def _boxes(rows: list[dict]) -> _Boxes:
    if not rows:
        return _Boxes(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64),
                      np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool))
    return _Boxes(np.array([r["center"] for r in rows], np.float64), np.array([r["yaw"] for r in rows], np.float64),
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
    static_boxes: _Boxes
    moving_cars: list[_MovingCar]
    poles: dict  # center_xz P x 2, radius P, height P, color P x 3, seed P
    background: tuple[float, float, float]  # centre x, centre z, radius of the far cylinder
    sun: np.ndarray  # unit vector towards the sun (world)
    noise: np.ndarray  # (_NOISE_SIZE + 1)^2 value-noise lattice in [0, 1] (wrapped)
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

    def boxes_at(self, frame: int) -> _Boxes:
        """Static boxes followed by the moving cars at their frame-``frame`` positions."""
        if not self.moving_cars:
            return self.static_boxes
        s = np.array([c.s_start + c.speed * frame for c in self.moving_cars])
        x, z, psi = self.centerline.pose(s)
        lat = np.array([c.lateral for c in self.moving_cars])
        half = np.array([c.half for c in self.moving_cars])
        center = np.stack([x + lat * np.cos(psi), self.camera_height_m - half[:, 1], z - lat * np.sin(psi)], 1)
        yaw = psi + np.where([c.speed < 0 for c in self.moving_cars], np.pi, 0.0)
        moving = _Boxes(center, yaw, half, np.full(len(s), CAR), np.zeros(len(s), np.int64),
                        np.array([c.color for c in self.moving_cars]), np.array([c.seed for c in self.moving_cars]),
                        np.ones(len(s), bool))
        return _Boxes.concat([self.static_boxes, moving])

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
    centerline = _make_centerline(rng_road, s_hi + 30.0)

    wob = rng_motion.uniform(0.5, 1.0, size=4) * np.array([0.004, 0.006, 0.004, 0.015])  # yaw, pitch, roll rad; bounce m
    freq = rng_motion.uniform(0.15, 0.5, size=4)  # rad per frame
    x, z, psi = centerline.pose(s_cam)
    T = np.zeros((n_frames, 4, 4))
    for f in range(n_frames):
        yaw_w, pitch, roll, bounce = wob * np.sin(freq * f)  # zero at frame 0: pose 0 is the identity
        R = _rot_y(psi[f] + yaw_w) @ _rot_x(pitch) @ _rot_z(roll)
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
    noise = _noise_table(rng_tex)
    return DriveScene(int(seed), int(drive_index), int(n_frames), int(n_moving), centerline, T, static_boxes,
                      moving, poles, (float(centre[0]), float(centre[1]), radius), sun, noise, speeds)


# --------------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------------

_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def _yaw_matrices(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def _screen_boxes(corners_world: np.ndarray, R_wc: np.ndarray, c_w: np.ndarray, K: np.ndarray,
                  height: int, width: int) -> np.ndarray:
    """Pixel bounding boxes ``M x 4`` (row0, row1, col0, col1; half-open) of convex hulls of 8 corners.

    The hull is clipped at a near plane: the corners in front and the points where edges cross
    it are projected, so the box is exact for any primitive, also one the camera is beside.
    Empty boxes have row0 >= row1.
    """
    near = 1e-3
    Xc = (corners_world - c_w) @ R_wc  # M x 8 x 3, camera coordinates (R^T (X - c))
    a, b = Xc[:, _BOX_EDGES[:, 0]], Xc[:, _BOX_EDGES[:, 1]]  # M x 12 x 3
    za, zb = a[..., 2], b[..., 2]
    crosses = (za > near) != (zb > near)
    lam = np.where(crosses, (near - za) / np.where(crosses, zb - za, 1.0), 0.0)
    inter = a + lam[..., None] * (b - a)
    pts = np.concatenate([Xc, inter], axis=1)  # M x 20 x 3
    ok = np.concatenate([Xc[..., 2] > near, crosses], axis=1)
    z = np.where(ok, np.maximum(pts[..., 2], near), 1.0)
    u = K[0, 0] * pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts[..., 1] / z + K[1, 2]
    big = 1e9
    u_lo, u_hi = np.where(ok, u, big).min(1), np.where(ok, u, -big).max(1)
    v_lo, v_hi = np.where(ok, v, big).min(1), np.where(ok, v, -big).max(1)
    out = np.stack([np.floor(v_lo), np.floor(v_hi) + 2, np.floor(u_lo), np.floor(u_hi) + 2], 1)
    out = np.clip(out, 0, [height, height, width, width]).astype(np.int64)
    out[~ok.any(1)] = 0
    return out


@dataclass
class _Hits:
    t: np.ndarray  # H x W depth (ray parameter with camera-z-normalised directions)
    prim: np.ndarray  # H x W int: -2 background, -1 ground, >= 0 box index, >= n_boxes pole index


def _cast(scene: DriveScene, boxes: _Boxes, o: np.ndarray, d: np.ndarray, R_wc: np.ndarray, K: np.ndarray) -> _Hits:
    H, W, _ = d.shape
    h_g = scene.camera_height_m
    # Background cylinder (camera inside: the far root), then the road plane.
    bx, bz, br = scene.background
    ox, oz = o[0] - bx, o[2] - bz
    dx, dz = d[..., 0], d[..., 2]
    a = dx * dx + dz * dz
    bq = ox * dx + oz * dz
    cq = ox * ox + oz * oz - br * br
    t = (-bq + np.sqrt(bq * bq - a * cq)) / a
    prim = np.full((H, W), _BG_ID, dtype=np.int64)
    dy = d[..., 1]
    with np.errstate(divide="ignore"):
        t_ground = np.where(dy > 1e-12, (h_g - o[1]) / np.where(dy > 1e-12, dy, 1.0), np.inf)
    closer = t_ground < t
    t = np.where(closer, t_ground, t)
    prim[closer] = _GROUND_ID

    # Oriented boxes: slab test in box coordinates, only inside each box's screen rectangle.
    n_boxes = len(boxes)
    if n_boxes:
        R_b = _yaw_matrices(boxes.yaw)
        corners = boxes.center[:, None, :] + np.einsum("mij,mkj->mki", R_b, _CORNER_SIGNS[None] * boxes.half[:, None, :])
        rects = _screen_boxes(corners, R_wc, o, K, H, W)
        dxs, dys, dzs = d[..., 0], d[..., 1], d[..., 2]
        for m in np.nonzero((rects[:, 1] > rects[:, 0]) & (rects[:, 3] > rects[:, 2]))[0]:
            r0, r1, c0, c1 = rects[m]
            cy, sy = np.cos(boxes.yaw[m]), np.sin(boxes.yaw[m])
            ox, oy, oz = o - boxes.center[m]
            ol = (cy * ox - sy * oz, oy, sy * ox + cy * oz)  # R^T (o - centre): box coordinates
            sdx, sdz = dxs[r0:r1, c0:c1], dzs[r0:r1, c0:c1]
            dl = (cy * sdx - sy * sdz, dys[r0:r1, c0:c1], sy * sdx + cy * sdz)
            t_near = t_far = None
            for k in range(3):  # slabs |p_k| <= half_k
                inv = 1.0 / np.where(np.abs(dl[k]) < 1e-12, 1e-12, dl[k])
                ta, tb = (-boxes.half[m, k] - ol[k]) * inv, (boxes.half[m, k] - ol[k]) * inv
                lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
                t_near = lo if t_near is None else np.maximum(t_near, lo)
                t_far = hi if t_far is None else np.minimum(t_far, hi)
            sub_t = t[r0:r1, c0:c1]
            win = (t_near <= t_far) & (t_near > 0) & (t_near < sub_t)
            sub_t[win] = t_near[win]
            prim[r0:r1, c0:c1][win] = m

    # Vertical cylinders (poles, trunks): side surface only (their tops are above the camera).
    P = len(scene.poles["radius"])
    if P:
        cxz, rad, hgt = scene.poles["center_xz"], scene.poles["radius"], scene.poles["height"]
        lo = np.stack([cxz[:, 0] - rad, h_g - hgt, cxz[:, 1] - rad], 1)
        hi = np.stack([cxz[:, 0] + rad, np.full(P, h_g), cxz[:, 1] + rad], 1)
        corners = (lo + hi)[:, None] / 2 + _CORNER_SIGNS[None] * ((hi - lo) / 2)[:, None]
        rects = _screen_boxes(corners, R_wc, o, K, H, W)
        for p in np.nonzero((rects[:, 1] > rects[:, 0]) & (rects[:, 3] > rects[:, 2]))[0]:
            r0, r1, c0, c1 = rects[p]
            ds = d[r0:r1, c0:c1]
            px, pz = o[0] - cxz[p, 0], o[2] - cxz[p, 1]
            ddx, ddz = ds[..., 0], ds[..., 2]
            aa = ddx * ddx + ddz * ddz
            bb = px * ddx + pz * ddz
            disc = bb * bb - aa * (px * px + pz * pz - rad[p] ** 2)
            with np.errstate(invalid="ignore"):
                tc = (-bb - np.sqrt(disc)) / aa
            y = o[1] + tc * ds[..., 1]
            hit = (disc >= 0) & (tc > 0) & (y >= h_g - hgt[p]) & (y <= h_g)
            sub_t = t[r0:r1, c0:c1]
            win = hit & (tc < sub_t)
            sub_t[win] = tc[win]
            prim[r0:r1, c0:c1][win] = n_boxes + p
    return _Hits(t, prim)


# --------------------------------------------------------------------------------------------
# Band-limited procedural textures
# --------------------------------------------------------------------------------------------

def _value_noise(table: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth (C1) value noise in [0, 1] on a unit lattice, periodic with ``_NOISE_SIZE``.

    ``table`` is the ``(n + 1) x (n + 1)`` lattice with its first row and column repeated at the
    end (see :func:`_noise_table`), so the four corners are read without wrapping.
    """
    n = table.shape[0] - 1
    xf, yf = np.floor(x), np.floor(y)
    fx, fy = x - xf, y - yf
    base = (yf.astype(np.int64) & (n - 1)) * (n + 1) + (xf.astype(np.int64) & (n - 1))
    flat = table.ravel()
    v00, v01 = flat[base], flat[base + 1]
    v10, v11 = flat[base + n + 1], flat[base + n + 2]
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    top = v00 + sx * (v01 - v00)
    bot = v10 + sx * (v11 - v10)
    return top + sy * (bot - top)


def _noise_table(rng: np.random.Generator) -> np.ndarray:
    lattice = rng.random((_NOISE_SIZE, _NOISE_SIZE)).astype(np.float32)
    return np.pad(lattice, ((0, 1), (0, 1)), mode="wrap")


def _fbm(table: np.ndarray, a: np.ndarray, b: np.ndarray, width: np.ndarray, cell: float, octaves: int,
         phase: np.ndarray | float = 0.0) -> np.ndarray:
    """Fractal noise in about [-1, 1] (octaves of halving cell size, amplitude ratio 0.55).

    Octaves whose lattice cell is smaller than twice the pixel footprint ``width`` (metres on the
    surface) fade out linearly until the cell equals the footprint: the box filter of the pixel.
    ``width`` must be sorted ascending (:func:`_shade` sorts each surface's pixels by footprint),
    so the pixels an octave reaches are a prefix and are sliced, not masked. Each pixel's value
    depends on its own coordinates and footprint only.
    """
    out = np.zeros(len(a), dtype=a.dtype)
    norm = sum(0.55 ** k for k in range(octaves)) / 1.6
    amp = 1.0
    for k in range(octaves):
        n = int(np.searchsorted(width, cell, side="left"))  # width < cell: the octave contributes
        if n == 0:
            break
        fade = np.clip(cell / width[:n] - 1.0, 0.0, 1.0)
        off = (phase[:n] if np.ndim(phase) else phase) + 17.3 * k
        val = _value_noise(table, a[:n] / cell + off, b[:n] / cell + 1.7 * off)
        out[:n] += (2.0 * amp) * fade * (val - 0.5)
        amp *= 0.55
        cell *= 0.5
    return out / norm


def _pulse(x: np.ndarray, period: float, duty: float, width: np.ndarray) -> np.ndarray:
    """Fraction of ``[x - width/2, x + width/2]`` covered by pulses ``[k p, k p + duty p)``: an exact box filter."""
    w = np.maximum(width, 1e-4 * period)

    def integral(y: np.ndarray) -> np.ndarray:
        q = y / period
        fq = np.floor(q)
        return (fq * duty + np.minimum(q - fq, duty)) * period

    return (integral(x + w / 2) - integral(x - w / 2)) / w


def _interval(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray, width: np.ndarray) -> np.ndarray:
    """Fraction of ``[x - width/2, x + width/2]`` inside ``[lo, hi]``."""
    w = np.maximum(width, 1e-6)
    return (np.clip(x + w / 2, lo, hi) - np.clip(x - w / 2, lo, hi)) / w


def _rgb(r: float, g: float, b: float) -> np.ndarray:
    """A constant colour in the textures' float32 (textures are float32: half the memory traffic)."""
    return np.array([r, g, b], dtype=np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a + (b - a) * t[..., None]


def _ground_albedo(table, s, l, ws, wl) -> np.ndarray:
    """Road (asphalt, dashed centre line, solid lane lines), curb, tiled sidewalk, grass verge.

    Each region's texture is evaluated only where its footprint-filtered coverage is non-zero.
    """
    al = np.abs(l)
    w = np.maximum(ws, wl)
    curb = _interval(al, HALF_ROAD, HALF_ROAD + CURB_W, wl)
    walk = _interval(al, HALF_ROAD + CURB_W, SIDEWALK_END, wl)
    verge_w = _interval(al, SIDEWALK_END, 1e9, wl)
    col = np.empty((len(s), 3), dtype=s.dtype)
    road = (curb + walk + verge_w) < 1.0
    if road.any():
        sr, lr, wr, wlr = s[road], l[road], w[road], wl[road]
        asphalt = 0.33 * (1.0 + 0.22 * _fbm(table, sr, lr, wr, 3.0, 6, 3.0))
        c = np.stack([asphalt, asphalt, asphalt * 1.03], -1)
        marking = np.maximum(_interval(lr, -0.075, 0.075, wlr) * _pulse(sr, 9.0, 0.35, ws[road]),
                             _interval(np.abs(lr), LANE_W - 0.075, LANE_W + 0.075, wlr))
        col[road] = _mix(c, _rgb(0.88, 0.88, 0.84), marking)
    col[~road] = 0.0
    col = _mix(col, _rgb(0.62, 0.62, 0.60), curb)
    side = walk > 0
    if side.any():
        ss, ls, ws_ = s[side], al[side], w[side]
        tiles = 0.6 * (1.0 + 0.15 * _fbm(table, ss, ls, ws_, 1.2, 4, 41.0))
        grout = 1.0 - (1.0 - _pulse(ss, 0.8, 0.07, ws[side])) * (1.0 - _pulse(ls, 0.8, 0.07, wl[side]))
        c = _mix(np.stack([tiles, tiles * 0.95, tiles * 0.86], -1), _rgb(0.36, 0.34, 0.32), grout)
        col[side] = _mix(col[side], c, walk[side])
    green = verge_w > 0
    if green.any():
        sg, lg, wg = s[green], l[green], w[green]
        grass = _fbm(table, sg, lg, wg, 1.5, 5, 83.0)
        verge = _mix(_rgb(0.30, 0.42, 0.18), _rgb(0.42, 0.34, 0.22), np.clip(0.5 + 0.6 * grass, 0, 1))
        verge *= (1.0 + 0.25 * _fbm(table, sg, lg, wg, 0.4, 3, 97.0))[..., None]
        col[green] = _mix(col[green], verge, verge_w[green])
    return col


def _building_albedo(table, a, b, wa, wb, color, style, seed, top) -> np.ndarray:
    w = np.maximum(wa, wb)
    phase = (seed % 997).astype(a.dtype)
    col = color * (1.0 + 0.18 * _fbm(table, a, b, w, 4.0, 6, phase))[..., None]
    bricks = style == 1
    if bricks.any():
        ab, bb, wab, wbb = a[bricks], b[bricks], wa[bricks], wb[bricks]
        row = np.floor(bb / 0.25)
        mortar = 1.0 - (1.0 - _pulse(bb, 0.25, 0.16, wbb)) * (1.0 - _pulse(ab + 0.25 * (row % 2), 0.5, 0.08, wab))
        col[bricks] = _mix(col[bricks], _rgb(0.72, 0.70, 0.64), mortar)
    stripes = style == 2  # horizontal panels
    if stripes.any():
        band = _pulse(b[stripes], 0.9, 0.12, wb[stripes])
        col[stripes] = col[stripes] * (1.0 - 0.25 * band[:, None])
    # Windows: a grid of floors 3.2 m, columns 2.5-4 m (depends on the building), above 1 m.
    period_a = 2.5 + (seed % 7) * 0.25
    win = _pulse(a + (seed % 13) * 0.3, period_a, 0.45, wa) * _pulse(b - 1.0, 3.2, 0.5, wb) * _interval(b, 1.0, top - 0.6, wb)
    lit = win > 0
    if lit.any():
        glass = 0.14 + 0.07 * _fbm(table, a[lit], b[lit], w[lit], 1.6, 3, phase[lit] + 5.0)
        col[lit] = _mix(col[lit], np.stack([glass, glass * 1.15, glass * 1.45], -1), win[lit])
    return col


def _car_albedo(table, a, b, wa, wb, color, seed, face_axis, car_height) -> np.ndarray:
    w = np.maximum(wa, wb)
    phase = (seed % 997).astype(a.dtype)
    col = color * (1.0 + 0.1 * _fbm(table, a, b, w, 0.6, 4, phase))[..., None]
    sides = face_axis != 1
    glass = _interval(b, 0.62 * car_height, 0.93 * car_height, wb) * sides
    col = _mix(col, _rgb(0.10, 0.12, 0.15), glass)
    seams = _pulse(a, 1.1, 0.04, wa) * _interval(b, 0.25, 0.6 * car_height, wb) * sides
    col = col * (1.0 - 0.5 * seams[..., None])
    dark = _interval(b, -1.0, 0.3, wb) * sides
    return _mix(col, _rgb(0.06, 0.06, 0.06), dark)


def _sky_albedo(table, a, b, wa, wb, radius) -> np.ndarray:
    """Sky gradient and clouds above a band of hills, painted on the backdrop cylinder."""
    elev = b / radius
    sky = _mix(_rgb(0.78, 0.84, 0.92), _rgb(0.36, 0.55, 0.86), np.clip(elev / 0.35, 0, 1))
    w = np.maximum(wa, wb)
    clouds = np.clip(_fbm(table, a, 2.5 * b, w, 60.0, 4, 151.0) * 1.5, 0, 1)
    sky = _mix(sky, _rgb(0.95, 0.95, 0.96), clouds)
    hill_top = 12.0 + 22.0 * (0.5 + 0.5 * _fbm(table, a, np.zeros_like(a), np.full(len(a), 1e-3, dtype=a.dtype), 90.0, 3, 211.0))
    hills = _interval(b, -1e9, hill_top, wb)
    hill_col = _mix(_rgb(0.30, 0.40, 0.28), _rgb(0.45, 0.48, 0.42),
                    np.clip(0.5 + 0.7 * _fbm(table, a, b, w, 18.0, 5, 233.0), 0, 1))
    return _mix(sky, hill_col, hills)


def _pole_albedo(table, a, b, wa, wb, color, seed) -> np.ndarray:
    w = np.maximum(wa, wb)
    phase = (seed % 997).astype(a.dtype)
    bark = _fbm(table, 3.0 * a, b, w, 0.6, 5, phase)
    rings = _pulse(b, 1.3, 0.06, wb)
    col = color * (1.0 + 0.3 * bark)[..., None]
    return col * (1.0 - 0.3 * rings[..., None])


def _dot(a: tuple, b: tuple):
    """Dot product of two 3-vectors given as component tuples (arrays or python numbers; zeros skipped)."""
    out = 0.0
    for x, y in zip(a, b):
        if (np.isscalar(x) and x == 0) or (np.isscalar(y) and y == 0):
            continue
        out = out + x * y
    return out


def _footprint(t: np.ndarray, d: tuple, normal: tuple, e1: tuple, e2: tuple, R_wc: np.ndarray, K: np.ndarray,
               blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Width (metres) of each pixel's footprint along the texture axes ``e1``, ``e2``.

    The hit point of pixel (u, v) on a surface with normal n moves by
    ``dX/du = t (a_u - d (n . a_u) / (n . d))`` with ``a_u = dd/du = R[:, 0] / fx`` (likewise v);
    the footprint's extent along ``e`` is ``|dX/du . e| + |dX/dv . e|``, times ``blur_px``.
    Vectors are component tuples (structure of arrays).
    """
    n_dot_d = _dot(normal, d)
    n_dot_d = np.where(np.abs(n_dot_d) < 1e-6, -1e-6, n_dot_d)
    d_e1, d_e2 = _dot(d, e1), _dot(d, e2)
    wa = wb = 0.0
    for col, f in ((0, K[0, 0]), (1, K[1, 1])):
        a_u = tuple(R_wc[:, col] / f)
        ratio = _dot(normal, a_u) / n_dot_d
        wa = wa + np.abs(_dot(e1, a_u) - d_e1 * ratio)
        wb = wb + np.abs(_dot(e2, a_u) - d_e2 * ratio)
    scale = blur_px * t
    return np.clip(scale * wa, 1e-4, 1e4), np.clip(scale * wb, 1e-4, 1e4)


def _shade(scene: DriveScene, boxes: _Boxes, hits: _Hits, o: np.ndarray, d: np.ndarray, R_wc: np.ndarray,
           K: np.ndarray, blur_px: float) -> np.ndarray:
    """Colour of every pixel: albedo filtered over the pixel footprint, times Lambertian shading.

    Surfaces are handled class by class (road, backdrop, boxes, poles) on the flat indices of
    their pixels, with vectors as component tuples.
    """
    H, W, _ = d.shape
    t, prim = hits.t.ravel(), hits.prim.ravel()
    dflat = d.reshape(-1, 3)
    dcomp = (dflat[:, 0], dflat[:, 1], dflat[:, 2])
    image = np.zeros((H * W, 3))
    h_g = scene.camera_height_m
    table = scene.noise
    up = (0.0, -1.0, 0.0)
    sun = tuple(scene.sun)
    f32 = np.float32  # texture coordinates and footprints: float32 (geometry stays float64)

    def hit_points(idx):
        ti = t[idx]
        di = tuple(c[idx] for c in dcomp)
        return ti, di, tuple(o[k] + ti * di[k] for k in range(3))

    def finish(idx, ti, di, normal, e1, e2, albedo_fn, lit=True):
        """Footprints, then ``albedo_fn(order, wa, wb)`` on the pixels sorted by footprint (see _fbm)."""
        wa, wb = _footprint(ti, di, normal, e1, e2, R_wc, K, blur_px)
        order = np.argsort(np.maximum(wa, wb), kind="stable")
        albedo = albedo_fn(order, wa[order].astype(f32), wb[order].astype(f32))
        if lit:
            cos_sun = _dot(normal, sun)
            cos_sun = cos_sun[order] if np.ndim(cos_sun) else cos_sun
            albedo = albedo * (0.5 + 0.6 * np.clip(cos_sun, 0.0, None))[..., None]
        image[idx[order]] = albedo

    idx = np.flatnonzero(prim == _GROUND_ID)
    if len(idx):
        ti, di, X = hit_points(idx)
        s, l, psi = scene.centerline.curvilinear(X[0], X[2])
        s32, l32 = s.astype(f32), l.astype(f32)
        sp, cp = np.sin(psi), np.cos(psi)
        finish(idx, ti, di, up, (sp, 0.0, cp), (cp, 0.0, -sp),
               lambda o_, wa, wb: _ground_albedo(table, s32[o_], l32[o_], wa, wb))

    idx = np.flatnonzero(prim == _BG_ID)
    if len(idx):
        ti, di, X = hit_points(idx)
        bx, bz, br = scene.background
        rx, rz = (X[0] - bx) / br, (X[2] - bz) / br
        a, b = (np.arctan2(rx, rz) * br).astype(f32), (h_g - X[1]).astype(f32)
        finish(idx, ti, di, (-rx, 0.0, -rz), (rz, 0.0, -rx), up,
               lambda o_, wa, wb: _sky_albedo(table, a[o_], b[o_], wa, wb, br), lit=False)

    n_boxes = len(boxes)
    idx = np.flatnonzero((prim >= 0) & (prim < n_boxes))
    if len(idx):
        ib = prim[idx]
        ti, di, X = hit_points(idx)
        c, sn = np.cos(boxes.yaw[ib]), np.sin(boxes.yaw[ib])
        center, half = boxes.center[ib], boxes.half[ib]
        rx, ry, rz = X[0] - center[:, 0], X[1] - center[:, 1], X[2] - center[:, 2]
        px, py, pz = c * rx - sn * rz, ry, sn * rx + c * rz  # box coordinates
        qx, qy, qz = np.abs(px) / half[:, 0], np.abs(py) / half[:, 1], np.abs(pz) / half[:, 2]
        axis = np.where((qx >= qy) & (qx >= qz), 0, np.where(qz >= qy, 2, 1))
        on_x, on_y, on_z = axis == 0, axis == 1, axis == 2
        sign = np.sign(np.where(on_x, px, np.where(on_z, pz, py)))
        # Normal: +-box x (= (c, 0, -s)), +-box z (= (s, 0, c)) or +-y; texture axes along the face.
        normal = (sign * np.where(on_x, c, np.where(on_z, sn, 0.0)), sign * on_y,
                  sign * np.where(on_x, -sn, np.where(on_z, c, 0.0)))
        e1 = (np.where(on_x, sn, c), 0.0, np.where(on_x, c, -sn))
        e2 = (np.where(on_y, sn, 0.0), np.where(on_y, 0.0, -1.0), np.where(on_y, c, 0.0))
        face_off = axis * 31.0 + (sign > 0) * 57.0
        ta = (np.where(on_x, pz, px) + face_off).astype(f32)
        tb = np.where(on_y, pz, half[:, 1] - py).astype(f32)  # height above the box bottom (top face: along)

        def box_albedo(o_, wa, wb):
            ib_, ta_, tb_, axis_ = ib[o_], ta[o_], tb[o_], axis[o_]
            col = np.zeros((len(ib), 3))
            is_b = boxes.material[ib_] == BUILDING
            if is_b.any():
                ii = ib_[is_b]
                col[is_b] = _building_albedo(table, ta_[is_b], tb_[is_b], wa[is_b], wb[is_b], boxes.color[ii].astype(f32),
                                             boxes.style[ii], boxes.seed[ii], f32(2) * boxes.half[ii, 1].astype(f32))
            if (~is_b).any():
                ii = ib_[~is_b]
                col[~is_b] = _car_albedo(table, ta_[~is_b], tb_[~is_b], wa[~is_b], wb[~is_b], boxes.color[ii].astype(f32),
                                         boxes.seed[ii], axis_[~is_b], f32(2) * boxes.half[ii, 1].astype(f32))
            return col

        finish(idx, ti, di, normal, e1, e2, box_albedo)

    idx = np.flatnonzero(prim >= n_boxes)
    if len(idx):
        ip = prim[idx] - n_boxes
        ti, di, X = hit_points(idx)
        r = scene.poles["radius"][ip]
        px, pz = (X[0] - scene.poles["center_xz"][ip, 0]) / r, (X[2] - scene.poles["center_xz"][ip, 1]) / r
        a, b = (np.arctan2(px, pz) * r).astype(f32), (h_g - X[1]).astype(f32)
        finish(idx, ti, di, (px, 0.0, pz), (pz, 0.0, -px), up,
               lambda o_, wa, wb: _pole_albedo(table, a[o_], b[o_], wa, wb, scene.poles["color"][ip[o_]].astype(f32),
                                                scene.poles["seed"][ip[o_]]))
    return np.clip(image, 0.0, 1.0).reshape(H, W, 3)


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------

@dataclass
class RenderedView:
    """One camera at one frame: ``image`` H x W x 3 float32 RGB in [0, 1], ``depth`` H x W float32
    metres (z along the optical axis), ``moving_mask`` H x W bool (pixel shows a moving car)."""

    image: np.ndarray
    depth: np.ndarray
    moving_mask: np.ndarray


def render_view(scene: DriveScene, frame: int, cam: int, height: int, width: int, blur_px: float = 1.5) -> RenderedView:
    """Ray-cast camera ``cam`` (2 left, 3 right) of ``scene`` at ``frame``, at ``height x width``.

    ``blur_px`` is the width, in pixels, of the box filter each pixel integrates the textures over
    (1 = an ideal pixel; the default 1.5 also stands for optics and demosaicing, and keeps bilinear
    warps accurate). Depth and masks are those of the ray through each pixel centre.
    """
    K = intrinsics_for_size(height, width)
    T = scene.T_world_cam(frame, cam)
    R_wc, o = T[:3, :3], T[:3, 3]
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    dirs_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = dirs_cam @ R_wc.T  # world directions whose camera z component is 1: ray parameter = depth
    boxes = scene.boxes_at(frame)
    hits = _cast(scene, boxes, o, d, R_wc, K)
    image = _shade(scene, boxes, hits, o, d, R_wc, K, blur_px)
    n_boxes = len(boxes)
    in_box = (hits.prim >= 0) & (hits.prim < n_boxes)
    moving = np.zeros((height, width), bool)
    moving[in_box] = boxes.moving[hits.prim[in_box]]
    return RenderedView(image.astype(np.float32), hits.t.astype(np.float32), moving)


@dataclass
class SyntheticSequence:
    """A drive rendered in memory. Arrays are stacked over frames (index 0 = frame 0).

    ``image_02``/``image_03``: N x H x W x 3 float32 in [0, 1]; ``depth_02``/``depth_03``:
    N x H x W float32 metres; ``mask_02``/``mask_03``: N x H x W bool (moving cars);
    ``T_world_cam02``: N x 4 x 4 float64; ``K``: 3 x 3 float64 at H x W; ``baseline_m``.
    """

    image_02: np.ndarray
    image_03: np.ndarray
    depth_02: np.ndarray
    depth_03: np.ndarray
    mask_02: np.ndarray
    mask_03: np.ndarray
    T_world_cam02: np.ndarray
    K: np.ndarray
    baseline_m: float
    scene: DriveScene = field(repr=False)

    @property
    def T_world_cam03(self) -> np.ndarray:
        return self.T_world_cam02 @ self.scene.T_cam02_cam03

    def T_src_tgt(self, src: int, tgt: int, cam: int = 2) -> np.ndarray:
        """``4 x 4`` motion mapping target-camera points into the source camera (eq. 5)."""
        T = self.T_world_cam02 if cam == 2 else self.T_world_cam03
        return np.linalg.inv(T[src]) @ T[tgt]


def render_sequence(n_frames: int = 10, height: int = 128, width: int = 416, seed: int = 0, drive_index: int = 0,
                    n_moving: int = 3, frames: Iterable[int] | None = None, blur_px: float = 1.5) -> SyntheticSequence:
    """Render a drive into memory (nothing is written): both cameras, depth, masks, poses.

    ``frames`` picks a subset of ``range(n_frames)`` (default all); the world is that of
    ``build_drive(seed, drive_index, n_frames, n_moving)``, the same as :func:`make_world` writes.
    """
    scene = build_drive(seed, drive_index, n_frames, n_moving)
    frames = list(range(n_frames)) if frames is None else [int(f) for f in frames]
    n = len(frames)
    arrays = {}
    for cam in (2, 3):  # preallocated: the peak stays the output plus one frame
        arrays[f"image_0{cam}"] = np.zeros((n, height, width, 3), np.float32)
        arrays[f"depth_0{cam}"] = np.zeros((n, height, width), np.float32)
        arrays[f"mask_0{cam}"] = np.zeros((n, height, width), bool)
    for k, f in enumerate(frames):
        for cam in (2, 3):
            view = render_view(scene, f, cam, height, width, blur_px)
            arrays[f"image_0{cam}"][k] = view.image
            arrays[f"depth_0{cam}"][k] = view.depth
            arrays[f"mask_0{cam}"][k] = view.moving_mask
    return SyntheticSequence(**arrays, T_world_cam02=scene.T_world_cam02[frames], K=intrinsics_for_size(height, width),
                             baseline_m=scene.baseline_m, scene=scene)


# --------------------------------------------------------------------------------------------
# Files: KITTI raw layout
# --------------------------------------------------------------------------------------------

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


def _check_existing(drive_dir: Path, expected: dict) -> None:
    meta = json.loads((drive_dir / "world.json").read_text())
    got = meta.get("params", {})
    got = {**got, "format_version": meta.get("format_version")}
    diff = {k: (got.get(k), v) for k, v in expected.items() if got.get(k) != v}
    if diff:
        detail = ", ".join(f"{k}: on disk {a!r}, asked {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"{drive_dir / 'world.json'}: this drive was generated with other settings ({detail}); "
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
            raise ValueError(f"{calib}: S_rect_02 is {size}, but {width} x {height} images were asked for; "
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

        pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"))
        done = pool.map(_write_one, jobs)
    try:
        for drive_dir in done:
            if progress:
                print(f"{drive_dir}: wrote {n_frames} frames", flush=True)
    finally:
        if workers > 1 and len(jobs) > 1:
            pool.shutdown()
    return paths


# --------------------------------------------------------------------------------------------
# Command line (data_prep/make_synthetic.py; `vdepth prepare` can delegate here)
# --------------------------------------------------------------------------------------------

def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the synthetic-world command."""
    parser.add_argument("out_root", help="folder that receives DATE/DATE_drive_XXXX_sync (KITTI raw layout)")
    parser.add_argument("--drives", type=int, default=2, help="number of drives (default 2)")
    parser.add_argument("--frames", type=int, default=100, help="frames per drive (default 100)")
    parser.add_argument("--height", type=int, default=128, help="image height in pixels (default 128)")
    parser.add_argument("--width", type=int, default=416, help="image width in pixels (default 416)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--moving", type=int, default=3, help="independently moving cars per drive (default 3)")
    parser.add_argument("--blur-px", type=float, default=1.5, help="texture filter width in pixels (default 1.5)")
    parser.add_argument("--workers", type=int, default=1, help="drives written in parallel processes (default 1)")


def run_cli(args: argparse.Namespace) -> int:
    """Write the world described by ``args``; print one line per drive."""
    make_world(args.out_root, n_drives=args.drives, n_frames=args.frames, height=args.height, width=args.width,
               seed=args.seed, n_moving=args.moving, blur_px=args.blur_px, progress=True,
               workers=args.workers)
    return 0
