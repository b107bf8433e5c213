"""vdepth.data.augment: the flip that swaps cameras and mirrors cx, the shared colour draw (sec. IV-A)."""
from __future__ import annotations

import pytest
import torch

from vdepth.data.augment import Augment, AugmentParams
from vdepth.warp import shift_horizontal

H, W = 6, 10


def make_item(gt: bool = False, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    item = {
        "tgt": torch.rand(3, H, W, generator=g),
        "srcs": torch.rand(2, 3, H, W, generator=g),
        "right": torch.rand(3, H, W, generator=g),
        "srcs_right": torch.rand(2, 3, H, W, generator=g),
        "K": torch.tensor([[5.0, 0.0, 3.2], [0.0, 5.0, 2.6], [0.0, 0.0, 1.0]]),
        "baseline": torch.tensor(0.54),
        "focal": torch.tensor(5.0),
    }
    if gt:
        item["gt_depth"] = torch.rand(1, 12, 20, generator=g)
        item["gt_depth_right"] = torch.rand(1, 12, 20, generator=g)
    return item


FLIP = AugmentParams(flip=True, color=False, gamma=1.0, brightness=1.0, channel_gains=(1.0, 1.0, 1.0))
NONE = AugmentParams(flip=False, color=False, gamma=1.0, brightness=1.0, channel_gains=(1.0, 1.0, 1.0))


def test_flip_swaps_cameras_and_mirrors_cx():
    item = make_item(gt=True)
    out = Augment().apply(item, FLIP)
    assert torch.equal(out["tgt"], item["right"].flip(-1))
    assert torch.equal(out["right"], item["tgt"].flip(-1))
    assert torch.equal(out["srcs"], item["srcs_right"].flip(-1))
    assert torch.equal(out["gt_depth"], item["gt_depth_right"].flip(-1))
    assert out["K"][0, 2] == pytest.approx(W - 1 - 3.2)
    assert torch.equal(out["K"][1], item["K"][1]) and out["K"][0, 0] == item["K"][0, 0]
    assert out["baseline"] == item["baseline"] and out["focal"] == item["focal"]
    assert "srcs_right" not in out and "gt_depth_right" not in out
    assert item["K"][0, 2] == pytest.approx(3.2)  # input untouched


def test_flip_keeps_a_valid_stereo_pair_with_positive_disparity():
    # right view of a scene at constant disparity d: left(x) = right(x - d)
    d = 2
    scene = torch.rand(1, 3, H, W + d)
    left, right = scene[..., :W], scene[..., d:]
    item = {**make_item(), "tgt": left[0].clone(), "right": right[0].clone()}
    disp = torch.full((1, 1, H, W), float(d))
    warped, valid = shift_horizontal(item["right"][None], -disp)  # left from right: sample right at x - d
    m = valid.bool().expand_as(warped)
    assert torch.allclose(warped[m], item["tgt"][None][m], atol=1e-6)
    out = Augment().apply(item, FLIP)
    warped, valid = shift_horizontal(out["right"][None], -disp)
    m = valid.bool().expand_as(warped)
    assert m.sum() > 0 and torch.allclose(warped[m], out["tgt"][None][m], atol=1e-6)


def test_mirrored_cx_projects_mirrored_points():
    K = make_item()["K"]
    out = Augment().apply(make_item(), FLIP)
    X = torch.tensor([[0.7, -0.2, 3.0], [-1.1, 0.4, 5.0]])
    u = (K @ X.T).T
    u = u[:, 0] / u[:, 2]
    Xm = X * torch.tensor([-1.0, 1.0, 1.0])  # the mirrored world
    um = (out["K"] @ Xm.T).T
    assert torch.allclose(um[:, 0] / um[:, 2], (W - 1) - u, atol=1e-5)


def test_colour_formula_and_shared_draw():
    item = make_item()
    p = AugmentParams(flip=False, color=True, gamma=1.15, brightness=1.3, channel_gains=(0.85, 1.0, 1.1))
    out = Augment().apply(item, p)
    gains = torch.tensor(p.channel_gains).view(3, 1, 1)
    for key in ("tgt", "srcs", "right"):
        ref = (item[key] ** 1.15 * 1.3 * gains).clamp(0, 1)
        assert torch.allclose(out[key], ref, atol=1e-6), key
    assert out["tgt"].max() <= 1.0 and out["tgt"].min() >= 0.0 and out["tgt"].dtype == torch.float32
    assert torch.equal(out["K"], item["K"])


def test_draw_ranges_probabilities_and_seed():
    aug = Augment()
    g = torch.Generator().manual_seed(3)
    draws = [aug.draw(g) for _ in range(2000)]
    flips = sum(d.flip for d in draws) / len(draws)
    colours = sum(d.color for d in draws) / len(draws)
    assert 0.45 < flips < 0.55 and 0.45 < colours < 0.55
    assert all(0.8 <= d.gamma <= 1.2 and 0.5 <= d.brightness <= 2.0 for d in draws)
    assert all(0.8 <= c <= 1.2 for d in draws for c in d.channel_gains)
    assert min(d.brightness for d in draws) < 0.55 and max(d.brightness for d in draws) > 1.95
    again = [aug.draw(torch.Generator().manual_seed(3)) for _ in range(1)]
    assert again[0] == draws[0]
    # the generator advances by the same amount whatever the coins: fixed-length draws
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    Augment(flip_prob=0.0, color_prob=0.0).draw(g1)
    Augment(flip_prob=1.0, color_prob=1.0).draw(g2)
    assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))


