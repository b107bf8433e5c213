"""Tests of vdepth.evaluate: Eigen metrics (closed forms), crops, flip post-processing (ramp oracle,
symmetry identities), metric depth at the ground truth's resolution, drive evaluation on a tiny
KITTI-layout world with exact depth, pose ATE and snippet trajectories, the CLI, and errors."""
from __future__ import annotations

import itertools
import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from vdepth import evaluate as E
from vdepth.errors import DataError, InputError
from vdepth.geometry import invert_pose, mat2pose_vec, pose_vec2mat
from vdepth.nets import DepthNet, DepthOutput, PoseMaskOutput



def sparse_gt(h=60, w=90, density=0.3, seed=0):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(2.0, 39.0, size=(h, w))
    gt[rng.random((h, w)) > density] = 0.0
    return gt


# --------------------------------------------------------------------------------------------
# depth_metrics
# --------------------------------------------------------------------------------------------

def test_gt_against_itself_is_exact():
    gt = sparse_gt()
    m = E.depth_metrics(gt, gt.copy())
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert m[k] == pytest.approx(0.0, abs=1e-12)
    assert m["a1"] == m["a2"] == m["a3"] == 1.0
    assert m["n_images"] == 1 and "ratios" not in m


def test_double_prediction_closed_form():
    gt = sparse_gt(60, 90)
    m = E.depth_metrics(gt, 2.0 * gt, crop=None)
    g = gt[gt > 0]
    assert m["abs_rel"] == pytest.approx(1.0)
    assert m["sq_rel"] == pytest.approx(np.mean(g))
    assert m["rmse"] == pytest.approx(np.sqrt(np.mean(g ** 2)))
    assert m["rmse_log"] == pytest.approx(np.log(2.0))
    assert m["a1"] == 0.0 and m["a2"] == 0.0 and m["a3"] == 0.0  # 2 > 1.25^3 = 1.953
    # half the depth: abs_rel 0.5, a3 still 0
    assert E.depth_metrics(gt, 0.5 * gt, crop=None)["abs_rel"] == pytest.approx(0.5)


def test_median_scaling_makes_a_scaled_prediction_exact():
    gts = [sparse_gt(seed=s) for s in range(3)]
    preds = [g * f for g, f in zip(gts, (2.0, 0.25, 7.0))]
    m = E.depth_metrics(gts, preds, median_scaling=True)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12) and m["a1"] == 1.0
    assert m["ratios"] == pytest.approx([0.5, 4.0, 1 / 7.0])


def test_metrics_are_averaged_per_image_not_per_pixel():
    gt1 = np.full((40, 40), 10.0)
    gt2 = np.zeros((40, 40))
    gt2[20:22, 10:12] = 10.0  # few valid pixels
    p1, p2 = gt1 * 1.1, gt2 * 1.5
    m = E.depth_metrics([gt1, gt2], [p1, p2], crop=None)
    assert m["abs_rel"] == pytest.approx((0.1 + 0.5) / 2)
    # batch layouts agree with the list
    for g, p in ((np.stack([gt1, gt2]), np.stack([p1, p2])),
                 (torch.tensor(np.stack([gt1, gt2]))[:, None], torch.tensor(np.stack([p1, p2]))[:, None])):
        assert E.depth_metrics(g, p, crop=None)["abs_rel"] == pytest.approx(m["abs_rel"])


def test_depth_range_and_clamping():
    gt = np.array([[0.0, 5.0, 10.0, 90.0]])  # 0 and 90 m are not valid ground truth
    pred = np.array([[1.0, 5.0, 1000.0, 1.0]])  # 1000 is clamped to 80
    m = E.image_depth_metrics(gt, pred, crop=None)
    assert m["n_valid"] == 2
    assert m["abs_rel"] == pytest.approx((0.0 + 70.0 / 10.0) / 2)
    # a non-positive prediction is clamped to min_depth, so the metrics stay finite
    m = E.image_depth_metrics(np.array([[5.0]]), np.array([[-3.0]]), crop=None)
    assert np.isfinite(m["rmse_log"]) and m["abs_rel"] == pytest.approx(abs(1e-3 - 5.0) / 5.0)


def test_crop_masks_match_monodepth2_indices():
    m = E.crop_mask(375, 1242, "garg")
    rows, cols = np.where(m)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
    m = E.crop_mask(375, 1242, "eigen")
    rows, cols = np.where(m)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (124, 342, 44, 1197)
    assert E.crop_mask(10, 20, None).all()
    assert E.crop_mask(10, 10, (0.5, 1.0, 0.0, 0.5)).sum() == 25


def test_crop_excludes_errors_outside_it():
    gt = np.full((100, 200), 10.0)
    pred = gt.copy()
    pred[:30] = 50.0  # the sky rows lie outside the Garg crop
    assert E.depth_metrics(gt, pred, crop="garg")["abs_rel"] == pytest.approx(0.0)
    assert E.depth_metrics(gt, pred, crop=None)["abs_rel"] == pytest.approx(0.3 * 4.0)


def test_constant_depth_baseline_is_the_median_predictor():
    gts = [sparse_gt(seed=s) for s in range(2)]
    ref = []
    for g in gts:
        valid = (g > 1e-3) & (g < 80) & E.crop_mask(*g.shape, "garg")
        ref.append(E.image_depth_metrics(g, np.full_like(g, np.median(g[valid])))["abs_rel"])
    assert E.constant_depth_baseline(gts)["abs_rel"] == pytest.approx(np.mean(ref))


def test_row_oracle_is_exact_on_a_ground_truth_that_depends_on_the_row_only():
    H, W = 40, 60
    rows = np.linspace(80.0, 3.0, H)[:, None] * np.ones((1, W))  # far at the top, near at the bottom
    rng = np.random.default_rng(0)
    gts = [np.where(rng.random((H, W)) < 0.3, rows, 0.0) for _ in range(3)]  # sparse, different pixels per frame
    np.testing.assert_allclose(E.row_oracle_depth(gts)[1:], rows[1:])  # row 0 (80 m) is outside (1e-3, 80): filled
    m = E.row_oracle_baseline(gts, crop=None)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12) and m["a1"] == 1.0 and m["n_images"] == 3
    assert E.constant_depth_baseline(gts, crop=None)["abs_rel"] > 0.3  # one depth per image cannot do that


def test_row_oracle_median_over_frames_and_nearest_row_fill():
    a = np.zeros((6, 2))
    b = np.zeros((6, 2))
    a[1] = [2.0, 4.0]
    b[1] = [9.0, 0.0]      # row 1: median of 2, 4, 9 = 4 (zeros are "no measurement")
    a[4, 0] = 10.0         # row 4: 10; b[4, 1] beyond max_depth is ignored
    b[4, 1] = 95.0
    # rows 0, 2, 3, 5 have no valid depth: 0 -> row 1, 2 -> row 1 (distance 1), 3 -> row 4 (distance 1),
    # 5 -> row 4; a tie would go to the upper row
    want = np.array([4.0, 4.0, 4.0, 10.0, 10.0, 10.0])[:, None] * np.ones((1, 2))
    np.testing.assert_array_equal(E.row_oracle_depth([a, b]), want)
    c = np.zeros((3, 2))
    c[0, 0], c[2, 1] = 1.0, 5.0
    assert E.row_oracle_depth([c])[1].tolist() == [1.0, 1.0]  # row 1 is as far from row 0 as from row 2: the upper one
    with pytest.raises(ValueError, match="one size"):
        E.row_oracle_depth([a, np.zeros((5, 2))])
    with pytest.raises(ValueError, match="no valid ground-truth pixel"):
        E.row_oracle_depth([np.zeros((4, 4))])


