"""Camera geometry: eq. 1 (stereo disparity <-> depth) and eq. 4-6 (back-project, move, project).

Conventions used everywhere in vdepth:

* Images are ``B x 3 x H x W`` floats in [0, 1]; depth and disparity are ``B x 1 x H x W``.
* Depth is in metres. Disparity is in pixels of the image it belongs to: resizing an image by
  ``s`` horizontally scales its disparity by ``s``. Eq. 1: ``z = f * b / d``.
* ``K`` is ``B x 3 x 3`` in pixels. Pixel ``(u, v)`` = (column, row); the centre of the
  top-left pixel is ``(0, 0)``, the centre of the bottom-right one is ``(W - 1, H - 1)``.
* ``T_a_b`` (``B x 4 x 4``) maps points from camera frame b into camera frame a:
  ``X_a = T_a_b @ X_b``. Camera frames are x right, y down, z forward.
* A pose vector is ``(tx, ty, tz, rx, ry, rz)``: translation in metres, angles in radians, with
  ``R = R_z(rz) @ R_y(ry) @ R_x(rx)`` (the SfMLearner order).
* Nothing is cached at module level; every function takes the device and dtype of its inputs.

Taught in notebooks ``01_stereo_geometry`` (eq. 1) and ``02_ego_motion_warping`` (eq. 4-6).
"""
from __future__ import annotations

from typing import Sequence, Union

import numpy as np
import torch

Number = Union[float, int]
ScalarOrBatch = Union[Number, torch.Tensor]

__all__ = [
    "check_shape",
    "disp_to_depth",
    "depth_to_disp",
    "scale_intrinsics",
    "stereo_baseline",
    "pose_vec2mat",
    "mat2pose_vec",
    "invert_pose",
    "pixel_grid",
    "backproject",
    "transform",
    "project",
    "rot_x",
    "rot_y",
    "rot_z",
]


def check_shape(name: str, tensor: torch.Tensor, expected: Sequence[Union[int, str, None]]) -> None:
    """Raise ``ValueError`` unless ``tensor`` has ``len(expected)`` dims matching ``expected``.

    ``expected`` holds ints (that size exactly) or names/None (any size), e.g. ``("B", 3, "H", "W")``.
    The message names the argument, the expected and the actual shape.
    """
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape {tuple(expected)}, got {type(tensor).__name__}")
    shape = tuple(tensor.shape)
    ok = len(shape) == len(expected) and all(
        not isinstance(e, int) or e == s for e, s in zip(expected, shape)
    )
    if not ok:
        want = " x ".join(str(e) for e in expected)
        raise ValueError(f"{name}: expected shape {want}, got {' x '.join(map(str, shape)) or 'a scalar'}")


def _per_batch(value: ScalarOrBatch, like: torch.Tensor, name: str) -> torch.Tensor:
    """A python number or a ``B`` / ``B x 1 x 1 x 1`` tensor, as a tensor broadcastable to ``like``."""
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if t.dim() == 0:
        return t
    if t.dim() == 1 and t.shape[0] in (1, like.shape[0]):
        return t.view(-1, *([1] * (like.dim() - 1)))
    if t.dim() == like.dim() and t.shape[0] in (1, like.shape[0]) and all(s == 1 for s in t.shape[1:]):
        return t
    raise ValueError(f"{name}: expected a number or a tensor of {like.shape[0]} values, got shape {tuple(t.shape)}")


def _positive_param(value: ScalarOrBatch, like: torch.Tensor, name: str) -> torch.Tensor:
    """:func:`_per_batch`, and ``ValueError`` naming ``name`` unless every value is finite and > 0."""
    t = _per_batch(value, like, name)
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise ValueError(f"{name}: expected finite values > 0, got {t.flatten().tolist()[:4]}")
    return t


def _positive_or_floor(x: torch.Tensor, eps: float | None, name: str) -> torch.Tensor:
    if not bool(torch.isfinite(x).all()):  # NaN passes "> 0" checks and the floor alike
        raise ValueError(f"{name}: {int((~torch.isfinite(x)).sum())} values are not finite (NaN or inf)")
    if eps is None:
        if bool((x <= 0).any()):
            raise ValueError(
                f"{name}: all values must be > 0 (found min {float(x.min()):.3g}); "
                f"pass eps=... to floor them instead"
            )
        return x
    return x.clamp(min=eps)


