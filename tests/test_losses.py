"""Tests for vdepth.losses (eq. 2, 3, 7-11), grouped by term, then the composer total().

Oracles: an exact integer stereo shift (eq. 2 vanishes; the border columns follow the documented
border padding), constant left/right disparities (eq. 3: ``2 |a - b|``), identity warps (eq. 7),
closed forms for L_reg, the smoothness of a slanted plane and of a step at an image edge (eq. 10),
the weighted sum of eq. 8 and 11, and a "consensus" check on the procedural world's exact depth and
poses: the single left disparity drives both the stereo and the temporal warp. gradcheck in float64.
Images are 64 x 192 or smaller so the file runs in seconds.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vdepth import geometry
from vdepth.losses import (LossConfig, lr_consistency, mask_regularization, photometric_error, smoothness, ssim,
                           stereo_appearance, synthesis, temporal_min_photometric, temporal_photometric, total)
from vdepth.nets import DepthOutput, PoseMaskOutput
from vdepth.warp import inverse_warp

TERMS = {"vs", "ap", "lr", "smooth", "reg", "syth", "total"}


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small tensors: intra-op threads only spin on a loaded 2-core machine. Restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def rand(*shape, dtype=torch.float64, seed=0, low=0.0, high=1.0):
    gen = torch.Generator().manual_seed(seed)
    return (low + (high - low) * torch.rand(*shape, generator=gen, dtype=torch.float64)).to(dtype)


def stereo_pair(B, H, W, d, dtype=torch.float64, margins=True, seed=0):
    """``right(x) = left(x + d)`` for an integer ``d``, so ``left(x) = right(x - d)``.

    Cut from one texture of width ``W + d``. With ``margins`` the texture is constant on columns
    ``[0, d]`` and ``[W - 1, W - 1 + d]``, so that even the border columns (where the warps repeat
    the edge pixel) are reconstructed exactly.
    """
    tex = rand(B, 3, H, W + d, dtype=dtype, seed=seed)
    if margins:
        tex[..., : d + 1] = tex[..., :1]
        tex[..., W - 1:] = tex[..., W - 1: W]
    return tex[..., :W].contiguous(), tex[..., d: d + W].contiguous()


def const(B, H, W, value, dtype=torch.float64):
    return torch.full((B, 1, H, W), float(value), dtype=dtype)


# ================================================================================================
# ssim and the photometric error


def test_ssim_of_an_image_with_itself_is_one():
    img = rand(2, 3, 16, 20)
    torch.testing.assert_close(ssim(img, img), torch.ones_like(img))


def test_ssim_drops_for_different_images():
    a, b = rand(2, 3, 16, 20, seed=1), rand(2, 3, 16, 20, seed=2)
    s = ssim(a, b)
    assert s.shape == a.shape and s.mean() < 0.5 and (s <= 1 + 1e-9).all() and (s >= -1 - 1e-9).all()



def test_ssim_is_the_3x3_window_statistics_of_its_definition():
    """The separable box filter gives the window means of ``avg_pool2d`` (the textbook form, in
    float64 here), so SSIM and its gradient are those of the definition."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2

    def textbook(x, y):
        px, py = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
        pool = lambda t: F.avg_pool2d(t, 3, 1)
        mu_x, mu_y = pool(px), pool(py)
        var_x, var_y, cov = pool(px * px) - mu_x ** 2, pool(py * py) - mu_y ** 2, pool(px * py) - mu_x * mu_y
        return ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))

    a, b = rand(2, 3, 13, 17, seed=3), rand(2, 3, 13, 17, seed=4)
    torch.testing.assert_close(ssim(a, b), textbook(a, b), rtol=1e-10, atol=1e-12)
    weights = rand(2, 3, 13, 17, seed=5)  # a gradient that weighs every pixel differently
    grads = []
    for f in (ssim, textbook):
        x = a.clone().requires_grad_()
        (f(x, b) * weights).sum().backward()
        grads.append(x.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-11)

def test_photometric_error_is_channel_mean_l1_by_default():
    a, b = rand(2, 3, 8, 10, seed=1), rand(2, 3, 8, 10, seed=2)
    torch.testing.assert_close(photometric_error(a, b), (a - b).abs().mean(dim=1, keepdim=True))


# ================================================================================================
# eq. 2: stereo appearance


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
@pytest.mark.parametrize("d", [1, 3])
def test_stereo_appearance_vanishes_for_an_exact_integer_shift(d, dtype, tol):
    B, H, W = 2, 8, 24
    left, right = stereo_pair(B, H, W, d, dtype)
    assert stereo_appearance(left, right, const(B, H, W, d, dtype), const(B, H, W, d, dtype)).item() < tol
    for wrong in (d - 1, d + 1, 0.5 * d):
        loss = stereo_appearance(left, right, const(B, H, W, wrong, dtype), const(B, H, W, wrong, dtype))
        assert loss.item() > 0.1, f"disparity {wrong} instead of {d}: loss {loss.item():.3g}"


@pytest.mark.parametrize("d", [1, 3])
def test_stereo_appearance_interior_is_exact_and_border_repeats_the_edge(d):
    """Random texture: the interior is reconstructed exactly; the ``d`` border columns of each view
    are compared with the repeated edge pixel (border padding, not masked), a closed form."""
    B, H, W = 2, 8, 24
    left, right = stereo_pair(B, H, W, d, margins=False)
    # Left from right samples right at x - d: columns x < d see right(0).
    err_l = torch.zeros(B, 1, H, W, dtype=left.dtype)
    err_l[..., :d] = (left[..., :d] - right[..., :1]).abs().mean(dim=1, keepdim=True)
    # Right from left samples left at x + d: columns x > W - 1 - d see left(W - 1).
    err_r = torch.zeros(B, 1, H, W, dtype=left.dtype)
    err_r[..., W - d:] = (right[..., W - d:] - left[..., W - 1:]).abs().mean(dim=1, keepdim=True)
    loss = stereo_appearance(left, right, const(B, H, W, d), const(B, H, W, d))
    torch.testing.assert_close(loss, err_l.mean() + err_r.mean())
    wrong = stereo_appearance(left, right, const(B, H, W, d + 1), const(B, H, W, d + 1))
    assert wrong > 5 * loss


