"""vdepth.data.poses: odometry and oxts trajectories as camera-2 poses T_world_cam2."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from tiny_kitti import DATE, R_VELO, make_tiny_kitti, write_calib
from vdepth.data.kitti import CalibError, find_drives, get_drive, read_calib
from vdepth.data.poses import (EARTH_RADIUS_M, OXTS_FIELDS, T_cam2_cam0, drive_poses, odometry_to_cam2,
                               oxts_to_imu_poses, pose_source, read_oxts, read_timestamps)
from vdepth.nets import DepthOutput, PoseMaskOutput

KITTI_ROOT = os.environ.get("VDEPTH_KITTI_ROOT")
needs_kitti = pytest.mark.skipif(not KITTI_ROOT, reason="VDEPTH_KITTI_ROOT not set (real KITTI subset)")

TX = 0.06  # tiny_kitti's camera-2 offset: P_rect_02[0, 3] / P_rect_02[0, 0]


def _write_oxts(drive_dir: Path, records: list[dict]) -> None:
    (drive_dir / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    for i, rec in enumerate(records):
        values = [rec.get(k, 0.0) for k in OXTS_FIELDS]
        (drive_dir / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(f"{v:.12f}" for v in values) + "\n")


def _write_imu_to_velo(date_dir: Path, t=(-0.8, 0.3, -0.8)) -> None:
    (date_dir / "calib_imu_to_velo.txt").write_text(
        "calib_time: 25-May-2012 16:47:16\nR: 1 0 0 0 1 0 0 0 1\nT: " + " ".join(map(str, t)) + "\n")


# ------------------------------------------------------------------------------------- oxts, by hand
def test_oxts_to_imu_poses_hand_computed():
    lat0 = 60.0  # Mercator scale s = cos(60 deg) = 0.5
    oxts = np.zeros((4, 30))
    oxts[:, 0], oxts[:, 2] = lat0, 100.0
    oxts[1, 1], oxts[1, 2] = 0.001, 101.0   # 1 millidegree east, 1 m up
    oxts[2, 0] = lat0 + 0.001                # 1 millidegree north
    oxts[3, 3:6] = 0.1, 0.2, 0.3             # roll, pitch, yaw (rad)
    T = oxts_to_imu_poses(oxts)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    # east: s r lon pi/180 = 0.5 * 6378137 * 0.001 * pi / 180 = 55.6597 m, along IMU x (yaw 0 = east = forward)
    assert EARTH_RADIUS_M == 6378137.0
    np.testing.assert_allclose(T[1, :3, 3], [55.6597, 0.0, 1.0], atol=1e-4)
    # north: s r [log tan((90 + lat) pi / 360)] differences ~ s r dlat sec(lat) = 0.5 r (1.745329e-5 rad) / 0.5
    # = 111.3195 m, plus the second-order term s r dlat^2 sec(lat) tan(lat) / 2 = 0.0017 m: 111.3212 m, along IMU y (left)
    np.testing.assert_allclose(T[2, :3, 3], [0.0, 111.3212, 0.0], atol=5e-4)
    # attitude Rz(yaw) Ry(pitch) Rx(roll): R[0,0] = cos(yaw) cos(pitch) = 0.955336 * 0.980067 = 0.936293,
    # R[1,0] = sin(yaw) cos(pitch) = 0.295520 * 0.980067 = 0.289629, R[2,0] = -sin(pitch) = -0.198669,
    # R[2,1] = cos(pitch) sin(roll) = 0.980067 * 0.099833 = 0.097843, R[2,2] = cos(pitch) cos(roll) = 0.975170
    R = T[3, :3, :3]
    np.testing.assert_allclose([R[0, 0], R[1, 0], R[2, 0], R[2, 1], R[2, 2]],
                               [0.936293, 0.289629, -0.198669, 0.097843, 0.975170], atol=2e-6)
    np.testing.assert_allclose(T[3, :3, 3], 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="at least lat lon alt roll pitch yaw"):
        oxts_to_imu_poses(np.zeros((3, 4)))


def test_drive_poses_from_oxts_into_camera_2(tmp_path):
    root = make_tiny_kitti(tmp_path, n_frames=3)
    drive_dir = root / DATE / f"{DATE}_drive_0001_sync"
    _write_oxts(drive_dir, [dict(lat=60.0, alt=100.0),
                            dict(lat=60.0, lon=0.001, alt=101.0),          # 55.6597 m east, 1 m up, yaw 0
                            dict(lat=60.0, alt=100.0, yaw=np.pi / 2)])     # turned 90 deg left where it started
    drive = find_drives(root)[0]
    assert pose_source(drive) == "oxts"
    with pytest.raises(CalibError, match="calib_imu_to_velo.txt"):
        drive_poses(drive)
    _write_imu_to_velo(root / DATE)  # IMU 0.8 m behind, 0.3 m left of, 0.8 m below the Velodyne (no rotation)
    T = drive_poses(drive)
    assert T.shape == (3, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    # A pure translation of the car: camera axes x right = -IMU y, y down = -IMU z, z forward = IMU x, so
    # (55.6597 forward, 0, 1 up) becomes (0, -1, 55.6597) and the camera does not turn.
    np.testing.assert_allclose(T[1, :3, 3], [0.0, -1.0, 55.6597], atol=1e-4)
    np.testing.assert_allclose(T[1, :3, :3], np.eye(3), atol=1e-12)
    # A 90 deg left turn about the IMU: camera 2 sits at (forward 0.8, left 0.06 - 0.3 = -0.24, up 0.8) in the
    # IMU frame (the Velodyne is the tiny rig's camera 0, camera 2 is 6 cm left of it), so it moves to
    # (forward 0.24, left 0.8): by (-0.56 forward, +1.04 left), i.e. camera x = -1.04, z = -0.56; its forward axis
    # now points along the first camera's -x (left).
    np.testing.assert_allclose(T[2, :3, 3], [-1.04, 0.0, -0.56], atol=1e-9)
    np.testing.assert_allclose(T[2, :3, 2], [-1.0, 0.0, 0.0], atol=1e-9)
    (drive_dir / "oxts" / "data" / "0000000001.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"0000000001\.txt: expected 30 numbers"):
        drive_poses(drive)
    (drive_dir / "oxts" / "data" / "0000000001.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"0000000001\.txt: oxts record not found"):
        read_oxts(drive)


# ------------------------------------------------------------------------------------- odometry
def test_odometry_poses_into_camera_2(tmp_path):
    root = make_tiny_kitti(tmp_path, n_frames=2)
    drive_dir = root / DATE / f"{DATE}_drive_0001_sync"
    # frame 1: camera 0 turned 90 deg about its y axis (R_y(90) = [[0,0,1],[0,1,0],[-1,0,0]]), moved to (1, 0, 2)
    lines = ["1 0 0 0 0 1 0 0 0 0 1 0", "0 0 1 1 0 1 0 0 -1 0 0 2"]
    (drive_dir / "odometry_poses.txt").write_text("\n".join(lines) + "\n")
    drive = find_drives(root)[0]
    assert pose_source(drive) == "odometry_poses.txt"
    T = drive_poses(drive)
    # T_world_cam2 = T_cam2_cam0 T T_cam0_cam2, T_cam2_cam0 = translation (tx, 0, 0), tx = 0.06:
    # rotation unchanged; translation R (-tx, 0, 0) + (1, 0, 2) + (tx, 0, 0) = (0, 0, tx) + (1 + tx, 0, 2) = (1.06, 0, 2.06)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T[1, :3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], [1.0 + TX, 0.0, 2.0 + TX], atol=1e-9)
    np.testing.assert_allclose(T_cam2_cam0(read_calib(root / DATE))[:3, 3], [TX, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(odometry_to_cam2(np.tile(np.eye(4), (2, 1, 1)), read_calib(root / DATE)),
                               np.tile(np.eye(4), (2, 1, 1)), atol=1e-12)
    (drive_dir / "odometry_poses.txt").write_text(lines[0] + "\n")  # one pose for two frames
    with pytest.raises(ValueError, match="1 poses, but the drive has frame 0000000001"):
        drive_poses(drive)


def test_drive_poses_synthetic_file_wins_and_none_without_source(tmp_path):
    root = make_tiny_kitti(tmp_path, n_frames=2)
    drive_dir = root / DATE / f"{DATE}_drive_0001_sync"
    drive = find_drives(root)[0]
    assert pose_source(drive) is None and drive_poses(drive) is None
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = 0.5, -0.25, 3.0
    np.savetxt(drive_dir / "poses_02.txt", T[:, :3, :4].reshape(2, 12))
    (drive_dir / "odometry_poses.txt").write_text("garbage\n")
    assert pose_source(drive) == "poses_02.txt"
    np.testing.assert_allclose(drive_poses(drive), T)  # as written: already camera-2 poses


def test_read_timestamps(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:08:24.969505176\n2011-09-26 13:08:25.079500082\n2011-09-26 13:09:00.000000000\n")
    np.testing.assert_allclose(read_timestamps(path), [0.0, 0.109994906, 35.030494824], atol=1e-6)
    path.write_text("13:08:24\n")
    with pytest.raises(ValueError, match="line 1: expected 'YYYY-MM-DD HH:MM:SS.fffffffff'"):
        read_timestamps(path)


# ------------------------------------------------------------------------------------- real drives
def _steps(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame travel (m) and the cosine between camera 2's forward axis (+z) and the travel direction."""
    d = np.diff(T[:, :3, 3], axis=0)
    step = np.linalg.norm(d, axis=1)
    return step, np.sum(T[:-1, :3, 2] * d, axis=1) / step


