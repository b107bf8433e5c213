"""vdepth.data.hints and losses.hint_loss: SGBM's disparity as a depth hint (Watson et al. 2019)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tiny_kitti import make_tiny_kitti
from vdepth.data.augment import Augment
from vdepth.data.hints import hint_num_disparities, stereo_hint
from vdepth.data.snippets import SnippetDataset
from vdepth.losses import LossConfig, hint_loss, total
from vdepth.nets import DepthOutput, PoseMaskOutput
from vdepth.synthetic import BASELINE_M, build_drive, intrinsics_for_size, render_view
from vdepth.warp import shift_horizontal


def test_search_range_is_a_multiple_of_16_covering_the_fraction():
    assert hint_num_disparities(320) == 48 and hint_num_disparities(512) == 80 and hint_num_disparities(40) == 16
    for w in (40, 320, 416, 1242):
        n = hint_num_disparities(w)
        assert n % 16 == 0 and 0.15 * w <= n < 0.15 * w + 16


def _synthetic_pair(H, W):
    """A synthetic stereo pair (``3 x H x W`` tensors) and its exact left disparity as width fractions."""
    scene = build_drive(seed=0, drive_index=0, n_frames=5)
    left, right = render_view(scene, 2, 2, H, W), render_view(scene, 2, 3, H, W)
    to_t = lambda v: torch.from_numpy(np.ascontiguousarray(v.image.transpose(2, 0, 1))).float()  # noqa: E731
    true_frac = torch.from_numpy(intrinsics_for_size(H, W)[0, 0] * BASELINE_M / left.depth / W).float()
    return to_t(left), to_t(right), true_frac


def test_hint_matches_the_synthetic_worlds_exact_disparity():
    H, W = 96, 320
    left, right, true_frac = _synthetic_pair(H, W)
    hint_px = stereo_hint(left, right)[0].numpy() * W
    true_px = true_frac.numpy() * W
    valid = hint_px > 0
    assert valid[:, hint_num_disparities(W):].mean() > 0.5
    assert not valid[:, :hint_num_disparities(W)].any()  # the band the right camera cannot match over the range
    err = np.abs(hint_px - true_px)[valid]
    assert np.median(err) < 0.5 and np.mean(err < 2.0) > 0.85


@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_dataset_adds_the_hint_of_the_augmented_pair(tmp_path, flip):
    root = make_tiny_kitti(tmp_path, n_frames=5, height=48, width=96)  # left(x) = right(x - 3)
    aug = Augment(flip_prob=flip, color_prob=0.0)
    ds = SnippetDataset(root, 48, 96, augment=aug, stereo_hints=True)
    item = ds[0]
    assert item["hint_disp"].shape == (1, 48, 96)
    hint_px = item["hint_disp"][0].numpy() * 96
    valid = hint_px > 0
    assert valid.mean() > 0.4 and np.median(np.abs(hint_px[valid] - 3.0)) < 0.5  # flipped and swapped: 3 px too
    assert "hint_disp" not in SnippetDataset(root, 48, 96, augment=aug)[0]


def _pair(d_px=4, B=1, H=24, W=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    right = torch.nn.functional.interpolate(torch.rand(B, 3, H // 2, W // 2, generator=g), size=(H, W), mode="bilinear")
    disp = torch.full((B, 1, H, W), float(d_px))
    left, _ = shift_horizontal(right, -disp)  # left(x) = right(x - d)
    return left, right, disp


def test_hint_loss_pulls_only_where_the_hint_explains_the_images_better():
    left, right, true_px = _pair()
    f, b = torch.tensor([50.0]), torch.tensor([0.5])
    assert hint_loss(left, right, true_px, true_px, f, b).item() == 0.0  # prediction = hint
    wrong = true_px + 3.0
    assert hint_loss(left, right, wrong, true_px, f, b).item() > 0.1  # the hint reconstructs better: pulled
    assert hint_loss(left, right, true_px, wrong, f, b).item() == 0.0  # a wrong hint loses to the right prediction
    assert hint_loss(left, right, wrong, torch.zeros_like(wrong), f, b).item() == 0.0  # 0 = no hint
    pred = wrong.clone().requires_grad_(True)
    hint_loss(left, right, pred, true_px, f, b).backward()
    assert (pred.grad > 0).float().mean() > 0.8  # too large a disparity: a descent step lowers it


def _batch_and_outputs(hint_disp=None, B=2, H=32, W=64):
    g = torch.Generator().manual_seed(0)
    K = torch.from_numpy(intrinsics_for_size(H, W)).float().expand(B, 3, 3).clone()
    batch = {"tgt": torch.rand(B, 3, H, W, generator=g), "srcs": torch.rand(B, 2, 3, H, W, generator=g),
             "right": torch.rand(B, 3, H, W, generator=g), "K": K, "baseline": torch.full((B,), BASELINE_M)}
    if hint_disp is not None:
        batch["hint_disp"] = hint_disp
    disp = [torch.full((B, 1, H // 2 ** r, W // 2 ** r), 0.02) for r in range(4)]
    depth = DepthOutput(disp, [d.clone() for d in disp])
    pose = PoseMaskOutput(torch.zeros(B, 2, 6), [torch.ones(B, 2, H // 2 ** r, W // 2 ** r) for r in range(4)])
    return batch, depth, pose


@pytest.mark.parametrize("scale_mode", ["upsample", "downscale"])
def test_total_adds_the_weighted_hint_term_only_when_asked(scale_mode):
    H, W = 32, 64
    hint = torch.full((2, 1, H, W), 0.08)
    off = total(*_batch_and_outputs(hint), LossConfig(scale_mode=scale_mode))
    assert "hint" not in off
    on = total(*_batch_and_outputs(hint), LossConfig(scale_mode=scale_mode, hint_weight=0.5))
    assert on["hint"].item() > 0
    assert on["total"].item() == pytest.approx(off["total"].item() + 0.5 * on["hint"].item(), rel=1e-5)
    no_hint = total(*_batch_and_outputs(None), LossConfig(scale_mode=scale_mode, hint_weight=0.5))
    assert "hint" not in no_hint  # validation batches carry no hint
    stereo_off = total(*_batch_and_outputs(hint), LossConfig(scale_mode=scale_mode, hint_weight=0.5, use_stereo=False))
    assert "hint" not in stereo_off


def test_total_hint_term_is_hint_loss_on_each_scale_with_the_shared_error():
    """total passes eq. 2's left error map to hint_loss; the sum must equal hint_loss computed alone."""
    from vdepth.geometry import scale_intrinsics
    from vdepth.losses import _resize

    H, W = 32, 64
    g = torch.Generator().manual_seed(1)
    hint = (0.02 + 0.1 * torch.rand(2, 1, H, W, generator=g)) * (torch.rand(2, 1, H, W, generator=g) > 0.3)
    batch, depth, pose = _batch_and_outputs(hint)
    depth = DepthOutput([d * (0.5 + torch.rand(d.shape, generator=g)) for d in depth.disp_left], depth.disp_right)
    on = total(batch, depth, pose, LossConfig(scale_mode="downscale", hint_weight=1.0, ssim_weight=0.85))
    expected = 0.0
    for dl in depth.disp_left:
        h, w = dl.shape[-2:]
        K_r = scale_intrinsics(batch["K"], w / W, h / H)
        hint_r = torch.nn.functional.interpolate(hint, size=(h, w), mode="nearest")
        expected += hint_loss(_resize(batch["tgt"], (h, w)), _resize(batch["right"], (h, w)), dl * w, hint_r * w,
                              K_r[:, 0, 0], batch["baseline"], 0.85).item()
    assert on["hint"].item() > 0 and on["hint"].item() == pytest.approx(expected, rel=1e-6)


