"""vdepth.data.kitti: calibration, drive discovery, images, Velodyne -> depth, split files."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tiny_kitti import DATE, R_VELO, make_drive, make_tiny_kitti, tiny_P, write_calib
from vdepth.data.kitti import (GT_CONVENTIONS, CalibError, ImageReadError, KittiCalib, check_split, drive_camera,
                               find_drives, frame_id, frame_span_error, get_drive, is_date_folder, left_path,
                               load_gt_depth, load_image, parse_frame_range, read_calib, read_image_uint8, read_split,
                               read_velodyne, right_path, velodyne_to_depth, write_split)
from vdepth.data.snippets import SnippetDataset
from vdepth.errors import InputError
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


def test_is_date_folder(tmp_path):
    """A date folder is a directory named YYYY_MM_DD: not a file of that name, not a drive or calibration folder."""
    (tmp_path / DATE).mkdir()
    (tmp_path / "2011_09_30").write_text("a file, not a folder")
    (tmp_path / f"{DATE}_drive_0001_sync").mkdir()
    (tmp_path / "2011_9_26").mkdir()
    assert is_date_folder(tmp_path / DATE)
    assert not is_date_folder(tmp_path / "2011_09_30")
    assert not is_date_folder(tmp_path / f"{DATE}_drive_0001_sync")
    assert not is_date_folder(tmp_path / "2011_9_26")
    assert not is_date_folder(tmp_path / "2011_10_03")  # absent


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


def test_parse_frame_range():
    assert parse_frame_range("92-107") == (92, 107) and parse_frame_range("5-5") == (5, 5)
    assert parse_frame_range(None) is None
    for bad in ("9-1", "3", "1-2-3", "a-4", "-4", ""):
        with pytest.raises(InputError, match="--frames: expected FIRST-LAST"):
            parse_frame_range(bad)


def test_frame_span_error_names_the_span_and_each_drives_numbers():
    err = frame_span_error((200, 210), {"a_sync": ["0000000000", "0000000107", "0000000005"], "b_sync": [3, 50],
                                        "c_sync": []}, "frame with ground truth")
    assert isinstance(err, InputError)
    assert str(err) == ("--frames 200-210: no frame with ground truth numbered 200-210; the selection has "
                        "a_sync 0..107, b_sync 3..50, c_sync (none)")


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
        depth = velodyne_to_depth(_velo_from_cam(X[order]), c, (24, 40), convention="pixel_centre")
        assert depth.dtype == np.float32 and depth.shape == (24, 40)
        assert depth[3, 5] == pytest.approx(4.0, rel=1e-5)
        assert depth[20, 30] == pytest.approx(25.0, rel=1e-5)
        assert (depth > 0).sum() == 2


def test_velodyne_to_depth_matches_brute_force(tmp_path):
    c = _tiny_calib(tmp_path)
    rng = np.random.default_rng(1)
    X = np.stack([rng.uniform(-20, 20, 3000), rng.uniform(-5, 5, 3000), rng.uniform(-10, 60, 3000)], 1)
    velo = _velo_from_cam(X)
    depth = velodyne_to_depth(velo, c, (24, 40), convention="pixel_centre")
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
    depth = velodyne_to_depth(_velo_from_cam(X), c, (48, 80), convention="pixel_centre")  # twice the size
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


# A hand-made rig for the two pixel conventions: f = 10 px, principal point (3, 2), an 8 x 6 image,
# camera 2 at camera 0 (no offset), no rectification, and a Velodyne 0.5 m behind the camera
# (camera z = Velodyne x - 0.5), so that a point can be in front of the scanner yet behind the camera.
_F, _CX, _CY, _W, _H = 10.0, 3.0, 2.0, 8, 6
_T_CAM_VELO = np.array([0.0, 0.0, -0.5])


def _hand_calib() -> KittiCalib:
    P2 = np.array([[_F, 0, _CX, 0], [0, _F, _CY, 0], [0, 0, 1, 0]], dtype=np.float64)
    P3 = P2.copy()
    P3[0, 3] = -0.5 * _F
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_VELO, _T_CAM_VELO
    return KittiCalib(K_02=P2[:, :3].copy(), K_03=P3[:, :3].copy(), P_rect_02=P2, P_rect_03=P3, R_rect_00=np.eye(3),
                      T_cam0_velo=T, baseline_m=0.5, image_size_hw=(_H, _W))


def _velo_at(u: float, v: float, z: float) -> list[float]:
    """The Velodyne point whose projection is pixel (u, v) at camera depth z (float32-exact for these values)."""
    X_cam = np.array([(u - _CX) * z / _F, (v - _CY) * z / _F, z])
    return [*(R_VELO.T @ (X_cam - _T_CAM_VELO)), 1.0]


def test_velodyne_to_depth_both_conventions_on_hand_placed_points():
    c = _hand_calib()
    pts = {
        "A": _velo_at(5.5, 3.0, 10.0),   # exact .5: np.round(5.5) = 6 (half to even) -> col 5; floor(6.0) = 6
        "B": _velo_at(4.5, 1.5, 20.0),   # exact .5s rounding down: np.round(4.5) = 4 -> col 3, np.round(1.5) = 2 -> row 1;
                                         # floor(5.0) = 5, floor(2.0) = 2
        "C_far": _velo_at(2.2, 4.1, 8.0), "C_near": _velo_at(1.9, 3.9, 4.0),  # one pixel under both rules: 4 m wins
        "D": [-0.5, 0.1, 0.1, 1.0],      # behind the scanner (Velodyne x < 0, camera z = -1): dropped by both
        "E": _velo_at(6.8, 1.2, 5.0),    # monodepth2 (0, 6), pixel centre (1, 7)
        "F": _velo_at(7.1, 0.8, -0.2),   # Velodyne x = 0.3 >= 0 but camera z < 0: monodepth2 keeps it, its
                                         # negative depth wins pixel (0, 6) over E and is zeroed; pixel centre drops it
        "G": _velo_at(0.4, 2.2, 6.0),    # left border: round(0.4) - 1 = -1 dropped; floor(0.9) = 0 kept
        "H": _velo_at(7.6, 5.6, 7.0),    # bottom-right: round - 1 = (5, 7) kept; floor -> (6, 8) outside an 8 x 6 image
    }
    assert pts["D"][0] < 0 and pts["F"][0] == pytest.approx(0.3)
    velo = np.array(list(pts.values()), dtype=np.float32)
    expected = {
        "monodepth2": {(2, 5): 10.0, (1, 3): 20.0, (3, 1): 4.0, (5, 7): 7.0},
        "pixel_centre": {(3, 6): 10.0, (2, 5): 20.0, (4, 2): 4.0, (1, 7): 5.0, (2, 0): 6.0},
    }
    for convention, cells in expected.items():
        want = np.zeros((_H, _W), np.float32)
        for (r, col), z in cells.items():
            want[r, col] = z
        for order in (np.arange(len(velo)), np.arange(len(velo))[::-1]):
            got = velodyne_to_depth(velo[order], c, convention=convention)
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=0, err_msg=convention)
    np.testing.assert_array_equal(velodyne_to_depth(velo, c), velodyne_to_depth(velo, c, convention="monodepth2"))


def _monodepth2_reference(velo: np.ndarray, P: np.ndarray, H: int, W: int) -> np.ndarray:
    """The rule of the docstring, one point at a time (x >= 0; round - 1; smallest depth per pixel; negatives zeroed)."""
    ref = np.full((H, W), np.inf)
    for p in velo.astype(np.float64):
        if p[0] < 0:
            continue
        q = P @ np.array([*p[:3], 1.0])
        x, y = np.round(q[0] / q[2]) - 1, np.round(q[1] / q[2]) - 1
        if 0 <= x < W and 0 <= y < H:
            ref[int(y), int(x)] = min(ref[int(y), int(x)], q[2])
    ref[~np.isfinite(ref) | (ref < 0)] = 0
    return ref.astype(np.float32)


def test_velodyne_to_depth_monodepth2_matches_point_by_point_rule():
    c = _hand_calib()
    rng = np.random.default_rng(4)
    X = np.stack([rng.uniform(-3, 3, 2000), rng.uniform(-2, 2, 2000), rng.uniform(-1.5, 12, 2000)], 1)
    velo = np.concatenate([(X - _T_CAM_VELO) @ R_VELO, np.ones((2000, 1))], 1).astype(np.float32)
    ref = _monodepth2_reference(velo, c.P_velo_to_image(2), _H, _W)
    np.testing.assert_allclose(velodyne_to_depth(velo, c), ref, rtol=1e-6)
    assert (ref > 0).sum() > 20 and ((velo[:, 0] >= 0) & (velo[:, 0] < 0.5)).sum() > 50  # points between scanner and camera


def test_velodyne_to_depth_convention_errors(tmp_path):
    c = _tiny_calib(tmp_path)
    with pytest.raises(ValueError, match="convention: expected one of"):
        velodyne_to_depth(np.zeros((3, 4)), c, convention="matlab")
    with pytest.raises(ValueError, match="'monodepth2' is defined at the calibration's image size 24 x 40"):
        velodyne_to_depth(np.zeros((3, 4)), c, (12, 20))
    assert GT_CONVENTIONS == ("monodepth2", "pixel_centre")


def test_load_gt_depth_convention_passes_through(tmp_path):
    c = _tiny_calib(tmp_path)
    drive_dir = make_drive(tmp_path, "0001", n_frames=2)
    (drive_dir / "velodyne_points" / "data").mkdir(parents=True)
    scan = _velo_from_cam(np.random.default_rng(3).uniform([-3, -1, 3], [3, 1, 30], (300, 3)))
    scan.tofile(drive_dir / "velodyne_points" / "data" / "0000000000.bin")
    drive = find_drives(tmp_path)[0]
    for convention in GT_CONVENTIONS:
        np.testing.assert_array_equal(load_gt_depth(drive, 0, c, convention=convention),
                                      velodyne_to_depth(scan, c, convention=convention))
    assert not np.array_equal(load_gt_depth(drive, 0, c), load_gt_depth(drive, 0, c, convention="pixel_centre"))
    with pytest.raises(ValueError, match="convention"):
        load_gt_depth(drive, 0, c, convention="centre")


def test_drive_camera_native_and_resized(tmp_path):
    root = make_tiny_kitti(tmp_path, n_frames=3, height=24, width=40)
    drive = find_drives(root)[0]
    calib = read_calib(root / DATE)
    K, focal, baseline, hw = drive_camera(drive)
    np.testing.assert_array_equal(K, calib.K_02)
    assert (focal, baseline, hw) == (calib.K_02[0, 0], calib.baseline_m, (24, 40))
    cam = drive_camera(drive, 12, 20, calib=calib)
    np.testing.assert_allclose(cam.K, scale_intrinsics(torch.from_numpy(calib.K_02), 0.5, 0.5).numpy(), rtol=1e-12)
    assert cam.focal_px == pytest.approx(calib.K_02[0, 0] / 2) and cam.image_hw == (12, 20)
    assert drive_camera(drive, cam=3).K[0, 0] == calib.K_03[0, 0]
    with pytest.raises(ValueError, match="both height and width"):
        drive_camera(drive, height=12)
    other = read_calib(root / DATE)
    other.date_dir = str(tmp_path / "2011_09_30")
    with pytest.raises(ValueError, match="calibration of .*2011_09_30 given for drive"):
        drive_camera(drive, calib=other)


@needs_kitti
def test_read_calib_real_2011_09_30_rectified_fields_only():
    date_dir = Path(KITTI_ROOT) / "2011_09_30"
    assert "K_02" not in (date_dir / "calib_cam_to_cam.txt").read_text()  # only the rectified fields
    c = read_calib(date_dir)
    assert c.K_02[0, 0] == pytest.approx(707.09, abs=0.01)
    assert c.baseline_m == pytest.approx(0.537, abs=0.001)
    assert c.image_size_hw == (370, 1226) and c.size_hw(3) == (370, 1226)
    c26 = read_calib(Path(KITTI_ROOT) / "2011_09_26")
    assert c26.K_02[0, 0] == pytest.approx(721.5377) and c26.baseline_m == pytest.approx(0.5327, abs=0.001)
    assert c26.image_size_hw == (375, 1242)


@needs_kitti
@pytest.mark.parametrize("name, focal, baseline, hw", [
    ("2011_09_30_drive_0016_sync", 707.0912, 0.5379, (370, 1226)),
    ("2011_09_26_drive_0009_sync", 721.5377, 0.5327, (375, 1242)),
])
def test_real_drives_of_two_dates_load_through_the_same_code(name, focal, baseline, hw):
    drive = get_drive(find_drives(KITTI_ROOT), name)
    assert len(drive.frames) == 51 and len(drive.right_frames) == 51 and len(drive.velodyne_frames) == 51
    assert read_image_uint8(left_path(drive, 0)).shape[:2] == hw
    assert read_image_uint8(right_path(drive, 50)).shape[:2] == hw
    cam = drive_camera(drive)
    assert cam.focal_px == pytest.approx(focal, abs=1e-3) and cam.baseline_m == pytest.approx(baseline, abs=1e-3)
    assert cam.image_hw == hw
    calib = read_calib(Path(drive.path).parent)
    for convention in GT_CONVENTIONS:
        gt = load_gt_depth(drive, 25, calib, convention=convention)
        valid = gt[gt > 0]
        assert gt.shape == hw and valid.size > 10_000
        assert valid.min() > 1.0 and valid.max() < 90.0 and 4.0 < np.median(valid) < 40.0
    ds = SnippetDataset(KITTI_ROOT, 64, 208, drives=[name], cache=False)
    item = ds[0]
    np.testing.assert_allclose(item["K"].numpy(), drive_camera(drive, 64, 208).K, rtol=1e-6)
    assert item["focal"].item() == pytest.approx(focal * 208 / hw[1], rel=1e-6)
    assert item["baseline"].item() == pytest.approx(cam.baseline_m, rel=1e-6)
    assert tuple(item["gt_depth"].shape) == (1, *hw) and item["tgt"].shape == (3, 64, 208)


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
