"""vdepth.stereo_reference: SGBM recovers a known disparity, eq. 1 turns it into depth, bad input is named."""
from __future__ import annotations

import numpy as np
import pytest

from vdepth.stereo_reference import depth_against_sgbm, drive_against_sgbm, sgbm_depth, sgbm_disparity


def textured_pair(disparity_px: int, height: int = 60, width: int = 220, seed: int = 0):
    """A fronto-parallel textured plane: the right view is the left shifted by ``disparity_px``."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, size=(height, width + disparity_px, 3), dtype=np.uint8)
    scene = cv2.GaussianBlur(noise, (3, 3), 0)
    left = np.ascontiguousarray(scene[:, :width])  # left(x) = scene(x) = right(x - d)
    right = np.ascontiguousarray(scene[:, disparity_px:])
    return left, right


def test_sgbm_recovers_a_constant_disparity_and_eq1_gives_depth():
    left, right = textured_pair(23)
    disp = sgbm_disparity(left, right, num_disparities=64)
    inner = disp[10:-10, 80:-10]
    assert (disp[:, :64] == 0).all()  # columns the search range cannot match
    assert (inner > 0).mean() > 0.9 and np.median(inner[inner > 0]) == pytest.approx(23.0, abs=0.25)
    depth = sgbm_depth(left, right, focal_px=700.0, baseline_m=0.5, num_disparities=64)
    assert np.median(depth[10:-10, 80:-10][inner > 0]) == pytest.approx(700.0 * 0.5 / 23.0, rel=0.01)
    assert (depth[disp == 0] == 0).all()


def test_bad_input_is_named():
    left, right = textured_pair(5)
    with pytest.raises(ValueError, match="multiple of 16"):
        sgbm_disparity(left, right, num_disparities=30)
    with pytest.raises(ValueError, match="right"):
        sgbm_disparity(left, right[:, :-1])
    with pytest.raises(ValueError, match="RGB"):
        sgbm_disparity(left[..., 0], right)
    with pytest.raises(ValueError, match="non-empty"):
        depth_against_sgbm(None, [], [], 700.0, 0.5, 64, 128)


def test_depth_against_sgbm_scores_a_network_that_predicts_the_true_disparity():
    """A stand-in network that outputs the plane's disparity: metric Abs Rel ~ 0 against SGBM."""
    import torch

    from vdepth.nets import DepthOutput

    left, right = textured_pair(20, height=64, width=256)

    class Oracle(torch.nn.Module):
        def forward(self, x):
            d = torch.full((x.shape[0], 1, x.shape[2], x.shape[3]), 20.0 / 256.0)  # fraction of width
            return DepthOutput([d], [d])

    res = depth_against_sgbm(Oracle(), [left], [right], focal_px=700.0, baseline_m=0.5, height=64, width=128,
                             post_process="none")
    assert res["n_frames"] == 1
    assert res["metric"]["abs_rel"] < 0.02 and res["metric"]["a1"] > 0.99


def _ConstantDisparity(fraction: float):
    """A stand-in DepthNet: the same disparity (a fraction of the width) everywhere."""
    import torch

    from vdepth.nets import DepthOutput

    class Constant(torch.nn.Module):
        def forward(self, x):
            d = torch.full((x.shape[0], 1, x.shape[2], x.shape[3]), fraction)
            return DepthOutput([d], [d])

    return Constant()


@pytest.fixture()
def stereo_drives(tmp_path):
    """A date folder at 64 x 256 with a stereo drive (a constant 3 px disparity) and a left-only one."""
    from tiny_kitti import make_drive, write_calib

    from vdepth.data.kitti import find_drives

    write_calib(tmp_path / "2011_09_26", 64, 256)
    make_drive(tmp_path, "0001", n_frames=4, height=64, width=256)
    make_drive(tmp_path, "0002", n_frames=3, height=64, width=256, right=False, seed=1)
    return tmp_path, {d.name: d for d in find_drives(tmp_path)}


def test_drive_against_sgbm_reads_frames_and_calibration(stereo_drives):
    root, drives = stereo_drives
    stereo, mono = drives["2011_09_26_drive_0001_sync"], drives["2011_09_26_drive_0002_sync"]
    true = drive_against_sgbm(_ConstantDisparity(3 / 256), stereo, ["0000000001", "0000000002"], 64, 128, "none")
    assert true["frames"] == ["0000000001", "0000000002"] and true["n_frames"] == 2
    assert true["metric"]["abs_rel"] < 0.05 and true["metric"]["a1"] > 0.95
    far = drive_against_sgbm(_ConstantDisparity(1.5 / 256), stereo, ["0000000001"], 64, 128, "none")
    assert far["metric"]["abs_rel"] == pytest.approx(1.0, abs=0.1)       # twice as far: Abs Rel 1
    assert far["median_scaled"]["abs_rel"] < 0.05                          # and right up to scale
    with pytest.raises(ValueError, match="drive_0002_sync: no right camera"):
        drive_against_sgbm(_ConstantDisparity(0.01), mono, ["0000000000"], 64, 128)
    with pytest.raises(ValueError, match=r"frames \['0000000009'\] not in the drive"):
        drive_against_sgbm(_ConstantDisparity(0.01), stereo, ["0000000009"], 64, 128)


def test_evaluate_cli_against_sgbm(stereo_drives, tmp_path, capsys):
    import json
    from dataclasses import asdict

    import torch

    from vdepth import cli
    from vdepth.train import build_models, load_config

    root, _ = stereo_drives
    cfg = load_config(None, ["data.height=64", "data.width=128", "model.base_channels=4", "loss.use_temporal=false"])
    ckpt = tmp_path / "net.pt"
    torch.save({"config": asdict(cfg), "depth_net": build_models(cfg)[0].state_dict()}, ckpt)
    out = tmp_path / "sgbm.json"
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(root), "--reference", "sgbm",
                   "--frames", "1-2", "--device", "cpu", "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "2 frames 0000000001..0000000002 of 2011_09_26_drive_0001_sync against SGBM" in printed
    assert "constant = SGBM median" in printed
    res = json.loads(out.read_text())
    assert list(res["drives"]) == ["2011_09_26_drive_0001_sync"]  # the left-only drive is not a candidate
    assert res["drives"]["2011_09_26_drive_0001_sync"]["n_frames"] == 2
    assert res["settings"]["zoomed_views"] is None
    for bad, message in ((["--frames", "5-1"], "FIRST <= LAST"), (["--frames", "7-9"], "--frames 7-9: no stereo frame numbered 7-9; the selection has 2011_09_26_drive_0001_sync 0.."),
                         (["--drives", "2011_09_26_drive_0002_sync"], "no right camera"),
                         (["--pose"], "do not apply")):
        rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(root), "--reference", "sgbm",
                       "--device", "cpu", *bad])
        assert rc == 2 and message in capsys.readouterr().err, bad
    # without --reference sgbm, --frames selects LiDAR frames, and these drives have none: a clear error
    rc = cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(root), "--frames", "1-2", "--device", "cpu"])
    assert rc == 2 and "has ground truth (velodyne scans or exact depth)" in capsys.readouterr().err