def test_stereo_appearance_left_and_right_terms_use_their_own_disparity():
    """A wrong right disparity spoils only the right term: the loss rises but stays below a wrong left+right."""
    B, H, W, d = 1, 8, 24, 2
    left, right = stereo_pair(B, H, W, d)
    good = const(B, H, W, d)
    only_right_wrong = stereo_appearance(left, right, good, const(B, H, W, d + 2))
    both_wrong = stereo_appearance(left, right, const(B, H, W, d + 2), const(B, H, W, d + 2))
    assert 0.1 < only_right_wrong < both_wrong


def test_stereo_appearance_ssim_variant():
    B, H, W, d = 2, 8, 24, 2
    left, right = stereo_pair(B, H, W, d)
    good = stereo_appearance(left, right, const(B, H, W, d), const(B, H, W, d), ssim_weight=0.85)
    bad = stereo_appearance(left, right, const(B, H, W, d + 1), const(B, H, W, d + 1), ssim_weight=0.85)
    assert good.item() < 1e-7 and bad.item() > 0.1
    # Differs from plain L1 for a wrong disparity (SSIM is actually mixed in).
    l1 = stereo_appearance(left, right, const(B, H, W, d + 1), const(B, H, W, d + 1))
    assert abs(bad.item() - l1.item()) > 1e-3


def test_stereo_appearance_shape_errors():
    left = rand(2, 3, 8, 12)
    with pytest.raises(ValueError, match="right"):
        stereo_appearance(left, rand(2, 3, 8, 10), const(2, 8, 12, 1), const(2, 8, 12, 1))
    with pytest.raises(ValueError, match="left"):
        stereo_appearance(rand(2, 1, 8, 12), rand(2, 1, 8, 12), const(2, 8, 12, 1), const(2, 8, 12, 1))


# ================================================================================================
# eq. 3: left-right consistency


def test_lr_consistency_zero_for_equal_constant_disparities():
    d = const(2, 6, 10, 2.5)
    assert lr_consistency(d, d.clone()).item() == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("a,b", [(2.0, 3.0), (1.0, 0.25), (0.0, 1.5)])
def test_lr_consistency_of_different_constants_is_twice_their_difference(a, b):
    assert lr_consistency(const(2, 6, 10, a), const(2, 6, 10, b)).item() == pytest.approx(2 * abs(a - b))


def test_lr_consistency_closed_form_for_a_ramp_against_a_constant():
    """One map constant ``a`` (integer), the other a ramp ``c + k x``; the sampling directions show
    in the value: ``d̂_l(x) = d_r(x - d_l)``, ``d̂_r(x) = d_l(x + d_r)``, the edge repeated outside."""
    B, H, W, a, c, k = 2, 3, 12, 2, 1.0, 0.1
    x = torch.arange(W, dtype=torch.float64)
    ramp = (c + k * x).expand(B, 1, H, W).clone()
    # d_l = a, d_r = ramp: d̂_l = ramp(x - a), d̂_r = a.
    right_on_left = c + k * (x - a).clamp(min=0)
    expected = (a - right_on_left).abs().mean() + (c + k * x - a).abs().mean()
    assert lr_consistency(const(B, H, W, a), ramp).item() == pytest.approx(expected.item())
    # d_l = ramp, d_r = a: d̂_l = a, d̂_r = ramp(x + a).
    left_on_right = c + k * (x + a).clamp(max=W - 1)
    expected = (c + k * x - a).abs().mean() + (a - left_on_right).abs().mean()
    assert lr_consistency(ramp, const(B, H, W, a)).item() == pytest.approx(expected.item())


def test_lr_consistency_positive_for_inconsistent_maps():
    dl, dr = rand(2, 1, 6, 10, seed=1, low=0.5, high=2.0), rand(2, 1, 6, 10, seed=2, low=0.5, high=2.0)
    assert lr_consistency(dl, dr) > 0.1


def test_lr_consistency_shape_errors():
    with pytest.raises(ValueError, match="disp_right_px"):
        lr_consistency(const(2, 6, 10, 1), const(2, 6, 9, 1))
    with pytest.raises(ValueError, match="disp_left_px"):
        lr_consistency(torch.ones(2, 2, 6, 10), torch.ones(2, 2, 6, 10))


# ================================================================================================
# eq. 7, 9: temporal photometric error


