"""Zoomed views at test time (vdepth.zoomed_views): the windows, the disparity's rescaling, the fusion."""
from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from vdepth.inference import predict_disparity
from vdepth.nets import DepthNet, DepthOutput
from vdepth.zoomed_views import ZoomedViews, corner_windows, window_scales


class RedIsDisparity(nn.Module):
    """A network whose disparity (fraction of width) is the red channel, at one scale; right = twice it."""

    def forward(self, img):
        red = img[:, :1]
        return DepthOutput([red], [2 * red])


class ZoomAware(nn.Module):
    """A network that sees the zoom: the disparity of a scene whose depth is the same everywhere is
    c W / w for a window w pixels wide resized to W, which it reads from the image's known width ramp
    (the green channel runs 0..1 across the input; a zoom-in shows a part of that range)."""

    def __init__(self, c: float):
        super().__init__()
        self.c = c

    def forward(self, img):
        green = img[:, 1:2]
        W = img.shape[-1]
        mid = W // 2                                         # the ramp's slope away from the clamped borders:
        span = (green[..., mid + 1:mid + 2] - green[..., mid:mid + 1]) * W   # 1 for the input, w / W for a zoom-in
        disp = (self.c / span).expand_as(green)
        return DepthOutput([disp], [disp])


def test_corner_windows_match_the_training_zoom_sizes():
    assert corner_windows(64, 192, 1.25) == [(0, 0, 51, 154), (0, 38, 51, 154), (13, 0, 51, 154), (13, 38, 51, 154)]
    for bad in (1.0, 0.8):
        with pytest.raises(ValueError, match="zoom factor > 1"):
            corner_windows(64, 192, bad)


def test_a_network_that_sees_the_zoom_gives_back_its_own_depth():
    """Exactness of the rescaling d = d' w / W: a network right about every zoom-in agrees with itself."""
    H, W = 16, 40
    img = torch.zeros(2, 3, H, W)
    img[:, 1] = (torch.arange(W) + 0.5) / W                   # green: the position across the image
    own = ZoomAware(0.05)(img).disp_left[0]
    fused = ZoomedViews(ZoomAware(0.05), zoom=1.25)(img).disp_left[0]
    assert torch.allclose(own, torch.full_like(own, 0.05), rtol=1e-5)
    assert torch.allclose(fused, own, rtol=2e-3)


def test_a_network_blind_to_the_zoom_is_fused_by_the_harmonic_mean_where_each_window_lies():
    """A network that reads the red channel as disparity whatever the zoom: each window's estimate is the red
    value times w / W, placed where the window lies; pixels covered by k windows fuse k + 1 estimates."""
    H, W, zoom = 20, 50, 1.25
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    img = torch.zeros(1, 3, H, W)
    img[0, 0] = 0.02 + 0.001 * x + 0.0005 * y                 # a linear ramp: bilinear resizing keeps it inside
    out = ZoomedViews(RedIsDisparity(), zoom)(img)
    red = img[0, 0]
    windows = corner_windows(H, W, zoom)
    (_, _, h, w) = windows[0]
    count = torch.ones(H, W)
    for y0, x0, hh, ww in windows:
        count[y0:y0 + hh, x0:x0 + ww] += 1
    expected = count / (1 / red + (count - 1) * W / (w * red))
    inner = (slice(3, H - 3), slice(3, W - 3))                 # the ramp's borders are clamped by the resize
    assert torch.allclose(out.disp_left[0][0, 0][inner], expected[inner], rtol=0.02)
    assert torch.allclose(out.disp_right[0][0, 0][inner], 2 * expected[inner], rtol=0.02)
    assert {int(c) for c in count.unique()} == {2, 3, 5}      # corners by one window, edges by two, the middle by all
    assert len(out.disp_left) == 1


def test_zoomed_views_run_through_flip_post_processing_and_refuse_training():
    net = DepthNet(base_channels=4, n_levels=4).eval()
    views = ZoomedViews(net, 1.25)
    img = torch.rand(2, 3, 32, 64)
    disp = predict_disparity(views, img, post_process="swapped")
    assert disp.shape == (2, 1, 32, 64) and torch.isfinite(disp).all() and (disp > 0).all()
    assert not torch.allclose(disp, predict_disparity(net, img, post_process="swapped"))
    with pytest.raises(RuntimeError, match="not trained"):
        views.train()
    with pytest.raises(ValueError, match="zoom factor > 1"):
        ZoomedViews(net, 1.0)


