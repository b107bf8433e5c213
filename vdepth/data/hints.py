"""Stereo depth hints (not in the paper; Watson et al., "Self-supervised monocular depth hints", ICCV 2019).

The photometric losses of eq. 2 only see a pixel's neighbourhood: a disparity that is off by many
pixels gets no useful gradient, and an untextured or repeated surface has several equally good
matches. A classical matcher searches the whole range. Its disparity on the *training* pair (the
same two images eq. 2 reads, after augmentation, so flips, zoom-ins and pasted occluders are matched
too) is a hint, not a label: :func:`vdepth.losses.hint_loss` pulls the prediction towards it only at
pixels where the hint reconstructs the left image better than the prediction does.

Where SGBM matches: on the training pair itself (``hint_resolution="training"``, the default), or on the
drive's pair as stored (``"original"``, :func:`hints_at_original_resolution`: 1242 px wide on KITTI, 6.5
times the disparity resolution of a 192 px training image), read at each training pixel's centre. The
original-resolution hints are computed once per frame before augmentation, so :mod:`vdepth.data.augment`
carries them through its flip (the right camera's hint) and zoom (cut and resized like the images).

Items gain ``hint_disp`` (``1 x H x W``, a fraction of the width like the network's disparity;
0 where SGBM found no match, which includes the left ``num_disparities`` columns) and ``hint_exact``
(``1 x H x W``, 1 where the hint is known by construction: a pasted occluder, ``vdepth.data.occluder``,
whose ``occluder_disp`` replaces SGBM's there; the loss uses those pixels whatever the photometric
comparison says, since an untextured plate gives SGBM and the photometric error nothing to go on).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .sgbm import sgbm_disparity

__all__ = ["HINT_RESOLUTIONS", "hint_num_disparities", "stereo_hint", "centre_pixels", "hints_at_original_resolution",
           "add_stereo_hint"]

HINT_MAX_DISP_FRAC = 0.15  # search range as a fraction of the width: 48 px at 320 (depth >= ~2 m on KITTI)
HINT_RESOLUTIONS = ("training", "original")  # where SGBM matches: the training pair, or the pair as stored


def hint_num_disparities(width: int) -> int:
    """SGBM's search range for an image ``width`` pixels wide: ``HINT_MAX_DISP_FRAC`` of it, rounded up to
    the multiple of 16 that OpenCV asks for."""
    return 16 * max(1, math.ceil(HINT_MAX_DISP_FRAC * int(width) / 16))


def stereo_hint(left: torch.Tensor, right: torch.Tensor, block_size: int = 5, upsample: int = 1) -> torch.Tensor:
    """SGBM disparity of a rectified pair (``3 x H x W`` float in [0, 1]) as ``1 x H x W`` width fractions,
    0 where there is no match.

    ``upsample`` k > 1: SGBM matches the pair resized (bilinear) to ``kH x kW``, and the map is sampled back
    at every k-th pixel (the one nearest each pixel's centre; a hole is never blended with a match). SGBM's
    sub-pixel fit locks onto whole pixels, so a whole pixel of the finer pair is 1/k of one here.
    """
    if left.ndim != 3 or left.shape[0] != 3 or tuple(left.shape) != tuple(right.shape):
        raise ValueError(f"stereo_hint: expected two 3 x H x W images of one size, got {tuple(left.shape)} and "
                         f"{tuple(right.shape)}")
    if int(upsample) != upsample or upsample < 1:
        raise ValueError(f"stereo_hint: upsample must be a whole factor >= 1, got {upsample}")
    k = int(upsample)
    height, width = left.shape[-2:]
    to_hwc = lambda t: np.ascontiguousarray(t.detach().cpu().numpy().transpose(1, 2, 0))  # noqa: E731
    left_hwc, right_hwc = to_hwc(left), to_hwc(right)
    if k > 1:
        import cv2

        size = (k * width, k * height)
        left_hwc, right_hwc = (cv2.resize(im, size, interpolation=cv2.INTER_LINEAR) for im in (left_hwc, right_hwc))
    disp_px = sgbm_disparity(left_hwc, right_hwc, hint_num_disparities(k * width), block_size)
    disp_px = disp_px[k // 2::k, k // 2::k]  # pixels of the finer pair: a fraction of k * width
    return torch.from_numpy(np.ascontiguousarray(disp_px) / float(k * width)).unsqueeze(0)


def centre_pixels(size_hw: tuple[int, int], height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, cols)``: the pixel of an ``H0 x W0`` image (``size_hw``) nearest the centre of each row and column
    of a ``height x width`` grid over it; ``image[np.ix_(rows, cols)]`` reads it at the grid."""
    H0, W0 = size_hw
    ys = np.clip(np.round((np.arange(height) + 0.5) * H0 / height - 0.5).astype(np.int64), 0, H0 - 1)
    xs = np.clip(np.round((np.arange(width) + 0.5) * W0 / width - 0.5).astype(np.int64), 0, W0 - 1)
    return ys, xs


def _sample_centres(disp_px: np.ndarray, height: int, width: int) -> torch.Tensor:
    """``disp_px`` (``H0 x W0`` pixels) read at the centres of a ``height x width`` grid (the nearest original
    pixel, :func:`centre_pixels`; a hole stays a hole) as ``1 x height x width`` fractions of the width."""
    W0 = disp_px.shape[1]
    ys, xs = centre_pixels(disp_px.shape, height, width)
    return torch.from_numpy(np.ascontiguousarray(disp_px[np.ix_(ys, xs)]) / float(W0)).float().unsqueeze(0)


def hints_at_original_resolution(left: np.ndarray, right: np.ndarray, height: int, width: int,
                                 with_right: bool = True, block_size: int = 5) -> tuple[torch.Tensor, torch.Tensor | None]:
    """SGBM on a rectified pair as stored (``H0 x W0 x 3`` uint8), read at a ``height x width`` image's pixel
    centres: ``(left camera's hint, right camera's hint)``, each ``1 x height x width`` width fractions, 0 = no
    match. The right camera's hint (``with_right``; else None) matches the mirrored pair, whose left view is the
    mirrored right image (as an augmentation flip sees it), and is mirrored back, so a flip mirrors it once more."""
    if left.ndim != 3 or left.shape[2] != 3 or left.shape != right.shape:
        raise ValueError(f"hints_at_original_resolution: expected two H x W x 3 images of one size, got "
                         f"{left.shape} and {right.shape}")
    n_disp = hint_num_disparities(left.shape[1])
    hint_left = _sample_centres(sgbm_disparity(left, right, n_disp, block_size), height, width)
    if not with_right:
        return hint_left, None
    mirrored = sgbm_disparity(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), n_disp,
                              block_size)
    return hint_left, _sample_centres(np.ascontiguousarray(mirrored[:, ::-1]), height, width)


def add_stereo_hint(item: dict, upsample: int = 1) -> dict:
    """``item`` (with ``tgt`` and ``right``, optionally ``occluder_disp``) plus ``hint_disp`` and
    ``hint_exact`` (see the module docstring; ``upsample``: :func:`stereo_hint`'s). An item that already
    holds ``hint_disp`` (matched at the original resolution and augmented with the images) keeps it; the
    occluder's exact disparity is written over either. The input is not modified."""
    out = dict(item)
    out.pop("hint_disp_right", None)
    hint = item["hint_disp"] if "hint_disp" in item else stereo_hint(item["tgt"], item["right"], upsample=upsample)
    exact = torch.zeros_like(hint)
    plate = item.get("occluder_disp")
    if plate is not None:
        on_plate = plate > 0
        hint = torch.where(on_plate, plate.to(hint.dtype), hint)
        exact[on_plate] = 1.0
    out["hint_disp"], out["hint_exact"] = hint, exact
    return out
