"""Tests for vdepth.synthetic: the procedural world's ground truth is exact, its files are KITTI-shaped.

Oracles: eq. 1-2 (the right image shifted by the true disparity f b / z is the left image at
non-occluded pixels), eq. 4-7 (the source warped with the true depth and pose is the target at
static non-occluded pixels), the analytic road plane, and round trips through the written files.
Sizes are small (64 x 208, a handful of frames) so the file runs in seconds.
"""
from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vdepth import geometry, synthetic
from vdepth.synthetic import (BASELINE_M, CAMERA_HEIGHT_M, DATE, build_drive, drive_is_complete, drive_name,
                              intrinsics_for_size, make_world, read_poses, render_sequence, render_view, write_poses)
from vdepth.warp import inverse_warp, sample_pixels, shift_horizontal

H, W = 64, 208
FRAMES = [10, 11, 12]
# Mean absolute photometric error (images in [0, 1], all three channels) that the exact ground
# truth must reach at valid pixels. Measured at 64 x 208: about 0.007 (stereo) and 0.007-0.009
# (temporal, one frame apart); a wrong (identity) pose or zero disparity gives 0.05-0.08.
MAX_PHOTOMETRIC_ERROR = 0.02
# Kept, non-occluded fraction below which the comparison would say too little.
MIN_VALID_FRACTION = 0.6

# Every key of KITTI's calib_cam_to_cam.txt (2011_09_26): the synthetic file must have them all.
KITTI_CAM_TO_CAM_KEYS = {"calib_time", "corner_dist"} | {
    f"{k}_0{i}" for i in range(4) for k in ("S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect")}
KITTI_VELO_TO_CAM_KEYS = {"calib_time", "R", "T", "delta_f", "delta_c"}


@pytest.fixture(scope="module")
def seq():
    return render_sequence(n_frames=30, height=H, width=W, seed=0, frames=FRAMES)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).double()


def _img(a: np.ndarray) -> torch.Tensor:
    return _t(a).permute(2, 0, 1)[None]


def _map(a: np.ndarray) -> torch.Tensor:
    return _t(a)[None, None]


