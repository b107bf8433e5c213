"""Depth-consensus pose scale (beyond the paper): the metric depth hands its scale to the pose.

The stereo term (eq. 2-3) makes the depth network metric; the temporal term (eq. 4-9) ties the pose
network's translations to that depth during training. On a drive neither network saw, the two can
drift apart: depth may keep its metres while the pose network misjudges the speed. At test time
the same reconstruction (eq. 4-7) measures the disagreement: with the target frame's metric depth,
each neighbour is warped into the target with the predicted motion, its translation multiplied by a
factor ``s``; the ``s`` whose reconstruction fits best (SSIM + L1 per pixel, eq. 8 without the mask,
each target pixel scored by its better-fitting neighbour, monodepth2's rule for occlusions) is the
scale the depth agrees with (1 where the images cannot tell: flat errors, or a minimum at an end of
the searched range). The trajectory is the network's, translations times ``s``. It uses the images alone
(no ground truth), so it can be run anywhere a snippet and a depth network exist.

One factor per snippet: ATE (:func:`vdepth.metrics.pose_ate`) aligns one scale per snippet, so the
unscaled ATE after this rescaling shows how far the depth's scale is from the truth.
:func:`vdepth.pose_eval.evaluate_pose` reports it beside the network's own when given a depth network.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .geometry import check_shape, invert_pose
from .losses import photometric_error
from .warp import inverse_warp

__all__ = ["DEFAULT_SCALES", "SSIM_WEIGHT", "FLAT_RTOL", "FLAT_ATOL", "snippet_reconstruction_error",
           "moving_with_camera_mask", "check_snippet", "consensus_scale", "rescale_translations"]

#: candidate factors: 0.5x to 2x, log-spaced 2.5% apart (a parabola refines the best one)
DEFAULT_SCALES = tuple(float(s) for s in np.exp(np.linspace(np.log(0.5), np.log(2.0), 57)))
SSIM_WEIGHT = 0.85  #: the photometric error's SSIM share (eq. 8; monodepth's 0.85)


def rescale_translations(T: torch.Tensor, scale: float) -> torch.Tensor:
    """``... x 4 x 4`` poses with their translations multiplied by ``scale``. For a snippet trajectory
    ``T_0_i`` chained from frame-to-frame motions this equals chaining the rescaled motions."""
    out = T.clone()
    out[..., :3, 3] *= scale
    return out


def _best_neighbour_errors(frames: torch.Tensor, depth_m: torch.Tensor, T_0_i: torch.Tensor, K: torch.Tensor,
                           scale: float, ssim_weight: float) -> torch.Tensor:
    """``(N - 2) x H x W``: each inner frame's per-pixel photometric error (eq. 8) after warping its two
    neighbours in (eq. 4-7) with the translations times ``scale``, the smaller of the two; ``inf`` where
    no neighbour sees the pixel."""
    N = frames.shape[0]
    centres = list(range(1, N - 1))
    tgt_idx = [c for c in centres for _ in (0, 1)]
    src_idx = [s for c in centres for s in (c - 1, c + 1)]
    T = T_0_i.double()
    T_src_tgt = invert_pose(T[src_idx]) @ T[tgt_idx]
    T_src_tgt = rescale_translations(T_src_tgt, scale).to(frames.dtype)
    Kb = K.to(frames.dtype).expand(len(tgt_idx), 3, 3)
    warped, valid = inverse_warp(frames[src_idx], depth_m[tgt_idx], T_src_tgt, Kb)
    err = photometric_error(frames[tgt_idx], warped, ssim_weight)
    err = torch.where(valid > 0, err, torch.full_like(err, float("inf"))).view(len(centres), 2, *err.shape[2:])
    return err.min(dim=1).values


def _unwarped_errors(frames: torch.Tensor, ssim_weight: float) -> torch.Tensor:
    """``(N - 2) x H x W``: each inner frame's per-pixel error against its two neighbours as they are
    (no warp), the smaller of the two: what a pixel that moves with the camera matches best."""
    N = frames.shape[0]
    tgt_idx = [c for c in range(1, N - 1) for _ in (0, 1)]
    src_idx = [s for c in range(1, N - 1) for s in (c - 1, c + 1)]
    err = photometric_error(frames[tgt_idx], frames[src_idx], ssim_weight)
    return err.view(N - 2, 2, *err.shape[2:]).min(dim=1).values


def _mean_error(best: torch.Tensor, keep: torch.Tensor | None) -> float:
    """Mean over inner frames of their scored pixels' mean (pixels seen by a neighbour, and in ``keep``)."""
    seen = torch.isfinite(best) if keep is None else torch.isfinite(best) & keep
    means = [best[k][seen[k]].mean() for k in range(best.shape[0]) if seen[k].any()]
    if not means:
        return float("inf")
    return float(torch.stack(means).mean())


def check_snippet(frames: torch.Tensor, depth_m: torch.Tensor, T_0_i: torch.Tensor, min_frames: int = 3,
                  caller: str = "snippet_reconstruction_error") -> None:
    """``frames`` ``N x 3 x H x W``, ``depth_m`` ``N x 1 x H x W`` and ``T_0_i`` ``N x 4 x 4`` of one snippet
    of at least ``min_frames`` frames, or a ``ValueError`` naming the tensor (and ``caller``)."""
    N = frames.shape[0]
    check_shape("frames", frames, (N, 3, "H", "W"))
    check_shape("depth_m", depth_m, (N, 1, frames.shape[2], frames.shape[3]))
    check_shape("T_0_i", T_0_i, (N, 4, 4))
    if N < min_frames:
        raise ValueError(f"{caller}: a snippet needs at least {min_frames} frames, got {N}")


