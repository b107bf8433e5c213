"""Loss terms of eq. 2, 3, 7-11, one function per term, and the composer :func:`total`.

Every term returns a scalar averaged over pixels (and over the batch), so that weights do not
depend on the image size. Images are ``B x 3 x H x W`` in [0, 1]; disparities passed to the
stereo terms are in *pixels* of the image they belong to (see ``geometry``).

Units of L_lr (eq. 3). The paper does not say; monodepth's code, whose weights the paper takes
(lambda_c = 0.5 against lambda_a = 0.5), compares disparities as *fractions of image width*. In
pixels the same term is ``w`` times larger (320x at 320 px wide) and its L1 gradient, a sign per
pixel, swamps the photometric one: measured on the KITTI subset, the disparity did not leave its
initial value in 160 steps (stereo only, 192x64), and moved onto the SGBM disparity of the training
frames in the same 160 steps with the term in width fractions or switched off. So :func:`total`
divides by the scale's width by default (``LossConfig.lr_units = "width"``); ``"pixels"`` keeps the
literal reading.

Photometric error: the paper uses L1 (``ssim_weight=0``); ``ssim_weight=alpha`` mixes in SSIM as
monodepth does, ``alpha (1 - SSIM) / 2 + (1 - alpha) |a - b|``.
Beyond the paper, :func:`hint_loss` (depth hints, Watson et al. 2019; ``LossConfig.hint_weight``)
pulls the disparity towards SGBM's where that explains the pair better (``vdepth.data.hints``), and
:func:`temporal_min_photometric` (monodepth2's per-pixel minimum and auto-mask;
``LossConfig.temporal_reduce``, ``LossConfig.automask``) scores each target pixel by the source that
explains it best and drops the pixels that the unwarped sources explain better.

Taught in ``01_stereo_geometry`` (eq. 2-3 and the hints), ``02_ego_motion_warping`` (eq. 7),
``03_explainability_masks`` (eq. 9, L_reg), ``04_smoothness`` (eq. 10) and ``05_training`` (eq. 11).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .geometry import check_shape, pose_vec2mat, scale_intrinsics
from .nets import DepthOutput, PoseMaskOutput, disparity_to_depth_m
from .warp import inverse_warp, inverse_warp_sources, sample_grid, shift_horizontal, shift_horizontal_grid
from .zoomed_views import zoomed_to_window

__all__ = [
    "photometric_error", "ssim", "stereo_errors", "stereo_appearance", "lr_consistency", "temporal_photometric",
    "temporal_min_photometric", "mask_regularization", "smoothness", "synthesis", "hint_loss", "zoom_consistency",
    "LossConfig", "total",
]


ZOOM_CONSISTENCY_MODES = ("teacher", "mutual")


def _box3(padded: torch.Tensor) -> torch.Tensor:
    """The 3x3 mean of a ``B x C x (H+2) x (W+2)`` tensor, ``B x C x H x W``: three shifted slices
    summed along each axis in turn (separable). ``avg_pool2d(x, 3, 1)`` up to float32 rounding, and
    about twice as fast forward and backward on a CPU."""
    rows = padded[..., :, :-2] + padded[..., :, 1:-1] + padded[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) * (1.0 / 9.0)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM of ``B x C x H x W`` images over 3x3 windows (reflect padded), in [-1, 1]."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = _box3(x), _box3(y)
    var_x = _box3(x * x) - mu_x ** 2
    var_y = _box3(y * y) - mu_y ** 2
    cov = _box3(x * y) - mu_x * mu_y
    return ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))


def photometric_error(a: torch.Tensor, b: torch.Tensor, ssim_weight: float = 0.0) -> torch.Tensor:
    """Per-pixel photometric error ``B x 1 x H x W``: mean-over-channels L1, optionally mixed with SSIM."""
    l1 = (a - b).abs().mean(dim=1, keepdim=True)
    if ssim_weight <= 0:
        return l1
    dssim = ((1 - ssim(a, b)) / 2).clamp(0, 1).mean(dim=1, keepdim=True)
    return ssim_weight * dssim + (1 - ssim_weight) * l1


def stereo_errors(left: torch.Tensor, right: torch.Tensor, disp_left_px: torch.Tensor,
                  disp_right_px: torch.Tensor, ssim_weight: float = 0.0,
                  padding_mode: str = "border") -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel errors of eq. 2, ``(|I_l - Î_l|, |I_r - Î_r|)``, each ``B x 1 x H x W``.

    ``Î_l`` samples the right image at ``x - d_l``; ``Î_r`` samples the left image at ``x + d_r``.
    Out-of-view samples repeat the border (``padding_mode="border"``) and are *not* masked out:
    masking them would let the network escape the loss by pushing disparities out of the image.
    """
    check_shape("left", left, ("B", 3, "H", "W"))
    check_shape("right", right, tuple(left.shape))
    left_from_right, _ = shift_horizontal(right, -disp_left_px, padding_mode)
    right_from_left, _ = shift_horizontal(left, disp_right_px, padding_mode)
    return (photometric_error(left, left_from_right, ssim_weight),
            photometric_error(right, right_from_left, ssim_weight))