def test_hints_test_weighs_ssim_as_asked_while_the_losses_stay_l1():
    """loss.hint_ssim_weight: the hint term is hint_loss with that SSIM weight in its test on every scale, the
    other terms are those of the L1 losses unchanged; None (the default) is the losses' own weight."""
    from vdepth.geometry import scale_intrinsics
    from vdepth.losses import _resize

    H, W = 32, 64
    g = torch.Generator().manual_seed(2)
    hint = (0.02 + 0.1 * torch.rand(2, 1, H, W, generator=g)) * (torch.rand(2, 1, H, W, generator=g) > 0.3)
    batch, depth, pose = _batch_and_outputs(hint)
    depth = DepthOutput([d * (0.5 + torch.rand(d.shape, generator=g)) for d in depth.disp_left], depth.disp_right)
    kw = dict(scale_mode="downscale", hint_weight=1.0, ssim_weight=0.0)
    plain = total(batch, depth, pose, LossConfig(**kw))
    same = total(batch, depth, pose, LossConfig(**kw, hint_ssim_weight=0.0))
    mixed = total(batch, depth, pose, LossConfig(**kw, hint_ssim_weight=0.85))
    assert same["hint"].item() == plain["hint"].item()
    expected = {0.0: 0.0, 0.85: 0.0}
    for dl in depth.disp_left:
        h, w = dl.shape[-2:]
        K_r = scale_intrinsics(batch["K"], w / W, h / H)
        hint_r = torch.nn.functional.interpolate(hint, size=(h, w), mode="nearest")
        for ssim in expected:
            expected[ssim] += hint_loss(_resize(batch["tgt"], (h, w)), _resize(batch["right"], (h, w)), dl * w,
                                        hint_r * w, K_r[:, 0, 0], batch["baseline"], ssim).item()
    assert plain["hint"].item() == pytest.approx(expected[0.0], rel=1e-6)
    assert mixed["hint"].item() == pytest.approx(expected[0.85], rel=1e-6)
    assert abs(expected[0.85] - expected[0.0]) > 1e-3 * expected[0.0]  # the test chooses other pixels
    for key in ("ap", "lr", "smooth"):
        assert mixed[key].item() == plain[key].item()
    with pytest.raises(ValueError, match="hint_ssim_weight"):
        LossConfig(hint_ssim_weight=1.5)