def make_K(B, H, W, dtype=torch.float64):
    K = torch.tensor([[0.6 * W, 0.0, 0.5 * (W - 1)], [0.0, 0.6 * W, 0.5 * (H - 1)], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def test_temporal_photometric_identity_warp_is_zero():
    B, H, W = 2, 8, 12
    tgt = rand(B, 3, H, W)
    depth = rand(B, 1, H, W, low=2.0, high=30.0, seed=3)
    identity = torch.eye(4, dtype=tgt.dtype).expand(B, 4, 4)
    warped = [inverse_warp(tgt, depth, identity, make_K(B, H, W))[0] for _ in range(2)]
    assert temporal_photometric(tgt, warped).item() < 1e-9
    assert temporal_photometric(tgt, warped, ssim_weight=0.85).item() < 1e-9


def test_temporal_photometric_mask_of_zeros_is_zero():
    B, H, W = 2, 8, 12
    tgt, a, b = rand(B, 3, H, W, seed=1), rand(B, 3, H, W, seed=2), rand(B, 3, H, W, seed=3)
    assert temporal_photometric(tgt, [a, b], mask=torch.zeros(B, 2, H, W, dtype=tgt.dtype)).item() == 0.0


def test_temporal_photometric_sums_over_sources_closed_form():
    B, H, W = 2, 8, 12
    tgt, a, b = rand(B, 3, H, W, seed=1), rand(B, 3, H, W, seed=2), rand(B, 3, H, W, seed=3)
    la, lb = temporal_photometric(tgt, [a]), temporal_photometric(tgt, [b])
    torch.testing.assert_close(la, (tgt - a).abs().mean())
    torch.testing.assert_close(temporal_photometric(tgt, [a, b]), la + lb)
    # Eq. 9: the mask weights each source's per-pixel error.
    mask = rand(B, 2, H, W, seed=4)
    expected = sum((m * (tgt - w).abs().mean(dim=1, keepdim=True)).mean()
                   for m, w in zip(mask.split(1, dim=1), (a, b)))
    torch.testing.assert_close(temporal_photometric(tgt, [a, b], mask=mask), expected)
    # valid restricts each source to its own pixels.
    valid = [(rand(B, 1, H, W, seed=5) > 0.5).double(), torch.ones(B, 1, H, W, dtype=tgt.dtype)]
    expected = (valid[0] * (tgt - a).abs().mean(dim=1, keepdim=True)).mean() + lb
    torch.testing.assert_close(temporal_photometric(tgt, [a, b], valid=valid), expected)


def test_temporal_photometric_mask_shape_error():
    tgt = rand(2, 3, 8, 12)
    with pytest.raises(ValueError, match="mask"):
        temporal_photometric(tgt, [tgt, tgt], mask=torch.ones(2, 1, 8, 12, dtype=tgt.dtype))


# ================================================================================================
# L_reg


def test_mask_regularization_closed_form():
    assert mask_regularization(torch.ones(2, 2, 4, 6)).item() == pytest.approx(0.0, abs=1e-12)
    for m in (0.9, 0.5, 0.1):
        assert mask_regularization(torch.full((2, 2, 4, 6), m, dtype=torch.float64)).item() == pytest.approx(-math.log(m))
    masks = rand(2, 2, 4, 6, low=0.05, high=1.0)
    torch.testing.assert_close(mask_regularization(masks), -torch.log(masks).mean())


def test_mask_regularization_grows_as_masks_shrink():
    masks = rand(2, 2, 4, 6, low=0.2, high=1.0)
    values = [mask_regularization(masks * s).item() for s in (1.0, 0.5, 0.1, 0.01)]
    assert all(a < b for a, b in zip(values, values[1:]))
    assert math.isfinite(mask_regularization(torch.zeros(1, 1, 2, 2)).item())


# ================================================================================================
# eq. 10: smoothness


def plane(B, H, W, a=1.0, bx=0.1, by=0.05, dtype=torch.float64):
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    return (a + bx * u + by * v).expand(B, 1, H, W).clone()


@pytest.mark.parametrize("edge_aware", [True, False])
@pytest.mark.parametrize("normalize", [True, False])
def test_second_order_is_zero_on_a_slanted_plane_where_first_order_is_not(edge_aware, normalize):
    img = rand(2, 3, 10, 14)
    d = plane(2, 10, 14)
    assert smoothness(d, img, order=2, edge_aware=edge_aware, normalize=normalize).item() < 1e-10
    assert smoothness(d, img, order=1, edge_aware=edge_aware, normalize=normalize).item() > 1e-3


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("edge_aware", [True, False])
@pytest.mark.parametrize("normalize", [True, False])
def test_smoothness_is_zero_on_a_constant(order, edge_aware, normalize):
    assert smoothness(const(2, 10, 14, 3.0), rand(2, 3, 10, 14), order, edge_aware, normalize).item() < 1e-12


def test_first_order_plain_smoothness_closed_form():
    d = plane(2, 10, 14, a=1.0, bx=0.1, by=0.05)
    flat = torch.full((2, 3, 10, 14), 0.5, dtype=torch.float64)
    assert smoothness(d, flat, order=1, edge_aware=False, normalize=False).item() == pytest.approx(0.15)
    # A flat image gives edge weights e^0 = 1: the same value edge-aware.
    assert smoothness(d, flat, order=1, edge_aware=True, normalize=False).item() == pytest.approx(0.15)
    # normalize divides by the per-image mean disparity first.
    assert smoothness(d, flat, order=1, edge_aware=False, normalize=True).item() == pytest.approx(0.15 / d.mean().item())


def step_at_image_edge(B=2, H=10, W=14, k=7, jump=2.0):
    """Disparity stepping by ``jump`` between columns k-1 and k; image stepping 0 -> 1 at the same place."""
    d = torch.ones(B, 1, H, W, dtype=torch.float64)
    d[..., k:] += jump
    img = torch.zeros(B, 3, H, W, dtype=torch.float64)
    img[..., k:] = 1.0
    return d, img


def test_edge_aware_first_order_closed_form_at_an_image_edge():
    d, img = step_at_image_edge(W=14, jump=2.0)
    plain = smoothness(d, img, order=1, edge_aware=False, normalize=False).item()
    aware = smoothness(d, img, order=1, edge_aware=True, normalize=False).item()
    assert plain == pytest.approx(2.0 / 13)  # one of 13 horizontal differences per row is the jump
    assert aware == pytest.approx(2.0 * math.exp(-1.0) / 13)  # weighted by e^{-|I_x|} = e^{-1}


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("normalize", [True, False])
def test_edge_aware_weights_reduce_the_penalty_at_a_strong_image_edge(order, normalize):
    d, img = step_at_image_edge()
    plain = smoothness(d, img, order=order, edge_aware=False, normalize=normalize)
    aware = smoothness(d, img, order=order, edge_aware=True, normalize=normalize)
    assert aware < 0.9 * plain
    # Without an image edge there, edge awareness changes nothing.
    flat = torch.full_like(img, 0.3)
    torch.testing.assert_close(smoothness(d, flat, order=order, edge_aware=True, normalize=normalize), plain)


@pytest.mark.parametrize("order", [1, 2])
def test_normalize_makes_smoothness_invariant_to_disparity_scale(order):
    d, img = rand(2, 1, 10, 14, low=0.5, high=2.0), rand(2, 3, 10, 14, seed=1)
    base = smoothness(d, img, order=order, normalize=True)
    torch.testing.assert_close(smoothness(5.0 * d, img, order=order, normalize=True), base, rtol=1e-5, atol=1e-7)
    # Per image: scaling one item of the batch only changes nothing either.
    scaled = d.clone()
    scaled[1] *= 0.1
    torch.testing.assert_close(smoothness(scaled, img, order=order, normalize=True), base, rtol=1e-5, atol=1e-7)
    raw = smoothness(d, img, order=order, normalize=False)
    torch.testing.assert_close(smoothness(5.0 * d, img, order=order, normalize=False), 5.0 * raw)


def test_smoothness_rejects_bad_order_and_shapes():
    d, img = rand(2, 1, 10, 14), rand(2, 3, 10, 14)
    with pytest.raises(ValueError, match="order"):
        smoothness(d, img, order=3)
    with pytest.raises(ValueError, match="img"):
        smoothness(d, rand(2, 3, 10, 12))
    with pytest.raises(ValueError, match="disp"):
        smoothness(rand(2, 2, 10, 14), img)


# ================================================================================================
# eq. 8


def test_synthesis_is_the_weighted_sum():
    vs, ap, lr = torch.tensor(0.3), torch.tensor(0.7), torch.tensor(1.1)
    assert synthesis(vs, ap, lr, 0.5, 0.25).item() == pytest.approx(0.3 + 0.5 * 0.7 + 0.25 * 1.1)
    assert synthesis(vs, ap, lr, 0.0, 0.0).item() == pytest.approx(0.3)


# ================================================================================================
# gradcheck (float64; inputs away from L1 ties and from integer sampling positions)


def test_gradcheck_smoothness():
    d = rand(1, 1, 5, 7, low=0.5, high=2.0).requires_grad_()
    img = rand(1, 3, 5, 7, seed=1).requires_grad_()
    for order in (1, 2):
        for normalize in (True, False):
            assert torch.autograd.gradcheck(lambda a, b: smoothness(a, b, order, True, normalize), (d, img))
        assert torch.autograd.gradcheck(lambda a: smoothness(a, img.detach(), order, False), (d,))


def test_gradcheck_lr_consistency():
    dl = rand(1, 1, 4, 9, low=0.55, high=1.45, seed=1).requires_grad_()
    dr = rand(1, 1, 4, 9, low=1.55, high=2.45, seed=2).requires_grad_()
    assert torch.autograd.gradcheck(lr_consistency, (dl, dr))


@pytest.mark.parametrize("ssim_weight", [0.0, 0.85])
def test_gradcheck_stereo_appearance(ssim_weight):
    left = rand(1, 3, 4, 9, seed=1).requires_grad_()
    right = rand(1, 3, 4, 9, seed=2).requires_grad_()
    dl = rand(1, 1, 4, 9, low=0.55, high=1.45, seed=3).requires_grad_()
    dr = rand(1, 1, 4, 9, low=0.55, high=1.45, seed=4).requires_grad_()
    assert torch.autograd.gradcheck(lambda *a: stereo_appearance(*a, ssim_weight=ssim_weight), (left, right, dl, dr))


# ================================================================================================
# eq. 11: total()


def make_inputs(B=2, H=32, W=64, with_masks=True, seed=0, requires_grad=False):
    """A random batch, 4-scale disparities (fractions of width), small poses and masks."""
    gen = torch.Generator().manual_seed(seed)

    def r(*shape, low=0.0, high=1.0):
        return low + (high - low) * torch.rand(*shape, generator=gen)

    batch = {"tgt": r(B, 3, H, W), "srcs": r(B, 2, 3, H, W), "right": r(B, 3, H, W),
             "K": torch.tensor([[0.6 * W, 0, 0.5 * W], [0, 0.6 * W, 0.5 * H], [0, 0, 1.0]]).expand(B, 3, 3).clone(),
             "baseline": torch.full((B,), 0.54)}
    sizes = [(H // 2 ** i, W // 2 ** i) for i in range(4)]
    dl = [r(B, 1, h, w, low=0.01, high=0.1).requires_grad_(requires_grad) for h, w in sizes]
    dr = [r(B, 1, h, w, low=0.01, high=0.1).requires_grad_(requires_grad) for h, w in sizes]
    pose = (0.02 * (r(B, 2, 6) - 0.5)).requires_grad_(requires_grad)
    masks = [r(B, 2, h, w, low=0.3, high=0.95).requires_grad_(requires_grad) for h, w in sizes] if with_masks else None
    return batch, DepthOutput(dl, dr), PoseMaskOutput(pose, masks)


def smoothness_per_scale(depth, batch, cfg, with_right=True):
    """Unweighted smoothness of each scale (edge_aware=False: the image resizing does not matter)."""
    assert not cfg.smooth_edge_aware
    out = []
    for dl, dr in zip(depth.disp_left, depth.disp_right):
        img = batch["tgt"][..., : dl.shape[-2], : dl.shape[-1]]  # any image of the right size
        s = smoothness(dl, img, cfg.smooth_order, False, cfg.smooth_normalize)
        if with_right:
            s = s + smoothness(dr, img, cfg.smooth_order, False, cfg.smooth_normalize)
        out.append(s)
    return out


@pytest.mark.parametrize("scale_mode", ["upsample", "downscale"])
def test_total_returns_every_named_term(scale_mode):
    batch, depth, pose = make_inputs(requires_grad=True)
    cfg = LossConfig(scale_mode=scale_mode)
    terms = total(batch, depth, pose, cfg)
    assert set(terms) == TERMS
    for name, value in terms.items():
        assert value.dim() == 0 and torch.isfinite(value), name
    for name in ("vs", "ap", "lr", "smooth", "reg"):
        assert terms[name] > 0, name
    torch.testing.assert_close(terms["syth"], synthesis(terms["vs"], terms["ap"], terms["lr"], cfg.lambda_a, cfg.lambda_c))
    torch.testing.assert_close(terms["total"], terms["syth"] + cfg.lambda_s * terms["smooth"] + cfg.lambda_e * terms["reg"])
    terms["total"].backward()
    for t in depth.disp_left + depth.disp_right + pose.masks + [pose.pose]:
        assert t.grad is not None and t.grad.abs().sum() > 0


def test_total_reg_is_the_sum_over_scales_of_mask_regularization():
    batch, depth, pose = make_inputs()
    terms = total(batch, depth, pose, LossConfig())
    torch.testing.assert_close(terms["reg"], sum(-torch.log(m).mean() for m in pose.masks))


def test_mask_regularization_sum_over_sources_is_n_sources_times_the_mean():
    for S in (1, 2, 3):
        masks = rand(2, S, 4, 6, low=0.05, high=1.0)
        summed = mask_regularization(masks, sources="sum")
        torch.testing.assert_close(summed, sum(-torch.log(masks[:, s]).mean() for s in range(S)))  # eq. 9/11: sum over s
        torch.testing.assert_close(summed, S * mask_regularization(masks))
    with pytest.raises(ValueError, match="sources"):
        mask_regularization(masks, sources="total")


def test_total_mask_reg_sources_sum_scales_reg_by_the_number_of_sources():
    """mask_reg_sources="sum" (eq. 9/11 as written): L_reg is S = 2 times the default's, nothing else moves,
    so the paper's lambda_e with "sum" is the library's S x lambda_e with "mean"."""
    batch, depth, pose = make_inputs()
    S = batch["srcs"].shape[1]
    mean = total(batch, depth, pose, LossConfig())
    summed = total(batch, depth, pose, LossConfig(mask_reg_sources="sum"))
    assert LossConfig().mask_reg_sources == "mean"
    torch.testing.assert_close(summed["reg"], S * mean["reg"])
    assert summed["reg"] > mean["reg"] > 0
    for k in ("vs", "ap", "lr", "smooth", "syth"):
        torch.testing.assert_close(summed[k], mean[k])
    lambda_e = LossConfig().lambda_e
    torch.testing.assert_close(summed["total"], mean["total"] + lambda_e * (S - 1) * mean["reg"])
    library = total(batch, depth, pose, LossConfig(lambda_e=S * lambda_e))
    torch.testing.assert_close(summed["total"], library["total"])


def test_mask_reg_sources_rejects_other_values():
    with pytest.raises(ValueError, match=r"LossConfig.mask_reg_sources: expected 'mean' or 'sum', got 'avg'"):
        LossConfig(mask_reg_sources="avg")
    from vdepth.config import ConfigError, load_config
    with pytest.raises(ConfigError, match=r"\[loss\].*mask_reg_sources.*'mean' or 'sum'"):
        load_config(None, ["loss.mask_reg_sources=pixels"])


def test_total_temporal_off_needs_no_pose_and_gives_zero_vs():
    batch, depth, _ = make_inputs()
    terms = total(batch, depth, None, LossConfig(use_temporal=False))
    assert terms["vs"].item() == 0.0 and terms["reg"].item() == 0.0
    assert terms["ap"] > 0 and terms["lr"] > 0


def test_total_temporal_on_without_pose_raises():
    batch, depth, _ = make_inputs()
    with pytest.raises(ValueError, match="pose"):
        total(batch, depth, None, LossConfig())


def test_total_stereo_off_gives_zero_ap_and_lr_and_left_smoothness_only():
    batch, depth, pose = make_inputs()
    cfg = LossConfig(use_stereo=False, smooth_edge_aware=False)
    terms = total(batch, depth, pose, cfg)
    assert terms["ap"].item() == 0.0 and terms["lr"].item() == 0.0 and terms["vs"] > 0
    torch.testing.assert_close(terms["smooth"], sum(smoothness_per_scale(depth, batch, cfg, with_right=False)))


def test_total_mask_off_gives_zero_reg_and_unmasked_vs():
    batch, depth, pose = make_inputs()
    off = total(batch, depth, pose, LossConfig(use_mask=False))
    assert off["reg"].item() == 0.0
    ones = PoseMaskOutput(pose.pose, [torch.ones_like(m) for m in pose.masks])
    on_with_ones = total(batch, depth, ones, LossConfig(use_mask=True))
    torch.testing.assert_close(off["vs"], on_with_ones["vs"])
    assert on_with_ones["reg"].item() == pytest.approx(0.0, abs=1e-6)
    # Masks below one lower the masked error (eq. 9) and cost L_reg.
    masked = total(batch, depth, pose, LossConfig(use_mask=True))
    assert masked["vs"] < off["vs"] and masked["reg"] > 0
    # A pose network without a mask head: no reg either.
    no_head = total(batch, depth, PoseMaskOutput(pose.pose, None), LossConfig(use_mask=True))
    assert no_head["reg"].item() == 0.0
    torch.testing.assert_close(no_head["vs"], off["vs"])


@pytest.mark.parametrize("rule", ["constant", "inverse"])
@pytest.mark.parametrize("use_stereo", [True, False])
def test_total_smoothness_scale_rule(rule, use_stereo):
    """``"inverse"`` weights scale r by lambda_s / 2^r, ``"constant"`` by lambda_s (sec. III-C vs IV-A)."""
    batch, depth, pose = make_inputs()
    cfg = LossConfig(smooth_scale_rule=rule, smooth_edge_aware=False, lambda_s=0.3, use_stereo=use_stereo)
    terms = total(batch, depth, pose, cfg)
    per_scale = smoothness_per_scale(depth, batch, cfg, with_right=use_stereo)
    weights = [cfg.lambda_s / 2 ** r if rule == "inverse" else cfg.lambda_s for r in range(4)]
    expected = sum(w * s for w, s in zip(weights, per_scale))
    torch.testing.assert_close(terms["total"] - terms["syth"] - cfg.lambda_e * terms["reg"], expected,
                               rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(terms["smooth"], sum(per_scale), rtol=1e-5, atol=1e-6)


def test_total_scale_modes_agree_at_full_resolution_and_differ_below():
    batch, depth, pose = make_inputs()
    up = total(batch, depth, pose, LossConfig(scale_mode="upsample"))
    down = total(batch, depth, pose, LossConfig(scale_mode="downscale"))
    assert torch.isfinite(up["total"]) and torch.isfinite(down["total"])
    assert abs(up["ap"].item() - down["ap"].item()) > 1e-4  # the setting does something
    only_full = DepthOutput(depth.disp_left[:1], depth.disp_right[:1])
    one_mask = PoseMaskOutput(pose.pose, pose.masks[:1])
    a = total(batch, only_full, one_mask, LossConfig(scale_mode="upsample"))
    b = total(batch, only_full, one_mask, LossConfig(scale_mode="downscale"))
    for name in ("vs", "ap", "lr"):
        torch.testing.assert_close(a[name], b[name])


def test_total_rejects_bad_smooth_order():
    batch, depth, pose = make_inputs()
    with pytest.raises(ValueError, match="order"):
        total(batch, depth, pose, LossConfig(smooth_order=3))


@pytest.mark.parametrize("kwargs,field", [
    ({"smooth_scale_rule": "linear"}, "smooth_scale_rule"),
    ({"scale_mode": "bilinear"}, "scale_mode"),
    ({"use_temporal": False, "use_stereo": False}, "use_temporal"),
])
def test_loss_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        LossConfig(**kwargs)


# ================================================================================================
# Disparity consensus on the procedural world (exact depth, poses and images)

CH, CW = 64, 192


@pytest.fixture(scope="module")
def snippet():
    """Left t-1, t, t+1, right t, exact disparities (fractions of width) and true poses T_src_tgt."""
    from vdepth.synthetic import render_sequence

    seq = render_sequence(n_frames=12, height=CH, width=CW, seed=0, frames=[4, 5, 6])

    def img(a):
        return torch.from_numpy(np.ascontiguousarray(a)).float().permute(2, 0, 1)

    f, b = float(seq.K[0, 0]), float(seq.baseline_m)
    batch = {"tgt": img(seq.image_02[1])[None], "srcs": torch.stack([img(seq.image_02[0]), img(seq.image_02[2])])[None],
             "right": img(seq.image_03[1])[None], "K": torch.from_numpy(seq.K).float()[None],
             "baseline": torch.tensor([b])}
    # Eq. 1 as a fraction of the width: d / W = f b / (z W).
    disp_l = f * b / (torch.from_numpy(seq.depth_02[1]).float()[None, None] * CW)
    disp_r = f * b / (torch.from_numpy(seq.depth_03[1]).float()[None, None] * CW)
    T = np.stack([seq.T_src_tgt(0, 1), seq.T_src_tgt(2, 1)])
    pose = geometry.mat2pose_vec(torch.from_numpy(T)).float()[None]  # 1 x 2 x 6
    return batch, disp_l, disp_r, pose


def pyramid(d):
    H, W = d.shape[-2:]
    return [d] + [F.interpolate(d, size=(H // 2 ** i, W // 2 ** i), mode="area") for i in range(1, 4)]


def consensus_terms(snippet, disp_l, disp_r, pose=None, scale_mode="upsample"):
    batch, _, _, true_pose = snippet
    pose = true_pose if pose is None else pose
    depth = DepthOutput(pyramid(disp_l), pyramid(disp_r))
    return total(batch, depth, PoseMaskOutput(pose, None), LossConfig(use_mask=False, scale_mode=scale_mode))


@pytest.mark.parametrize("scale_mode,vs_factor,ap_factor", [("upsample", 0.6, 0.5), ("downscale", 0.85, 0.6)])
def test_exact_disparity_and_pose_beat_a_wrong_constant_disparity(snippet, scale_mode, vs_factor, ap_factor):
    """Measured (64 x 192, 4 scales summed, upsample): exact vs 0.13, ap 0.12; the median constant
    disparity vs 0.28, ap 0.38. In "downscale" mode the coarse scales compare bilinearly downscaled
    images, which alias, so the margin is smaller (exact vs 0.22 against 0.27-0.33)."""
    _, disp_l, disp_r, _ = snippet
    good = consensus_terms(snippet, disp_l, disp_r, scale_mode=scale_mode)
    for value in (0.005, float(disp_l.median()), 0.1):
        c = torch.full_like(disp_l, value)
        bad = consensus_terms(snippet, c, c, scale_mode=scale_mode)
        assert good["vs"] < vs_factor * bad["vs"], f"vs: exact {good['vs'].item():.4f} vs constant {value}: {bad['vs'].item():.4f}"
        assert good["ap"] < ap_factor * bad["ap"], f"ap: exact {good['ap'].item():.4f} vs constant {value}: {bad['ap'].item():.4f}"


def test_the_left_disparity_drives_both_warps(snippet):
    """Disparity consensus: vs depends on the left disparity only (through z = f b / d), and the
    same left disparity drives the stereo warp of eq. 2; the right disparity does not enter vs."""
    _, disp_l, disp_r, pose = snippet
    wrong = torch.full_like(disp_l, float(disp_l.median()))
    exact = consensus_terms(snippet, disp_l, disp_r)
    wrong_left = consensus_terms(snippet, wrong, disp_r)
    wrong_right = consensus_terms(snippet, disp_l, wrong)
    assert wrong_left["vs"] > 1.5 * exact["vs"] and wrong_left["ap"] > 1.5 * exact["ap"]
    torch.testing.assert_close(wrong_right["vs"], exact["vs"])  # the right disparity is not in eq. 7
    assert wrong_right["ap"] > exact["ap"]
    # With the exact disparity, a wrong (zero) motion spoils vs but not the stereo terms.
    no_motion = consensus_terms(snippet, disp_l, disp_r, pose=torch.zeros_like(pose))
    assert no_motion["vs"] > 2 * exact["vs"]
    torch.testing.assert_close(no_motion["ap"], exact["ap"])


@pytest.mark.parametrize("scale_mode", ["upsample", "downscale"])
def test_total_lr_units_width_divides_each_scale_by_its_width(scale_mode):
    """lr_units="width" (default) is eq. 3 on width fractions: each scale's pixel term over its width."""
    batch, depth, pose = make_inputs()
    W = batch["tgt"].shape[-1]
    px = total(batch, depth, pose, LossConfig(scale_mode=scale_mode, lr_units="pixels"))["lr"]
    frac = total(batch, depth, pose, LossConfig(scale_mode=scale_mode))["lr"]
    expected = 0.0
    for dl, dr in zip(depth.disp_left, depth.disp_right):
        if scale_mode == "upsample":
            dl, dr = (torch.nn.functional.interpolate(d, size=(batch["tgt"].shape[-2], W), mode="bilinear",
                                                      align_corners=False) for d in (dl, dr))
        w = dl.shape[-1]
        expected = expected + lr_consistency(dl * w, dr * w) / w
    torch.testing.assert_close(frac, expected)
    assert px > 10 * frac  # in pixels the same disagreement weighs w times more
    with pytest.raises(ValueError, match="lr_units"):
        LossConfig(lr_units="metres")


def test_temporal_min_photometric_scores_each_pixel_by_its_best_source():
    B, H, W = 2, 8, 12
    tgt, a, b = rand(B, 3, H, W, seed=1), rand(B, 3, H, W, seed=2), rand(B, 3, H, W, seed=3)
    e_a, e_b = (tgt - a).abs().mean(dim=1, keepdim=True), (tgt - b).abs().mean(dim=1, keepdim=True)
    torch.testing.assert_close(temporal_min_photometric(tgt, [a, b]), 2 * torch.minimum(e_a, e_b).mean())
    # Equal to eq. 7's sum when both sources have the same error, below it otherwise.
    torch.testing.assert_close(temporal_min_photometric(tgt, [a, a]), temporal_photometric(tgt, [a, a]))
    assert temporal_min_photometric(tgt, [a, b]) < temporal_photometric(tgt, [a, b])
    # Eq. 9: the chosen source's mask weights its error, and only it receives a gradient.
    mask = rand(B, 2, H, W, seed=4).requires_grad_()
    value = temporal_min_photometric(tgt, [a, b], mask=mask)
    chosen_a = (e_a < e_b).double()
    torch.testing.assert_close(value, 2 * (chosen_a * mask[:, :1] * e_a + (1 - chosen_a) * mask[:, 1:] * e_b).mean())
    value.backward()
    assert (mask.grad[:, :1][chosen_a == 0] == 0).all() and (mask.grad[:, 1:][chosen_a == 1] == 0).all()
    assert (mask.grad[:, :1][chosen_a == 1] > 0).all()


def test_temporal_min_photometric_automask_drops_what_the_unwarped_sources_explain():
    B, H, W = 2, 8, 12
    tgt, noise = rand(B, 3, H, W, seed=1), rand(B, 3, H, W, seed=2)
    # A still camera: the unwarped source is the target, so every pixel is left out.
    warped = 0.5 * tgt + 0.5 * noise
    assert temporal_min_photometric(tgt, [warped, warped], srcs=[tgt, tgt]).item() == 0.0
    # Only where an unwarped source matches better than both warped ones.
    src = tgt.clone()
    src[..., :, W // 2:] = noise[..., :, W // 2:]  # the right half moved, the left half did not
    left = torch.zeros(B, 1, H, W, dtype=tgt.dtype)
    left[..., :, : W // 2] = 1
    e = (tgt - warped).abs().mean(dim=1, keepdim=True)
    torch.testing.assert_close(temporal_min_photometric(tgt, [warped, warped], srcs=[src, src]), 2 * ((1 - left) * e).mean())
    # weight multiplies each pixel's score.
    torch.testing.assert_close(temporal_min_photometric(tgt, [warped, warped], srcs=[src, src], weight=1 - left),
                               2 * ((1 - left) * e).mean())
    with pytest.raises(ValueError, match="unwarped"):
        temporal_min_photometric(tgt, [warped, warped], srcs=[src])
    with pytest.raises(ValueError, match="temporal_reduce"):
        LossConfig(temporal_reduce="mean")


# ================================================================================================
# total() computes each term in fewer, larger calls: it must equal the term-by-term composition

def reference_total(batch, depth, pose, cfg):
    """eq. 11 written the straightforward way: one public function per term, one call per source and
    direction, images resized where they are used (what total() computed before its batched calls)."""
    from vdepth.losses import _resize, hint_loss, stereo_errors
    from vdepth.nets import disparity_to_depth_m

    tgt, right, K, srcs = batch["tgt"], batch["right"], batch["K"], batch["srcs"]
    baseline, tw = batch["baseline"].reshape(-1), batch.get("temporal_weight")
    B, _, H, W = tgt.shape
    z = tgt.new_zeros(())
    t = {k: z for k in ("vs", "ap", "lr", "smooth", "reg")}
    hint = batch.get("hint_disp") if cfg.use_stereo and cfg.hint_weight > 0 else None
    if hint is not None:
        t["hint"] = z
    wsm = z
    T = [geometry.pose_vec2mat(pose.pose[:, s]) for s in range(srcs.shape[1])] if cfg.use_temporal else None
    for r, (dl, dr) in enumerate(zip(depth.disp_left, depth.disp_right)):
        if cfg.scale_mode == "upsample":
            dl, dr, h, w, K_r, img_l, img_r, img_s = _resize(dl, (H, W)), _resize(dr, (H, W)), H, W, K, tgt, right, srcs
        else:
            h, w = dl.shape[-2:]
            K_r = geometry.scale_intrinsics(K, w / W, h / H)
            img_l, img_r = _resize(tgt, (h, w)), _resize(right, (h, w))
            img_s = _resize(srcs.flatten(0, 1), (h, w)).view(B, -1, 3, h, w)
        dl_px, dr_px = dl * w, dr * w
        if cfg.use_stereo:
            el, er = stereo_errors(img_l, img_r, dl_px, dr_px, cfg.ssim_weight, cfg.padding_mode)
            t["ap"] = t["ap"] + el.mean() + er.mean()
            lr = lr_consistency(dl_px, dr_px, cfg.padding_mode)
            t["lr"] = t["lr"] + (lr / w if cfg.lr_units == "width" else lr)
            if hint is not None:
                hr = hint if (h, w) == (H, W) else F.interpolate(hint, size=(h, w), mode="nearest")
                ex = batch.get("hint_exact")
                ex = ex if ex is None or (h, w) == (H, W) else F.interpolate(ex, size=(h, w), mode="nearest")
                t["hint"] = t["hint"] + hint_loss(img_l, img_r, dl_px, hr * w, K_r[:, 0, 0], baseline,
                                                  cfg.ssim_weight, cfg.padding_mode, ex)
        if cfg.use_temporal:
            depth_m = disparity_to_depth_m(dl, K_r[:, 0, 0], baseline)
            warped = [inverse_warp(img_s[:, s], depth_m, Ts, K_r, cfg.padding_mode)[0] for s, Ts in enumerate(T)]
            mask = None
            if cfg.use_mask and pose.masks is not None:
                mask = _resize(pose.masks[r], (h, w))
                t["reg"] = t["reg"] + mask_regularization(pose.masks[r], cfg.mask_reg_sources)
            tw_r = None if tw is None else _resize(tw, (h, w))
            unwarped = [img_s[:, s] for s in range(img_s.shape[1])]
            if cfg.temporal_reduce == "min":
                t["vs"] = t["vs"] + temporal_min_photometric(img_l, warped, mask, unwarped if cfg.automask else None,
                                                             cfg.ssim_weight, tw_r)
            else:
                keep = tw_r
                if cfg.automask:  # the auto-mask by hand: some warped source beats every unwarped one
                    e_w = torch.stack([photometric_error(img_l, x, cfg.ssim_weight) for x in warped]).amin(dim=0)
                    e_id = torch.stack([photometric_error(img_l, x, cfg.ssim_weight) for x in unwarped]).amin(dim=0)
                    moved = (e_w < e_id).to(img_l.dtype)
                    keep = moved if keep is None else keep * moved
                valid = None if keep is None else [keep] * len(warped)
                t["vs"] = t["vs"] + temporal_photometric(img_l, warped, mask, valid, cfg.ssim_weight)
        dl_r, dr_r = depth.disp_left[r], depth.disp_right[r]
        hw = tuple(dl_r.shape[-2:])
        sm = smoothness(dl_r, _resize(tgt, hw), cfg.smooth_order, cfg.smooth_edge_aware, cfg.smooth_normalize)
        if cfg.use_stereo:
            sm = sm + smoothness(dr_r, _resize(right, hw), cfg.smooth_order, cfg.smooth_edge_aware, cfg.smooth_normalize)
        t["smooth"] = t["smooth"] + sm
        wsm = wsm + (cfg.lambda_s if cfg.smooth_scale_rule == "constant" else cfg.lambda_s / 2 ** r) * sm
    t["syth"] = synthesis(t["vs"], t["ap"], t["lr"], cfg.lambda_a, cfg.lambda_c)
    t["total"] = t["syth"] + wsm + cfg.lambda_e * t["reg"]
    if hint is not None:
        t["total"] = t["total"] + cfg.hint_weight * t["hint"]
    return t


def _as_dtype(batch, depth, pose, dtype):
    b = {k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()}
    leaf = lambda x: x.detach().to(dtype).requires_grad_()  # noqa: E731
    d = DepthOutput([leaf(x) for x in depth.disp_left], [leaf(x) for x in depth.disp_right])
    p = PoseMaskOutput(leaf(pose.pose), None if pose.masks is None else [leaf(m) for m in pose.masks])
    return b, d, p


@pytest.mark.parametrize("overrides", [
    {}, {"scale_mode": "downscale"}, {"ssim_weight": 0.85, "hint_weight": 1.0},
    {"scale_mode": "downscale", "ssim_weight": 0.85, "hint_weight": 1.0, "padding_mode": "zeros", "lr_units": "pixels"},
    {"use_stereo": False}, {"use_temporal": False, "ssim_weight": 0.85}, {"use_mask": False, "smooth_order": 1},
    {"mask_reg_sources": "sum", "lambda_e": 0.1},
    {"temporal_reduce": "min"}, {"temporal_reduce": "min", "automask": True, "ssim_weight": 0.85, "scale_mode": "downscale"},
    {"automask": True}, {"temporal_reduce": "min", "use_mask": False},
])
def test_total_equals_the_term_by_term_composition(overrides):
    batch, depth, pose = make_inputs(B=2, H=24, W=40)
    gen = torch.Generator().manual_seed(7)
    batch["temporal_weight"] = (torch.rand(2, 1, 24, 40, generator=gen) > 0.2).float()
    batch["hint_disp"] = (0.02 + 0.05 * torch.rand(2, 1, 24, 40, generator=gen)) * (torch.rand(2, 1, 24, 40, generator=gen) > 0.3)
    batch["hint_exact"] = (torch.rand(2, 1, 24, 40, generator=gen) > 0.9).float()
    cfg = LossConfig(**overrides)
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        values, grads = [], []
        for fn in (total, reference_total):
            b, d, p = _as_dtype(batch, depth, pose, dtype)
            terms = fn(b, d, p, cfg)
            leaves = [*d.disp_left, *d.disp_right, p.pose, *(p.masks or [])]
            values.append({k: v.item() for k, v in terms.items()})
            grads.append(torch.autograd.grad(terms["total"], leaves, allow_unused=True))
        assert values[0].keys() == values[1].keys()
        for k in values[1]:
            assert values[0][k] == pytest.approx(values[1][k], rel=tol, abs=tol), (dtype, k)
        for g_fast, g_ref in zip(*grads):
            if g_ref is None:
                assert g_fast is None or not g_fast.any()
                continue
            assert torch.allclose(g_fast, g_ref, rtol=0, atol=tol * max(1.0, g_ref.abs().max().item())), dtype


def test_zoom_consistency_is_zero_for_views_that_agree_and_teaches_the_zoomed_view_only():
    """vdepth.losses.zoom_consistency: a zoomed disparity rescaled by W / w agrees (0); one blind to the zoom
    is off by log(W / w) everywhere; the gradient reaches the zoomed view, not the whole image's (detached)."""
    from vdepth.losses import zoom_consistency

    H, W, (y0, x0, h, w) = 16, 40, (2, 5, 13, 32)
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    full = (0.03 + 0.01 * torch.sin(xx / 6) * torch.cos(yy / 5)).expand(2, 1, H, W).clone().requires_grad_()
    window = full.detach()[..., y0:y0 + h, x0:x0 + w]
    agreeing = torch.nn.functional.interpolate(window, size=(H, W), mode="bilinear", align_corners=False) * (W / w)
    inner = zoom_consistency(full, agreeing, (y0, x0, h, w))
    assert float(inner) < 0.01  # resizing up and back down blurs a smooth field a little
    flat = torch.full((2, 1, H, W), 0.03, requires_grad=True)
    assert float(zoom_consistency(flat, flat.detach() * W / w, (y0, x0, h, w))) == pytest.approx(0.0, abs=1e-6)
    blind = flat.detach().clone().requires_grad_()
    loss = zoom_consistency(flat, blind, (y0, x0, h, w))
    assert loss.item() == pytest.approx(abs(math.log(w / W)), rel=1e-5)
    loss.backward()
    assert flat.grad is None and blind.grad is not None and blind.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="disp_zoomed"):
        zoom_consistency(flat, flat[..., :8], (y0, x0, h, w))
    # "mutual": the same value, and the gradient reaches both views, in opposite directions
    a, b = flat.detach().clone().requires_grad_(), flat.detach().clone().requires_grad_()
    mutual = zoom_consistency(a, b, (y0, x0, h, w), mode="mutual")
    assert mutual.item() == pytest.approx(loss.item(), rel=1e-6)
    mutual.backward()
    assert a.grad.abs().sum() > 0 and b.grad.abs().sum() > 0
    assert (a.grad.sum() > 0) != (b.grad.sum() > 0)  # the whole image's disparity down, the zoom-in's up
    assert float(a.grad[..., :y0, :].abs().sum()) == 0.0  # outside the window nothing moves
    with pytest.raises(ValueError, match="mode expected one of"):
        zoom_consistency(a, b, (y0, x0, h, w), mode="both")