def test_call_reproducible_and_never_flips_at_zero():
    item = make_item()
    a = Augment()(item, torch.Generator().manual_seed(11))
    b = Augment()(item, torch.Generator().manual_seed(11))
    assert all(torch.equal(a[k], b[k]) for k in a)
    no_flip = Augment(flip_prob=0.0, color_prob=0.0)
    assert not no_flip.needs_right_sources and Augment().needs_right_sources
    for s in range(20):
        out = no_flip(item, torch.Generator().manual_seed(s))
        assert torch.equal(out["tgt"], item["tgt"]) and "srcs_right" not in out
    assert set(Augment().apply(item, NONE)) == set(item) - {"srcs_right"}


def test_augment_errors():
    with pytest.raises(ValueError, match="flip_prob"):
        Augment(flip_prob=1.5)
    with pytest.raises(ValueError, match="gamma"):
        Augment(gamma=(1.2, 0.8))
    item = make_item()
    del item["srcs_right"]
    with pytest.raises(KeyError, match="srcs_right"):
        Augment().apply(item, FLIP)
    item = make_item(gt=True)
    del item["gt_depth_right"]
    with pytest.raises(KeyError, match="gt_depth_right"):
        Augment().apply(item, FLIP)
    item = make_item()
    item["right"] = torch.rand(3, H, W + 1)
    with pytest.raises(ValueError, match="right"):
        Augment().apply(item, NONE)


def zoom_params(scale: float, x: float, y: float) -> AugmentParams:
    return AugmentParams(flip=False, color=False, gamma=1.0, brightness=1.0, channel_gains=(1.0, 1.0, 1.0),
                         zoom=True, zoom_scale=scale, zoom_x=x, zoom_y=y)


def test_zoom_resamples_every_frame_where_the_new_intrinsics_say():
    """A pixel u' of the zoomed image shows the original point u = x0 + (u' + 0.5) / s - 0.5 (per axis),
    the point that K and K' put there: the same 3-D ray, checked on images that are their own coordinates."""
    from vdepth.data.augment import zoom_window

    Hz, Wz = 24, 40
    ys, xs = torch.meshgrid(torch.arange(Hz, dtype=torch.float64), torch.arange(Wz, dtype=torch.float64), indexing="ij")
    coords = torch.stack([xs, ys, xs + ys])  # channel 0 = x, 1 = y: bilinear resampling of a ramp is exact
    item = {"tgt": coords.clone(), "srcs": torch.stack([coords, coords + 1]), "right": coords + 2,
            "K": torch.tensor([[30.0, 0.0, 19.0], [0.0, 28.0, 11.0], [0.0, 0.0, 1.0]], dtype=torch.float64),
            "baseline": torch.tensor(0.54), "focal": torch.tensor(30.0, dtype=torch.float64)}
    p = zoom_params(1.3, 0.7, 0.25)
    y0, x0, h, w = zoom_window(Hz, Wz, p)
    assert (h, w) == (18, 31) and 0 <= x0 <= Wz - w and 0 <= y0 <= Hz - h
    out = Augment().apply(item, p)
    sx, sy = Wz / w, Hz / h
    # interior pixels (bilinear clamps at the window's border)
    inner = (slice(2, -2), slice(2, -2))
    u_expected = x0 + (xs + 0.5) / sx - 0.5
    v_expected = y0 + (ys + 0.5) / sy - 0.5
    torch.testing.assert_close(out["tgt"][0][inner], u_expected[inner])
    torch.testing.assert_close(out["tgt"][1][inner], v_expected[inner])
    torch.testing.assert_close(out["srcs"][1, 0][inner], u_expected[inner] + 1)  # every frame, same window
    torch.testing.assert_close(out["right"][0][inner], u_expected[inner] + 2)
    # a 3-D point: K projects it to (u, v); K' to the zoomed pixel that shows (u, v)
    X = torch.tensor([1.3, -0.4, 7.0], dtype=torch.float64)
    u, v = (item["K"] @ X / X[2])[:2]
    u2, v2 = (out["K"] @ X / X[2])[:2]
    assert float(x0 + (u2 + 0.5) / sx - 0.5) == pytest.approx(float(u))
    assert float(y0 + (v2 + 0.5) / sy - 0.5) == pytest.approx(float(v))
    assert float(out["focal"]) == pytest.approx(30.0 * sx) and out["baseline"] == item["baseline"]