def test_metric_errors():
    gt = sparse_gt()
    with pytest.raises(ValueError, match="shape"):
        E.depth_metrics(gt, gt[:-1])
    with pytest.raises(ValueError, match="no valid ground-truth"):
        E.depth_metrics(np.zeros((20, 20)), np.ones((20, 20)))
    outside = np.zeros((100, 100))
    outside[:10] = 5.0  # only outside the Garg crop
    with pytest.raises(ValueError, match=r"image 1\).*no valid"):
        E.depth_metrics([gt, outside], [gt, outside])
    with pytest.raises(ValueError, match="2 ground-truth maps but 1"):
        E.depth_metrics([gt, gt], [gt])
    bad = gt.copy()
    bad[gt > 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        E.depth_metrics(gt, bad, crop=None)
    with pytest.raises(ValueError, match="crop"):
        E.depth_metrics(gt, gt, crop="kitti")
    with pytest.raises(ValueError, match="N x H x W"):
        E.depth_metrics(np.zeros((2, 3, 4, 5)), np.zeros((2, 3, 4, 5)))


# --------------------------------------------------------------------------------------------
# predict_disparity and flip post-processing
# --------------------------------------------------------------------------------------------

class RampNet(nn.Module):
    """Content-free disparity: ``base`` plus a disocclusion-like ramp on the leftmost ``ramp_cols`` columns."""

    def __init__(self, base=0.05, ramp=0.1, ramp_cols=10):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))
        self.base, self.ramp, self.ramp_cols = base, ramp, ramp_cols
        self.seen_training = None

    def forward(self, img):
        self.seen_training = self.training
        B, _, H, W = img.shape
        d = torch.full((B, 1, H, W), self.base, dtype=img.dtype) + 0 * self.dummy
        k = self.ramp_cols
        d[..., :k] = d[..., :k] + self.ramp * torch.linspace(1.0, 0.1, k, dtype=img.dtype)
        return DepthOutput([d], [d])


def test_post_processing_variants_on_a_left_ramp():
    W = 200  # linspace(0, 1, 200): the left mask is exactly 1 on columns 0..9 (5%)
    net = RampNet(ramp_cols=10).train()
    img = torch.rand(2, 3, 8, W)
    left, right = E.flip_blend_masks(W)
    assert torch.all(left[:10] == 1) and left[10] < 1 and torch.all(left[20:] == 0)
    assert torch.equal(right, left.flip(0))
    raw = E.predict_disparity(net, img, "none")
    assert net.seen_training is False and net.training  # evaluated in eval mode, mode restored
    ramp = raw[..., :10] - 0.05
    swapped = E.predict_disparity(net, img, "swapped")
    assert torch.allclose(swapped, torch.full_like(swapped, 0.05), atol=1e-7)  # ramp removed everywhere
    paper = E.predict_disparity(net, img, "paper")
    assert torch.allclose(paper[..., :10] - 0.05, ramp)  # the text keeps the ramp on the left ...
    assert torch.allclose(paper[..., -10:] - 0.05, ramp.flip(-1))  # ... and adds its mirror on the right
    assert torch.allclose(paper[..., 10:-10], torch.full_like(paper[..., 10:-10], 0.05))
    mean = E.predict_disparity(net, img, "mean")
    assert torch.allclose(mean[..., :10] - 0.05, ramp / 2) and torch.allclose(mean[..., -10:] - 0.05, ramp.flip(-1) / 2)
    assert not raw.requires_grad and not swapped.requires_grad


@pytest.fixture(scope="module")
def small_net():
    torch.manual_seed(0)
    net = DepthNet(base_channels=4, n_levels=4)
    with torch.no_grad():  # make the output depend on the content (the init is nearly constant)
        for p in net.pred:
            p.weight.normal_(0.0, 0.3)
    return net.eval()


def test_flip_identities_with_a_real_network(small_net):
    img = torch.rand(2, 3, 32, 48)
    d = small_net(img).disp_left[0]
    d_fb = small_net(img.flip(-1)).disp_left[0].flip(-1)
    assert not torch.allclose(d, d_fb, atol=1e-4)  # the network is not flip-equivariant: the test has teeth
    mean = E.predict_disparity(small_net, img, "mean")
    assert torch.allclose(mean, 0.5 * (d + d_fb), atol=1e-6)
    paper, swapped = E.predict_disparity(small_net, img, "paper"), E.predict_disparity(small_net, img, "swapped")
    assert torch.allclose(0.5 * (paper + swapped), mean, atol=1e-6)
    # every flip variant is mirror-equivariant: mirroring the input mirrors the result
    for mode, out in (("mean", mean), ("paper", paper), ("swapped", swapped)):
        assert torch.allclose(E.predict_disparity(small_net, img.flip(-1), mode), out.flip(-1), atol=1e-6), mode
    assert not torch.allclose(paper, swapped, atol=1e-4)
    assert torch.allclose(E.predict_disparity(small_net, img, "none"), d, atol=1e-6)


def test_flip_post_processing_of_a_symmetric_image_is_the_mean_and_symmetric(small_net):
    half = torch.rand(1, 3, 32, 24)
    img = torch.cat([half, half.flip(-1)], dim=-1)
    d = small_net(img).disp_left[0]
    mean = E.predict_disparity(small_net, img, "mean")
    assert torch.allclose(mean, 0.5 * (d + d.flip(-1)), atol=1e-6)
    for mode in ("mean", "paper", "swapped"):
        out = E.predict_disparity(small_net, img, mode)
        assert torch.allclose(out, out.flip(-1), atol=1e-6), mode


def test_predict_disparity_any_size_and_errors(small_net):
    out = E.predict_disparity(small_net, torch.rand(1, 3, 37, 53), "swapped")
    assert out.shape == (1, 1, 37, 53) and torch.all(out > 0)
    with pytest.raises(ValueError, match="images"):
        E.predict_disparity(small_net, torch.rand(3, 32, 48))
    with pytest.raises(ValueError, match="post_process"):
        E.predict_disparity(small_net, torch.rand(1, 3, 32, 48), "flip")


def test_disparity_is_resized_before_conversion():
    disp = torch.tensor([[[[0.1, 0.2]]]], dtype=torch.float64)  # fraction of width, 1 x 2
    depth = E.disparity_to_gt_depth(disp, (1, 4), focal_px_gt=100.0, baseline_m=0.5)
    d_up = torch.tensor([0.1, 0.125, 0.175, 0.2], dtype=torch.float64)  # bilinear, align_corners=False
    assert torch.allclose(depth[0, 0, 0], 100.0 * 0.5 / (d_up * 4))
    # depth at the GT resolution does not depend on the network's resolution for a constant disparity
    a = E.disparity_to_gt_depth(torch.full((1, 1, 8, 16), 0.05), (30, 90), 200.0, 0.54)
    assert torch.allclose(a, torch.full_like(a, 200.0 * 0.54 / (0.05 * 90)))


# --------------------------------------------------------------------------------------------
# a tiny KITTI-layout world with exact depth, and the drive evaluation
# --------------------------------------------------------------------------------------------

FX, BASELINE, GT_H, GT_W = 100.0, 0.5, 40, 120