@needs_kitti
def test_real_drive_0009_oxts_trajectory():
    drive = get_drive(find_drives(KITTI_ROOT), "2011_09_26_drive_0009_sync")
    assert pose_source(drive) == "oxts"
    T = drive_poses(drive)
    assert T.shape == (51, 4, 4)
    step, cos = _steps(T)
    assert 0.9 < np.median(step) < 1.3
    oxts = read_oxts(drive)
    dt = np.diff(read_timestamps(Path(drive.path) / "oxts" / "timestamps.txt"))
    vf = oxts[:, OXTS_FIELDS.index("vf")]
    from_velocity = 0.5 * (vf[1:] + vf[:-1]) * dt
    np.testing.assert_allclose(step, from_velocity, rtol=0.10)
    assert cos.min() > 0.95  # the camera looks where the car goes: catches a wrong IMU -> camera conversion


@needs_kitti
def test_real_drive_0016_odometry_trajectory():
    drive = get_drive(find_drives(KITTI_ROOT), "2011_09_30_drive_0016_sync")
    assert pose_source(drive) == "odometry_poses.txt"
    T = drive_poses(drive)
    assert T.shape == (51, 4, 4)
    step, cos = _steps(T)
    assert 1.2 < np.median(step) < 1.5
    assert cos.min() > 0.95
    np.testing.assert_allclose(T[:, :3, :3] @ np.transpose(T[:, :3, :3], (0, 2, 1)), np.tile(np.eye(3), (51, 1, 1)),
                               atol=1e-6)