def test_zoom_draw_only_when_enabled_and_reproducible():
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    plain = Augment().draw(g1)
    zoomed = Augment(zoom_prob=1.0, zoom=(1.1, 1.2)).draw(g2)
    assert not plain.zoom and zoomed.zoom and 1.1 <= zoomed.zoom_scale <= 1.2
    assert (plain.flip, plain.gamma) == (zoomed.flip, zoomed.gamma)  # the first seven draws are shared
    assert Augment(zoom_prob=1.0).draw(torch.Generator().manual_seed(9)) == \
        Augment(zoom_prob=1.0).draw(torch.Generator().manual_seed(9))
    with pytest.raises(ValueError, match="zoom"):
        Augment(zoom=(0.8, 1.2))
    out = Augment().apply(make_item(gt=True), zoom_params(1.25, 0.5, 0.5))
    assert out["gt_depth"].shape == (1, 12, 20) and out["tgt"].shape == (3, H, W)


# --- pitch: every camera turned about its x-axis -------------------------------------------------------------

PH, PW = 64, 192
PK = torch.tensor([[110.0, 0.0, 95.5], [0.0, 120.0, 31.5], [0.0, 0.0, 1.0]])


def _blob(u: float, v: float, sigma: float = 1.5) -> torch.Tensor:
    """A ``3 x PH x PW`` image, dark but for a Gaussian dot centred on pixel ``(u, v)``."""
    vv, uu = torch.meshgrid(torch.arange(PH, dtype=torch.float32), torch.arange(PW, dtype=torch.float32), indexing="ij")
    return torch.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma ** 2)).expand(3, PH, PW).clone()


def _centroid(img: torch.Tensor) -> tuple[float, float]:
    w = img[0] * (img[0] > 0.05)
    vv, uu = torch.meshgrid(torch.arange(PH, dtype=torch.float32), torch.arange(PW, dtype=torch.float32), indexing="ij")
    return float((w * uu).sum() / w.sum()), float((w * vv).sum() / w.sum())


def _project(X: torch.Tensor) -> tuple[float, float]:
    p = PK.double() @ X
    return float(p[0] / p[2]), float(p[1] / p[2])


def pitch_params(deg: float) -> AugmentParams:
    return AugmentParams(flip=False, color=False, gamma=1.0, brightness=1.0, channel_gains=(1.0, 1.0, 1.0),
                         pitch=True, pitch_deg=deg)


@pytest.mark.parametrize("deg", [2.5, -3.0])
def test_pitch_moves_a_point_where_the_turned_camera_sees_it_and_keeps_the_pair_rectified(deg):
    """A point X (metres, left camera frame) drawn as a dot in both views of a rectified pair (the right camera
    0.54 m along +x) appears, after the turn, at ``K R X`` in the left view and at the same row in the right
    one, with the disparity ``f b / z'`` of the turned camera's depth ``z' = (R X)_z``."""
    import math

    X, b = torch.tensor([3.0, 1.2, 12.0], dtype=torch.float64), 0.54
    (ul, vl), (ur, vr) = _project(X), _project(X - torch.tensor([b, 0.0, 0.0], dtype=torch.float64))
    item = {"tgt": _blob(ul, vl), "srcs": _blob(ul, vl)[None].repeat(2, 1, 1, 1), "right": _blob(ur, vr), "K": PK,
            "baseline": torch.tensor(b), "focal": PK[0, 0].clone(),
            "gt_depth": torch.zeros(1, PH, PW)}
    item["gt_depth"][0, round(vl), round(ul)] = 12.0
    out = Augment().apply(item, pitch_params(deg))
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    RX = torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64) @ X
    (ul2, vl2) = _project(RX)
    assert abs(vl2 - vl) > 3.0  # the turn does move the point
    got_l, got_r = _centroid(out["tgt"]), _centroid(out["right"])
    assert got_l == pytest.approx((ul2, vl2), abs=0.15)
    assert got_r[1] == pytest.approx(got_l[1], abs=0.15)  # still rectified: the same row
    assert got_l[0] - got_r[0] == pytest.approx(float(PK[0, 0]) * b / float(RX[2]), abs=0.2)
    assert torch.equal(out["K"], item["K"]) and torch.equal(out["baseline"], item["baseline"])
    depth = out["gt_depth"][out["gt_depth"] > 0]
    assert depth.numel() >= 1 and depth.sub(float(RX[2])).abs().max() < 0.1  # z' of the turned camera
    assert _centroid(out["srcs"][1]) == pytest.approx(got_l, abs=1e-4)  # every frame turned alike