def _write_calib(date_dir: Path, h=GT_H, w=GT_W, fx=FX, b=BASELINE):
    date_dir.mkdir(parents=True, exist_ok=True)
    P2 = [fx, 0, w / 2, 0, 0, fx, h / 2, 0, 0, 0, 1, 0]
    P3 = [fx, 0, w / 2, -fx * b, 0, fx, h / 2, 0, 0, 0, 1, 0]
    eye = "1 0 0 0 1 0 0 0 1"
    (date_dir / "calib_cam_to_cam.txt").write_text(
        f"S_rect_02: {w} {h}\nP_rect_02: {' '.join(map(str, P2))}\nS_rect_03: {w} {h}\n"
        f"P_rect_03: {' '.join(map(str, P3))}\nR_rect_00: {eye}\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(f"R: {eye}\nT: 0 0 0\n")


def oracle_disp(level):
    """The disparity (fraction of width) OracleNet predicts for a uniform image of grey ``level``/255."""
    return 0.02 + 0.1 * level / 255.0


class OracleNet(nn.Module):
    """Disparity from the image's brightness: exact on uniform images."""

    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, img):
        d = 0.02 + 0.1 * img.mean(dim=1, keepdim=True) + 0 * self.dummy
        return DepthOutput([d], [d])


def make_world(root: Path, depth_factor=1.0, n_frames=6):
    """Two drives of uniform grey frames; exact depth = the oracle's depth x ``depth_factor``."""
    date = "2011_01_01"
    _write_calib(root / date)
    levels = {}
    for k, drive in enumerate(("0001", "0002")):
        d = root / date / f"{date}_drive_{drive}_sync"
        for i in range(n_frames):
            level = 40 + 30 * i + 5 * k
            fid = f"{i:010d}"
            for cam in ("02", "03"):
                p = d / f"image_{cam}" / "data" / f"{fid}.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(p), np.full((GT_H, GT_W, 3), level, np.uint8))
            if i % 2 == 0 or drive == "0001":
                depth = np.full((GT_H, GT_W), FX * BASELINE / (oracle_disp(level) * GT_W) * depth_factor, np.float32)
                depth[:3] = 0.0  # no ground truth on the top rows
                dp = d / "depth_02" / "data" / f"{fid}.npy"
                dp.parent.mkdir(parents=True, exist_ok=True)
                np.save(dp, depth)
                if drive == "0001" and i == 1:  # one right-camera ground truth
                    dp3 = d / "depth_03" / "data" / f"{fid}.npy"
                    dp3.parent.mkdir(parents=True, exist_ok=True)
                    np.save(dp3, depth)
            levels[(drive, fid)] = level
    return date, levels


def test_evaluate_drives_metric_depth_is_exact_with_an_oracle(tmp_path):
    make_world(tmp_path)
    res = E.evaluate_drives(OracleNet(), tmp_path, height=16, width=48, post_process="swapped", keep_examples=2)
    assert res["settings"]["n_frames"] == 6 + 3
    assert res["mean"]["metric"]["abs_rel"] < 1e-5 and res["mean"]["metric"]["a1"] == 1.0
    assert res["mean"]["median_scaled"]["abs_rel"] < 1e-5
    assert res["median_ratio"]["mean"] == pytest.approx(1.0, abs=1e-5)
    # uniform depth: the GT-median constant is exact too
    assert res["mean"]["constant_gt_median"]["abs_rel"] < 1e-6
    assert len(res["examples"]) == 2 and res["examples"][0]["depth"].shape == (GT_H, GT_W)
    json.dumps({k: v for k, v in res.items() if k != "examples"})  # JSON-ready


def _row_ramp_world(root: Path, n_frames: int = 2) -> np.ndarray:
    """One drive whose grey level grows down the image, row by row (so OracleNet reads each row's exact
    depth from it), with that exact depth as ground truth. Returns the per-row disparity OracleNet gives."""
    date = "2011_01_01"
    _write_calib(root / date)
    levels = 40.0 + 4.0 * np.arange(GT_H)
    image = np.repeat(levels[:, None, None], GT_W, axis=1).repeat(3, axis=2).astype(np.uint8)
    depth = np.repeat((FX * BASELINE / (oracle_disp(levels) * GT_W))[:, None], GT_W, axis=1).astype(np.float32)
    d = root / date / f"{date}_drive_0001_sync"
    for i in range(n_frames):
        for cam in ("02", "03"):
            p = d / f"image_{cam}" / "data" / f"{i:010d}.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), image)
        (d / "depth_02" / "data").mkdir(parents=True, exist_ok=True)
        np.save(d / "depth_02" / "data" / f"{i:010d}.npy", depth)
    return oracle_disp(levels)


class RowPriorNet(nn.Module):
    """Disparity from the row alone, whatever the image shows: the ground-plane cue at its purest."""

    def __init__(self, disp_by_row: np.ndarray):
        super().__init__()
        self.register_buffer("disp_by_row", torch.as_tensor(disp_by_row, dtype=torch.float32).view(1, 1, -1, 1))

    def forward(self, img):
        d = F.interpolate(self.disp_by_row, size=(img.shape[2], 1), mode="bilinear", align_corners=False)
        d = d.expand(img.shape[0], 1, img.shape[2], img.shape[3])
        return DepthOutput([d], [d])


def test_shift_rows_moves_the_image_and_its_ground_truth_together(tmp_path):
    """A network that reads depth from the image follows a shifted scene; one that reads it from the row
    alone does not: the probe separates the two."""
    disp_by_row = _row_ramp_world(tmp_path)
    kw = dict(height=20, width=60, crop=None, median_scaling=False)
    for shift in (0, 6, -6):
        res = E.evaluate_drives(OracleNet(), tmp_path, shift_rows=shift, **kw)
        assert res["mean"]["metric"]["abs_rel"] < 0.02, shift  # the scene moved, the image-reading network with it
        assert res["settings"]["shift_rows"] == shift
    row_prior = RowPriorNet(disp_by_row)
    assert E.evaluate_drives(row_prior, tmp_path, shift_rows=0, **kw)["mean"]["metric"]["abs_rel"] < 0.02
    for shift in (6, -6):  # the row prior stays where it was while the ground truth moved
        assert E.evaluate_drives(row_prior, tmp_path, shift_rows=shift, **kw)["mean"]["metric"]["abs_rel"] > 0.1
    with pytest.raises(DataError, match="shift_rows"):
        E.evaluate_drives(OracleNet(), tmp_path, shift_rows=GT_H, **kw)


def test_ratio_by_depth_band_closed_form():
    from vdepth.metrics import ratio_by_depth_band, valid_pairs

    gt = [np.array([2.0, 4.0, 10.0, 30.0]), np.array([5.0, 50.0])]
    pred = [np.array([1.0, 4.0, 5.0, 30.0]), np.array([5.0, 25.0])]  # ratios 2, 1, 2, 1 | 1, 2
    res = ratio_by_depth_band(gt, pred, [0, 8, 20, 80, 100])
    assert res["n_pixels"] == 6 and res["pooled_median_ratio"] == 1.5
    assert [b["median_ratio"] for b in res["bands"]] == [1.0, 2.0, 1.5, None]  # 0-8 m: 2, 1, 1; 8-20: 2; 20-80: 1, 2
    assert [round(b["share"], 3) for b in res["bands"]] == [0.5, 0.167, 0.333, 0.0]
    with pytest.raises(ValueError, match="increasing"):
        ratio_by_depth_band(gt, pred, [0, 8, 8])
    # valid_pairs: what image_depth_metrics scores, the prediction clamped to the range
    g, p = valid_pairs(np.array([[0.0, 5.0, 90.0]]), np.array([[3.0, 200.0, 4.0]]), 1e-3, 80.0, None)
    assert g.tolist() == [5.0] and p.tolist() == [80.0]


def test_evaluate_drives_depth_bands_find_a_scale_error(tmp_path):
    make_world(tmp_path, depth_factor=2.0)  # the ground truth twice as far as the oracle says
    res = E.evaluate_drives(OracleNet(), tmp_path, height=16, width=48, depth_bands=(0, 20, 40, 1000), max_depth=1000)
    assert res["depth_bands"]["pooled_median_ratio"] == pytest.approx(2.0, rel=1e-4)
    assert all(b["median_ratio"] == pytest.approx(2.0, rel=1e-4) for b in res["depth_bands"]["bands"] if b["share"] > 0)
    assert sum(b["share"] for b in res["depth_bands"]["bands"]) == pytest.approx(1.0)
    assert "depth_bands" not in E.evaluate_drives(OracleNet(), tmp_path, height=16, width=48)