def stereo_appearance(left: torch.Tensor, right: torch.Tensor, disp_left_px: torch.Tensor,
                      disp_right_px: torch.Tensor, ssim_weight: float = 0.0,
                      padding_mode: str = "border") -> torch.Tensor:
    """Eq. 2, ``L_ap = |I_l - Î_l| + |I_r - Î_r|``: the means of :func:`stereo_errors`."""
    err_left, err_right = stereo_errors(left, right, disp_left_px, disp_right_px, ssim_weight, padding_mode)
    return err_left.mean() + err_right.mean()


def lr_consistency(disp_left_px: torch.Tensor, disp_right_px: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Eq. 3, ``L_lr = |d_l - d̂_l| + |d_r - d̂_r|``, disparities in pixels.

    ``d̂_l`` is the right disparity sampled at ``x - d_l`` (warped onto the left view), ``d̂_r`` the
    left disparity sampled at ``x + d_r``.
    """
    check_shape("disp_left_px", disp_left_px, ("B", 1, "H", "W"))
    check_shape("disp_right_px", disp_right_px, tuple(disp_left_px.shape))
    right_on_left, _ = shift_horizontal(disp_right_px, -disp_left_px, padding_mode)
    left_on_right, _ = shift_horizontal(disp_left_px, disp_right_px, padding_mode)
    return (disp_left_px - right_on_left).abs().mean() + (disp_right_px - left_on_right).abs().mean()


def hint_loss(left: torch.Tensor, right: torch.Tensor, disp_left_px: torch.Tensor, hint_px: torch.Tensor,
              focal_px: torch.Tensor, baseline_m: torch.Tensor, ssim_weight: float = 0.0,
              padding_mode: str = "border", exact: torch.Tensor | None = None,
              err_pred: torch.Tensor | None = None) -> torch.Tensor:
    """Depth hints (Watson et al. 2019; not in the paper): ``mean_p [e(h) < e(d)] log(1 + |z(d) - z(h)|)``.

    ``e`` is the per-pixel error of reconstructing the left image from the right one (as in eq. 2)
    with the predicted disparity ``d`` or the hint ``h`` (``vdepth.data.hints``; 0 = no hint, never
    used); ``z = f b / d`` in metres (eq. 1). Only where the hint explains the images better does it
    pull the prediction, so a wrong hint costs nothing once the network has found a better match;
    ``exact`` (``B x 1 x H x W``, 1 = a hint known by construction, a pasted occluder) is used wherever
    it is set. ``err_pred``, when given, is ``e(d)`` already computed (the left map of
    :func:`stereo_errors` for the same images and disparity, as :func:`total` passes it).
    """
    check_shape("disp_left_px", disp_left_px, (left.shape[0], 1, left.shape[2], left.shape[3]))
    check_shape("hint_px", hint_px, tuple(disp_left_px.shape))
    with torch.no_grad():
        if err_pred is None:
            err_pred = photometric_error(left, shift_horizontal(right, -disp_left_px, padding_mode)[0], ssim_weight)
        check_shape("err_pred", err_pred, tuple(disp_left_px.shape))
        err_hint = photometric_error(left, shift_horizontal(right, -hint_px, padding_mode)[0], ssim_weight)
        better = err_hint < err_pred
        if exact is not None:
            better = better | (exact > 0)
        use = ((hint_px > 0) & better).to(disp_left_px.dtype)
    fb = (focal_px.reshape(-1, 1, 1, 1) * baseline_m.reshape(-1, 1, 1, 1)).to(disp_left_px.dtype)
    z_pred = fb / disp_left_px.clamp(min=1e-3)
    z_hint = fb / hint_px.clamp(min=1e-3)
    return (use * torch.log1p((z_pred - z_hint).abs())).mean()


def temporal_photometric(tgt: torch.Tensor, warped_srcs: list[torch.Tensor], mask: torch.Tensor | None = None,
                         valid: list[torch.Tensor] | None = None, ssim_weight: float = 0.0) -> torch.Tensor:
    """Eq. 7 (and eq. 9 with ``mask``): ``sum_s mean_p M_s(p) |I_t(p) - Î_s(p)|``.

    ``warped_srcs`` are the sources reconstructed into the target view (``warp.inverse_warp``);
    ``mask`` is ``B x S x H x W`` (one explainability map per source); ``valid`` optionally restricts
    each source to the pixels that project inside it.
    """
    check_shape("tgt", tgt, ("B", 3, "H", "W"))
    if mask is not None:
        check_shape("mask", mask, (tgt.shape[0], len(warped_srcs), tgt.shape[2], tgt.shape[3]))
    loss = tgt.new_zeros(())
    for s, warped in enumerate(warped_srcs):
        err = photometric_error(tgt, warped, ssim_weight)
        if mask is not None:
            err = err * mask[:, s:s + 1]
        if valid is not None:
            err = err * valid[s]
        loss = loss + err.mean()
    return loss


def _automask(err: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
    """``B x 1 x H x W``, 1 where some warped source's error (``err``, ``B x S x H x W``) is below every
    unwarped source's (``identity``), else 0; no gradient."""
    moved = err.detach().amin(dim=1, keepdim=True) < identity.detach().amin(dim=1, keepdim=True)
    return moved.to(err.dtype)


def _pick_sources(err: torch.Tensor, weighted: torch.Tensor, identity: torch.Tensor | None) -> torch.Tensor:
    """``B x 1 x H x W``: per pixel, ``weighted`` (``B x S x H x W``) at the source of least ``err``,
    times ``S`` (so that equal errors score as eq. 7's sum), and 0 where :func:`_automask` of
    ``identity`` (the unwarped sources' errors) is 0."""
    picked = weighted.gather(1, err.detach().argmin(dim=1, keepdim=True)) * err.shape[1]
    return picked if identity is None else picked * _automask(err, identity)


def temporal_min_photometric(tgt: torch.Tensor, warped_srcs: list[torch.Tensor], mask: torch.Tensor | None = None,
                             srcs: list[torch.Tensor] | None = None, ssim_weight: float = 0.0,
                             weight: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 7 (eq. 9 with ``mask``) with monodepth2's per-pixel minimum (not in the paper):
    ``S mean_p M_s*(p) e_s*(p)``, ``s*`` the source of least error ``e_s = |I_t - Î_s|`` at ``p``.

    A pixel occluded in one neighbour is scored by the other instead of by both. With ``srcs`` (the
    sources *unwarped*, in the order of ``warped_srcs``) it also applies the auto-mask: pixels where
    some unwarped source matches the target better than every warped one (a car driving along at the
    camera's speed, a still camera, a uniform wall) are left out. The choice of ``s*`` and the auto-mask
    carry no gradient; the mask ``M`` of the chosen source does. ``weight`` (``B x 1 x H x W``)
    multiplies each pixel's score (:func:`total`'s ``temporal_weight``). Equal to
    :func:`temporal_photometric` when every source has the same error; :func:`total` computes it with
    ``LossConfig.temporal_reduce = "min"``.
    """
    check_shape("tgt", tgt, ("B", 3, "H", "W"))
    err = torch.cat([photometric_error(tgt, w, ssim_weight) for w in warped_srcs], dim=1)
    weighted = err
    if mask is not None:
        check_shape("mask", mask, tuple(err.shape))
        weighted = err * mask
    identity = None
    if srcs is not None:
        if len(srcs) != len(warped_srcs):
            raise ValueError(f"temporal_min_photometric: {len(srcs)} unwarped sources for {len(warped_srcs)} warped ones")
        identity = torch.cat([photometric_error(tgt, s, ssim_weight) for s in srcs], dim=1)
    picked = _pick_sources(err, weighted, identity)
    return (picked if weight is None else picked * weight).mean()


TEMPORAL_REDUCE = ("sum", "min")    # how eq. 7/9 combines the S sources (LossConfig.temporal_reduce)
MASK_REG_SOURCES = ("mean", "sum")  # how L_reg combines the S sources (LossConfig.mask_reg_sources)


def mask_regularization(masks: torch.Tensor, sources: str = "mean") -> torch.Tensor:
    """``L_reg = -ln M`` over the ``B x S x H x W`` masks: cross-entropy towards 1 (SfMLearner).

    Always the mean over pixels (as :func:`temporal_photometric`); over the S sources the ``"mean"``
    (the library's default) or, with ``sources="sum"``, the sum, as eq. 9 and eq. 11 write it (and as
    :func:`temporal_photometric` sums eq. 9's sources). With ``"mean"`` a given ``lambda_e`` is
    S times the paper's for the same mask threshold; with ``"sum"`` the paper's ``lambda_e`` applies
    as it is. Without it, eq. 9 is minimised by ``M = 0`` everywhere (shown in ``03_explainability_masks``).
    """
    if sources not in MASK_REG_SOURCES:
        raise ValueError(f"mask_regularization: sources must be one of {list(MASK_REG_SOURCES)}, got {sources!r}")
    check_shape("masks", masks, ("B", "S", "H", "W"))
    neg_log = -torch.log(masks.clamp(min=1e-6))
    return neg_log.mean() if sources == "mean" else neg_log.mean(dim=(0, 2, 3)).sum()


def _image_gradients(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return img[..., :, 1:] - img[..., :, :-1], img[..., 1:, :] - img[..., :-1, :]


def smoothness(disp: torch.Tensor, img: torch.Tensor, order: int = 2, edge_aware: bool = True,
               normalize: bool = True) -> torch.Tensor:
    """Eq. 10: ``|d_xx| e^{-|I_x|} + |d_yy| e^{-|I_y|}``, averaged over pixels.

    ``order=2`` is the paper's second-order term (``order=1``: first-order, as monodepth);
    ``edge_aware=False`` drops the image weights (SfMLearner). The image gradient is first-order,
    averaged over colour channels. ``normalize`` divides the disparity by its per-image mean first,
    so that the term cannot be lowered by shrinking all disparities (monodepth2's choice).
    """
    check_shape("disp", disp, ("B", 1, "H", "W"))
    check_shape("img", img, (disp.shape[0], 3, disp.shape[2], disp.shape[3]))
    if order not in (1, 2):
        raise ValueError(f"smoothness: order must be 1 or 2, got {order}")
    if normalize:
        disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx, dy = _image_gradients(disp)
    if order == 2:
        dx, dy = dx[..., :, 1:] - dx[..., :, :-1], dy[..., 1:, :] - dy[..., :-1, :]
    if edge_aware:
        ix, iy = _image_gradients(img)
        wx = torch.exp(-ix.abs().mean(dim=1, keepdim=True))[..., :, : dx.shape[-1]]
        wy = torch.exp(-iy.abs().mean(dim=1, keepdim=True))[..., : dy.shape[-2], :]
        dx, dy = dx * wx, dy * wy
    return dx.abs().mean() + dy.abs().mean()


def synthesis(l_vs: torch.Tensor, l_ap: torch.Tensor, l_lr: torch.Tensor, lambda_a: float, lambda_c: float) -> torch.Tensor:
    """Eq. 8: ``L_syth = L_vs + lambda_a L_ap + lambda_c L_lr``."""
    return l_vs + lambda_a * l_ap + lambda_c * l_lr


@dataclass
class LossConfig:
    """Weights and switches of eq. 11. Defaults are the paper's (sec. IV-A) unless noted."""

    lambda_a: float = 0.5          # stereo appearance L_ap (eq. 2)
    lambda_c: float = 0.5          # left-right consistency L_lr (eq. 3)
    lambda_s: float = 0.2          # smoothness base weight (eq. 10; sec. IV-A says 0.2)
    lambda_e: float = 0.2          # mask regularisation L_reg (its convention: mask_reg_sources)
    smooth_scale_rule: str = "constant"  # "constant": lambda_s at every scale; "inverse": lambda_s / 2^r (sec. III-C's 0.1/r)
    smooth_order: int = 2          # 2: the paper's eq. 10; 1: first-order (monodepth)
    smooth_edge_aware: bool = True  # False: SfMLearner's plain smoothness
    smooth_normalize: bool = True   # divide disparity by its mean before eq. 10 (not in the paper)
    ssim_weight: float = 0.0        # 0: the paper's L1; 0.85: monodepth's SSIM + L1 mix
    use_temporal: bool = True       # eq. 7/9; False gives the stereo-only (monodepth-style) baseline
    use_stereo: bool = True         # eq. 2-3; False gives the temporal-only (SfMLearner) baseline
    use_mask: bool = True           # explainability mask in eq. 9 with L_reg
    scale_mode: str = "upsample"    # "upsample": disparities upsampled to full resolution; "downscale": images and K downscaled
    padding_mode: str = "border"    # grid_sample padding for both warps
    hint_weight: float = 0.0        # depth hints from SGBM on the training pair (Watson et al. 2019; not in the paper), 0: off
    hint_min_px: float = 0.0        # hints below this disparity in pixels at the training resolution are not used (SGBM's
                                    # sub-pixel fit locks onto whole pixels: the far field piles up at 1 px); exact hints always are; 0: all
    hint_ssim_weight: float | None = None  # SSIM weight of the hints' test, e(h) < e(d) (Watson et al. use 0.85); None: ssim_weight's
    mask_reg_sources: str = "mean"  # L_reg over the S sources: "mean" (library; lambda_e = S x the paper's for the same threshold) or "sum" (eq. 9/11 as written: the paper's lambda_e as it is)
    lr_units: str = "width"         # L_lr's disparity unit: "width" (fractions of image width, monodepth's code, which lambda_c = 0.5 comes from) or "pixels"
    temporal_reduce: str = "sum"    # eq. 7/9 over the sources: "sum" (the paper) or "min": each pixel scored by its best source, x S (monodepth2; not in the paper)
    automask: bool = False          # leave out pixels an unwarped source explains better than every warped one (monodepth2's auto-mask; not in the paper)
    zoom_consistency_weight: float = 0.0  # beyond the paper: a zoom-in of each batch's target images must give the depth the whole
                                    # image gives (zoom_consistency; vdepth.training.step draws the window), 0: off
    zoom_consistency_mode: str = "teacher"  # "teacher": the whole image's depth, detached, teaches the zoom-in (it runs away:
                                    # docs/results.md); "mutual": neither detached, the two views pulled together

    def __post_init__(self):
        if self.smooth_scale_rule not in ("constant", "inverse"):
            raise ValueError(f"LossConfig.smooth_scale_rule: expected 'constant' or 'inverse', got {self.smooth_scale_rule!r}")
        if self.scale_mode not in ("upsample", "downscale"):
            raise ValueError(f"LossConfig.scale_mode: expected 'upsample' or 'downscale', got {self.scale_mode!r}")
        if self.lr_units not in ("width", "pixels"):
            raise ValueError(f"LossConfig.lr_units: expected 'width' or 'pixels', got {self.lr_units!r}")
        if self.temporal_reduce not in TEMPORAL_REDUCE:
            raise ValueError(f"LossConfig.temporal_reduce: expected 'sum' or 'min', got {self.temporal_reduce!r}")
        if self.mask_reg_sources not in MASK_REG_SOURCES:
            raise ValueError(f"LossConfig.mask_reg_sources: expected 'mean' or 'sum', got {self.mask_reg_sources!r}")
        if not self.hint_weight >= 0:
            raise ValueError(f"LossConfig.hint_weight: expected a weight >= 0, got {self.hint_weight}")
        if not self.hint_min_px >= 0:
            raise ValueError(f"LossConfig.hint_min_px: expected pixels >= 0, got {self.hint_min_px}")
        if self.hint_ssim_weight is not None and not 0.0 <= self.hint_ssim_weight <= 1.0:
            raise ValueError(f"LossConfig.hint_ssim_weight: expected a weight in [0, 1] or None, got {self.hint_ssim_weight}")
        if self.zoom_consistency_mode not in ZOOM_CONSISTENCY_MODES:
            raise ValueError(f"LossConfig.zoom_consistency_mode: expected one of {ZOOM_CONSISTENCY_MODES}, got "
                             f"{self.zoom_consistency_mode!r}")
        if not self.zoom_consistency_weight >= 0:
            raise ValueError(f"LossConfig.zoom_consistency_weight: expected a weight >= 0, got {self.zoom_consistency_weight}")
        if not (self.use_temporal or self.use_stereo):
            raise ValueError("LossConfig: at least one of use_temporal and use_stereo must be true")


def zoom_consistency(disp_full: torch.Tensor, disp_zoomed: torch.Tensor, window: tuple[int, int, int, int],
                     mode: str = "teacher") -> torch.Tensor:
    """Beyond the paper: ``mean |log d_zoom - log d_full|`` over a window ``(y0, x0, h, w)`` of the images.

    ``disp_zoomed`` (``B x 1 x H x W``, a fraction of the zoomed width) is the network's disparity of the window
    resized to the full ``H x W``, a view with the focal length ``W / w`` times longer; resized back to the window
    and times ``w / W`` it is the whole image's disparity there (eq. 1, as ``vdepth.zoomed_views`` fuses views).
    With ``mode="teacher"`` ``disp_full`` (``B x 1 x H x W``) is detached: the whole image's depth teaches the
    zoomed view, so a network that reads depth from the image row (a window moves the rows) pays; but a network
    partly blind to the zoom, pushed to give the zoom-in ``W / w`` times the disparity, gives the whole image more
    too, which raises the next target: measured, the full-resolution disparity ran away to its cap.
    ``mode="mutual"`` detaches neither, so the two views are pulled towards each other.
    """
    if mode not in ZOOM_CONSISTENCY_MODES:
        raise ValueError(f"zoom_consistency: mode expected one of {ZOOM_CONSISTENCY_MODES}, got {mode!r}")
    y0, x0, h, w = window
    check_shape("disp_full", disp_full, ("B", 1, "H", "W"))
    check_shape("disp_zoomed", disp_zoomed, tuple(disp_full.shape))
    back = zoomed_to_window(disp_zoomed, window)
    ref = disp_full[..., y0:y0 + h, x0:x0 + w]
    if mode == "teacher":
        ref = ref.detach()
    return (back.clamp_min(1e-8).log() - ref.clamp_min(1e-8).log()).abs().mean()


def _resize(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize; anti-aliased when shrinking, so coarse-scale images do not alias."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    shrink = hw[0] < x.shape[-2] or hw[1] < x.shape[-1]
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=shrink)


def _stereo_terms(img_l: torch.Tensor, img_r: torch.Tensor, dl_px: torch.Tensor, dr_px: torch.Tensor,
                  ssim_weight: float, padding_mode: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(err_left, err_right, L_lr)``: :func:`stereo_errors` and :func:`lr_consistency` (pixels) in two
    ``grid_sample`` calls: both directions share one batch, images and disparities one grid."""
    B = img_l.shape[0]
    grid = torch.cat([shift_horizontal_grid(-dl_px), shift_horizontal_grid(dr_px)])  # left from right, right from left
    imgs = sample_grid(torch.cat([img_r, img_l]), grid, padding_mode)
    disps = sample_grid(torch.cat([dr_px, dl_px]), grid, padding_mode)
    err = photometric_error(torch.cat([img_l, img_r]), imgs, ssim_weight)
    lr = (torch.cat([dl_px, dr_px]) - disps).abs()
    return err[:B], err[B:], lr[:B].mean() + lr[B:].mean()


def _temporal_errors(tgt: torch.Tensor, warped: torch.Tensor, ssim_weight: float) -> torch.Tensor:
    """``B x S x H x W``: :func:`photometric_error` of ``tgt`` against each of ``warped`` (``B x S x 3 x H x W``)."""
    B, S, C, H, W = warped.shape
    if ssim_weight <= 0:
        return (tgt.unsqueeze(1) - warped).abs().mean(dim=2)
    flat_tgt = tgt.unsqueeze(1).expand(B, S, C, H, W).reshape(B * S, C, H, W)
    return photometric_error(flat_tgt, warped.reshape(B * S, C, H, W), ssim_weight).view(B, S, H, W)


def total(batch: dict, depth: DepthOutput, pose: PoseMaskOutput | None, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """Eq. 11, ``L_final = L_syth + sum lambda_s L_smooth + lambda_e sum L_reg``, summed over 4 scales.

    ``batch`` holds ``tgt`` (left t), ``srcs`` (``B x S x 3 x H x W``, left t-1, t+1), ``right``
    (right t; only when ``cfg.use_stereo``), ``K`` (``B x 3 x 3`` at H x W) and ``baseline`` (``B``, metres), optionally
    ``temporal_weight`` (``B x 1 x H x W``, multiplies eq. 7/9 per pixel: 0 on pasted occluders,
    ``vdepth.data.occluder``) and ``hint_disp``, ``hint_exact`` (``B x 1 x H x W``, ``vdepth.data.hints``:
    :func:`hint_loss`, weighted by ``cfg.hint_weight``). Disparity consensus: the
    left disparity drives the stereo warp and, as depth ``f b / d``, the temporal warp.
    Returns every term by name (each summed over scales, unweighted) and ``"total"`` (weighted).

    Each term is the function of this module named in the table of the guide (``stereo_errors``,
    ``lr_consistency``, ``temporal_photometric`` over ``inverse_warp``, ``smoothness``, ...), computed
    in fewer, larger calls: both stereo directions and the disparity warps of eq. 3 share one grid
    (:func:`vdepth.warp.shift_horizontal_grid`), all sources are warped at once
    (:func:`vdepth.warp.inverse_warp_sources`), and each resized image is made once per call. The
    result equals the term-by-term composition up to round-off (``tests/test_losses.py``).
    """
    tgt, right, K = batch["tgt"], batch.get("right"), batch["K"]
    if cfg.use_stereo and right is None:
        raise ValueError("total: use_stereo needs the right image (batch['right']); a drive of left frames "
                         "alone trains with use_stereo = False")
    srcs = batch["srcs"]
    baseline = batch["baseline"].reshape(-1)
    temporal_weight = batch.get("temporal_weight")
    B, _, H, W = tgt.shape
    zero = tgt.new_zeros(())
    terms = {k: zero for k in ("vs", "ap", "lr", "smooth", "reg")}
    hint = batch.get("hint_disp") if cfg.use_stereo and cfg.hint_weight > 0 else None
    if hint is not None:
        terms["hint"] = zero
        if cfg.hint_min_px > 0:  # in pixels of the full-resolution batch, before any scale resizes the hint
            keep = hint * W >= cfg.hint_min_px
            if batch.get("hint_exact") is not None:
                keep = keep | (batch["hint_exact"] > 0)
            hint = torch.where(keep, hint, torch.zeros_like(hint))
    weighted_smooth = zero
    resized: dict[tuple[str, tuple[int, int]], torch.Tensor] = {}

    def image_at(name: str, hw: tuple[int, int]) -> torch.Tensor:  # each image is resized once per size
        key = (name, tuple(hw))
        if key not in resized:
            img = {"tgt": tgt, "right": right}.get(name)
            resized[key] = _resize(img, hw) if img is not None else \
                _resize(srcs.flatten(0, 1), hw).view(B, -1, 3, *hw)
        return resized[key]

    T_src_tgt = None
    if cfg.use_temporal:
        if pose is None:
            raise ValueError("total: use_temporal needs the pose network's output")
        S = srcs.shape[1]
        check_shape("pose.pose", pose.pose, (B, S, 6))
        T_src_tgt = pose_vec2mat(pose.pose.reshape(B * S, 6)).view(B, S, 4, 4)
    for r, (dl, dr) in enumerate(zip(depth.disp_left, depth.disp_right)):
        if cfg.scale_mode == "upsample":
            if tuple(dl.shape[-2:]) != (H, W):  # both disparities in one resize (bilinear is per channel)
                dl, dr = _resize(torch.cat([dl, dr], dim=1), (H, W)).split(1, dim=1)
            h, w, K_r = H, W, K
        else:
            h, w = dl.shape[-2:]
            K_r = scale_intrinsics(K, w / W, h / H)
        img_l = image_at("tgt", (h, w))
        img_r = image_at("right", (h, w)) if cfg.use_stereo else None
        dl_px, dr_px = dl * w, dr * w
        if cfg.use_stereo:
            err_l, err_r, l_lr = _stereo_terms(img_l, img_r, dl_px, dr_px, cfg.ssim_weight, cfg.padding_mode)
            terms["ap"] = terms["ap"] + err_l.mean() + err_r.mean()
            # L1 is homogeneous: dividing by w gives eq. 3 on width fractions (lr_units "width")
            terms["lr"] = terms["lr"] + (l_lr / w if cfg.lr_units == "width" else l_lr)
            if hint is not None:  # nearest: a hint is never blended with the holes beside it
                hint_r, exact_r = hint, batch.get("hint_exact")
                if (h, w) != (H, W):
                    hint_r = F.interpolate(hint, size=(h, w), mode="nearest")
                    exact_r = None if exact_r is None else F.interpolate(exact_r, size=(h, w), mode="nearest")
                # the test of eq. 2's own error map, unless the hints' test weighs SSIM otherwise
                test_ssim = cfg.ssim_weight if cfg.hint_ssim_weight is None else cfg.hint_ssim_weight
                err_pred = err_l.detach() if test_ssim == cfg.ssim_weight else None
                terms["hint"] = terms["hint"] + hint_loss(img_l, img_r, dl_px, hint_r * w, K_r[:, 0, 0], baseline,
                                                          test_ssim, cfg.padding_mode, exact_r, err_pred)
        if cfg.use_temporal:
            depth_m = disparity_to_depth_m(dl, K_r[:, 0, 0], baseline)
            warped = inverse_warp_sources(image_at("srcs", (h, w)), depth_m, T_src_tgt, K_r, cfg.padding_mode)
            err = _temporal_errors(img_l, warped, cfg.ssim_weight)  # B x S x h x w, eq. 7
            weighted = err
            if cfg.use_mask and pose.masks is not None:  # eq. 9
                check_shape(f"pose.masks[{r}]", pose.masks[r], (B, warped.shape[1], "h", "w"))
                weighted = err * _resize(pose.masks[r], (h, w))
                terms["reg"] = terms["reg"] + mask_regularization(pose.masks[r], cfg.mask_reg_sources)
            if cfg.temporal_reduce == "min" or cfg.automask:
                identity = _temporal_errors(img_l, image_at("srcs", (h, w)), cfg.ssim_weight) if cfg.automask else None
                if cfg.temporal_reduce == "min":  # temporal_min_photometric
                    weighted = _pick_sources(err, weighted, identity)
                else:
                    weighted = weighted * _automask(err, identity)
            if temporal_weight is not None:
                weighted = weighted * _resize(temporal_weight, (h, w))
            terms["vs"] = terms["vs"] + (weighted.mean() if cfg.temporal_reduce == "min"
                                         else weighted.mean(dim=(0, 2, 3)).sum())
        # Smoothness at the scale's own resolution (image resized to it), on the left disparity and
        # on the right one when the stereo branch trains it.
        dl_r, dr_r = depth.disp_left[r], depth.disp_right[r]
        hw_r = tuple(dl_r.shape[-2:])
        sm = smoothness(dl_r, image_at("tgt", hw_r), cfg.smooth_order, cfg.smooth_edge_aware, cfg.smooth_normalize)
        if cfg.use_stereo:
            sm = sm + smoothness(dr_r, image_at("right", hw_r), cfg.smooth_order, cfg.smooth_edge_aware,
                                 cfg.smooth_normalize)
        terms["smooth"] = terms["smooth"] + sm
        weighted_smooth = weighted_smooth + (cfg.lambda_s if cfg.smooth_scale_rule == "constant" else cfg.lambda_s / 2 ** r) * sm
    terms["syth"] = synthesis(terms["vs"], terms["ap"], terms["lr"], cfg.lambda_a, cfg.lambda_c)
    terms["total"] = terms["syth"] + weighted_smooth + cfg.lambda_e * terms["reg"]
    if hint is not None:
        terms["total"] = terms["total"] + cfg.hint_weight * terms["hint"]
    return terms