def _parse_kitti(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        out[key.strip()] = value.strip()
    return out


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


# ----------------------------------------------------------------------------------- camera rig

def test_intrinsics_are_kitti_like_and_follow_the_scaling_rule():
    K = intrinsics_for_size(128, 416)
    assert K[0, 0] == pytest.approx(0.58 * 416, rel=0.01)
    assert K[1, 1] == pytest.approx(1.92 * 128, rel=0.01)
    assert K[0, 2] == pytest.approx(416 / 2, rel=0.03)
    assert K[1, 2] == pytest.approx(0.46 * 128, rel=0.03)
    # The same as geometry.scale_intrinsics applied to KITTI's native 1242 x 375 camera.
    K_full = intrinsics_for_size(375, 1242)
    K_scaled = geometry.scale_intrinsics(torch.from_numpy(K_full), 416 / 1242, 128 / 375).numpy()
    np.testing.assert_allclose(K, K_scaled, rtol=1e-12)
    with pytest.raises(ValueError, match="height, width"):
        intrinsics_for_size(1, 416)


def test_poses_follow_geometry_conventions():
    scene = build_drive(seed=0, drive_index=0, n_frames=30)
    T = scene.T_world_cam02
    np.testing.assert_array_equal(T[0], np.eye(4))  # world = camera 02 at frame 0
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert step.min() >= 0.45 and step.max() <= 1.25  # forward motion 0.5-1.2 m per frame
    # Motion is forward (+z of the earlier camera) and the camera keeps its height over the road.
    T_prev_next = np.linalg.inv(T[:-1]) @ T[1:]
    assert (T_prev_next[:, 2, 3] > 0.4).all()
    assert np.abs(T[:, 1, 3]).max() < 0.05
    # Right camera: b metres along the left camera's x axis.
    T03 = scene.T_world_cam(7, 3)
    np.testing.assert_allclose(T03[:3, 3] - T[7, :3, 3], BASELINE_M * T[7, :3, 0], atol=1e-12)
    # pose vectors (geometry.pose_vec2mat order) reproduce the relative motion
    vec = geometry.mat2pose_vec(torch.from_numpy(T_prev_next))
    np.testing.assert_allclose(geometry.pose_vec2mat(vec).numpy(), T_prev_next, atol=1e-12)
    with pytest.raises(ValueError, match="cam"):
        scene.T_world_cam(0, 1)
    with pytest.raises(ValueError, match="frame"):
        scene.T_world_cam(30, 2)


def test_depth_is_z_along_the_optical_axis_on_the_road_plane():
    """At frame 0 (identity pose) the ray through pixel (u, v) meets the road at z = h fy / (v - cy)."""
    scene = build_drive(seed=0, drive_index=0, n_frames=5)
    view = render_view(scene, 0, 2, H, W)
    K = intrinsics_for_size(H, W)
    rows = np.arange(H - 4, H)
    expected = CAMERA_HEIGHT_M * K[1, 1] / (rows - K[1, 2])
    np.testing.assert_allclose(view.depth[rows, W // 2], expected, rtol=1e-6)
    assert np.isfinite(view.depth).all() and view.depth.min() > 0.5
    assert view.depth.max() < 300.0  # the backdrop is at finite depth
    assert view.image.dtype == np.float32 and view.image.min() >= 0 and view.image.max() <= 1
    assert view.image.std() > 0.1  # textured, not flat


# ----------------------------------------------------------------------------------- warps

def test_true_disparity_reproduces_left_from_right(seq):
    """Eq. 1-2: left(x) = right(x - f b / z_left(x)) where the left-right disparities agree."""
    fb = seq.K[0, 0] * seq.baseline_m
    for i in range(len(FRAMES)):
        left, right = _img(seq.image_02[i]), _img(seq.image_03[i])
        disp_l, disp_r = fb / _map(seq.depth_02[i]), fb / _map(seq.depth_03[i])
        warped, valid = shift_horizontal(right, -disp_l)
        disp_r_at_l, _ = shift_horizontal(disp_r, -disp_l)
        visible = (valid > 0) & ((disp_r_at_l - disp_l).abs() < 0.5)  # left-right consistency: not occluded
        assert visible.double().mean() > MIN_VALID_FRACTION
        err = (warped - left).abs().mean(1, keepdim=True)[visible].mean().item()
        assert err < MAX_PHOTOMETRIC_ERROR, f"frame {FRAMES[i]}: stereo error {err:.4f}"
        no_shift = (right - left).abs().mean(1, keepdim=True)[visible].mean().item()
        assert no_shift > 4 * err  # the texture is rich enough for disparity to matter
        # Occluded pixels are exactly those the check removes: they lie left of nearer surfaces.
        assert (~visible & (valid > 0)).any()


def _static_visible(seq, tgt: int, src: int, T_src_tgt: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Target pixels that are static in both frames and visible in the source (depth test, 2 %)."""
    uv, z = geometry.project(geometry.transform(T_src_tgt, geometry.backproject(_map(seq.depth_02[tgt]), K)), K)
    depth_src, inside = sample_pixels(_map(seq.depth_02[src]), uv)
    moving_src, _ = sample_pixels(_map(seq.mask_02[src].astype(np.float64)), uv)
    return ((inside > 0) & ((z - depth_src).abs() < 0.02 * z) & (_map(seq.mask_02[tgt]) == 0) & (moving_src == 0))


@pytest.mark.parametrize("tgt, src", [(1, 0), (1, 2)])
def test_true_depth_and_pose_reproduce_target(seq, tgt, src):
    """Eq. 4-7: inverse_warp(src, depth_tgt, T_src_tgt, K) = tgt at static, non-occluded pixels."""
    K = _t(seq.K)[None]
    T_src_tgt = _t(seq.T_src_tgt(src, tgt))[None]
    target, source = _img(seq.image_02[tgt]), _img(seq.image_02[src])
    warped, valid = inverse_warp(source, _map(seq.depth_02[tgt]), T_src_tgt, K)
    keep = (valid > 0) & _static_visible(seq, tgt, src, T_src_tgt, K)
    assert keep.double().mean() > MIN_VALID_FRACTION
    err = (warped - target).abs().mean(1, keepdim=True)[keep].mean().item()
    assert err < MAX_PHOTOMETRIC_ERROR, f"temporal error {err:.4f}"
    frozen, _ = inverse_warp(source, _map(seq.depth_02[tgt]), torch.eye(4, dtype=torch.float64)[None], K)
    assert (frozen - target).abs().mean(1, keepdim=True)[keep].mean().item() > 3 * err


def test_right_camera_warps_too(seq):
    """The same temporal identity holds for camera 03 with T_world_cam03 and depth_03."""
    K = _t(seq.K)[None]
    T = seq.T_world_cam03
    T_src_tgt = _t(np.linalg.inv(T[0]) @ T[1])[None]
    warped, valid = inverse_warp(_img(seq.image_03[0]), _map(seq.depth_03[1]), T_src_tgt, K)
    uv, z = geometry.project(geometry.transform(T_src_tgt, geometry.backproject(_map(seq.depth_03[1]), K)), K)
    depth_src, _ = sample_pixels(_map(seq.depth_03[0]), uv)
    keep = (valid > 0) & ((z - depth_src).abs() < 0.02 * z) & (_map(seq.mask_03[1]) == 0)
    err = (warped - _img(seq.image_03[1])).abs().mean(1, keepdim=True)[keep].mean().item()
    assert err < MAX_PHOTOMETRIC_ERROR


def test_moving_mask_marks_pixels_that_break_the_static_scene():
    """Pixels of moving cars do not follow the camera motion; static pixels do."""
    scene_seq = render_sequence(n_frames=20, height=H, width=W, seed=1, frames=[3, 4])
    K = _t(scene_seq.K)[None]
    T_src_tgt = _t(scene_seq.T_src_tgt(1, 0))[None]
    uv, z = geometry.project(geometry.transform(T_src_tgt, geometry.backproject(_map(scene_seq.depth_02[0]), K)), K)
    depth_src, inside = sample_pixels(_map(scene_seq.depth_02[1]), uv)
    residual = ((z - depth_src).abs() / z)[0, 0].numpy()
    inside = inside[0, 0].numpy() > 0
    moving = scene_seq.mask_02[0]
    assert moving[inside].sum() > 50, "seed 1 frame 3 should show a moving car"
    assert np.median(residual[moving & inside]) > 0.05
    assert np.mean(residual[~moving & inside] < 0.02) > 0.8
    # and the moving cars really move in the world, the parked ones do not
    scene = scene_seq.scene
    b3, b4 = scene.boxes_at(3), scene.boxes_at(4)
    shift = np.linalg.norm(b4.center - b3.center, axis=1)
    assert (shift[b3.moving] > 0.4).all() and (shift[~b3.moving] == 0).all()
    assert b3.moving.sum() == scene.n_moving == 3


def test_rendering_is_deterministic_and_seeded(seq):
    again = render_sequence(n_frames=30, height=H, width=W, seed=0, frames=FRAMES[:1])
    np.testing.assert_array_equal(again.image_02[0], seq.image_02[0])
    np.testing.assert_array_equal(again.depth_03[0], seq.depth_03[0])
    np.testing.assert_array_equal(again.T_world_cam02, seq.T_world_cam02[:1])
    other = render_sequence(n_frames=30, height=H, width=W, seed=1, frames=FRAMES[:1])
    assert np.abs(other.image_02[0] - seq.image_02[0]).mean() > 0.02
    first, second = build_drive(seed=0, drive_index=0, n_frames=30), build_drive(seed=0, drive_index=1, n_frames=30)
    np.testing.assert_array_equal(first.T_world_cam02[FRAMES], seq.T_world_cam02)
    assert np.abs(second.T_world_cam02[-1, :3, 3] - first.T_world_cam02[-1, :3, 3]).max() > 0.1


def test_build_drive_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_frames"):
        build_drive(n_frames=0)
    with pytest.raises(ValueError, match="n_moving"):
        build_drive(n_moving=-1)


# ----------------------------------------------------------------------------------- files

def test_poses_file_round_trips(tmp_path):
    scene = build_drive(seed=3, n_frames=12)
    path = tmp_path / "poses.txt"
    write_poses(path, scene.T_world_cam02)
    lines = path.read_text().splitlines()
    assert len(lines) == 12 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_poses(path), scene.T_world_cam02, rtol=0, atol=1e-11)
    (tmp_path / "bad.txt").write_text(lines[0] + "\n1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.txt, line 2: expected 12 numbers"):
        read_poses(tmp_path / "bad.txt")
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_poses(tmp_path / "missing.txt")
    with pytest.raises(ValueError, match="N x 4 x 4"):
        write_poses(path, np.eye(4))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    paths = make_world(root, n_drives=2, n_frames=3, height=H, width=W, seed=5, n_moving=2)
    return root, paths


def test_make_world_writes_the_kitti_layout(world):
    root, paths = world
    date_dir = root / DATE
    assert [p.name for p in paths] == [drive_name(0), drive_name(1)] == [f"{DATE}_drive_000{i}_sync" for i in (0, 1)]
    cam = _parse_kitti(date_dir / "calib_cam_to_cam.txt")
    assert set(cam) == KITTI_CAM_TO_CAM_KEYS
    assert set(_parse_kitti(date_dir / "calib_velo_to_cam.txt")) == KITTI_VELO_TO_CAM_KEYS
    K = intrinsics_for_size(H, W)
    P2, P3 = _floats(cam["P_rect_02"]).reshape(3, 4), _floats(cam["P_rect_03"]).reshape(3, 4)
    np.testing.assert_allclose(P2[:, :3], K, rtol=1e-6)
    assert P2[0, 3] == 0 and P3[0, 3] == pytest.approx(-K[0, 0] * BASELINE_M, rel=1e-6)
    assert geometry.stereo_baseline(torch.from_numpy(P2), torch.from_numpy(P3)) == pytest.approx(BASELINE_M, rel=1e-6)
    np.testing.assert_array_equal(_floats(cam["S_rect_02"]), [W, H])
    np.testing.assert_array_equal(_floats(cam["R_rect_00"]).reshape(3, 3), np.eye(3))

    drive = paths[0]
    meta = json.loads((drive / "world.json").read_text())
    assert meta["params"]["n_frames"] == 3 and meta["frames"] == ["0000000000", "0000000001", "0000000002"]
    for pattern in meta["files"]:  # every documented file exists
        if pattern.startswith(".."):
            assert (drive / pattern).resolve().is_file()
        elif "<id>" in pattern:
            assert all((drive / pattern.replace("<id>", f)).is_file() for f in meta["frames"])
        else:
            assert (drive / pattern).is_file(), pattern
    assert len((drive / "image_02" / "timestamps.txt").read_text().splitlines()) == 3

    # Files hold exactly what render_sequence renders in memory.
    mem = render_sequence(n_frames=3, height=H, width=W, seed=5, drive_index=0, n_moving=2, frames=[2])
    left = cv2.imread(str(drive / "image_02" / "data" / "0000000002.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    assert left.dtype == np.uint8 and left.shape == (H, W, 3)
    np.testing.assert_array_equal(left, np.round(mem.image_02[0] * 255).astype(np.uint8))
    right = cv2.imread(str(drive / "image_03" / "data" / "0000000002.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    np.testing.assert_array_equal(right, np.round(mem.image_03[0] * 255).astype(np.uint8))
    depth = np.load(drive / "depth_02" / "data" / "0000000002.npy")
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    np.testing.assert_array_equal(depth, mem.depth_02[0])
    np.testing.assert_array_equal(np.load(drive / "depth_03" / "data" / "0000000002.npy"), mem.depth_03[0])
    mask = cv2.imread(str(drive / "motion_mask_02" / "data" / "0000000002.png"), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and mask.shape == (H, W) and set(np.unique(mask)) <= {0, 255}
    np.testing.assert_array_equal(mask == 255, mem.mask_02[0])
    poses = read_poses(drive / "poses_02.txt")
    np.testing.assert_allclose(poses, build_drive(5, 0, 3, 2).T_world_cam02, atol=1e-11)
    np.testing.assert_allclose(read_poses(drive / "poses_03.txt")[2], mem.T_world_cam03[0], atol=1e-11)
    assert not list(root.rglob("*.tmp"))  # atomic writes leave no temporary files


def test_make_world_is_idempotent_and_refuses_to_mix_settings(world):
    root, paths = world
    png = paths[1] / "image_02" / "data" / "0000000001.png"
    stamp = png.stat().st_mtime_ns
    assert make_world(root, n_drives=2, n_frames=3, height=H, width=W, seed=5, n_moving=2) == paths
    assert png.stat().st_mtime_ns == stamp  # complete drives are skipped
    with pytest.raises(ValueError, match="other settings"):
        make_world(root, n_drives=1, n_frames=3, height=H, width=W, seed=6, n_moving=2)
    with pytest.raises(ValueError, match="S_rect_02"):
        make_world(root, n_drives=1, n_frames=3, height=32, width=104, seed=5, n_moving=2)
    # an interrupted drive (a file missing) is detected and written again
    depth = paths[1] / "depth_03" / "data" / "0000000000.npy"
    depth.unlink()
    assert not drive_is_complete(paths[1])
    make_world(root, n_drives=2, n_frames=3, height=H, width=W, seed=5, n_moving=2)
    assert drive_is_complete(paths[1], 3) and depth.is_file()


def test_parallel_workers_write_the_same_files(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    make_world(one, n_drives=2, n_frames=2, height=32, width=104, seed=2)
    make_world(two, n_drives=2, n_frames=2, height=32, width=104, seed=2, workers=2)
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    assert all((one / f).read_bytes() == (two / f).read_bytes() for f in files)
    with pytest.raises(ValueError, match="workers"):
        make_world(tmp_path / "three", n_drives=1, n_frames=1, height=32, width=104, workers=0)


@pytest.mark.skipif(not os.environ.get("VDEPTH_KITTI_ROOT"), reason="VDEPTH_KITTI_ROOT not set: no real KITTI calibration to compare keys with")
def test_calibration_has_the_keys_of_real_kitti(world):
    root, _ = world
    real = Path(os.environ["VDEPTH_KITTI_ROOT"]) / "2011_09_26"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        assert set(_parse_kitti(root / DATE / name)) == set(_parse_kitti(real / name))


def test_data_prep_script_is_a_thin_wrapper(tmp_path):
    script = Path(__file__).resolve().parents[1] / "data_prep" / "make_synthetic.py"
    spec = importlib.util.spec_from_file_location("make_synthetic", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([str(tmp_path), "--drives", "1", "--frames", "2", "--height", "32", "--width", "104"]) == 0
    drive = tmp_path / DATE / drive_name(0)
    assert drive_is_complete(drive, 2)
    assert synthetic.read_poses(drive / "poses_02.txt").shape == (2, 4, 4)