def test_depth_ceiling_closed_form_and_errors():
    from vdepth.metrics import depth_ceiling

    res = depth_ceiling([np.array([[10.0, 9.9], [5.0, 9.7]]), np.array([10.0])])
    assert res == {"largest_m": 10.0, "share_within": 0.6, "within": 0.02, "n_pixels": 5}  # 10, 9.9, 10 of 5
    assert depth_ceiling([np.array([10.0, 9.7])], within=0.05)["share_within"] == 1.0
    for bad in ([], [np.array([1.0, 0.0])], [np.array([np.inf])]):
        with pytest.raises(ValueError, match="depth_ceiling"):
            depth_ceiling(bad)
    with pytest.raises(ValueError, match="within"):
        depth_ceiling([np.array([1.0])], within=1.5)


class CeilingNet(OracleNet):
    """The oracle below the middle row; above it the disparity a dead decoder gives: one constant."""

    def forward(self, img):
        d = super().forward(img).disp_left[0].clone()
        d[..., : d.shape[-2] // 2, :] = 0.01
        return DepthOutput([d], [d])


def test_evaluate_drives_depth_ceiling_finds_a_plateau(tmp_path):
    make_world(tmp_path)
    plain = E.evaluate_drives(OracleNet(), tmp_path, height=16, width=48, depth_bands=(0, 1000), max_depth=1000,
                              keep_examples=12)
    # uniform frames: the darkest one (level 40) is the farthest; the next darkest (45) is 5 % nearer
    n = plain["settings"]["n_frames"]
    assert n >= 6 and plain["depth_ceiling"]["share_within"] == pytest.approx(1 / n)
    assert plain["depth_ceiling"]["largest_m"] == pytest.approx(max(e["depth"].max() for e in plain["examples"]), rel=1e-5)
    assert plain["depth_ceiling"]["n_pixels"] == n * 16 * 48
    capped = E.evaluate_drives(CeilingNet(), tmp_path, height=16, width=48, depth_bands=(0, 1000), max_depth=1000)
    assert capped["depth_ceiling"]["share_within"] == pytest.approx(0.5)  # the upper half of every frame
    assert capped["depth_ceiling"]["largest_m"] > 2 * plain["depth_ceiling"]["largest_m"]


def test_shift_down():
    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    assert np.array_equal(E.shift_down(a, 1, repeat_edge=False), [[0, 0, 0], [0, 1, 2], [3, 4, 5], [6, 7, 8]])
    assert np.array_equal(E.shift_down(a, 2, repeat_edge=True), [[0, 1, 2], [0, 1, 2], [0, 1, 2], [3, 4, 5]])
    assert np.array_equal(E.shift_down(a, -1, repeat_edge=True), [[3, 4, 5], [6, 7, 8], [9, 10, 11], [9, 10, 11]])
    assert np.array_equal(E.shift_down(a, 0, repeat_edge=False), a)


def test_evaluate_drives_metric_vs_median_scaled(tmp_path):
    make_world(tmp_path, depth_factor=2.0)  # the prediction is half the true depth
    res = E.evaluate_drives(OracleNet(), tmp_path, drives=["2011_01_01_drive_0001_sync"], height=16, width=48,
                            max_frames=4)
    assert res["settings"]["n_frames"] == 4 and res["settings"]["drives"] == ["2011_01_01_drive_0001_sync"]
    assert res["mean"]["metric"]["abs_rel"] == pytest.approx(0.5, abs=1e-5)
    assert res["mean"]["median_scaled"]["abs_rel"] < 1e-5
    assert res["median_ratio"]["mean"] == pytest.approx(2.0, rel=1e-5)
    assert [f["frame"] for f in res["frames"]] == ["0000000000", "0000000002", "0000000003", "0000000005"]
    only = E.evaluate_drives(OracleNet(), tmp_path, height=16, width=48, median_scaling=False, max_frames=2)
    assert set(only["mean"]) == {"metric", "constant_gt_median"} and "median_ratio" not in only


def test_evaluate_drives_with_a_split_file(tmp_path):
    date, _ = make_world(tmp_path)
    split = tmp_path / "split.txt"
    split.write_text(f"{date}/{date}_drive_0002_sync 4 l\n{date}/{date}_drive_0001_sync 1 r\n"
                     f"{date}/{date}_drive_0001_sync 3 r\n")
    res = E.evaluate_drives(OracleNet(), tmp_path, split=split, height=16, width=48)
    assert [(f["drive"][-9:], f["frame"], f["cam"]) for f in res["frames"]] == [
        ("0002_sync", "0000000004", 2), ("0001_sync", "0000000001", 3)]
    assert res["settings"]["skipped"] == [f"{date}_drive_0001_sync 0000000003"]  # no right-camera ground truth
    assert res["mean"]["metric"]["abs_rel"] < 1e-5  # the right camera's focal length and image were used
    split.write_text(f"{date}/{date}_drive_0002_sync 4 l\n{date}/{date}_drive_0009_sync 1 l\n")
    with pytest.raises(FileNotFoundError, match="1 of 2 frames"):
        E.evaluate_drives(OracleNet(), tmp_path, split=split, height=16, width=48)


def test_evaluate_drives_errors(tmp_path):
    make_world(tmp_path)
    with pytest.raises(FileNotFoundError, match="not found"):
        E.evaluate_drives(OracleNet(), tmp_path, drives=["nope"], height=16, width=48)
    with pytest.raises(ValueError, match="post_process"):
        E.evaluate_drives(OracleNet(), tmp_path, height=16, width=48, post_process="both")


# --------------------------------------------------------------------------------------------
# pose
# --------------------------------------------------------------------------------------------

def trajectory(n=8, seed=0) -> np.ndarray:
    """``T_world_cam`` of a camera driving forward with small turns, in an arbitrary world frame."""
    rng = np.random.default_rng(seed)
    vec = torch.zeros(n, 6, dtype=torch.float64)
    vec[:, 2] = torch.arange(n) * 1.0
    vec[:, 0] = torch.tensor(rng.normal(0, 0.1, n))
    vec[:, 4] = torch.tensor(np.cumsum(rng.normal(0, 0.05, n)))
    T = pose_vec2mat(vec)
    G = pose_vec2mat(torch.tensor([[5.0, -2.0, 3.0, 0.3, -0.2, 1.0]], dtype=torch.float64))
    return (G @ T).numpy()


def test_pose_ate_exact_scaled_and_reframed_is_zero():
    gt = trajectory(5)
    assert E.pose_ate(gt, gt) == pytest.approx(0.0, abs=1e-12)
    rebased = np.linalg.inv(gt[0]) @ gt  # the prediction in its own first frame, at another scale
    rebased[:, :3, 3] *= 0.37
    assert E.pose_ate(rebased, gt) == pytest.approx(0.0, abs=1e-10)


def test_pose_ate_known_error():
    N = 5
    gt = np.tile(np.eye(4), (N, 1, 1))
    gt[:, 2, 3] = np.arange(N)  # straight along z
    e = np.array([0.0, 0.1, -0.2, 0.3, 0.0])
    pred = gt.copy()
    pred[:, 0, 3] = e  # lateral errors, the first frame exact
    A, Ee = np.sum(np.arange(N) ** 2.0), np.sum(e ** 2)
    s = A / (A + Ee)  # least-squares scale
    expected = np.sqrt((s - 1) ** 2 * A + s ** 2 * Ee) / N  # SfMLearner: sqrt(sum |err|^2) / N
    assert E.pose_ate(pred, gt) == pytest.approx(expected, rel=1e-12)
    assert E.pose_ate(pred, gt) > 0.01
    m = E.mean_pose_ate([pred, gt], [gt, gt])
    assert m["mean"] == pytest.approx(expected / 2) and m["n"] == 2
    with pytest.raises(ValueError, match="same number"):
        E.pose_ate(pred[:4], gt)
    with pytest.raises(ValueError, match="N x 4 x 4"):
        E.pose_ate(np.eye(4), np.eye(4))


def test_pose_ate_unscaled_and_scale_ratio():
    gt = trajectory(5)
    half = np.linalg.inv(gt[0]) @ gt  # the prediction: the right path, in its own first frame, at half the scale
    half[:, :3, 3] /= 2
    assert E.pose_ate(half, gt) == pytest.approx(0.0, abs=1e-12)
    assert E.pose_scale_ratio(half, gt) == pytest.approx(2.0, rel=1e-12)
    xyz = (np.linalg.inv(gt[0]) @ gt)[:, :3, 3]
    expected = np.sqrt(np.sum((xyz / 2 - xyz) ** 2)) / 5  # SfMLearner's normalisation, no scaling
    assert E.pose_ate(half, gt, align_scale=False) == pytest.approx(expected, rel=1e-12) and expected > 0.1
    assert E.pose_scale_ratio(gt, half) == pytest.approx(0.5, rel=1e-12)
    assert E.pose_ate(gt, gt, align_scale=False) == pytest.approx(0.0, abs=1e-12)
    m = E.mean_pose_ate([half, gt], [gt, gt])
    assert m["mean"] == pytest.approx(0.0, abs=1e-12) and m["mean_unscaled"] == pytest.approx(expected / 2)
    assert m["scale_ratio"]["max"] == pytest.approx(2.0) and m["scale_ratio"]["min"] == pytest.approx(1.0)
    assert m["per_snippet_unscaled"][1] == pytest.approx(0.0, abs=1e-12)


class OraclePoseNet(nn.Module):
    """Exact ``T_src_tgt`` pose vectors, reading each frame's index from its grey level (index * 10 / 255)."""

    def __init__(self, T_world_cam: np.ndarray, n_frames=3):
        super().__init__()
        self.n_src = n_frames - 1
        self.T = torch.tensor(T_world_cam)
        self.dummy = nn.Parameter(torch.zeros(()))

    def _index(self, img):
        return int(round(float(img.mean()) * 255.0 / 10.0))

    def forward(self, tgt, srcs):
        poses = []
        for b in range(tgt.shape[0]):
            t = self._index(tgt[b])
            row = [invert_pose(self.T[self._index(s)][None])[0] @ self.T[t] for s in srcs[b]]
            poses.append(mat2pose_vec(torch.stack(row)))
        return PoseMaskOutput(torch.stack(poses).float(), None)


@pytest.mark.parametrize("n_frames", [3, 5])
def test_snippet_trajectory_from_exact_relative_poses(n_frames):
    T = trajectory(5)
    frames = torch.stack([torch.full((3, 8, 8), i * 10 / 255.0) for i in range(5)])
    net = OraclePoseNet(T, n_frames)
    T_0_i = E.predict_snippet_trajectory(net, frames).numpy()
    expected = np.linalg.inv(T[0]) @ T
    assert np.allclose(T_0_i, expected, atol=1e-5)
    assert E.pose_ate(T_0_i, T) < 1e-5


def _drive_with_poses(root, n_frames: int, seed: int):
    """A one-drive tree whose frame i is grey level 10 i (read by OraclePoseNet), with poses_02.txt."""
    date = "2011_01_01"
    _write_calib(root / date)
    T = trajectory(n_frames, seed=seed)
    d = root / date / f"{date}_drive_0001_sync"
    for i in range(n_frames):
        p = d / "image_02" / "data" / f"{i:010d}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.full((GT_H, GT_W, 3), i * 10, np.uint8))
    np.savetxt(d / "poses_02.txt", T[:, :3, :4].reshape(n_frames, 12))
    return d, T


def test_evaluate_pose_on_a_world_with_poses(tmp_path):
    d, T = _drive_with_poses(tmp_path, 7, seed=1)
    assert np.allclose(E.read_poses(d / "poses_02.txt"), T)
    res = E.evaluate_pose(OraclePoseNet(T), tmp_path, height=16, width=48, snippet_length=5, stride=1)
    assert res["n"] == 3 and res["mean"] < 1e-5
    # with a depth network: uniform grey frames place no factor inside the range, so the consensus keeps the exact poses
    from vdepth.config import config_from_dict
    from vdepth.models import build_depth_net

    depth_net = build_depth_net(config_from_dict({"model": {"base_channels": 4, "n_levels": 4}})).eval()
    res = E.evaluate_pose(OraclePoseNet(T), tmp_path, height=16, width=48, snippet_length=5, stride=1, depth_net=depth_net)
    assert res["consensus"]["factor"]["min"] == res["consensus"]["factor"]["max"] == 1.0
    assert res["consensus"]["mean_unscaled"] == pytest.approx(res["mean_unscaled"], abs=1e-12)
    (d / "poses_02.txt").write_text("1 2 3\n")
    with pytest.raises(DataError, match="poses_02.txt, line 1: expected 12 numbers"):
        E.read_poses(d / "poses_02.txt")
    with pytest.raises(DataError, match="missing.txt"):
        E.read_poses(d / "missing.txt")


def test_evaluate_pose_with_frames_two_apart_from_a_first_frame(tmp_path):
    """frame_step=2 scores snippets of frames 0, 2, 4, 6, 8 (shifted by first_frame) against the poses of
    those frames: an exact pose network stays exact, and a wrong pairing of frames and poses would not."""
    _, T = _drive_with_poses(tmp_path, 12, seed=2)
    res = E.evaluate_pose(OraclePoseNet(T), tmp_path, height=16, width=48, snippet_length=5, stride=1,
                          frame_step=2, first_frame=1)
    assert res["n"] == 3 and res["frame_step"] == 2 and res["mean"] < 1e-5  # snippets from frames 1, 2, 3
    assert E.evaluate_pose(OraclePoseNet(T), tmp_path, height=16, width=48, snippet_length=5, stride=1,
                           first_frame=5)["n"] == 3  # consecutive frames from 5: 5-9, 6-10, 7-11
    with pytest.raises(ValueError, match="no 5-frame snippet"):
        E.evaluate_pose(OraclePoseNet(T), tmp_path, height=16, width=48, snippet_length=5, frame_step=3)
    with pytest.raises(ValueError, match="frame_step"):
        E.evaluate_pose(OraclePoseNet(T), tmp_path, height=16, width=48, snippet_length=5, frame_step=0)


# --------------------------------------------------------------------------------------------
# reporting and CLI
# --------------------------------------------------------------------------------------------

def test_format_table_and_atomic_json(tmp_path):
    mean = {"metric": dict.fromkeys(E.METRIC_NAMES, 0.5), "constant_gt_median": dict.fromkeys(E.METRIC_NAMES, 0.25)}
    text = E.format_table(mean)
    assert "Abs Rel" in text and "metric (no scaling)" in text and "0.250" in text
    assert E.format_table(mean, markdown=True).startswith("| ")
    out = tmp_path / "sub" / "r.json"
    E.write_json_atomic({"a": 1}, out)
    assert json.loads(out.read_text()) == {"a": 1} and os.listdir(out.parent) == ["r.json"]


def test_image_gain_darkens_or_brightens_what_the_network_sees(tmp_path):
    """--gain: the image times the gain, clipped to [0, 1], reaches the network; the ground truth does not move.
    OracleNet reads depth from the brightness, so it is exact at gain 1 and off by a closed form otherwise."""
    _, levels = make_world(tmp_path)
    kw = dict(height=16, width=48, drives=["2011_01_01_drive_0001_sync"], crop=None, median_scaling=False)
    assert E.evaluate_drives(OracleNet(), tmp_path, image_gain=1.0, **kw)["mean"]["metric"]["abs_rel"] < 1e-5
    for gain in (0.5, 10.0):  # 10: every grey level clips to white
        res = E.evaluate_drives(OracleNet(), tmp_path, image_gain=gain, **kw)
        assert res["settings"]["image_gain"] == gain
        # depth = f b / (d W): Abs Rel = |d_true / d_seen - 1| per frame
        want = np.mean([abs(oracle_disp(lv) / oracle_disp(min(255.0, lv * gain)) - 1.0)
                        for (drive, _), lv in levels.items() if drive == "0001"])
        assert res["mean"]["metric"]["abs_rel"] == pytest.approx(want, rel=1e-3)
    with pytest.raises(ValueError, match="image_gain"):
        E.evaluate_drives(OracleNet(), tmp_path, image_gain=0.0, **kw)


def _checkpoint(tmp_path, root):
    from vdepth.train import build_models, config_from_dict

    cfg = {"data": {"root": str(root), "height": 16, "width": 48}, "model": {"base_channels": 4, "n_levels": 4}}
    depth_net, pose_net = build_models(config_from_dict(cfg))
    ckpt = tmp_path / "ckpt.pt"
    torch.save({"config": cfg, "depth_net": depth_net.state_dict(),
                "pose_net": None if pose_net is None else pose_net.state_dict()}, ckpt)
    return ckpt


def test_frame_span_keeps_the_frame_numbers_asked_for(tmp_path, capsys):
    """frame_span / --frames: only those frame numbers of every selected drive, before --max-frames thins
    them; a span with none is an error naming what there is; --frames with --make3d or --pose is refused."""
    from vdepth import cli

    date, _ = make_world(tmp_path / "world")
    root = tmp_path / "world"
    kw = dict(height=16, width=48, median_scaling=False)
    res = E.evaluate_drives(OracleNet(), root, frame_span=(2, 4), **kw)
    scored = sorted((f["drive"][-9:-5], int(f["frame"])) for f in res["frames"])
    assert scored == [("0001", 2), ("0001", 3), ("0001", 4), ("0002", 2), ("0002", 4)]  # 0002 has even frames only
    assert res["settings"]["frame_span"] == [2, 4] and res["settings"]["n_frames"] == 5
    thinned = E.evaluate_drives(OracleNet(), root, drives=[f"{date}_drive_0001_sync"], frame_span=(1, 5), max_frames=2, **kw)
    assert [int(f["frame"]) for f in thinned["frames"]] == [1, 5]
    with pytest.raises(InputError, match=f"--frames 3-3: no frame with ground truth numbered 3-3; the selection has "
                                         f"{date}_drive_0002_sync 0..4"):
        E.evaluate_drives(OracleNet(), root, drives=[f"{date}_drive_0002_sync"], frame_span=(3, 3), **kw)
    ckpt = _checkpoint(tmp_path, root)
    out = tmp_path / "res.json"
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(root), "--drives", f"{date}_drive_0001_sync",
                   "--frames", "2-4", "--metric-only", "--device", "cpu", "--out", str(out)])
    res = json.loads(out.read_text())
    assert rc == 0 and [int(f["frame"]) for f in res["frames"]] == [2, 3, 4] and res["settings"]["frame_span"] == [2, 4]
    capsys.readouterr()
    for extra in (["--frames", "4-2"], ["--frames", "2-4", "--pose"], ["--frames", "2-4", "--make3d", str(tmp_path)]):
        rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(root), *extra])
        assert rc == 2 and "--frames" in capsys.readouterr().err


