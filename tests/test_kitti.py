"""vdepth.data.kitti: calibration, drive discovery, images, Velodyne -> depth, split files."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tiny_kitti import DATE, R_VELO, make_drive, make_tiny_kitti, tiny_P, write_calib
from vdepth.data.kitti import (CalibError, ImageReadError, check_split, find_drives, frame_id, get_drive, left_path,
                               load_gt_depth, load_image, read_calib, read_split, read_velodyne, right_path,
                               velodyne_to_depth, write_split)
from vdepth.geometry import scale_intrinsics

KITTI_ROOT = os.environ.get("VDEPTH_KITTI_ROOT")
SPLITS_DIR = os.environ.get("VDEPTH_SPLITS_DIR")
needs_kitti = pytest.mark.skipif(not KITTI_ROOT, reason="VDEPTH_KITTI_ROOT not set (real KITTI subset)")
needs_splits = pytest.mark.skipif(not SPLITS_DIR, reason="VDEPTH_SPLITS_DIR not set (split lists)")


# ------------------------------------------------------------------------------------- calibration
def test_read_calib_tiny(tmp_path):
    write_calib(tmp_path / DATE, 24, 40)
    c = read_calib(tmp_path / DATE)
    np.testing.assert_allclose(c.P_rect_02, tiny_P(24, 40, 2), rtol=1e-6)
    np.testing.assert_allclose(c.K_03, tiny_P(24, 40, 3)[:, :3], rtol=1e-6)
    np.testing.assert_allclose(c.T_cam0_velo[:3, :3], R_VELO)
    assert c.image_size_hw == (24, 40)
    assert c.baseline_m == pytest.approx(0.54, rel=1e-5)
    assert c.K_02.dtype == np.float64 and c.T_cam0_velo.shape == (4, 4)


@needs_kitti
def test_read_calib_real():
    c = read_calib(Path(KITTI_ROOT) / "2011_09_26")
    assert c.image_size_hw == (375, 1242)
    assert c.K_02[0, 0] == pytest.approx(721.5377)
    assert c.K_02[0, 2] == pytest.approx(609.5593) and c.K_02[1, 2] == pytest.approx(172.854)
    assert 0.52 < c.baseline_m < 0.56
    # R_rect_00 and the Velodyne rotation are rotations
    np.testing.assert_allclose(c.R_rect_00 @ c.R_rect_00.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(c.T_cam0_velo[:3, :3] @ c.T_cam0_velo[:3, :3].T, np.eye(3), atol=1e-5)


def test_calib_missing_file(tmp_path):
    with pytest.raises(CalibError, match="calib_cam_to_cam.txt"):
        read_calib(tmp_path)


def test_calib_missing_key_names_file_and_key(tmp_path):
    write_calib(tmp_path / DATE, 24, 40, drop_key="P_rect_03")
    with pytest.raises(CalibError, match=r"calib_cam_to_cam\.txt.*'P_rect_03'.*12 numbers"):
        read_calib(tmp_path / DATE)


def test_calib_wrong_count_names_line(tmp_path):
    write_calib(tmp_path / DATE, 24, 40)
    path = tmp_path / DATE / "calib_cam_to_cam.txt"
    lines = path.read_text().splitlines()
    n = next(i for i, ln in enumerate(lines) if ln.startswith("R_rect_00:"))
    lines[n] = "R_rect_00: 1 0 0 0 1 0 0 0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibError, match=rf"line {n + 1}: key 'R_rect_00' expected 9 numbers, got 8"):
        read_calib(tmp_path / DATE)


def test_calib_non_numeric_and_malformed_lines(tmp_path):
    write_calib(tmp_path / DATE, 24, 40)
    velo = tmp_path / DATE / "calib_velo_to_cam.txt"
    velo.write_text(velo.read_text().replace("T: 0.000000e+00", "T: zero"))
    with pytest.raises(CalibError, match=r"calib_velo_to_cam\.txt, line 3: key 'T' expected 3 numbers"):
        read_calib(tmp_path / DATE)
    velo.write_text("calib_time: x\nthis line has no colon\n")
    with pytest.raises(CalibError, match=r"line 2: malformed line"):
        read_calib(tmp_path / DATE)


# ------------------------------------------------------------------------------------- drives
def test_find_drives_any_id_and_extensions(tmp_path):
    write_calib(tmp_path / DATE, 24, 40)
    make_drive(tmp_path, "0001", n_frames=4)
    make_drive(tmp_path, "sfnd", n_frames=3, right=False, ext=".jpg")
    make_drive(tmp_path, "x-Y_2", n_frames=2)
    (tmp_path / DATE / "not_a_drive").mkdir()
    (tmp_path / "notes").mkdir()
    (tmp_path / DATE / f"{DATE}_drive_empty_sync" / "image_02" / "data").mkdir(parents=True)
    drives = find_drives(tmp_path)
    assert [d.name for d in drives] == [f"{DATE}_drive_0001_sync", f"{DATE}_drive_sfnd_sync", f"{DATE}_drive_x-Y_2_sync"]
    d1, ds, dx = drives
    assert d1.frames == [f"{i:010d}" for i in range(4)] and d1.has_right and d1.ext_left == ".png"
    assert ds.ext_left == ".jpg" and not ds.has_right and ds.drive_id == "sfnd"
    assert dx.drive_id == "x-Y_2" and dx.rel == f"{DATE}/{DATE}_drive_x-Y_2_sync"
    assert left_path(ds, 2).endswith("image_02/data/0000000002.jpg") and os.path.isfile(left_path(ds, 2))
    assert right_path(d1, "3").endswith("image_03/data/0000000003.png") and os.path.isfile(right_path(d1, 3))
    assert get_drive(drives, "2011_09_26_drive_sfnd") is ds
    with pytest.raises(KeyError, match="0099"):
        get_drive(drives, "2011_09_26_drive_0099_sync")


def test_find_drives_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        find_drives(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="no drives found"):
        find_drives(tmp_path)
    drive = make_drive(tmp_path, "0001", n_frames=2)
    cv2.imwrite(str(drive / "image_02" / "data" / "0000000005.jpg"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="mixed extensions"):
        find_drives(tmp_path)


@needs_kitti
def test_find_drives_real_subset():
    # the drives this test is about, by name: adding drives to the subset must not break it
    drives = {d.name: d for d in find_drives(KITTI_ROOT)}
    assert {"2011_09_26_drive_0001_sync", "2011_09_26_drive_sfnd_sync"} <= set(drives)
    drives = {d.drive_id: d for d in drives.values() if d.date == "2011_09_26"}
    assert len(drives["0001"].frames) == 108 and drives["0001"].has_right and drives["0001"].ext_left == ".jpg"
    assert len(drives["sfnd"].frames) == 78 and not drives["sfnd"].has_right
    assert drives["sfnd"].velodyne_frames == [f"{i:010d}" for i in range(0, 39, 2)]
    img = load_image(left_path(drives["0001"], 0))
    assert img.shape == (375, 1242, 3) and img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1


def test_frame_id():
    assert frame_id(473) == "0000000473" == frame_id("473") == frame_id("0000000473")
    with pytest.raises(ValueError, match="frame id"):
        frame_id("12a")


# ------------------------------------------------------------------------------------- images
def test_load_image_rgb_order_and_range(tmp_path):
    rgb = np.zeros((5, 7, 3), np.uint8)
    rgb[..., 0] = 255  # red
    rgb[0, 0] = (0, 51, 102)
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    img = load_image(path)
    assert img.dtype == np.float32 and img.shape == (5, 7, 3)
    np.testing.assert_allclose(img[1, 1], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(img[0, 0], [0.0, 0.2, 0.4], atol=1e-6)


def test_load_image_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.png"):
        load_image(tmp_path / "missing.png")
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not an image at all")
    with pytest.raises(ImageReadError, match="broken.jpg"):
        load_image(bad)


# ------------------------------------------------------------------------------------- velodyne
def test_read_velodyne_roundtrip_and_errors(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    pts.tofile(tmp_path / "a.bin")
    np.testing.assert_array_equal(read_velodyne(tmp_path / "a.bin"), pts)
    np.arange(7, dtype=np.float32).tofile(tmp_path / "b.bin")
    with pytest.raises(ValueError, match=r"b\.bin.*multiple of 4"):
        read_velodyne(tmp_path / "b.bin")
    with pytest.raises(FileNotFoundError, match="c.bin"):
        read_velodyne(tmp_path / "c.bin")


def _tiny_calib(tmp_path, h=24, w=40):
    write_calib(tmp_path / DATE, h, w)
    return read_calib(tmp_path / DATE)


def _velo_from_cam(X_cam: np.ndarray) -> np.ndarray:
    """Velodyne points whose camera-0 coordinates are ``X_cam`` (tiny calib: T = R_VELO, no translation)."""
    return np.concatenate([X_cam @ R_VELO, np.ones((len(X_cam), 1))], axis=1).astype(np.float32)


def test_velodyne_to_depth_exact_pixels_nearest_wins_and_drops(tmp_path):
    c = _tiny_calib(tmp_path)
    P = c.P_rect_02
    f, cx, cy, tx = P[0, 0], P[0, 2], P[1, 2], P[0, 3] / P[0, 0]

    def cam_point(u, v, z):  # camera-0 point that projects (with P_rect_02) to pixel (u, v) at depth z
        return [(u - cx) * z / f - tx, (v - cy) * z / f, z]

    X = np.array([cam_point(5, 3, 10.0), cam_point(5, 3, 4.0), cam_point(5.4, 3.3, 7.0),  # one pixel: nearest 4 m
                  cam_point(30, 20, 25.0),
                  [0.0, 0.0, -5.0],                      # behind the camera
                  cam_point(41, 10, 8.0), cam_point(-1, 10, 8.0), cam_point(10, 24, 8.0)])  # outside
    for order in (np.arange(len(X)), np.arange(len(X))[::-1]):
        depth = velodyne_to_depth(_velo_from_cam(X[order]), c, (24, 40))
        assert depth.dtype == np.float32 and depth.shape == (24, 40)
        assert depth[3, 5] == pytest.approx(4.0, rel=1e-5)
        assert depth[20, 30] == pytest.approx(25.0, rel=1e-5)
        assert (depth > 0).sum() == 2


def test_velodyne_to_depth_matches_brute_force(tmp_path):
    c = _tiny_calib(tmp_path)
    rng = np.random.default_rng(1)
    X = np.stack([rng.uniform(-20, 20, 3000), rng.uniform(-5, 5, 3000), rng.uniform(-10, 60, 3000)], 1)
    velo = _velo_from_cam(X)
    depth = velodyne_to_depth(velo, c, (24, 40))
    ref = np.zeros((24, 40), np.float32)
    P = c.P_velo_to_image(2)
    for p in velo.astype(np.float64):
        q = P @ np.array([*p[:3], 1.0])
        if q[2] <= 0:
            continue
        u, v = int(np.floor(q[0] / q[2] + 0.5)), int(np.floor(q[1] / q[2] + 0.5))
        if 0 <= u < 40 and 0 <= v < 24 and (ref[v, u] == 0 or q[2] < ref[v, u]):
            ref[v, u] = q[2]
    np.testing.assert_allclose(depth, ref, rtol=1e-6)
    assert (ref > 0).sum() > 100


def test_velodyne_to_depth_resized_grid_follows_scale_intrinsics(tmp_path):
    c = _tiny_calib(tmp_path, 24, 40)
    X = np.array([[1.0, 0.5, 6.0], [-2.0, -0.3, 9.0], [0.2, 1.0, 12.0]])
    depth = velodyne_to_depth(_velo_from_cam(X), c, (48, 80))  # twice the size
    K2 = scale_intrinsics(torch.from_numpy(c.K_02), 2.0, 2.0).numpy()
    t = c.P_rect_02[:, 3:] / c.P_rect_02[0, 0]
    for x in X:
        q = K2 @ (x + np.array([t[0, 0], 0, 0]))
        u, v = int(np.floor(q[0] / q[2] + 0.5)), int(np.floor(q[1] / q[2] + 0.5))
        assert depth[v, u] == pytest.approx(x[2], rel=1e-5)


def test_velodyne_to_depth_bad_shape(tmp_path):
    with pytest.raises(ValueError, match="points: expected shape N x 4"):
        velodyne_to_depth(np.zeros((5, 2)), _tiny_calib(tmp_path), (24, 40))
    with pytest.raises(ValueError, match="cam"):
        velodyne_to_depth(np.zeros((5, 4)), _tiny_calib(tmp_path), (24, 40), cam=1)


@needs_kitti
def test_velodyne_depth_real_sfnd_plausible():
    drive = get_drive(find_drives(KITTI_ROOT), "2011_09_26_drive_sfnd_sync")
    calib = read_calib(Path(KITTI_ROOT) / drive.date)
    depth = load_gt_depth(drive, drive.velodyne_frames[0], calib)
    valid = depth[depth > 0]
    assert depth.shape == (375, 1242)
    assert valid.size > 10_000
    assert valid.min() > 2.0 and valid.max() < 80.0
    assert 5.0 < np.median(valid) < 30.0
    rows = np.nonzero(depth)[0]
    assert rows.min() > 50  # the 64-beam scanner sees nothing in the top of the image
    # the road at the bottom of the image is nearer than the scene's median (checked by eye in 00_data_tour)
    bottom = depth[-40:][depth[-40:] > 0]
    assert np.median(bottom) < 0.85 * np.median(valid)
    assert load_gt_depth(drive, 1, calib) is None  # odd frames have no scan in the subset


def test_load_gt_depth_exact_file_wins(tmp_path):
    c = _tiny_calib(tmp_path)
    drive_dir = make_drive(tmp_path, "0001", n_frames=3)
    exact = np.full((24, 40), 7.5, np.float32)
    (drive_dir / "depth_02" / "data").mkdir(parents=True)
    np.save(drive_dir / "depth_02" / "data" / "0000000001.npy", exact)
    (drive_dir / "velodyne_points" / "data").mkdir(parents=True)
    _velo_from_cam(np.array([[0.0, 0.0, 5.0]])).tofile(drive_dir / "velodyne_points" / "data" / "0000000001.bin")
    _velo_from_cam(np.array([[0.0, 0.0, 5.0]])).tofile(drive_dir / "velodyne_points" / "data" / "0000000002.bin")
    drive = find_drives(tmp_path)[0]
    assert drive.gt_depth_frames == ["0000000001"] and drive.velodyne_frames == ["0000000001", "0000000002"]
    np.testing.assert_array_equal(load_gt_depth(drive, 1, c), exact)
    lidar = load_gt_depth(drive, 2, c)
    assert (lidar > 0).sum() == 1 and lidar.max() == pytest.approx(5.0)
    assert load_gt_depth(drive, 0, c) is None


# ------------------------------------------------------------------------------------- splits
def test_split_roundtrip_and_malformed(tmp_path):
    entries = [(f"{DATE}/{DATE}_drive_0001_sync", "3", "l"), (f"{DATE}/{DATE}_drive_0001_sync", "0000000004", "r")]
    write_split(tmp_path / "s.txt", entries)
    assert (tmp_path / "s.txt").read_text().splitlines()[0] == f"{DATE}/{DATE}_drive_0001_sync 0000000003 l"
    assert read_split(tmp_path / "s.txt") == [(e[0], frame_id(e[1]), e[2]) for e in entries]
    (tmp_path / "bad.txt").write_text(f"{DATE}/{DATE}_drive_0001_sync 3 l\n\n{DATE}/x 4 left\n")
    with pytest.raises(ValueError, match=r"bad\.txt, line 3: malformed entry"):
        read_split(tmp_path / "bad.txt")
    with pytest.raises(ValueError, match="side"):
        write_split(tmp_path / "t.txt", [("a/b", "1", "x")])


def test_check_split_reports_every_missing_frame(tmp_path):
    make_tiny_kitti(tmp_path, n_frames=3)
    rel = f"{DATE}/{DATE}_drive_0001_sync"
    ok = [(rel, "0000000000", "l"), (rel, "0000000002", "r")]
    assert [Path(p).name for p in check_split(tmp_path, ok)] == ["0000000000.png", "0000000002.png"]
    bad = ok + [(rel, "0000000009", "l"), (f"{DATE}/{DATE}_drive_0042_sync", "0000000001", "r")]
    with pytest.raises(FileNotFoundError) as err:
        check_split(tmp_path, bad)
    msg = str(err.value)
    assert msg.startswith("2 split entries")
    assert "image_02/data/0000000009" in msg and "drive_0042_sync/image_03/data/0000000001" in msg
    with pytest.raises(FileNotFoundError, match="velodyne_points"):
        check_split(tmp_path, ok, require_gt=True)


@needs_splits
def test_read_real_splits():
    test = read_split(Path(SPLITS_DIR) / "eigen_test_files.txt")
    assert len(test) == 697 and len({e[0] for e in test}) == 28
    assert all(len(f) == 10 and s == "l" for _, f, s in test)
    train = read_split(Path(SPLITS_DIR) / "eigen_zhou_train_files.txt")
    assert len(train) == 39810 and {s for _, _, s in train} == {"l", "r"}


@needs_kitti
@needs_splits
def test_check_split_real_eigen_test_frames_of_named_drives():
    entries = read_split(Path(SPLITS_DIR) / "eigen_test_files.txt")
    drive_0016 = "2011_09_30/2011_09_30_drive_0016_sync"
    if not (Path(KITTI_ROOT) / drive_0016).is_dir():
        pytest.skip(f"{drive_0016} is not in the subset")
    # the subset holds frames 0-50 of drive 0016: check_split finds its five Eigen test frames among them
    of_0016 = [e for e in entries if e[0] == drive_0016]
    present = sorted((e for e in of_0016 if int(e[1]) <= 50), key=lambda e: int(e[1]))
    assert [int(f) for _, f, _ in present] == [0, 11, 22, 33, 44]
    found = check_split(KITTI_ROOT, present, require_gt=True)
    assert [Path(p).stem for p in found] == [f for _, f, _ in present]
    with pytest.raises(FileNotFoundError) as err:
        check_split(KITTI_ROOT, of_0016)
    assert str(err.value).startswith(f"{len(of_0016) - 5} split entries")
    # the entries of drives the subset does not hold: each one is reported missing, by path
    of_absent = [e for e in entries if not (Path(KITTI_ROOT) / e[0]).is_dir()]
    assert len(of_absent) > 600  # the subset holds at most a few of the 28 Eigen test drives
    with pytest.raises(FileNotFoundError) as err:
        check_split(KITTI_ROOT, of_absent + present)
    assert str(err.value).startswith(f"{len(of_absent)} split entries")
    assert f"{of_absent[0][0]}/image_02/data/{of_absent[0][1]}" in str(err.value)
