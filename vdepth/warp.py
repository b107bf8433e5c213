"""Differentiable image warps: the bilinear sampling of eq. 7 (temporal) and eq. 2-3 (stereo).

Both warps are *inverse* warps: for every pixel of the image being reconstructed they compute
where to look in the source image and sample it bilinearly (spatial transformer sampling).
``grid_sample`` is always called with ``align_corners=True``, matching the normalisation
``u_norm = 2 u / (W - 1) - 1`` used here, so that pixel ``u`` maps to the centre of column ``u``.
Samples outside the source are zero-padded and reported by a ``valid`` mask (1 inside, 0 out).

Taught in ``02_ego_motion_warping`` (inverse_warp) and ``01_stereo_geometry`` (shift_horizontal).

Fast paths for the training loss (``vdepth.losses.total``), same sampling up to round-off:
:func:`inverse_warp_sources` warps every source frame in one call (one back-projection, one batched
transform and projection, one ``grid_sample``), and :func:`shift_horizontal_grid`
builds the stereo sampling grid once so that images and disparities, and both directions, share it
(:func:`sample_grid`). Neither computes a ``valid`` mask the loss does not use.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import backproject, check_shape, project, transform

__all__ = ["sample_pixels", "inverse_warp", "shift_horizontal", "inverse_warp_sources", "shift_horizontal_grid",
           "sample_grid"]


def _to_grid(coord: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel coordinate along an axis of ``size`` pixels -> grid_sample's [-1, 1] (align_corners=True)."""
    return 2.0 * coord / max(size - 1, 1) - 1.0


def sample_grid(src: torch.Tensor, grid: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """Bilinear ``grid_sample`` of ``src`` at a normalised ``grid`` (``B x h x w x 2``, align_corners=True),
    as built by :func:`shift_horizontal_grid` or used inside :func:`sample_pixels`."""
    return F.grid_sample(src, grid.to(src.dtype), mode="bilinear", padding_mode=padding_mode, align_corners=True)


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
    grid = torch.stack([_to_grid(u, W), _to_grid(v, H)], dim=-1)
    sampled = sample_grid(src, grid, padding_mode)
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


def shift_horizontal_grid(shift: torch.Tensor) -> torch.Tensor:
    """The normalised sampling grid (``B x H x W x 2``) of :func:`shift_horizontal` for ``shift`` (``B x 1 x H x W``,
    pixels): ``sample_grid(src, shift_horizontal_grid(shift))`` equals ``shift_horizontal(src, shift)[0]``.

    Built without materialising the constant row coordinate per pixel, and reusable for several
    sources that share the shift (images and disparities in ``vdepth.losses.total``).
    """
    check_shape("shift", shift, ("B", 1, "H", "W"))
    B, _, H, W = shift.shape
    x = torch.arange(W, device=shift.device, dtype=shift.dtype).view(1, 1, 1, W)
    gy = _to_grid(torch.arange(H, device=shift.device, dtype=shift.dtype), H).view(1, H, 1)
    return torch.stack([_to_grid(x + shift, W)[:, 0], gy.expand(B, H, W)], dim=-1)


def inverse_warp_sources(srcs: torch.Tensor, tgt_depth: torch.Tensor, T_src_tgt: torch.Tensor, K: torch.Tensor,
                         padding_mode: str = "zeros", eps: float = 1e-3) -> torch.Tensor:
    """Eq. 4-7 for every source at once: ``warped[:, s] == inverse_warp(srcs[:, s], tgt_depth, T_src_tgt[:, s], K)[0]``.

    Args:
        srcs: ``B x S x C x H x W`` source images.
        tgt_depth: ``B x 1 x H x W`` target depth in metres (shared by all sources).
        T_src_tgt: ``B x S x 4 x 4``.
        K: ``B x 3 x 3`` intrinsics of every view.
    Returns ``B x S x C x H x W``. The target points ``X = z K^-1 [u, v, 1]`` (eq. 4) are computed once
    and moved into every source in one batched product, ``K (R X + t)`` (eq. 5-6, in the order of
    :func:`inverse_warp`, so the sampled values are the same to the last bit: merging ``K R`` into one
    matrix saves a product but moves coordinates by round-off, which near integer pixel positions
    flips bilinear gradients and changed some pose-network gradients by 1e-3 of their size).
    """
    check_shape("srcs", srcs, ("B", "S", "C", "H", "W"))
    B, S, C, H, W = srcs.shape
    check_shape("tgt_depth", tgt_depth, (B, 1, H, W))
    check_shape("T_src_tgt", T_src_tgt, (B, S, 4, 4))
    check_shape("K", K, (B, 3, 3))
    dtype = tgt_depth.dtype
    points = backproject(tgt_depth, K).reshape(B, 1, 3, H * W)            # X, B x 1 x 3 x N
    K_ = K.to(dtype).unsqueeze(1)                                          # B x 1 x 3 x 3
    T = T_src_tgt.to(dtype)
    cam = K_ @ (T[..., :3, :3] @ points + T[..., :3, 3:])
    u, v, z = cam.unbind(dim=2)
    z = z.clamp(min=eps)
    grid = torch.stack([_to_grid(u / z, W), _to_grid(v / z, H)], dim=-1).view(B * S, H, W, 2)
    warped = sample_grid(srcs.reshape(B * S, C, H, W), grid, padding_mode)
    return warped.view(B, S, C, H, W)
