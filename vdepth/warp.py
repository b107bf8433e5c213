"""Differentiable image warps: the bilinear sampling of eq. 7 (temporal) and eq. 2-3 (stereo).

Both warps are *inverse* warps: for every pixel of the image being reconstructed they compute
where to look in the source image and sample it bilinearly (spatial transformer sampling).
``grid_sample`` is always called with ``align_corners=True``, matching the normalisation
``u_norm = 2 u / (W - 1) - 1`` used here, so that pixel ``u`` maps to the centre of column ``u``.
Samples outside the source are zero-padded and reported by a ``valid`` mask (1 inside, 0 out).

Taught in ``02_ego_motion_warping`` (inverse_warp) and ``01_stereo_geometry`` (shift_horizontal).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import backproject, check_shape, project, transform

__all__ = ["sample_pixels", "inverse_warp", "shift_horizontal"]


def sample_pixels(src: torch.Tensor, uv: torch.Tensor, padding_mode: str = "zeros") -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinearly sample ``src`` (``B x C x H x W``) at pixel coordinates ``uv`` (``B x 2 x h x w``).

    Returns ``(sampled B x C x h x w, valid B x 1 x h x w)``; ``valid`` is 1 where the coordinate lies
    inside ``[0, W - 1] x [0, H - 1]``. ``padding_mode`` is passed to ``grid_sample`` ("zeros" by
    default, "border" to repeat the edge); ``valid`` is the same either way.
    """
    check_shape("src", src, ("B", "C", "H", "W"))
    check_shape("uv", uv, (src.shape[0], 2, "h", "w"))
    H, W = src.shape[-2:]
    u, v = uv[:, 0], uv[:, 1]
    # align_corners=True: -1 and +1 are the centres of the first and last pixels.
    grid = torch.stack([2.0 * u / max(W - 1, 1) - 1.0, 2.0 * v / max(H - 1, 1) - 1.0], dim=-1)
    sampled = F.grid_sample(src, grid.to(src.dtype), mode="bilinear", padding_mode=padding_mode, align_corners=True)
    tol = 1e-3  # pixels: absorbs round-off of coordinates that land exactly on the border
    valid = ((u >= -tol) & (u <= W - 1 + tol) & (v >= -tol) & (v <= H - 1 + tol)).unsqueeze(1).to(src.dtype)
    return sampled, valid


def inverse_warp(src: torch.Tensor, tgt_depth: torch.Tensor, T_src_tgt: torch.Tensor, K: torch.Tensor,
                 padding_mode: str = "zeros") -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 4-7: reconstruct the target view from a source view.

    Each target pixel is back-projected with ``tgt_depth`` (metres, eq. 4), moved into the source
    camera by ``T_src_tgt`` (eq. 5), projected with ``K`` (eq. 6) and the source is sampled there.

    Args:
        src: source image ``B x C x H x W``.
        tgt_depth: target depth ``B x 1 x H x W`` in metres.
        T_src_tgt: ``B x 4 x 4``, maps target-camera points into the source camera.
        K: ``B x 3 x 3`` intrinsics of both views (same camera).
    Returns:
        ``(warped B x C x H x W, valid B x 1 x H x W)``; ``valid`` is 0 where the projection falls
        outside the source or behind its camera.
    """
    check_shape("src", src, ("B", "C", "H", "W"))
    check_shape("tgt_depth", tgt_depth, (src.shape[0], 1, src.shape[2], src.shape[3]))
    check_shape("T_src_tgt", T_src_tgt, (src.shape[0], 4, 4))
    check_shape("K", K, (src.shape[0], 3, 3))
    points_src = transform(T_src_tgt, backproject(tgt_depth, K))
    uv, z = project(points_src, K)
    warped, valid = sample_pixels(src, uv, padding_mode)
    return warped, valid * (z > 1e-3).to(valid.dtype)


def shift_horizontal(src: torch.Tensor, shift: torch.Tensor, padding_mode: str = "zeros") -> tuple[torch.Tensor, torch.Tensor]:
    """Stereo warp of eq. 2-3: ``warped(x, y) = src(x + shift(x, y), y)``, ``shift`` in pixels.

    The left view from the right one is ``shift_horizontal(right, -d_left)``; the right view from the
    left one is ``shift_horizontal(left, +d_right)``. ``shift`` is ``B x 1 x H x W``.
    Returns ``(warped, valid)`` as :func:`sample_pixels`.
    """
    check_shape("src", src, ("B", "C", "H", "W"))
    check_shape("shift", shift, (src.shape[0], 1, src.shape[2], src.shape[3]))
    B, _, H, W = src.shape
    x = torch.arange(W, device=src.device, dtype=shift.dtype).view(1, 1, 1, W)
    y = torch.arange(H, device=src.device, dtype=shift.dtype).view(1, 1, H, 1)
    uv = torch.cat([x + shift, y.expand(B, 1, H, W)], dim=1)
    return sample_pixels(src, uv, padding_mode)
