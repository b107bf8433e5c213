"""Photometric pose refinement (beyond the paper): the metric depth refines the pose network's motions.

:mod:`vdepth.pose_scale` hands the depth's scale to the pose network's translations with one factor per
snippet, the rotation and the direction of travel held as the network says. Here each consecutive
motion of a snippet is refined instead, all six degrees of freedom, by direct image alignment: frame
``i + 1`` warped into frame ``i`` with frame ``i``'s metric depth (eq. 4-7), the photometric error
(eq. 8: SSIM and L1, without the mask) minimised by Adam from the network's motion on. The pixels
scored are those that land inside frame ``i + 1`` at the start (a fixed set, so the error stays
comparable while the motion moves). Images and the depth network only, no ground truth.
:func:`vdepth.pose_eval.evaluate_pose` reports its ATE beside the network's own (``refine=True``), and
``vdepth demo`` makes it its pose headline (chosen by a rule on drive 0009's held-out frames; the rule
and its numbers are in docs/results.md). Adam's path depends on round-off: with another thread count
the ATE of a drive moves by a few millimetres (0.1593 against 0.1627 m on one drive, docs/results.md).
"""
from __future__ import annotations

from typing import Sequence

import torch

from .geometry import check_shape, invert_pose, pose_vec2mat
from .losses import photometric_error
from .metrics import crop_mask
from .pose_scale import check_snippet
from .warp import inverse_warp

__all__ = ["STEPS", "LR_TRANSLATION_M", "LR_ROTATION_RAD", "SSIM_WEIGHT", "LR_DECAY", "TRANSLATION_STARTS",
           "refine_motions", "refine_trajectory"]

STEPS = 100               #: Adam steps per snippet
LR_TRANSLATION_M = 0.01   #: Adam's learning rate on the translation correction (metres)
LR_ROTATION_RAD = 0.001   #: ... and on the rotation correction (radians)
SSIM_WEIGHT = 0.85        #: the photometric error's SSIM share (eq. 8; as the depth consensus)
LR_DECAY = False          #: decay both rates to zero along a half cosine (see docs/results.md)
TRANSLATION_STARTS = (1.0,)  #: factors on the starting translation to refine from (see docs/results.md)