class _ForwardPoseNet(nn.Module):
    """Predicts 1 m of straight forward travel per frame for every triple (source t-1 1 m behind, t+1 1 m ahead)."""

    n_src = 2

    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, tgt, srcs):
        pose = torch.zeros(tgt.shape[0], 2, 6)
        pose[:, 0, 2], pose[:, 1, 2] = 1.0, -1.0  # T_src_tgt: target points seen from the source
        return PoseMaskOutput(pose, None)


@needs_kitti
def test_evaluate_pose_on_real_drives_with_odometry_and_oxts():
    from vdepth.evaluate import evaluate_pose

    res = evaluate_pose(_ForwardPoseNet(), KITTI_ROOT, height=32, width=104, snippet_length=5)
    assert res["pose_sources"] == {"2011_09_26_drive_0009_sync": "oxts", "2011_09_30_drive_0016_sync": "odometry_poses.txt"}
    assert res["n"] == 20  # 10 non-overlapping 5-frame snippets of 51 frames per drive
    # 1 m a frame predicted; the car drives 1.07 m (0009) and 1.39 m (0016): the least-squares scale says so
    ratios = np.asarray(res["scale_ratio"]["min"]), np.asarray(res["scale_ratio"]["max"])
    assert 1.0 < ratios[0] and ratios[1] < 1.5
    assert res["mean"] < 0.05 < res["mean_unscaled"]  # nearly straight: the shape is right, the scale is not
    # the held-out frames of drive 0009 two apart: the car drives 2.2 m per pair, a net that says 1 m is off by 2x
    held = evaluate_pose(_ForwardPoseNet(), KITTI_ROOT, drives=["2011_09_26_drive_0009_sync"], height=32, width=104,
                         snippet_length=5, stride=1, frame_step=2, first_frame=39)
    assert held["n"] == 4 and held["frame_step"] == 2 and 2.0 < held["scale_ratio"]["median"] < 2.5


