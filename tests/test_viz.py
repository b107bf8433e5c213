"""Tests of vdepth.viz: colourisers (dtype, ordering, invalid pixels), sparse splatting, report
panels, figures, loss curves from a train_log.jsonl, atomic saving, and errors."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
import torch
from matplotlib.figure import Figure

from vdepth import viz


def luminance(rgb):
    rgb = np.asarray(rgb, dtype=np.float64)
    return 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]


def test_colorize_disparity_is_uint8_rgb_and_monotone():
    disp = np.tile(np.linspace(0.0, 0.3, 50), (10, 1))
    rgb = viz.colorize_disparity(disp)
    assert rgb.dtype == np.uint8 and rgb.shape == (10, 50, 3)
    lum = luminance(rgb[0])
    assert lum[-1] > lum[25] > lum[0]  # near (large disparity) is bright
    # the 95th percentile saturates: the top 5% share one colour
    assert np.all(rgb[0, -2] == rgb[0, -1])
    # torch input with batch/channel dims is accepted
    assert np.array_equal(viz.colorize_disparity(torch.tensor(disp)[None, None]), rgb)


def test_colorize_depth_near_is_bright_and_invalid_is_black():
    depth = np.array([[2.0, 10.0, 50.0, 0.0, np.nan]])
    rgb = viz.colorize_depth(depth, vmin=2.0, vmax=50.0)
    lum = luminance(rgb[0])
    assert lum[0] > lum[1] > lum[2]
    assert np.all(rgb[0, 3] == 0) and np.all(rgb[0, 4] == 0)
    assert np.all(viz.colorize_depth(depth, 2.0, 50.0, invalid_rgb=(255, 255, 255))[0, 3] == 255)


def test_error_map_and_its_colours():
    gt = np.array([[10.0, 10.0, 0.0]])
    pred = np.array([[10.0, 20.0, 5.0]])
    err = viz.abs_rel_error_map(gt, pred)
    assert err[0, 0] == 0.0 and err[0, 1] == pytest.approx(1.0) and np.isnan(err[0, 2])
    rgb = viz.colorize_error(err, vmax=0.5)
    assert rgb[0, 0, 1] > rgb[0, 0, 0]  # 0 error: green
    assert rgb[0, 1, 0] > rgb[0, 1, 1]  # large error: red
    assert np.all(rgb[0, 2] == 0)
    with pytest.raises(ValueError, match="one shape"):
        viz.abs_rel_error_map(gt, pred[:, :2])


def test_splat_sparse_depth_grows_points_and_near_wins():
    z = np.zeros((9, 9), np.float32)
    z[2, 2] = 10.0
    z[2, 4] = 5.0  # its square overlaps the first one's at column 3
    out = viz.splat_sparse_depth(z, radius=1)
    assert out[1, 1] == pytest.approx(10.0) and out[3, 1] == pytest.approx(10.0)
    assert out[2, 3] == pytest.approx(5.0)  # the nearer point wins
    assert out[6, 6] == 0.0
    assert ((out > 0).sum()) == 9 + 6
    assert np.array_equal(viz.splat_sparse_depth(z, radius=0), z)


def test_depth_panels_and_figure(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.random((40, 60, 3)).astype(np.float32)
    pred = rng.uniform(5, 30, (40, 60))
    gt = np.where(rng.random((40, 60)) < 0.1, rng.uniform(5, 30, (40, 60)), 0.0)
    panels = viz.depth_panels(image, pred, gt)
    assert list(panels) == ["input", "prediction", "ground truth", "abs rel error"]
    assert all(p.shape == (40, 60, 3) and p.dtype == np.uint8 for p in panels.values())
    assert (luminance(panels["ground truth"]) > 0).mean() > 0.2  # LiDAR points splatted, not invisible
    only = viz.depth_panels(torch.rand(3, 20, 30), pred)  # CHW tensor, resized to the prediction's size
    assert list(only) == ["input", "prediction"] and only["input"].shape == (40, 60, 3)
    with pytest.raises(ValueError, match="one shape"):
        viz.depth_panels(image, pred, gt[:20])
    fig = viz.plot_depth_panels([dict(image=image, pred_depth=pred, gt_depth=gt)] * 2, titles=["a", "b"])
    # 8 panels, and per row a colour bar in metres beside prediction and ground truth, one beside the error
    assert isinstance(fig, Figure) and len(fig.axes) == 8 + 2 * 3
    labels = [ax.get_ylabel() for ax in fig.axes[8:]]
    assert labels.count("depth (m)") == 4 and labels.count("Abs Rel") == 2
    assert fig.get_figwidth() * fig.dpi >= 900  # a four-panel row people can read
    ticks = [t.get_text() for t in fig.axes[8].get_yticklabels()]
    assert "10" in ticks and "20" in ticks  # depths in metres on an inverse-depth scale (5th-95th pct ~6-29 m)
    path = viz.save_figure(fig, tmp_path / "figs" / "panels.png")
    assert cv2.imread(str(path)) is not None and os.listdir(tmp_path / "figs") == ["panels.png"]
    with pytest.raises(ValueError, match="no rows"):
        viz.plot_depth_panels([])


def test_loss_curves_from_a_train_log(tmp_path):
    log = tmp_path / "train_log.jsonl"
    lines = [{"kind": "train", "step": s, "epoch": 0, "total": 1.0 / (s + 1), "lr": 1e-4} for s in range(0, 50, 10)]
    lines += [{"kind": "val", "step": s, "abs_rel": 0.5 - s / 200} for s in (0, 40)]
    log.write_text("\n".join(json.dumps(r) for r in lines) + "\n\n")
    assert len(viz.read_train_log(log)) == 7
    fig = viz.plot_loss_curves(log)
    labels = sorted(l.get_label() for l in fig.axes[0].get_lines())
    assert labels == ["train/total", "val/abs_rel"]  # lr, step, epoch, kind are not curves
    line = next(l for l in fig.axes[0].get_lines() if l.get_label() == "train/total")
    assert list(line.get_xdata()) == [0, 10, 20, 30, 40]
    assert fig.axes[0].get_yscale() == "log"
    fig = viz.plot_loss_curves(viz.read_train_log(log), keys=["abs_rel"])
    assert [l.get_label() for l in fig.axes[0].get_lines()] == ["val/abs_rel"]
    with pytest.raises(ValueError, match="no numeric field"):
        viz.plot_loss_curves(log, keys=["missing"])
    log.write_text('{"step": 1}\nnot json\n')
    with pytest.raises(ValueError, match=r"train_log.jsonl:2"):
        viz.read_train_log(log)


def test_disparity_pairs_have_a_colour_bar_in_fractions_of_width():
    rng = np.random.default_rng(1)
    rows = [dict(image=rng.random((30, 90, 3)).astype(np.float32), disp=rng.uniform(0.0, 0.2, (16, 48)))] * 2
    fig = viz.plot_disparity_pairs(rows, titles=["a", "b"])
    assert len(fig.axes) == 4 + 2 and fig.get_figwidth() * fig.dpi >= 800
    assert [ax.get_ylabel() for ax in fig.axes[4:]] == ["disparity (fraction of width)"] * 2
    assert fig.axes[0].get_title() == "a: input"
    with pytest.raises(ValueError, match="no rows"):
        viz.plot_disparity_pairs([])