def snippet_reconstruction_error(frames: torch.Tensor, depth_m: torch.Tensor, T_0_i: torch.Tensor, K: torch.Tensor,
                                 scale: float = 1.0, ssim_weight: float = SSIM_WEIGHT,
                                 keep: torch.Tensor | None = None) -> float:
    """Mean photometric error of reconstructing each inner frame of a snippet from its two neighbours.

    ``frames``: ``N x 3 x H x W`` (N >= 3); ``depth_m``: ``N x 1 x H x W`` metres; ``T_0_i``: ``N x 4 x 4``
    camera i -> camera 0 (:func:`vdepth.inference.predict_snippet_trajectory`); ``K``: ``3 x 3`` intrinsics
    at ``H x W``. Motions ``T_src_tgt = T_0_src^-1 T_0_tgt`` get their translations times ``scale``; each
    target pixel keeps the smaller error of its two neighbours (pixels no neighbour sees are left out, and
    with ``keep``, an ``(N - 2) x H x W`` bool mask, those outside it: :func:`moving_with_camera_mask`);
    the result is the mean over inner frames of their pixel means.
    """
    check_snippet(frames, depth_m, T_0_i)
    return _mean_error(_best_neighbour_errors(frames, depth_m, T_0_i, K, scale, ssim_weight), keep)


def moving_with_camera_mask(frames: torch.Tensor, best_by_scale: Sequence[torch.Tensor],
                            ssim_weight: float = SSIM_WEIGHT) -> torch.Tensor:
    """Monodepth2's auto-mask, one per snippet: ``(N - 2) x H x W``, True where some candidate factor's
    warp (``best_by_scale``: :func:`_best_neighbour_errors` of each) reconstructs the pixel better than
    its unwarped neighbours do. False marks what moves with the camera (a car driving ahead at the same
    speed, the sky, a textureless patch): pixels that would pull the factor towards standing still."""
    warped_best = torch.stack(list(best_by_scale)).min(dim=0).values
    return warped_best < _unwarped_errors(frames, ssim_weight)


#: errors that vary over the candidates by less than FLAT_RTOL of their minimum, or than FLAT_ATOL (in
#: units of the photometric error, a fraction of the intensity range), say nothing: the factor is 1
FLAT_RTOL, FLAT_ATOL = 1e-3, 1e-4


@torch.no_grad()
def consensus_scale(frames: torch.Tensor, depth_m: torch.Tensor, T_0_i: torch.Tensor, K: torch.Tensor,
                    scales=DEFAULT_SCALES, ssim_weight: float = SSIM_WEIGHT,
                    automask: bool = False, max_depth_m: float | None = None) -> tuple[float, np.ndarray]:
    """The translation factor whose reconstruction (:func:`snippet_reconstruction_error`) fits best:
    the minimum over ``scales``, refined by a parabola through it and its neighbours in log-scale.
    Where the errors are flat (within ``FLAT_RTOL`` / ``FLAT_ATOL``: a textureless scene, a camera standing still)
    or smallest at either end of ``scales`` (the images do not place the scale inside the range), the
    factor is 1: the network's own scale. ``automask``: the pixels that move with the camera
    (:func:`moving_with_camera_mask`) are left out of every candidate's error; ``max_depth_m``: so are
    the pixels whose depth is not below it (far pixels barely move with the factor, and they are where
    a network's depth is worst); where that leaves none, the factor is 1. Both are off by default: neither
    was adopted (docs/results.md, the depth consensus). Returns ``(scale, errors)``, ``errors`` one per candidate in ascending order of
    ``scales``."""
    scales = np.sort(np.asarray(scales, dtype=np.float64))
    if scales.ndim != 1 or scales.size == 0 or not np.all(scales > 0):
        raise ValueError(f"consensus_scale: scales must be positive numbers, got {scales}")
    check_snippet(frames, depth_m, T_0_i)
    best_by_scale = [_best_neighbour_errors(frames, depth_m, T_0_i, K, float(s), ssim_weight) for s in scales]
    if not any(torch.isfinite(b).any() for b in best_by_scale):
        raise ValueError("consensus_scale: no pixel of any inner frame is seen by a neighbour at any scale")
    if max_depth_m is not None and not max_depth_m > 0:
        raise ValueError(f"consensus_scale: max_depth_m must be a positive number of metres or None, got {max_depth_m}")
    keep = moving_with_camera_mask(frames, best_by_scale, ssim_weight) if automask else None
    if max_depth_m is not None:
        near = depth_m[1:-1, 0] < float(max_depth_m)  # the inner (target) frames' own depth
        keep = near if keep is None else keep & near
    errors = np.array([_mean_error(b, keep) for b in best_by_scale])
    if not np.isfinite(errors).any():  # the masks left no pixel: everything far, or moving with the camera
        return 1.0, errors
    finite = errors[np.isfinite(errors)]
    if finite.max() - finite.min() <= max(FLAT_RTOL * abs(float(finite.min())), FLAT_ATOL):
        return 1.0, errors
    k = int(np.nanargmin(np.where(np.isfinite(errors), errors, np.nan)))
    if k in (0, len(scales) - 1):
        return 1.0, errors
    best = float(scales[k])
    if np.all(np.isfinite(errors[k - 1:k + 2])):
        x = np.log(scales[k - 1:k + 2])
        a, b, _ = np.polyfit(x, errors[k - 1:k + 2], 2)  # the parabola through the minimum and its neighbours
        if a > 0:
            best = float(np.exp(np.clip(-b / (2 * a), x[0], x[2])))
    return best, errors