def test_cli_zoomed_views_change_the_depth_and_are_recorded(tmp_path, capsys):
    """--zoomed-views ZOOM wraps the network (vdepth.zoomed_views): other depths, the factor in the settings
    and a line saying so; a factor of 1 or less is refused before the checkpoint is read."""
    from vdepth import cli

    date, _ = make_world(tmp_path / "world")
    root = tmp_path / "world"
    ckpt = _checkpoint(tmp_path, root)
    results = {}
    for extra in ([], ["--zoomed-views", "1.25"]):
        out = tmp_path / f"res{len(extra)}.json"
        rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(root), "--max-frames", "3", "--metric-only",
                       "--device", "cpu", "--out", str(out), *extra])
        assert rc == 0
        results[len(extra)] = json.loads(out.read_text())
    assert results[0]["settings"]["zoomed_views"] is None and results[2]["settings"]["zoomed_views"] == 1.25
    assert results[0]["mean"]["metric"]["abs_rel"] != results[2]["mean"]["metric"]["abs_rel"]
    assert "four corner zoom-ins by 1.25 (--zoomed-views)" in capsys.readouterr().out
    for bad in ("1", "0.5", "nan"):
        rc = cli.main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt"), "--data", str(root),
                       "--zoomed-views", bad])
        assert rc == 2 and "--zoomed-views" in capsys.readouterr().err


