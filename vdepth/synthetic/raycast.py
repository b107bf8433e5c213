"""Ray casting: the first surface hit by every pixel's ray, and its exact depth.

Each pixel casts one ray through its centre (``geometry`` conventions), with directions scaled so
that their camera z component is 1: the ray parameter of a hit is then its depth, z along the
optical axis. The primitives are analytic: the background cylinder (the camera is inside it, so
every ray hits it), the road plane, oriented boxes (slab test) and vertical cylinders (their side
surface). Boxes and cylinders are tested only inside their exact screen rectangles.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import Boxes, DriveScene

BG_ID, GROUND_ID = -2, -1  # primitive ids of the background cylinder and the road plane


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
class Hits:
    t: np.ndarray  # H x W depth (ray parameter with camera-z-normalised directions)
    prim: np.ndarray  # H x W int: -2 background, -1 ground, >= 0 box index, >= n_boxes pole index


def cast_rays(scene: DriveScene, boxes: Boxes, o: np.ndarray, d: np.ndarray, R_wc: np.ndarray, K: np.ndarray) -> Hits:
    """Depth and primitive of the first hit of the rays from ``o`` along ``d`` (H x W x 3, world)."""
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
    prim = np.full((H, W), BG_ID, dtype=np.int64)
    dy = d[..., 1]
    with np.errstate(divide="ignore"):
        t_ground = np.where(dy > 1e-12, (h_g - o[1]) / np.where(dy > 1e-12, dy, 1.0), np.inf)
    closer = t_ground < t
    t = np.where(closer, t_ground, t)
    prim[closer] = GROUND_ID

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
    return Hits(t, prim)

