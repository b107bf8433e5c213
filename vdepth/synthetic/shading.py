"""Shading: the colour of every pixel from its ray hit.

Lambertian appearance: one sun and an ambient term, no shadows and no view-dependent effect (the
backdrop is unlit), so a surface point has the same colour in every view: the brightness constancy
that eq. 2 and 7 assume. Each pixel's albedo (``textures``) is filtered over the pixel's footprint on the surface,
computed analytically from the ray derivatives (:func:`_footprint`).
"""
from __future__ import annotations

import numpy as np

from .raycast import BG_ID, GROUND_ID, Hits
from .scene import BUILDING, Boxes, DriveScene
from .textures import building_albedo, car_albedo, ground_albedo, pole_albedo, sky_albedo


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


def shade(scene: DriveScene, boxes: Boxes, hits: Hits, o: np.ndarray, d: np.ndarray, R_wc: np.ndarray,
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
        """Footprints, then ``albedo_fn(order, wa, wb)`` on the pixels sorted by footprint (see textures._fbm)."""
        wa, wb = _footprint(ti, di, normal, e1, e2, R_wc, K, blur_px)
        order = np.argsort(np.maximum(wa, wb), kind="stable")
        albedo = albedo_fn(order, wa[order].astype(f32), wb[order].astype(f32))
        if lit:
            cos_sun = _dot(normal, sun)
            cos_sun = cos_sun[order] if np.ndim(cos_sun) else cos_sun
            albedo = albedo * (0.5 + 0.6 * np.clip(cos_sun, 0.0, None))[..., None]
        image[idx[order]] = albedo

    idx = np.flatnonzero(prim == GROUND_ID)
    if len(idx):
        ti, di, X = hit_points(idx)
        s, l, psi = scene.centerline.curvilinear(X[0], X[2])
        s32, l32 = s.astype(f32), l.astype(f32)
        sp, cp = np.sin(psi), np.cos(psi)
        finish(idx, ti, di, up, (sp, 0.0, cp), (cp, 0.0, -sp),
               lambda o_, wa, wb: ground_albedo(table, s32[o_], l32[o_], wa, wb))

    idx = np.flatnonzero(prim == BG_ID)
    if len(idx):
        ti, di, X = hit_points(idx)
        bx, bz, br = scene.background
        rx, rz = (X[0] - bx) / br, (X[2] - bz) / br
        a, b = (np.arctan2(rx, rz) * br).astype(f32), (h_g - X[1]).astype(f32)
        finish(idx, ti, di, (-rx, 0.0, -rz), (rz, 0.0, -rx), up,
               lambda o_, wa, wb: sky_albedo(table, a[o_], b[o_], wa, wb, br), lit=False)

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
                col[is_b] = building_albedo(table, ta_[is_b], tb_[is_b], wa[is_b], wb[is_b], boxes.color[ii].astype(f32),
                                             boxes.style[ii], boxes.seed[ii], f32(2) * boxes.half[ii, 1].astype(f32))
            if (~is_b).any():
                ii = ib_[~is_b]
                col[~is_b] = car_albedo(table, ta_[~is_b], tb_[~is_b], wa[~is_b], wb[~is_b], boxes.color[ii].astype(f32),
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
               lambda o_, wa, wb: pole_albedo(table, a[o_], b[o_], wa, wb, scene.poles["color"][ip[o_]].astype(f32),
                                                scene.poles["seed"][ip[o_]]))
    return np.clip(image, 0.0, 1.0).reshape(H, W, 3)
