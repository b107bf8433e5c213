"""The road of one drive: its cross-section and its centreline (lengths in metres).

The centreline lies in the ground plane (world x, z) and is made of pieces of constant curvature:
straights and circular arcs of radius 60-300 m joined with a common tangent, so it has a closed
form both ways, arc length -> point (:meth:`Centerline.pose`) and point -> arc length and lateral
offset (:meth:`Centerline.curvilinear`, which the road texture is painted in). Across it: two
3.5 m lanes, parking strips, curbs, sidewalks, then a verge.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Road cross-section (lateral offset l from the centreline, positive to the right).
LANE_W = 3.5
HALF_ROAD = 5.7  # 3.5 m lane + 2.2 m parking strip
CURB_W = 0.2
SIDEWALK_END = 8.7
EGO_LATERAL = LANE_W / 2  # the camera drives in the right lane
START_S = 30.0  # centreline arc length at the camera's first position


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


def make_centerline(rng: np.random.Generator, length: float) -> Centerline:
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