def test_hint_loss_uses_the_error_map_it_is_handed():
    left, right, true_px = _pair()
    f, b = torch.tensor([50.0]), torch.tensor([0.5])
    wrong = true_px + 3.0
    assert hint_loss(left, right, wrong, true_px, f, b).item() > 0.1
    # a prediction said to reconstruct perfectly is never pulled
    assert hint_loss(left, right, wrong, true_px, f, b, err_pred=torch.zeros_like(wrong)).item() == 0.0
    with pytest.raises(ValueError, match="err_pred"):
        hint_loss(left, right, wrong, true_px, f, b, err_pred=torch.zeros(1, 1, 3, 3))


def test_negative_hint_weight_is_refused():
    with pytest.raises(ValueError, match="hint_weight"):
        LossConfig(hint_weight=-1.0)


def test_a_pasted_plate_is_an_exact_hint_and_its_pixels_skip_the_photometric_test():
    from vdepth.data.hints import add_stereo_hint
    from vdepth.data.occluder import OccluderParams, occluder_box, paste_occluder

    H, W = 64, 208
    K = torch.from_numpy(intrinsics_for_size(H, W)).float()
    g = torch.Generator().manual_seed(0)
    item = {"tgt": torch.rand(3, H, W, generator=g), "srcs": torch.rand(2, 3, H, W, generator=g),
            "right": torch.rand(3, H, W, generator=g), "K": K, "baseline": torch.tensor(BASELINE_M)}
    p = OccluderParams(0.5, 0.6, 0.5, 0.5, 0.0, 0.3, 0.2, 0.0)
    box = occluder_box(K, BASELINE_M, 1.65, H, W, p)
    pasted = paste_occluder(item, p, 1.65)
    on_plate = torch.zeros(1, H, W, dtype=torch.bool)
    on_plate[:, box["y0"]:box["y1"], box["x0"]:box["x1"]] = True
    assert torch.equal(pasted["occluder_disp"] > 0, on_plate)
    assert torch.allclose(pasted["occluder_disp"][on_plate], torch.tensor(box["disp_px"] / W))
    hinted = add_stereo_hint(pasted)
    assert torch.equal(hinted["hint_exact"] > 0, on_plate)
    assert torch.equal(hinted["hint_disp"][on_plate], pasted["occluder_disp"][on_plate])
    assert "hint_exact" in add_stereo_hint(item) and not add_stereo_hint(item)["hint_exact"].any()
    # no draw this time: the same keys, empty, so items still collate into one batch
    out = Augment(occluder_prob=1e-9, flip_prob=0.0, color_prob=0.0)(item, torch.Generator().manual_seed(0))
    assert not out["occluder_disp"].any() and out["temporal_weight"].all()