class _RoadPlaneDepthNet(nn.Module):
    """Metric depth of a flat road 1.65 m below the camera (KITTI's camera height) below the horizon row, 80 m
    above it, as a disparity fraction of width for camera ``K`` (at the network's size) and ``baseline_m``."""

    def __init__(self, K, baseline_m: float, height_m: float = 1.65):
        super().__init__()
        self.fx, self.fy, self.cy, self.b, self.h = float(K[0, 0]), float(K[1, 1]), float(K[1, 2]), baseline_m, height_m

    def forward(self, images):
        B, _, H, W = images.shape
        v = torch.arange(H, dtype=images.dtype).view(1, 1, H, 1) - self.cy
        z = torch.where(v > 1, self.fy * self.h / v.clamp(min=1e-3), torch.tensor(80.0)).clamp(max=80.0).expand(B, 1, H, W)
        disp = self.fx * self.b / (z * W)
        return DepthOutput([disp], [disp])


@needs_kitti
def test_depth_consensus_rescales_a_one_speed_pose_net_towards_the_truth():
    """A pose network that says 1 m a frame, a depth that knows only the road (metres from the camera
    height): the road's motion in the images says the car goes faster (0009: 1.09 m, 0016: 1.39 m a frame);
    on 0016, 39% off, the unscaled ATE after the rescaling is well below the network's own."""
    from vdepth.data.kitti import drive_camera
    from vdepth.evaluate import evaluate_pose

    drives = {d.name: d for d in find_drives(KITTI_ROOT)}
    for name, lo, hi in (("2011_09_26_drive_0009_sync", 1.0, 1.25), ("2011_09_30_drive_0016_sync", 1.3, 1.8)):
        cam = drive_camera(drives[name], 64, 208)
        res = evaluate_pose(_ForwardPoseNet(), KITTI_ROOT, [name], height=64, width=208, max_snippets=5,
                            depth_net=_RoadPlaneDepthNet(cam.K, cam.baseline_m))
        c = res["consensus"]
        assert res["n"] == 5 and lo < c["factor"]["median"] < hi, (name, c["factor"])
    assert c["mean_unscaled"] < 0.85 * res["mean_unscaled"], (c["mean_unscaled"], res["mean_unscaled"])
    assert abs(np.log(c["scale_ratio"]["median"])) < abs(np.log(res["scale_ratio"]["median"]))