def disp_to_depth(disp: torch.Tensor, focal: ScalarOrBatch, baseline: ScalarOrBatch,
                  eps: float | None = None) -> torch.Tensor:
    """Eq. 1: depth ``z = f b / d`` in metres from disparity ``d`` in pixels.

    ``focal`` is the horizontal focal length in pixels of the image ``disp`` belongs to, ``baseline``
    the stereo baseline in metres; each a number or one value per batch item. A non-positive
    disparity raises ``ValueError`` unless ``eps`` is given, in which case disparities are floored
    at ``eps`` pixels (depth is then at most ``f b / eps``). A non-finite disparity, or a focal length
    or baseline that is not finite and > 0, is always a ``ValueError``. Taught in ``01_stereo_geometry``.
    """
    fb = _positive_param(focal, disp, "focal") * _positive_param(baseline, disp, "baseline")
    return fb / _positive_or_floor(disp, eps, "disp")


def depth_to_disp(depth: torch.Tensor, focal: ScalarOrBatch, baseline: ScalarOrBatch,
                  eps: float | None = None) -> torch.Tensor:
    """Eq. 1 inverted: disparity ``d = f b / z`` in pixels from depth ``z`` in metres.

    Same arguments and the same rule for non-positive input as :func:`disp_to_depth`.
    """
    fb = _positive_param(focal, depth, "focal") * _positive_param(baseline, depth, "baseline")
    return fb / _positive_or_floor(depth, eps, "depth")


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of an image resized by ``sx`` horizontally and ``sy`` vertically.

    Exact for pixel-centre coordinates (and for ``cv2.resize`` / ``interpolate(align_corners=False)``):
    ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5``, likewise for y. ``K`` is ``3 x 3`` or ``B x 3 x 3``.
    """
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected shape 3 x 3 or B x 3 x 3, got {' x '.join(map(str, K.shape))}")
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def stereo_baseline(P_left: torch.Tensor, P_right: torch.Tensor) -> float:
    """Baseline in metres between two rectified cameras from their ``3 x 4`` projection matrices.

    KITTI's ``P_rect_0i = K [I | t_i]`` with ``P[0, 3] = fx * t_i,x``; the baseline is
    ``t_left,x - t_right,x`` (about 0.54 m between cameras 02 and 03).
    """
    P_left = torch.as_tensor(P_left, dtype=torch.float64)
    P_right = torch.as_tensor(P_right, dtype=torch.float64)
    check_shape("P_left", P_left, (3, 4))
    check_shape("P_right", P_right, (3, 4))
    for name, P in (("P_left", P_left), ("P_right", P_right)):
        if not bool(torch.isfinite(P).all()) or not float(P[0, 0]) > 0:
            raise ValueError(f"{name}: expected finite values and a focal length P[0, 0] > 0, got {P[0].tolist()}")
    b = float(P_left[0, 3] / P_left[0, 0] - P_right[0, 3] / P_right[0, 0])
    if not b > 0:
        raise ValueError(f"stereo_baseline: the right camera must lie to the right of the left one, got {b:.4f} m")
    return b


def _rot_x(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], dim=-1).view(-1, 3, 3)


def _rot_y(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).view(-1, 3, 3)


def _rot_z(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).view(-1, 3, 3)


def pose_vec2mat(vec: torch.Tensor) -> torch.Tensor:
    """``B x 6`` pose vectors ``(tx, ty, tz, rx, ry, rz)`` to ``B x 4 x 4`` rigid transforms.

    ``R = R_z(rz) R_y(ry) R_x(rx)``, ``T = [[R, t], [0, 1]]``; the matrix maps points of the frame
    the network regards as origin into the other (a ``T_src_tgt`` when the pose network predicts
    source-from-target motion). Eq. 5; taught in ``02_ego_motion_warping``.
    """
    check_shape("vec", vec, ("B", 6))
    R = _rot_z(vec[:, 5]) @ _rot_y(vec[:, 4]) @ _rot_x(vec[:, 3])
    T = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype, device=vec.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = vec[:, :3]
    T[:, 3, 3] = 1.0
    return T


def mat2pose_vec(T: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pose_vec2mat`: ``B x 4 x 4`` (or ``B x 3 x 4``) to ``B x 6``.

    Angles come back with ``ry`` in [-pi/2, pi/2] and ``rx``, ``rz`` in (-pi, pi].
    """
    if T.dim() != 3 or T.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"T: expected shape B x 4 x 4, got {' x '.join(map(str, T.shape))}")
    R = T[:, :3, :3]
    ry = torch.asin((-R[:, 2, 0]).clamp(-1.0, 1.0))
    rx = torch.atan2(R[:, 2, 1], R[:, 2, 2])
    rz = torch.atan2(R[:, 1, 0], R[:, 0, 0])
    return torch.cat([T[:, :3, 3], torch.stack([rx, ry, rz], dim=1)], dim=1)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """``T_b_a`` from ``T_a_b`` for rigid ``B x 4 x 4`` transforms (``R^T``, ``-R^T t``)."""
    check_shape("T", T, ("B", 4, 4))
    R_t = T[:, :3, :3].transpose(1, 2)
    out = torch.zeros_like(T)
    out[:, :3, :3] = R_t
    out[:, :3, 3:] = -R_t @ T[:, :3, 3:]
    out[:, 3, 3] = 1.0
    return out