def test_exact_hints_pull_where_the_images_cannot_tell():
    B, H, W = 1, 16, 48
    flat = torch.full((B, 3, H, W), 0.5)  # an untextured plate: every disparity reconstructs it equally well
    pred, hint = torch.full((B, 1, H, W), 2.0), torch.full((B, 1, H, W), 6.0)
    f, b = torch.tensor([50.0]), torch.tensor([0.5])
    assert hint_loss(flat, flat, pred, hint, f, b).item() == 0.0
    exact = torch.zeros(B, 1, H, W)
    exact[..., :, 10:20] = 1.0
    z_pred, z_hint = 25.0 / 2.0, 25.0 / 6.0
    expected = float(np.log1p(z_pred - z_hint)) * exact.mean().item()
    assert hint_loss(flat, flat, pred, hint, f, b, exact=exact).item() == pytest.approx(expected, rel=1e-5)


def test_build_datasets_adds_hints_to_training_items_only(tmp_path):
    from vdepth.train import build_datasets, load_config

    root = make_tiny_kitti(tmp_path, n_frames=8, height=32, width=96)
    base = [f"data.root={root}", "data.height=32", "data.width=96", "data.val_fraction=0.3",
            "data.occluder_prob=0.5", "data.occluders_max=2", "data.occluder_plain_prob=0.5"]
    train, val = build_datasets(load_config(None, base + ["loss.hint_weight=1.0"]))
    base_ds = train.dataset if hasattr(train, "dataset") else train
    assert base_ds.stereo_hints and "hint_disp" in train[0] and "hint_exact" in train[0]
    assert "hint_disp" not in val[0]
    aug = base_ds.augment
    assert (aug.occluders_max, aug.occluder_plain_prob) == (2, 0.5)
    for off in (["loss.hint_weight=0"], ["loss.hint_weight=1.0", "loss.use_stereo=false"]):
        train, _ = build_datasets(load_config(None, base + off))
        assert "hint_disp" not in train[0]
    assert base_ds.hint_upsample == 1
    train2, _ = build_datasets(load_config(None, base + ["loss.hint_weight=1.0", "data.hint_upsample=2"]))
    ds2 = train2.dataset if hasattr(train2, "dataset") else train2
    assert ds2.hint_upsample == 2 and tuple(train2[0]["hint_disp"].shape) == (1, 32, 96)
    with pytest.raises(ValueError, match="hint_upsample"):
        load_config(None, base + ["data.hint_upsample=0"])