def test_cli_writes_json(tmp_path, capsys):
    pytest.importorskip("vdepth.train")
    from vdepth import cli

    date, _ = make_world(tmp_path / "world")
    drive_dir = tmp_path / "world" / date / f"{date}_drive_0001_sync"
    np.savetxt(drive_dir / "poses_02.txt", trajectory(6)[:, :3, :4].reshape(6, 12))
    ckpt = _checkpoint(tmp_path, tmp_path / "world")
    out = tmp_path / "res.json"
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--pose", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "metric (no scaling)" in printed and "median-scaled" in printed and "constant = GT median" in printed
    assert "(poses_02.txt): ATE over 1 5-frame snippets scale-aligned" in printed and "unscaled" in printed
    res = json.loads(out.read_text())
    assert res["settings"]["n_frames"] == 3 and res["settings"]["height"] == 16
    assert set(res["mean"]) == {"metric", "median_scaled", "constant_gt_median"}
    assert res["pose"]["n"] == 1 and res["pose"]["mean"] > 0
    assert res["pose"]["consensus"]["automask"] is False and res["pose"]["consensus"]["max_depth_m"] is None  # the defaults
    # snippets from the second frame on, one starting at every frame: frames 1-5 only (6 frames)
    for start, n in ((0, 2), (1, 1)):
        rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                       "--device", "cpu", "--pose", "--pose-from", str(start), "--pose-stride", "1",
                       "--consensus-mask", "auto", "--out", str(out)])
        pose = json.loads(out.read_text())["pose"]
        assert rc == 0 and pose["n"] == n and pose["consensus"]["automask"] is True
    assert "depth consensus, auto-masked" in capsys.readouterr().out
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--pose", "--pose-refine", "--pose-refine-decay", "--out", str(out)])
    refined = json.loads(out.read_text())["pose"]["refined"]
    assert rc == 0 and refined["mean_unscaled"] >= refined["mean"] and len(refined["per_snippet_unscaled"]) == 1
    assert "refined by direct alignment, rates decayed" in capsys.readouterr().out and refined["options"] == {"lr_decay": True}
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--pose", "--pose-refine", "--pose-refine-mask", "auto", "--pose-refine-max-depth", "25",
                   "--out", str(out)])
    assert rc == 0 and json.loads(out.read_text())["pose"]["refined"]["options"] == {"automask": True, "max_depth_m": 25.0}
    assert "refined by direct alignment, auto-masked, pixels nearer than 25 m:" in capsys.readouterr().out
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--pose", "--pose-refine", "--pose-refine-starts", "0.8,1,1.25",
                   "--pose-refine-crop", "garg", "--pose-refine-trim", "0.2", "--pose-network-scale", "0.5", "--out", str(out)])
    pose = json.loads(out.read_text())["pose"]
    assert rc == 0 and pose["refined"]["options"] == {"starts": [0.8, 1.0, 1.25], "crop": "garg", "trim": 0.2}
    assert pose["network_scale"] == 0.5
    printed = capsys.readouterr().out
    assert "started at 0.8/1/1.25x, inside the garg crop, the worst 20% trimmed" in printed and "the network's translations times 0.5" in printed
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--pose", "--consensus-max-depth", "30", "--out", str(out)])
    assert rc == 0 and json.loads(out.read_text())["pose"]["consensus"]["max_depth_m"] == 30.0
    assert "pixels nearer than 30 m" in capsys.readouterr().out
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--shift-rows", "2",
                   "--reference", "sgbm"])
    assert rc == 2 and "--shift-rows applies to" in capsys.readouterr().err
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--gain", "0.5",
                   "--reference", "sgbm"])
    assert rc == 2 and "--gain applies to" in capsys.readouterr().err
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--gain", "0.5", "--out", str(out)])
    assert rc == 0 and json.loads(out.read_text())["settings"]["image_gain"] == 0.5
    assert "every image multiplied by 0.5" in capsys.readouterr().out
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--max-frames", "3",
                   "--device", "cpu", "--depth-bands", "0,20,1000", "--max-depth", "1000", "--out", str(out)])
    assert rc == 0 and len(json.loads(out.read_text())["depth_bands"]["bands"]) == 2
    assert "LiDAR / predicted depth, median over" in capsys.readouterr().out
    for option, value in (("--pose-from", "-1"), ("--pose-stride", "0"), ("--consensus-max-depth", "-5"),
                          ("--consensus-max-depth", "inf"), ("--depth-bands", "8,0"), ("--depth-bands", "5"),
                          ("--pose-refine-decay", None), ("--pose-refine-mask", "auto"), ("--pose-refine-max-depth", "25"),
                          ("--pose-refine-max-depth", "0"), ("--pose-refine-starts", "1,2"),
                          ("--pose-refine-starts", "1,-2"), ("--pose-network-scale", "0"), ("--pose-refine-crop", "garg"),
                          ("--pose-refine-trim", "0.2"), ("--pose-refine-trim", "1"), ("--gain", "0"), ("--gain", "nan")):
        rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--pose", option]
                      + ([] if value is None else [value]))
        assert rc == 2 and option in capsys.readouterr().err
    rc = cli.main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt"), "--data", str(tmp_path / "world")])
    assert rc == 2
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tmp_path / "world"), "--drives", "nope"])
    assert rc == 2 and "'nope' not found" in capsys.readouterr().err