def test_pitch_scales_disparity_maps_inversely_and_zero_is_the_identity():
    from vdepth.data.augment import pitch_source_rays

    uv, ratio = pitch_source_rays(PK, PH, PW, 0.0)
    vv, uu = torch.meshgrid(torch.arange(PH, dtype=torch.float64), torch.arange(PW, dtype=torch.float64), indexing="ij")
    assert torch.allclose(uv, torch.stack([uu, vv], -1), atol=1e-9) and torch.allclose(ratio, torch.ones_like(ratio))
    item = {"tgt": torch.rand(3, PH, PW), "srcs": torch.rand(2, 3, PH, PW), "right": torch.rand(3, PH, PW), "K": PK,
            "hint_disp": torch.full((1, PH, PW), 0.05), "occluder_disp": torch.zeros(1, PH, PW),
            "temporal_weight": torch.ones(1, PH, PW)}
    assert all(torch.equal(v, item[k]) for k, v in Augment().apply(item, pitch_params(0.0)).items()
               if isinstance(v, torch.Tensor))
    out = Augment().apply(item, pitch_params(3.0))
    _, ratio = pitch_source_rays(PK, PH, PW, 3.0)
    inside = out["hint_disp"] > 0
    assert inside.float().mean() > 0.85 and (~inside).any()  # the uncovered rows have no hint
    assert torch.allclose(out["hint_disp"][inside], (0.05 / ratio.float())[inside[0]], rtol=1e-5)
    assert out["occluder_disp"].abs().max() == 0 and torch.equal(out["temporal_weight"], item["temporal_weight"])


def test_pitch_draw_only_when_enabled_in_range_and_reproducible():
    plain, turned = Augment(), Augment(pitch_prob=0.5, pitch_max_deg=2.0)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = plain.draw(g1), turned.draw(g2)
    assert (a.flip, a.gamma) == (b.flip, b.gamma) and not a.pitch  # the first seven draws are shared
    draws = [turned.draw(torch.Generator().manual_seed(k)) for k in range(400)]
    share = sum(d.pitch for d in draws) / len(draws)
    assert 0.4 < share < 0.6 and all(-2.0 <= d.pitch_deg <= 2.0 for d in draws)
    assert max(abs(d.pitch_deg) for d in draws) > 1.8
    assert turned.draw(torch.Generator().manual_seed(9)) == turned.draw(torch.Generator().manual_seed(9))
    with pytest.raises(ValueError, match="pitch_prob"):
        Augment(pitch_prob=1.5)
    with pytest.raises(ValueError, match="pitch_max_deg"):
        Augment(pitch_max_deg=45.0)


def test_config_pitch_reaches_the_training_augmentation(tmp_path):
    from tiny_kitti import make_tiny_kitti
    from vdepth.train import build_datasets, load_config

    root = make_tiny_kitti(tmp_path, n_frames=8, height=64, width=128)
    base = [f"data.root={root}", "data.height=64", "data.width=128", "data.val_fraction=0.3"]
    train, _ = build_datasets(load_config(None, base + ["data.pitch_prob=1.0", "data.pitch_max_deg=2.5",
                                                        "loss.hint_weight=1.0"]))
    ds = train.dataset if hasattr(train, "dataset") else train
    assert (ds.augment.pitch_prob, ds.augment.pitch_max_deg) == (1.0, 2.5)
    item = train[0]
    assert item["tgt"].shape == (3, 64, 128) and item["hint_disp"].shape == (1, 64, 128)
    with pytest.raises(ValueError, match="data.pitch_prob"):
        load_config(None, base + ["data.pitch_prob=2"])
    with pytest.raises(ValueError, match="data.pitch_max_deg"):
        load_config(None, base + ["data.pitch_max_deg=40"])
