"""Tests of vdepth.predict: eq. 1 at the input's resolution, the camera from a checkpoint, and the
``vdepth predict`` command on a tmp image, folder and short video, with its errors."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn as nn

from vdepth import predict as P
from vdepth.nets import DepthNet, DepthOutput

FX, BASELINE, CAL_H, CAL_W = 100.0, 0.5, 40, 120


class ConstNet(nn.Module):
    def __init__(self, disp=0.05):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))
        self.disp = disp

    def forward(self, img):
        d = torch.full((img.shape[0], 1, *img.shape[-2:]), self.disp) + 0 * self.dummy
        return DepthOutput([d], [d])


def test_predict_frame_depth_is_independent_of_the_input_size():
    cam = P.Camera(focal_over_width=0.8, baseline_m=0.5)
    for h, w in ((30, 50), (375, 1242)):
        disp, depth = P.predict_frame(ConstNet(0.05), np.random.rand(h, w, 3).astype(np.float32), 16, 48, camera=cam)
        assert disp.shape == depth.shape == (h, w)
        assert np.allclose(depth, 0.8 * 0.5 / 0.05)  # f b / (d W) = (f / W) b / d
    # focal in pixels at the input's resolution overrides the camera
    _, depth = P.predict_frame(ConstNet(0.05), np.zeros((30, 50, 3), np.float32), 16, 48, camera=cam, focal_px=200.0)
    assert np.allclose(depth, 200.0 * 0.5 / (0.05 * 50))
    disp, depth = P.predict_frame(ConstNet(), np.zeros((30, 50, 3), np.float32), 16, 48)
    assert depth is None and disp.shape == (30, 50)
    with pytest.raises(ValueError, match="H x W x 3"):
        P.predict_frame(ConstNet(), np.zeros((30, 50)), 16, 48)


def test_camera_from_config():
    assert P.camera_from_config({}, {"camera": {"focal_over_width": 0.6, "baseline_m": 0.54}}).focal_px(100) == pytest.approx(60)
    assert P.camera_from_config({"data": {"root": "/nonexistent/kitti"}}) is None


def _write_calib_world(root: Path):
    date = "2011_01_01"
    dd = root / date
    dd.mkdir(parents=True)
    eye = "1 0 0 0 1 0 0 0 1"
    (dd / "calib_cam_to_cam.txt").write_text(
        f"S_rect_02: {CAL_W} {CAL_H}\nP_rect_02: {FX} 0 60 0 0 {FX} 20 0 0 0 1 0\n"
        f"P_rect_03: {FX} 0 60 {-FX * BASELINE} 0 {FX} 20 0 0 0 1 0\nR_rect_00: {eye}\n")
    (dd / "calib_velo_to_cam.txt").write_text(f"R: {eye}\nT: 0 0 0\n")
    img = dd / f"{date}_drive_0001_sync" / "image_02" / "data" / "0000000000.png"
    img.parent.mkdir(parents=True)
    cv2.imwrite(str(img), np.zeros((CAL_H, CAL_W, 3), np.uint8))


@pytest.fixture()
def checkpoint(tmp_path):
    pytest.importorskip("vdepth.train")
    _write_calib_world(tmp_path / "world")
    torch.manual_seed(0)
    net = DepthNet(base_channels=4, n_levels=4)
    path = tmp_path / "ckpt.pt"
    cfg = {"data": {"root": str(tmp_path / "world"), "height": 16, "width": 48}, "model": {"base_channels": 4, "n_levels": 4}}
    torch.save({"config": cfg, "depth_net": net.state_dict(), "pose_net": None}, path)
    return path


def _write_image(path: Path, h=30, w=50, seed=0):
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return path


def run(args):
    from vdepth import cli

    return cli.main(["predict", *map(str, args)])


def test_cli_image_matches_the_library_and_the_calibration(tmp_path, checkpoint):
    from vdepth.train import load_depth_net

    img = _write_image(tmp_path / "in" / "frame.png", 30, 50)
    out = tmp_path / "out"
    assert run([img, "--checkpoint", checkpoint, "--out", out, "--post-process", "none", "--device", "cpu"]) == 0
    assert sorted(os.listdir(out)) == ["frame_depth.npy", "frame_disp.png"]
    rgb = cv2.imread(str(out / "frame_disp.png"))
    depth = np.load(out / "frame_depth.npy")
    assert rgb.shape == (30, 50, 3) and depth.shape == (30, 50) and depth.dtype == np.float32
    net, _ = load_depth_net(checkpoint)
    cam = P.Camera(FX / CAL_W, BASELINE)  # what the checkpoint's training calibration gives
    disp, ref = P.predict_frame(net, P.read_image(img), 16, 48, camera=cam, post_process="none")
    assert np.allclose(depth, ref, rtol=1e-5)
    assert np.allclose(depth * disp * 50, FX / CAL_W * 50 * BASELINE, rtol=1e-4)  # eq. 1 at the input's width
    # --focal / --baseline override the calibration
    assert run([img, "--checkpoint", checkpoint, "--out", out, "--focal", 20, "--baseline", 1.0,
                "--post-process", "none"]) == 0
    assert np.allclose(np.load(out / "frame_depth.npy") * disp * 50, 20.0, rtol=1e-4)


def test_cli_folder_of_mixed_sizes(tmp_path, checkpoint):
    _write_image(tmp_path / "in" / "a.png", 30, 50, 1)
    _write_image(tmp_path / "in" / "b.jpg", 45, 70, 2)
    (tmp_path / "in" / "notes.txt").write_text("not an image")
    out = tmp_path / "out"
    assert run([tmp_path / "in", "--checkpoint", checkpoint, "--out", out]) == 0
    assert sorted(os.listdir(out)) == ["a_depth.npy", "a_disp.png", "b_depth.npy", "b_disp.png"]
    assert np.load(out / "b_depth.npy").shape == (45, 70)


def _write_video(path: Path, n=5, h=32, w=48):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    if not writer.isOpened():
        pytest.skip("OpenCV cannot write mp4v here")
    for i in range(n):
        writer.write(np.full((h, w, 3), 30 * i, np.uint8))
    writer.release()
    return path


def test_cli_video_to_mp4_and_to_frames(tmp_path, checkpoint):
    video = _write_video(tmp_path / "clip.mp4")
    out = tmp_path / "out"
    assert run([video, "--checkpoint", checkpoint, "--out", out]) == 0
    assert sorted(os.listdir(out)) == ["clip_depth", "clip_disp.mp4"]
    assert sorted(os.listdir(out / "clip_depth")) == [f"{i:06d}.npy" for i in range(5)]
    cap = cv2.VideoCapture(str(out / "clip_disp.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 5
    out2 = tmp_path / "out2"
    assert run([video, "--checkpoint", checkpoint, "--out", out2, "--frames", "--max-frames", 2, "--no-depth"]) == 0
    assert sorted(os.listdir(out2)) == ["clip_disp"] and sorted(os.listdir(out2 / "clip_disp")) == ["000000.png", "000001.png"]


def test_cli_errors(tmp_path, checkpoint, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"this is not a png")
    assert run([bad, "--checkpoint", checkpoint, "--out", tmp_path / "o"]) == 2
    assert f"{bad}: cannot decode image" in capsys.readouterr().err
    assert run([tmp_path / "missing.png", "--checkpoint", checkpoint, "--out", tmp_path / "o"]) == 2
    assert "input not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert run([tmp_path / "empty", "--checkpoint", checkpoint, "--out", tmp_path / "o"]) == 2
    assert "holds no image" in capsys.readouterr().err
    odd = tmp_path / "data.xyz"
    odd.write_text("?")
    assert run([odd, "--checkpoint", checkpoint, "--out", tmp_path / "o"]) == 2
    assert "unknown input type" in capsys.readouterr().err
    fake_video = tmp_path / "broken.mp4"
    fake_video.write_bytes(b"\x00" * 100)
    assert run([fake_video, "--checkpoint", checkpoint, "--out", tmp_path / "o"]) == 2
    assert "broken.mp4" in capsys.readouterr().err
    assert run([bad, "--checkpoint", tmp_path / "none.pt", "--out", tmp_path / "o"]) == 2
    assert "checkpoint" in capsys.readouterr().err


def test_cli_without_calibration_needs_focal_and_baseline(tmp_path, checkpoint, capsys):
    ckpt = torch.load(checkpoint, weights_only=True)
    ckpt["config"]["data"]["root"] = str(tmp_path / "elsewhere")
    torch.save(ckpt, checkpoint)
    img = _write_image(tmp_path / "x.png")
    assert run([img, "--checkpoint", checkpoint, "--out", tmp_path / "o"]) == 2
    assert "--focal" in capsys.readouterr().err
    assert run([img, "--checkpoint", checkpoint, "--out", tmp_path / "o", "--focal", 50, "--baseline", 0.54]) == 0
    assert run([img, "--checkpoint", checkpoint, "--out", tmp_path / "o2", "--no-depth"]) == 0
    assert os.listdir(tmp_path / "o2") == ["x_disp.png"]


def test_cli_several_checkpoints_predict_their_ensemble(tmp_path, checkpoint, capsys):
    from vdepth.ensemble import DepthEnsemble
    from vdepth.train import load_depth_net

    second = tmp_path / "ckpt2.pt"
    saved = torch.load(checkpoint, weights_only=True)
    torch.manual_seed(1)
    other = DepthNet(base_channels=4, n_levels=4)
    for prm in other.parameters():
        prm.data.add_(0.05 * torch.randn_like(prm))
    torch.save({**saved, "depth_net": other.state_dict()}, second)
    img = _write_image(tmp_path / "in" / "frame.png", 30, 50)
    out = tmp_path / "out"
    assert run([img, "--checkpoint", checkpoint, second, "--out", out, "--post-process", "none"]) == 0
    ens = DepthEnsemble([load_depth_net(checkpoint)[0], load_depth_net(second)[0]])
    _, ref = P.predict_frame(ens, P.read_image(img), 16, 48, camera=P.Camera(FX / CAL_W, BASELINE), post_process="none")
    _, one = P.predict_frame(load_depth_net(checkpoint)[0], P.read_image(img), 16, 48,
                             camera=P.Camera(FX / CAL_W, BASELINE), post_process="none")
    depth = np.load(out / "frame_depth.npy")
    assert np.allclose(depth, ref, rtol=1e-5) and not np.allclose(depth, one, rtol=1e-3)
    # members trained with other cameras are refused, naming both files
    torch.save({**saved, "depth_net": other.state_dict(), "camera": {"focal_over_width": 0.9, "baseline_m": 0.3}}, second)
    assert run([img, "--checkpoint", checkpoint, second, "--out", out]) == 2
    err = capsys.readouterr().err
    assert "different cameras" in err and str(second) in err
    assert run([img, "--checkpoint", checkpoint, second, "--out", out, "--backend", "onnxruntime"]) == 2
    assert "one checkpoint" in capsys.readouterr().err