@pytest.mark.parametrize("scale_mode", ["upsample", "downscale"])
def test_hints_below_the_minimum_disparity_are_dropped_but_exact_ones_kept(scale_mode):
    """loss.hint_min_px: a hint under that many pixels at the batch's width is no hint at any scale;
    an exact (pasted occluder) hint is used whatever its disparity."""
    H, W = 32, 64
    edge = torch.full((2, 1, H, W), 1.1 / W)          # 1.1 px: at SGBM's range edge
    far = torch.full((2, 1, H, W), 3.0 / W)           # 3 px: a usable hint
    cfg = dict(scale_mode=scale_mode, hint_weight=1.0)
    assert total(*_batch_and_outputs(edge), LossConfig(**cfg))["hint"].item() > 0
    assert total(*_batch_and_outputs(edge), LossConfig(**cfg, hint_min_px=1.25))["hint"].item() == 0.0
    kept = total(*_batch_and_outputs(far), LossConfig(**cfg, hint_min_px=1.25))["hint"].item()
    assert kept > 0 and kept == pytest.approx(total(*_batch_and_outputs(far), LossConfig(**cfg))["hint"].item())
    # half the image at the edge, half usable: only the usable half is pulled
    mixed = torch.cat([edge[..., : W // 2], far[..., W // 2:]], dim=-1)
    batch, depth, pose = _batch_and_outputs(mixed)
    only_far = far.clone()
    only_far[..., : W // 2] = 0.0
    expected = total(*_batch_and_outputs(only_far), LossConfig(**cfg))["hint"].item()
    assert total(batch, depth, pose, LossConfig(**cfg, hint_min_px=1.25))["hint"].item() == pytest.approx(expected)
    # exact hints at the edge stay
    batch, depth, pose = _batch_and_outputs(edge)
    batch["hint_exact"] = torch.ones_like(edge)
    with_exact = total(batch, depth, pose, LossConfig(**cfg, hint_min_px=1.25))["hint"].item()
    assert with_exact > 0 and with_exact == pytest.approx(total(batch, depth, pose, LossConfig(**cfg))["hint"].item())
    with pytest.raises(ValueError, match="hint_min_px"):
        LossConfig(hint_min_px=-1.0)


def test_hint_on_the_pair_upsampled_is_the_finer_match_sampled_back():
    """stereo_hint(upsample=2): SGBM on the pair resized twice, disparity a fraction of the finer width,
    every other pixel; on the synthetic world it is closer to the exact disparity than the plain hint."""
    import cv2

    from vdepth.data.sgbm import sgbm_disparity

    H, W = 64, 192
    left, right, true_frac = _synthetic_pair(H, W)
    plain, fine = stereo_hint(left, right), stereo_hint(left, right, upsample=2)
    assert fine.shape == plain.shape == (1, H, W)
    to_hwc = lambda t: np.ascontiguousarray(t.numpy().transpose(1, 2, 0))  # noqa: E731
    big = [cv2.resize(to_hwc(t), (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR) for t in (left, right)]
    expected = sgbm_disparity(*big, hint_num_disparities(2 * W))[1::2, 1::2] / (2 * W)
    assert np.allclose(fine[0].numpy(), expected, atol=1e-7)
    both = (plain[0] > 0) & (fine[0] > 0) & (true_frac > 0)
    err = lambda h: ((h[0][both] - true_frac[both]).abs() * W).mean().item()  # noqa: E731
    assert both.float().mean() > 0.5 and err(fine) < err(plain)
    with pytest.raises(ValueError, match="upsample"):
        stereo_hint(left, right, upsample=0)


def _uint8_hwc(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray((t.numpy().transpose(1, 2, 0) * 255.0 + 0.5).clip(0, 255).astype(np.uint8))


def test_hints_at_original_resolution_are_closer_than_the_training_pairs_for_both_cameras():
    """data.hint_resolution="original": SGBM on the pair as stored (here 3x the training size), read at the
    training pixels' centres. Both cameras' hints are nearer the synthetic world's exact disparity than SGBM on
    the training pair, the right one (the mirrored pair, mirrored back) included."""
    from vdepth.data.hints import hints_at_original_resolution
    from vdepth.image import resize_image

    H0, W0, H, W = 192, 576, 64, 192
    scene = build_drive(seed=0, drive_index=0, n_frames=5)
    views = {cam: render_view(scene, 2, cam, H0, W0) for cam in (2, 3)}
    f0 = intrinsics_for_size(H0, W0)[0, 0]
    raw = {cam: _uint8_hwc(torch.from_numpy(np.ascontiguousarray(v.image.transpose(2, 0, 1))).float())
           for cam, v in views.items()}
    hint_left, hint_right = hints_at_original_resolution(raw[2], raw[3], H, W)
    assert hint_left.shape == hint_right.shape == (1, H, W) and hint_left.dtype == torch.float32
    ys = np.round((np.arange(H) + 0.5) * H0 / H - 0.5).astype(int)
    xs = np.round((np.arange(W) + 0.5) * W0 / W - 0.5).astype(int)
    small = {cam: torch.from_numpy(resize_image(raw[cam], H, W).transpose(2, 0, 1).copy()).float() / 255.0
             for cam in (2, 3)}
    mirror = lambda t: t.flip(-1)  # noqa: E731
    plain = {2: stereo_hint(small[2], small[3]), 3: mirror(stereo_hint(mirror(small[3]), mirror(small[2])))}
    for cam, hint in ((2, hint_left), (3, hint_right)):
        true_frac = torch.from_numpy(f0 * BASELINE_M / views[cam].depth[np.ix_(ys, xs)] / W0).float()
        both = (hint[0] > 0) & (plain[cam][0] > 0)
        err = lambda h: ((h[0][both] - true_frac[both]).abs() * W).median().item()  # noqa: E731
        assert both.float().mean() > 0.5, cam
        assert err(hint) < 0.2 and err(hint) < 0.5 * err(plain[cam]), (cam, err(hint), err(plain[cam]))
    left_only, none = hints_at_original_resolution(raw[2], raw[3], H, W, with_right=False)
    assert none is None and torch.equal(left_only, hint_left)
    with pytest.raises(ValueError, match="one size"):
        hints_at_original_resolution(raw[2], raw[3][:, :-8], H, W)


@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_dataset_matches_hints_on_the_stored_pair_once_per_frame(tmp_path, flip):
    root = make_tiny_kitti(tmp_path, n_frames=5, height=48, width=96)  # stored 96 wide: left(x) = right(x - 3)
    aug = Augment(flip_prob=flip, color_prob=0.0)
    ds = SnippetDataset(root, 24, 48, augment=aug, stereo_hints=True, hint_resolution="original")
    item = ds[0]
    assert item["hint_disp"].shape == (1, 24, 48) and "hint_disp_right" not in item and "hint_exact" in item
    frac = item["hint_disp"][0].numpy()
    valid = frac > 0
    assert valid.mean() > 0.4 and np.median(np.abs(frac[valid] * 96 - 3.0)) < 0.25  # 3 px of 96, either camera
    (key, (left, right)), = ds._hints.items()  # matched once, kept: the target frame of snippet 0
    assert (right is None) == (flip == 0.0)
    again = ds[0]
    assert torch.equal(again["hint_disp"], item["hint_disp"]) and len(ds._hints) == 1
    with pytest.raises(Exception, match="hint_resolution"):
        SnippetDataset(root, 24, 48, stereo_hints=True, hint_resolution="full")
    with pytest.raises(Exception, match="hint_upsample"):
        SnippetDataset(root, 24, 48, stereo_hints=True, hint_resolution="original", hint_upsample=2)


def test_augment_carries_a_hint_matched_before_it_through_flip_and_zoom():
    from vdepth.data.augment import AugmentParams, zoom_window

    H, W = 16, 40
    g = torch.Generator().manual_seed(0)
    K = torch.from_numpy(intrinsics_for_size(H, W)).float()
    ramp = torch.arange(W, dtype=torch.float32).expand(1, H, W) / (10 * W)  # a hint growing to the right
    item = {"tgt": torch.rand(3, H, W, generator=g), "srcs": torch.rand(2, 3, H, W, generator=g),
            "right": torch.rand(3, H, W, generator=g), "srcs_right": torch.rand(2, 3, H, W, generator=g), "K": K,
            "hint_disp": ramp.clone(), "hint_disp_right": 2 * ramp}
    aug = Augment(color_prob=0.0)
    base = dict(color=False, gamma=1.0, brightness=1.0, channel_gains=(1.0, 1.0, 1.0))
    flipped = aug.apply(item, AugmentParams(flip=True, **base))
    assert torch.equal(flipped["hint_disp"], (2 * ramp).flip(-1)) and "hint_disp_right" not in flipped
    kept = aug.apply(item, AugmentParams(flip=False, **base))
    assert torch.equal(kept["hint_disp"], ramp) and "hint_disp_right" not in kept
    params = AugmentParams(flip=False, zoom=True, zoom_scale=2.0, zoom_x=0.5, zoom_y=0.5, **base)
    zoomed = aug.apply(item, params)
    y0, x0, h, w = zoom_window(H, W, params)
    expected = torch.nn.functional.interpolate(ramp[None, :, y0:y0 + h, x0:x0 + w], size=(H, W), mode="nearest")[0]
    assert torch.allclose(zoomed["hint_disp"], expected * (W / w))
    assert zoomed["hint_disp"][0, 0, 0].item() == pytest.approx(x0 / (10 * W) * W / w)  # the window's first column
    no_right = {k: v for k, v in item.items() if k != "hint_disp_right"}
    with pytest.raises(KeyError, match="hint_disp_right"):
        aug.apply(no_right, AugmentParams(flip=True, **base))


def test_hint_resolution_is_checked_and_reaches_the_training_dataset(tmp_path):
    from vdepth.train import build_datasets, load_config

    root = make_tiny_kitti(tmp_path, n_frames=8, height=32, width=96)
    base = [f"data.root={root}", "data.height=16", "data.width=48", "data.val_fraction=0.3", "loss.hint_weight=1.0"]
    train, _ = build_datasets(load_config(None, base + ["data.hint_resolution=original"]))
    ds = train.dataset if hasattr(train, "dataset") else train
    assert ds.hint_resolution == "original" and tuple(train[0]["hint_disp"].shape) == (1, 16, 48)
    with pytest.raises(ValueError, match="data.hint_resolution"):
        load_config(None, base + ["data.hint_resolution=full"])
    with pytest.raises(ValueError, match="data.hint_upsample"):
        load_config(None, base + ["data.hint_resolution=original", "data.hint_upsample=2"])


def test_hint_accuracy_script_scores_both_hints_against_the_lidar(tmp_path, capsys):
    """docs/hint_accuracy.py on a tiny drive whose pair is 3 px apart everywhere and whose LiDAR points all lie
    at the depth 3 px means: the original-resolution hint is exact there, and both lines are printed."""
    import importlib.util
    from pathlib import Path

    from tiny_kitti import BASELINE_M, DATE, FOCAL_FRAC, R_VELO

    H0, W0 = 48, 192
    root = make_tiny_kitti(tmp_path, n_frames=3, height=H0, width=W0)
    z_m = FOCAL_FRAC * W0 * BASELINE_M / 3.0                       # the depth of a 3 px disparity
    rng = np.random.default_rng(0)
    velo = root / DATE / f"{DATE}_drive_0001_sync" / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    for i in range(3):
        cam = np.stack([rng.uniform(-0.4, 0.4, 600) * z_m, rng.uniform(-0.15, 0.15, 600) * z_m, np.full(600, z_m)], 1)
        np.concatenate([cam @ R_VELO, np.ones((600, 1))], 1).astype(np.float32).tofile(velo / f"{i:010d}.bin")
    path = Path(__file__).resolve().parents[1] / "docs" / "hint_accuracy.py"
    spec = importlib.util.spec_from_file_location("hint_accuracy", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.main(["--data", str(root), "--drive", f"{DATE}_drive_0001_sync", "--frames", "0-2", "--height", "24",
                 "--width", "96"])
    out = capsys.readouterr().out
    assert "(3 frames), hints at 96x24" in out
    lines = {ln.split(" pair:")[0].split()[-1]: ln for ln in out.splitlines() if " pair:" in ln}
    assert set(lines) == {"training", "original"}
    rel = lambda ln: float(ln.split("median relative depth error ")[1].split(",")[0])  # noqa: E731
    cover = lambda ln: float(ln.split("with a hint ")[1].split(",")[0])  # noqa: E731
    assert cover(lines["original"]) > 0.3 and rel(lines["original"]) < 0.02
