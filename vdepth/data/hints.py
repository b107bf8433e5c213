"""Stereo depth hints (not in the paper; Watson et al., "Self-supervised monocular depth hints", ICCV 2019).

The photometric losses of eq. 2 only see a pixel's neighbourhood: a disparity that is off by many
pixels gets no useful gradient, and an untextured or repeated surface has several equally good
matches. A classical matcher searches the whole range. Its disparity on the *training* pair (the
same two images eq. 2 reads, after augmentation, so flips, zoom-ins and pasted occluders are matched
too) is a hint, not a label: :func:`vdepth.losses.hint_loss` pulls the prediction towards it only at
pixels where the hint reconstructs the left image better than the prediction does.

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

__all__ = ["hint_num_disparities", "stereo_hint", "add_stereo_hint"]

HINT_MAX_DISP_FRAC = 0.15  # search range as a fraction of the width: 48 px at 320 (depth >= ~2 m on KITTI)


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


def add_stereo_hint(item: dict, upsample: int = 1) -> dict:
    """``item`` (with ``tgt`` and ``right``, optionally ``occluder_disp``) plus ``hint_disp`` and
    ``hint_exact`` (see the module docstring; ``upsample``: :func:`stereo_hint`'s); the input is not modified."""
    out = dict(item)
    hint = stereo_hint(item["tgt"], item["right"], upsample=upsample)
    exact = torch.zeros_like(hint)
    plate = item.get("occluder_disp")
    if plate is not None:
        on_plate = plate > 0
        hint = torch.where(on_plate, plate.to(hint.dtype), hint)
        exact[on_plate] = 1.0
    out["hint_disp"], out["hint_exact"] = hint, exact
    return out