def test_window_scales_tell_a_network_that_sees_the_zoom_from_one_blind_to_it():
    H, W = 16, 40
    img = torch.zeros(3, 3, H, W)
    img[:, 1] = (torch.arange(W) + 0.5) / W
    img[:, 0] = 0.03
    w = corner_windows(H, W, 1.25)[0][3]
    aware, blind = window_scales(ZoomAware(0.05), img), window_scales(RedIsDisparity(), img)
    assert aware.shape == blind.shape == (3, 4)
    assert torch.allclose(aware, torch.ones(3, 4), rtol=2e-3)
    assert torch.allclose(blind, torch.full((3, 4), w / W), rtol=1e-5)


class RowIsDepth(nn.Module):
    """A ground-plane prior and nothing else: disparity grows with the row below a horizon at 40% of the height."""

    def forward(self, img):
        H = img.shape[-2]
        row = ((torch.arange(H, dtype=img.dtype) + 0.5) / H).view(1, 1, H, 1)
        disp = (0.002 + 0.1 * (row - 0.4).clamp_min(0)).expand(img.shape[0], 1, H, img.shape[-1])
        return DepthOutput([disp], [disp])


def test_window_scales_show_a_network_that_reads_the_row():
    scales = window_scales(RowIsDepth(), torch.rand(2, 3, 64, 192))[0]
    top, bottom = scales[:2], scales[2:]                     # corner_windows: top left, top right, bottom left, right
    assert (top > 1.05).all() and (bottom < 0.95).all() and torch.allclose(top[0], top[1])


def test_zoom_scales_script_is_window_scales_over_the_drive(tmp_path, capsys):
    """docs/zoom_scales.py: per window, the median over the selected frames of window_scales of the network."""
    import importlib.util
    import json
    from pathlib import Path

    import numpy as np

    from tiny_kitti import DATE, make_tiny_kitti
    from vdepth.data.kitti import find_drives, get_drive, left_path, load_image
    from vdepth.image import resize_image
    from vdepth.inference import image_tensor, load_for_inference
    from vdepth.train import build_models, config_from_dict

    root = make_tiny_kitti(tmp_path / "kitti", n_frames=4, height=32, width=96)
    cfg = {"data": {"root": str(root), "height": 32, "width": 96}, "model": {"base_channels": 4, "n_levels": 5}}
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config_from_dict(cfg))
    for p in depth_net.pred:  # away from the untrained constant
        torch.nn.init.normal_(p.weight, 0.0, 0.3)
    torch.save({"config": cfg, "depth_net": depth_net.state_dict(), "pose_net": pose_net.state_dict()}, tmp_path / "n.pt")
    spec = importlib.util.spec_from_file_location("zoom_scales", Path(__file__).resolve().parents[1] / "docs" / "zoom_scales.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    drive_name = f"{DATE}_drive_0001_sync"
    records = script.main(["--checkpoint", str(tmp_path / "n.pt"), "--data", str(root), "--drive", drive_name,
                           "--frames", "1-2", "--zoom", "1.2"])
    net, _, h, w = load_for_inference(tmp_path / "n.pt", "cpu")
    drive = get_drive(find_drives(root), drive_name)
    images = image_tensor([resize_image(load_image(left_path(drive, f)), h, w) for f in drive.frames[1:3]],
                          "cpu", torch.float32)
    direct = window_scales(net.eval(), images, 1.2).numpy()
    assert [r["window"] for r in records] == ["top left", "top right", "bottom left", "bottom right"]
    for k, rec in enumerate(records):
        assert rec["median_scale"] == round(float(np.median(direct[:, k])), 4)
        assert (rec["y0"], rec["x0"], rec["h"], rec["w"]) == corner_windows(h, w, 1.2)[k]
    with pytest.raises(SystemExit, match="--zoom: expected a zoom factor > 1, got 1.0"):
        script.main(["--checkpoint", str(tmp_path / "n.pt"), "--data", str(root), "--drive", drive_name, "--zoom", "1"])
    printed = capsys.readouterr().out.splitlines()
    assert json.loads(printed[0]) == records[0] and printed[-1].startswith(f"{drive_name}, 2 frames, zoom 1.2:")