@needs_kitti
def test_demo_scores_the_pose_on_held_out_frames_consecutive_and_two_apart():
    """``vdepth demo``'s pose on a training drive's held-out frames (0009: 39-50), at frame steps 1 and 2,
    and its report rows: a one-speed pose network is metric-ish at step 1 and off by 2x at step 2."""
    from vdepth.config import load_config
    from vdepth.data.kitti import drive_camera
    from vdepth.demo_eval import _held_out_pose
    from vdepth.demo_report import pose_section

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "kitti_subset_cpu.toml",
                      ["data.height=32", "data.width=104"])
    from vdepth.training.datasets import holdout_frames_by_drive

    held_frames = holdout_frames_by_drive(cfg)["2011_09_26_drive_0009_sync"]
    held = _held_out_pose(cfg, _ForwardPoseNet(), "2011_09_26_drive_0009_sync", held_frames)
    one, two = held["by_step"]["1"], held["by_step"]["2"]
    assert held["first_frame"] == "0000000039" and (one["n"], two["n"]) == (8, 4)  # starts 39-46, and 39-42
    assert 1.0 < one["scale_ratio"]["median"] < 1.3 and 2.0 < two["scale_ratio"]["median"] < 2.5
    assert two["mean_unscaled"] > 3 * one["mean_unscaled"]
    rows = [ln for ln in pose_section({"2011_09_26_drive_0009_sync": {**one, "n": 10, "trained_on": True, "held_out": held}})
            if "held-out frames from 39" in ln]
    assert len(rows) == 2 and "consecutive" in rows[0] and "2 apart" in rows[1]
    cells = [c.strip() for c in rows[1].split("|")]
    assert cells[3] == "4" and cells[6] == f"{two['scale_ratio']['median']:.3f}" and cells[7:12] == ["-"] * 5
    # with a depth network the rows gain the depth-consensus columns (vdepth.pose_scale)
    cam = drive_camera({d.name: d for d in find_drives(KITTI_ROOT)}["2011_09_26_drive_0009_sync"], 32, 104)
    held = _held_out_pose(cfg, _ForwardPoseNet(), "2011_09_26_drive_0009_sync", held_frames[-5:],
                          _RoadPlaneDepthNet(cam.K, cam.baseline_m))
    c = held["by_step"]["1"]["consensus"]
    assert held["by_step"]["1"]["n"] == 1 and set(c) == {"mean_unscaled", "std_unscaled", "scale_ratio", "factor"}
    (row,) = [ln for ln in pose_section({"d": {**one, "n": 10, "held_out": held}}) if ln.startswith("| d, held-out")]
    assert [x.strip() for x in row.split("|")][7:9] == [f"{c['mean_unscaled']:.4f} +- {c['std_unscaled']:.4f}",
                                                        f"{c['scale_ratio']['median']:.3f}"]
    # ... and the refined trajectory's columns (vdepth.pose_refine), its unscaled ATE in bold
    r = held["by_step"]["1"]["refined"]
    assert set(r) == {"mean", "std", "mean_unscaled", "std_unscaled", "scale_ratio"}
    assert [x.strip() for x in row.split("|")][9:12] == [f"{r['mean']:.4f} +- {r['std']:.4f}",
                                                         f"**{r['mean_unscaled']:.4f}** +- {r['std_unscaled']:.4f}",
                                                         f"{r['scale_ratio']['median']:.3f}"]


@needs_kitti
def test_evaluate_cli_pose_frame_step(tmp_path, capsys):
    """``vdepth evaluate --pose --pose-frame-step 2``: snippets of frames two apart, said in the output line
    and the JSON; a step below 1 is refused naming the flag."""
    import json

    from vdepth import cli
    from vdepth.config import config_from_dict
    from vdepth.models import build_models

    cfg = {"data": {"root": KITTI_ROOT, "height": 32, "width": 104}, "model": {"base_channels": 4, "n_levels": 4}}
    depth_net, pose_net = build_models(config_from_dict(cfg))
    ckpt = tmp_path / "ckpt.pt"
    torch.save({"config": cfg, "depth_net": depth_net.state_dict(), "pose_net": pose_net.state_dict()}, ckpt)
    base = ["evaluate", "--checkpoint", str(ckpt), "--data", KITTI_ROOT, "--drives", "2011_09_26_drive_0009_sync",
            "--max-frames", "2", "--device", "cpu", "--pose"]
    assert cli.main(base + ["--pose-frame-step", "2", "--out", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert "ATE over 2 5-frame snippets of frames 2 apart" in out
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["pose"]["frame_step"] == 2 and res["pose"]["n"] == 2
    # beside the network's own unscaled ATE, the one after the depth-consensus rescaling (vdepth.pose_scale)
    c = res["pose"]["consensus"]
    assert len(c["per_snippet_unscaled"]) == 2 and 0.5 <= c["factor"]["min"] <= c["factor"]["max"] <= 2.0
    assert f"depth consensus (factor {c['factor']['median']:.3f}): unscaled {c['mean_unscaled']:.4f}" in out
    assert cli.main(base + ["--pose-frame-step", "0"]) == 2
    assert "--pose-frame-step" in capsys.readouterr().err