def test_resolve_split(tmp_path, monkeypatch):
    (tmp_path / "eigen_test_files.txt").write_text("")
    monkeypatch.setenv("VDEPTH_SPLITS_DIR", str(tmp_path))
    assert E.resolve_split("eigen") == tmp_path / "eigen_test_files.txt"
    assert E.resolve_split(tmp_path / "eigen_test_files.txt") == tmp_path / "eigen_test_files.txt"
    with pytest.raises(FileNotFoundError, match="VDEPTH_SPLITS_DIR"):
        E.resolve_split("zhou")


# --------------------------------------------------------------------------------------------
# real data (the KITTI subset's LiDAR clip)
# --------------------------------------------------------------------------------------------

@pytest.mark.kitti
@pytest.mark.skipif(not os.environ.get("VDEPTH_KITTI_ROOT"), reason="VDEPTH_KITTI_ROOT is not set (real KITTI subset)")
def test_lidar_clip_constant_baseline_and_self_evaluation():
    from vdepth.data import kitti

    root = os.environ["VDEPTH_KITTI_ROOT"]
    d = kitti.get_drive(kitti.find_drives(root), "2011_09_26_drive_sfnd_sync")  # the LiDAR clip, by name
    assert len(d.velodyne_frames) == 20
    calib = kitti.read_calib(Path(d.path).parent)
    gts = [kitti.load_gt_depth(d, f, calib) for f in d.velodyne_frames]
    self_eval = E.depth_metrics(gts, gts)
    assert self_eval["abs_rel"] == 0.0 and self_eval["a1"] == 1.0
    base = E.constant_depth_baseline(gts)
    assert 0.25 < base["abs_rel"] < 0.45  # about 0.35 on the sfnd clip


@pytest.mark.kitti
@pytest.mark.skipif(not (os.environ.get("VDEPTH_KITTI_ROOT") and os.environ.get("VDEPTH_SPLITS_DIR")),
                    reason="VDEPTH_KITTI_ROOT / VDEPTH_SPLITS_DIR are not set (real KITTI and split lists)")
def test_eigen_split_needs_the_full_dataset():
    from vdepth.data import kitti

    root = os.environ["VDEPTH_KITTI_ROOT"]
    entries = kitti.read_split(E.resolve_split("eigen"))
    assert len(entries) == 697
    try:
        kitti.check_split(root, entries)
    except FileNotFoundError:
        with pytest.raises(FileNotFoundError, match="of 697 frames are not under"):
            E.evaluate_drives(OracleNet(), root, split="eigen", height=16, width=48)
    else:
        pytest.skip("the full Eigen test split is present: evaluated by vdepth evaluate --split eigen, not by a unit test")


@pytest.mark.kitti
@pytest.mark.skipif(not os.environ.get("VDEPTH_KITTI_ROOT"), reason="VDEPTH_KITTI_ROOT is not set (real KITTI subset)")
def test_a_2011_09_26_checkpoint_on_the_2011_09_30_drive_uses_that_drives_calibration(tmp_path):
    """A checkpoint trained on 2011_09_26 data (focal 721.54 px, baseline 0.533 m, 1242 wide) scored on
    2011_09_30_drive_0016: metres come from 0016's own camera, 707.09 px and 0.538 m at 1226 px."""
    import dataclasses

    from vdepth.data import kitti
    from vdepth.inference import disparity_to_gt_depth, load_for_inference
    from vdepth.train import build_models, load_config

    root = os.environ["VDEPTH_KITTI_ROOT"]
    cfg = load_config(None, [f"data.root={root}", "data.train_drives=['2011_09_26_drive_0001_sync']",
                             "data.height=64", "data.width=192", "model.base_channels=4", "model.n_levels=4",
                             f"runtime.out_dir={tmp_path / 'run'}"])
    torch.manual_seed(0)
    net, _ = build_models(cfg)
    ckpt = tmp_path / "model.pt"
    torch.save({"config": dataclasses.asdict(cfg), "depth_net": net.state_dict(),
                "camera": {"focal_over_width": 721.5377 / 1242, "baseline_m": 0.5327}}, ckpt)
    net, _, height, width = load_for_inference(ckpt)
    drive = "2011_09_30_drive_0016_sync"
    res = E.evaluate_drives(net, root, drives=[drive], height=height, width=width, post_process="none",
                            median_scaling=False, max_frames=1, keep_examples=1)
    (ex,) = res["examples"]
    assert ex["gt"].shape == (370, 1226) and ex["depth"].shape == (370, 1226)
    cam = kitti.drive_camera(kitti.get_drive(kitti.find_drives(root), drive))
    assert cam.focal_px == pytest.approx(707.09, abs=0.01) and cam.baseline_m == pytest.approx(0.5379, abs=1e-3)
    disp = torch.from_numpy(ex["disp"])[None, None]
    own = disparity_to_gt_depth(disp, (370, 1226), 707.0912, 0.5379)[0, 0].numpy()
    theirs = disparity_to_gt_depth(disp, (370, 1226), 721.5377 * 1226 / 1242, 0.5327)[0, 0].numpy()
    np.testing.assert_allclose(ex["depth"], own, rtol=1e-4)
    assert np.abs(ex["depth"] / theirs - 1).min() > 0.002  # the training date's f b / W would be 0.25% off