def pixel_grid(batch: int, height: int, width: int, device=None, dtype=None) -> torch.Tensor:
    """Homogeneous pixel coordinates ``B x 3 x H x W``: channel 0 is u (column), 1 is v (row), 2 is 1."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    grid = torch.stack([u, v, torch.ones_like(u)], dim=0)
    return grid.unsqueeze(0).expand(batch, 3, height, width)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Eq. 4: camera points ``X = z K^-1 [u, v, 1]^T``, ``B x 3 x H x W`` in metres."""
    check_shape("depth", depth, ("B", 1, "H", "W"))
    check_shape("K", K, (depth.shape[0], 3, 3))
    B, _, H, W = depth.shape
    pix = pixel_grid(B, H, W, depth.device, depth.dtype).reshape(B, 3, H * W)
    rays = torch.linalg.inv(K.to(depth.dtype)) @ pix
    return rays.view(B, 3, H, W) * depth


def transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Eq. 5: ``X_a = R X_b + t`` for ``T = T_a_b`` (``B x 4 x 4``) and points ``B x 3 x H x W``."""
    check_shape("points", points, ("B", 3, "H", "W"))
    check_shape("T", T, (points.shape[0], 4, 4))
    B, _, H, W = points.shape
    T = T.to(points.dtype)
    out = T[:, :3, :3] @ points.reshape(B, 3, H * W) + T[:, :3, 3:]
    return out.view(B, 3, H, W)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 6: pixel coordinates ``B x 2 x H x W`` (u, v) and depth ``B x 1 x H x W`` of camera points.

    Points with ``z < eps`` (behind or at the camera) are divided by ``eps`` so the result stays
    finite; callers mark them invalid with ``z > eps`` (as :func:`vdepth.warp.inverse_warp` does).
    """
    check_shape("points", points, ("B", 3, "H", "W"))
    check_shape("K", K, (points.shape[0], 3, 3))
    B, _, H, W = points.shape
    cam = K.to(points.dtype) @ points.reshape(B, 3, H * W)
    z = cam[:, 2:3]
    uv = cam[:, :2] / z.clamp(min=eps)
    return uv.view(B, 2, H, W), z.view(B, 1, H, W)


def rot_x(angle_rad: float) -> np.ndarray:
    """3 x 3 rotation (numpy, float64) by ``angle_rad`` about the x axis (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """3 x 3 rotation (numpy, float64) by ``angle_rad`` about the y axis (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """3 x 3 rotation (numpy, float64) by ``angle_rad`` about the z axis (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