def refine_motions(tgt: torch.Tensor, src: torch.Tensor, depth_tgt_m: torch.Tensor, T_src_tgt: torch.Tensor,
                   K: torch.Tensor, steps: int = STEPS, lr_translation_m: float = LR_TRANSLATION_M,
                   lr_rotation_rad: float = LR_ROTATION_RAD, ssim_weight: float = SSIM_WEIGHT,
                   lr_decay: bool = LR_DECAY, max_depth_m: float | None = None,
                   automask: bool = False, starts: Sequence[float] = TRANSLATION_STARTS,
                   crop: str | Sequence[float] | None = None, trim: float = 0.0) -> torch.Tensor:
    """``B`` motions ``T_src_tgt`` (``B x 4 x 4``, target-camera points into the source camera) refined so
    that ``src`` warped into ``tgt`` with ``depth_tgt_m`` (``B x 1 x H x W`` metres) and ``K`` (``3 x 3`` or
    ``B x 3 x 3``) matches ``tgt`` best. The refined motion is ``[R(dr) R0, t0 + dt]``: a rotation
    correction applied to the network's rotation and a translation correction in metres, both starting
    at zero. Each pair's error is its own mean over the pixels valid at the start; the pairs do not
    interact (Adam works per element). ``lr_decay``: both learning rates fall along a half cosine to zero
    over the ``steps`` (else they stay fixed). Two options shrink the pixel set (both off by default; the
    rule that judged them is in docs/results.md): ``max_depth_m`` keeps the pixels whose depth is below
    it, ``automask`` those that ``src`` warped with the starting motion reconstructs better than ``src``
    unwarped (monodepth2's auto-mask, once, at the start: the sky and what moves with the camera leave);
    ``crop`` (:func:`vdepth.metrics.crop_mask`'s names or fractions, e.g. ``"garg"``) keeps the pixels
    inside that part of the image; ``trim`` (a fraction, 0 = off) drops, halfway through the steps, that
    share of each pair's pixels with the largest error at the motion reached (a trimmed estimator).
    ``starts``: the factors on the starting motion's translation to refine from (default: the motion
    as given); with several, each pair keeps the refined motion of lowest mean error over the pixel set
    of the motion as given (the rule that judged three starts is in docs/results.md).
    Returns the refined ``B x 4 x 4`` motions (no gradient)."""
    B = tgt.shape[0]
    check_shape("tgt", tgt, (B, 3, "H", "W"))
    check_shape("src", src, tuple(tgt.shape))
    check_shape("depth_tgt_m", depth_tgt_m, (B, 1, tgt.shape[2], tgt.shape[3]))
    check_shape("T_src_tgt", T_src_tgt, (B, 4, 4))
    if int(steps) < 0:
        raise ValueError(f"refine_motions: steps must be >= 0, got {steps}")
    if max_depth_m is not None and not 0 < float(max_depth_m) < float("inf"):
        raise ValueError(f"refine_motions: max_depth_m must be a positive number of metres or None, got {max_depth_m}")
    starts = tuple(float(f) for f in starts)
    if not starts or not all(0 < f < float("inf") for f in starts):
        raise ValueError(f"refine_motions: starts must be positive translation factors, got {starts}")
    inside = None if crop is None else torch.from_numpy(crop_mask(tgt.shape[2], tgt.shape[3], crop))  # refused if bad
    if not 0.0 <= float(trim) < 1.0:
        raise ValueError(f"refine_motions: trim must be a fraction in [0, 1), got {trim}")
    tgt, src, depth = (t.detach().float().clone() for t in (tgt, src, depth_tgt_m))  # inference tensors -> plain
    T0 = T_src_tgt.detach().float().clone()
    Kb = K.detach().float().expand(B, 3, 3).clone()
    with torch.no_grad():
        _, valid = inverse_warp(src, depth, T0, Kb)
        if max_depth_m is not None:
            valid = valid * (depth < float(max_depth_m)).to(valid)
        if inside is not None:
            valid = valid * inside.to(valid)
        if automask:
            warped0, _ = inverse_warp(src, depth, T0, Kb, padding_mode="border")
            valid = valid * (photometric_error(tgt, warped0, ssim_weight) < photometric_error(tgt, src, ssim_weight)).to(valid)
    S = len(starts)
    tile = lambda t: t.repeat(S, *([1] * (t.dim() - 1)))  # noqa: E731  (start-major: row k * B + b)
    T_start = tile(T0)
    T_start[:, :3, 3] *= torch.tensor(starts, dtype=T0.dtype, device=T0.device).repeat_interleave(B)[:, None]
    tgt, src, depth, Kb, valid = (tile(t) for t in (tgt, src, depth, Kb, valid))
    n_valid = valid.flatten(1).sum(dim=1).clamp_min(1.0)
    d_t = torch.zeros(S * B, 3, device=tgt.device, requires_grad=True)
    d_r = torch.zeros(S * B, 3, device=tgt.device, requires_grad=True)
    opt = torch.optim.Adam([{"params": [d_t], "lr": float(lr_translation_m)},
                            {"params": [d_r], "lr": float(lr_rotation_rad)}])
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(int(steps), 1)) if lr_decay else None

    def motion() -> torch.Tensor:
        R_corr = pose_vec2mat(torch.cat([torch.zeros_like(d_r), d_r], dim=1))[:, :3, :3]
        T = torch.zeros_like(T_start)
        T[:, :3, :3] = R_corr @ T_start[:, :3, :3]
        T[:, :3, 3] = T_start[:, :3, 3] + d_t
        T[:, 3, 3] = 1.0
        return T

    def pixel_errors() -> torch.Tensor:
        warped, _ = inverse_warp(src, depth, motion(), Kb, padding_mode="border")
        return photometric_error(tgt, warped, ssim_weight)

    def pair_errors() -> torch.Tensor:
        return (pixel_errors() * valid).flatten(1).sum(dim=1) / n_valid

    with torch.enable_grad():
        for step in range(int(steps)):
            if trim > 0 and step == int(steps) // 2:  # keep each pair's best-fitting (1 - trim) of its pixels
                with torch.no_grad():
                    err = torch.where(valid > 0, pixel_errors(), torch.full_like(valid, float("nan"))).flatten(1)
                    bound = torch.nanquantile(err, 1.0 - float(trim), dim=1)
                    valid = valid * (err <= bound[:, None]).view_as(valid).to(valid)
                    n_valid = valid.flatten(1).sum(dim=1).clamp_min(1.0)
            opt.zero_grad(set_to_none=True)
            pair_errors().sum().backward()
            opt.step()
            if schedule is not None:
                schedule.step()
    with torch.no_grad():
        refined = motion()
        if S > 1:  # per pair, the start whose refined motion fits best
            best = pair_errors().view(S, B).argmin(dim=0)
            refined = refined.view(S, B, 4, 4)[best, torch.arange(B, device=best.device)]
        return refined.to(T_src_tgt.dtype)


def refine_trajectory(frames: torch.Tensor, depth_m: torch.Tensor, T_0_i: torch.Tensor, K: torch.Tensor,
                      **kwargs) -> torch.Tensor:
    """A snippet's trajectory ``T_0_i`` (``N x 4 x 4``, camera i -> camera 0, e.g.
    :func:`vdepth.inference.predict_snippet_trajectory`) with each consecutive motion refined by
    :func:`refine_motions` (frame ``i + 1`` into frame ``i``, ``depth_m`` ``N x 1 x H x W`` metres),
    chained again from ``T_0_0 = I``. ``kwargs`` go to :func:`refine_motions`."""
    check_snippet(frames, depth_m, T_0_i, min_frames=2, caller="refine_trajectory")
    T = T_0_i.double()
    T_next_cur = invert_pose(T[1:]) @ T[:-1]  # camera i points into camera i + 1
    refined = refine_motions(frames[:-1], frames[1:], depth_m[:-1], T_next_cur, K, **kwargs).double()
    chain = [torch.eye(4, dtype=torch.float64, device=T.device)]
    for M in refined:
        chain.append(chain[-1] @ invert_pose(M[None])[0])
    return torch.stack(chain).to(T_0_i.dtype)