def test_pairs_script_scores_every_network_and_every_pair(tmp_path, capsys):
    """docs/pairs_h9.py: two runs of two networks give 4 networks and 6 pairs, each pair's number that of
    vdepth evaluate on the two networks as one; a folder without train/last.pt is refused, naming it."""
    import importlib.util

    from tiny_kitti import DATE, add_velodyne, make_tiny_kitti
    from vdepth.inference import load_for_inference
    from vdepth.train import build_models, config_from_dict

    root = make_tiny_kitti(tmp_path / "kitti", n_frames=4, height=32, width=96)
    add_velodyne(root / DATE / f"{DATE}_drive_0001_sync", range(4))
    cfg = {"data": {"root": str(root), "height": 32, "width": 96}, "model": {"base_channels": 4, "n_levels": 5}}
    for k, (run, member) in enumerate(itertools.product(("a", "b"), ("train", "train_member1"))):
        torch.manual_seed(k)
        depth_net, pose_net = build_models(config_from_dict(cfg))
        for p in depth_net.pred:  # away from the untrained constant, so the networks differ
            torch.nn.init.normal_(p.weight, 0.0, 0.3)
        (tmp_path / run / member).mkdir(parents=True)
        torch.save({"config": cfg, "depth_net": depth_net.state_dict(), "pose_net": pose_net.state_dict()},
                   tmp_path / run / member / "last.pt")
    spec = importlib.util.spec_from_file_location("pairs_h9", Path(__file__).resolve().parents[1] / "docs" / "pairs_h9.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    records = script.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--data", str(root),
                           "--drive", f"{DATE}_drive_0001_sync", "--frames", "1-3", "--below", "100",
                           "--subsets", "3"])
    assert [len(r["networks"]) for r in records] == [1] * 4 + [2] * 6 and all(r["n_frames"] == 3 for r in records)
    assert len({r["abs_rel"] for r in records}) > 1
    pair = next(r for r in records if r["networks"] == ["a:1", "b:0"])
    net, _, h, w = load_for_inference([tmp_path / "a" / "train_member1" / "last.pt", tmp_path / "b" / "train" / "last.pt"])
    (tmp_path / "split.txt").write_text("".join(f"{DATE}/{DATE}_drive_0001_sync {f} l\n" for f in (1, 2, 3)))
    direct = E.evaluate_drives(net, root, split=tmp_path / "split.txt", height=h, width=w, median_scaling=False)
    assert pair["abs_rel"] == round(direct["mean"]["metric"]["abs_rel"], 4)
    *_, summary_line, subsets_line = capsys.readouterr().out.splitlines()
    assert summary_line.startswith("6 pairs: mean") and summary_line.endswith("; 6 below 100")
    # four choices of three networks, each the mean of its three pairs (by hand, from the printed pairs)
    by_pair = {tuple(r["networks"]): r["abs_rel"] for r in records if len(r["networks"]) == 2}
    labels = ["a:0", "a:1", "b:0", "b:1"]
    means = sorted(np.mean([by_pair[p] for p in itertools.combinations(c, 2)]) for c in itertools.combinations(labels, 3))
    found = re.match(r"4 choices of 3 networks, mean of their pairs: mean (\S+), sd (\S+), range (\S+)-(\S+), "
                     r"5th percentile (\S+)$", subsets_line)
    mean, sd, lo, hi, p5 = (float(v) for v in found.groups())
    assert mean == pytest.approx(np.mean(means), abs=2e-4) and sd == pytest.approx(np.std(means, ddof=1), abs=2e-4)
    assert (lo, hi) == pytest.approx((means[0], means[-1]), abs=2e-4)
    assert p5 == pytest.approx(means[0] + 0.15 * (means[1] - means[0]), abs=2e-4)  # 0.05 x 3 of the way
    assert lo < hi  # the networks differ, so the choices do
    # --versus: each line also scored on all LiDAR frames of a drive, and the agreement of the two rankings
    records = script.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--data", str(root),
                           "--drive", f"{DATE}_drive_0001_sync", "--frames", "1-3", "--versus", f"{DATE}_drive_0001_sync"])
    pair = next(r for r in records if r["networks"] == ["a:1", "b:0"])
    whole = E.evaluate_drives(net, root, drives=[f"{DATE}_drive_0001_sync"], height=h, width=w, median_scaling=False)
    assert whole["settings"]["n_frames"] == 4
    assert pair["versus_abs_rel"] == round(whole["mean"]["metric"]["abs_rel"], 4)
    assert pair["versus_a1"] == round(whole["mean"]["metric"]["a1"], 3)
    *_, on_abs_rel, on_a1 = capsys.readouterr().out.splitlines()
    assert on_abs_rel.startswith(f"6 pairs, Abs Rel on {DATE}_drive_0001_sync 1-3 against Abs Rel on ")
    assert "d<1.25 (higher is better)" in on_a1 and on_a1.endswith("of the 15 comparisons")
    script.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--data", str(root),  # the same frames twice
                 "--drive", f"{DATE}_drive_0001_sync", "--frames", "0-3", "--versus", f"{DATE}_drive_0001_sync"])
    assert capsys.readouterr().out.splitlines()[-2].endswith(
        ": Pearson r 1.00, Spearman rho 1.00; the lower of two pairs on the first is the lower on the second in 100% "
        "of the 15 comparisons")
    (tmp_path / "c").mkdir()
    with pytest.raises(SystemExit, match="train/last.pt"):
        script.main(["--runs", str(tmp_path / "c"), "--data", str(root), "--drive", f"{DATE}_drive_0001_sync",
                     "--frames", "1-3"])
    with pytest.raises(SystemExit, match="--subsets 5: only 4 networks"):
        script.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--data", str(root),
                     "--drive", f"{DATE}_drive_0001_sync", "--frames", "1-3", "--subsets", "5"])


def test_pairs_agreement_line():
    """docs/pairs_h9.py's agreement of two rankings: 1 and 100% for the same order, -1 and 0% reversed; the
    share of agreeing comparisons counted by hand on an order with one swap; a tie counts half."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("pairs_h9", Path(__file__).resolve().parents[1] / "docs" / "pairs_h9.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    x = [0.10, 0.20, 0.30, 0.40]
    assert script.agreement_line(x, [1.0, 2.0, 3.0, 9.0]).startswith("Pearson r 0.9") and \
        "Spearman rho 1.00;" in script.agreement_line(x, [1.0, 2.0, 3.0, 9.0])
    assert script.agreement_line(x, [4.0, 3.0, 2.0, 1.0]).startswith("Pearson r -1.00, Spearman rho -1.00;")
    assert script.agreement_line(x, x).endswith("in 100% of the 6 comparisons")
    assert script.agreement_line(x, [2.0, 1.0, 3.0, 4.0]).endswith("in 83% of the 6 comparisons")  # 5 of 6 agree
    assert script.agreement_line(x, [1.0, 1.0, 3.0, 4.0]).endswith("in 92% of the 6 comparisons")  # 5.5 of 6
    assert "Spearman rho 0.95" in script.agreement_line(x, [1.0, 1.0, 3.0, 4.0])  # ranks 0.5, 0.5, 2, 3
    assert script.lower_is_better({"abs_rel": 0.2, "a1": 0.7, "a2": 0.9}) == (0.2, -0.7)
