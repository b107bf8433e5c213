"""Tests for vdepth.geometry (eq. 1 and eq. 4-6), grouped smoke / shape / invariants / oracles /
gradcheck / exceptions. Each test asserts something that fails if the geometry were wrong."""
from __future__ import annotations

import math
import os
from pathlib import Path

import pytest
import torch

from vdepth.geometry import (
    backproject,
    check_shape,
    depth_to_disp,
    disp_to_depth,
    invert_pose,
    mat2pose_vec,
    pixel_grid,
    pose_vec2mat,
    project,
    scale_intrinsics,
    stereo_baseline,
    transform,
)

DTYPES = [torch.float32, torch.float64]
BATCHES = [1, 3]
SIZES = [(5, 7), (12, 17)]  # odd and non-square on purpose
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

# KITTI 2011_09_26 rectified projections of cameras 02 and 03 (calib_cam_to_cam.txt).
P_RECT_02 = torch.tensor([[7.215377e02, 0.0, 6.095593e02, 4.485728e01],
                          [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
                          [0.0, 0.0, 1.0, 2.745884e-03]], dtype=torch.float64)
P_RECT_03 = torch.tensor([[7.215377e02, 0.0, 6.095593e02, -3.395242e02],
                          [0.0, 7.215377e02, 1.728540e02, 2.199936e00],
                          [0.0, 0.0, 1.0, 2.729905e-03]], dtype=torch.float64)


def make_K(batch: int, height: int, width: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    """Plausible pinhole intrinsics for an image of this size (focal ~ width, centre off the middle)."""
    K = torch.tensor([[0.9 * width, 0.0, 0.48 * (width - 1)],
                      [0.0, 0.85 * width, 0.52 * (height - 1)],
                      [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    return K.expand(batch, 3, 3).clone()


def random_pose_vec(batch: int, gen: torch.Generator, dtype=torch.float64, angle: float = 0.3,
                    trans: float = 1.0) -> torch.Tensor:
    t = (torch.rand(batch, 3, generator=gen, dtype=torch.float64) * 2 - 1) * trans
    r = (torch.rand(batch, 3, generator=gen, dtype=torch.float64) * 2 - 1) * angle
    return torch.cat([t, r], dim=1).to(dtype)


# ----------------------------------------------------------------------------------------------
# smoke


def test_smoke_full_chain_runs():
    depth = torch.full((2, 1, 4, 6), 3.0)
    K = make_K(2, 4, 6, torch.float32)
    T = pose_vec2mat(torch.zeros(2, 6))
    uv, z = project(transform(T, backproject(depth, K)), K)
    assert torch.isfinite(uv).all() and torch.isfinite(z).all()
    assert mat2pose_vec(invert_pose(T)).shape == (2, 6)


# ----------------------------------------------------------------------------------------------
# shape


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("hw", SIZES)
def test_shapes_dtypes_devices(device, dtype, batch, hw):
    H, W = hw
    depth = torch.rand(batch, 1, H, W, dtype=dtype, device=device) + 1.0
    K = make_K(batch, H, W, dtype, device)
    gen = torch.Generator().manual_seed(0)
    T = pose_vec2mat(random_pose_vec(batch, gen, dtype).to(device))
    assert T.shape == (batch, 4, 4) and T.dtype == dtype and T.device.type == device
    pts = backproject(depth, K)
    assert pts.shape == (batch, 3, H, W) and pts.dtype == dtype and pts.device.type == device
    moved = transform(T, pts)
    assert moved.shape == (batch, 3, H, W) and moved.dtype == dtype
    uv, z = project(moved, K)
    assert uv.shape == (batch, 2, H, W) and z.shape == (batch, 1, H, W)
    assert uv.dtype == dtype and uv.device.type == device
    assert mat2pose_vec(T).shape == (batch, 6)
    assert disp_to_depth(depth, 700.0, 0.54).shape == depth.shape


def test_pixel_grid_layout():
    grid = pixel_grid(2, 3, 4, dtype=torch.float64)
    assert grid.shape == (2, 3, 3, 4)
    assert torch.equal(grid[0, 0, 1], torch.arange(4, dtype=torch.float64))  # u = column
    assert torch.equal(grid[0, 1, :, 2], torch.arange(3, dtype=torch.float64))  # v = row
    assert torch.equal(grid[:, 2], torch.ones(2, 3, 4, dtype=torch.float64))


def test_backproject_accepts_float32_K_with_float64_depth():
    depth = torch.ones(1, 1, 3, 5, dtype=torch.float64)
    pts = backproject(depth, make_K(1, 3, 5, torch.float32))
    assert pts.dtype == torch.float64


# ----------------------------------------------------------------------------------------------
# invariants


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("hw", SIZES)
def test_project_after_backproject_is_identity(dtype, batch, hw):
    H, W = hw
    gen = torch.Generator().manual_seed(1)
    depth = (torch.rand(batch, 1, H, W, generator=gen, dtype=torch.float64) * 50 + 0.5).to(dtype)
    K = make_K(batch, H, W, dtype)
    uv, z = project(backproject(depth, K), K)
    tol = 1e-9 if dtype == torch.float64 else 2e-3
    grid = pixel_grid(batch, H, W, dtype=dtype)[:, :2]
    torch.testing.assert_close(uv, grid, atol=tol, rtol=0)
    torch.testing.assert_close(z, depth, atol=tol * 50, rtol=1e-5)


def test_backproject_centre_ray_and_depth():
    """The principal point back-projects onto the optical axis at distance z; z is preserved."""
    H, W = 5, 7
    K = torch.tensor([[[10.0, 0, 3.0], [0, 10.0, 2.0], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, 1, H, W), 4.0, dtype=torch.float64)
    pts = backproject(depth, K)
    torch.testing.assert_close(pts[0, :, 2, 3], torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64))
    torch.testing.assert_close(pts[0, 2], depth[0, 0])
    # one pixel to the right at z=4, f=10: X = 4 * 1 / 10
    assert pts[0, 0, 2, 4].item() == pytest.approx(0.4)
    assert pts[0, 1, 3, 3].item() == pytest.approx(0.4)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotations_orthonormal_det_one(dtype):
    gen = torch.Generator().manual_seed(2)
    vec = random_pose_vec(64, gen, dtype, angle=math.pi)
    R = pose_vec2mat(vec)[:, :3, :3]
    eye = torch.eye(3, dtype=dtype).expand(64, 3, 3)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(R @ R.transpose(1, 2), eye, atol=tol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=dtype), atol=tol, rtol=0)
    T = pose_vec2mat(vec)
    assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(64, 4))
    assert torch.equal(T[:, :3, 3], vec[:, :3])


@pytest.mark.parametrize("dtype", DTYPES)
def test_pose_vec_round_trip(dtype):
    """mat2pose_vec inverts pose_vec2mat inside its angle ranges (|ry| < pi/2, |rx|, |rz| < pi)."""
    gen = torch.Generator().manual_seed(3)
    vec = random_pose_vec(100, gen, torch.float64, angle=1.4, trans=5.0)
    vec[:, 3] *= 2.0  # rx and rz may go up to +-2.8 rad
    vec[:, 5] *= 2.0
    vec = vec.to(dtype)
    back = mat2pose_vec(pose_vec2mat(vec))
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(back, vec, atol=tol, rtol=0)
    # and the other way round: matrix -> vector -> matrix
    T = pose_vec2mat(vec)
    torch.testing.assert_close(pose_vec2mat(mat2pose_vec(T)), T, atol=tol, rtol=0)
    # 3 x 4 input is accepted too
    torch.testing.assert_close(mat2pose_vec(T[:, :3]), back)


def test_invert_pose_composes_to_identity():
    gen = torch.Generator().manual_seed(4)
    T = pose_vec2mat(random_pose_vec(5, gen, angle=math.pi, trans=10.0))
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    torch.testing.assert_close(invert_pose(T) @ T, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(T @ invert_pose(T), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(invert_pose(T), torch.linalg.inv(T), atol=1e-12, rtol=0)


def test_transform_matches_homogeneous_product_and_identity():
    gen = torch.Generator().manual_seed(5)
    T = pose_vec2mat(random_pose_vec(2, gen))
    pts = torch.randn(2, 3, 4, 5, generator=gen, dtype=torch.float64)
    homog = torch.cat([pts, torch.ones(2, 1, 4, 5, dtype=torch.float64)], 1).reshape(2, 4, 20)
    expect = (T @ homog)[:, :3].reshape(2, 3, 4, 5)
    torch.testing.assert_close(transform(T, pts), expect, atol=1e-12, rtol=0)
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    torch.testing.assert_close(transform(eye, pts), pts)
    # composition: transform(A, transform(B, X)) == transform(A @ B, X)
    A = pose_vec2mat(random_pose_vec(2, gen))
    torch.testing.assert_close(transform(A, transform(T, pts)), transform(A @ T, pts), atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_disparity_depth_round_trip(dtype):
    disp = torch.rand(3, 1, 4, 5, dtype=dtype) * 100 + 0.5
    back = depth_to_disp(disp_to_depth(disp, 721.5, 0.54), 721.5, 0.54)
    torch.testing.assert_close(back, disp, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=0)


def test_disparity_scales_with_image_width():
    """Disparity is in pixels of its image: half the width, half the disparity, the same depth."""
    d_full = torch.tensor([[[[40.0]]]], dtype=torch.float64)
    K = torch.tensor([[[720.0, 0, 620.0], [0, 720.0, 187.0], [0, 0, 1]]], dtype=torch.float64)
    K_half = scale_intrinsics(K, 0.5, 0.5)
    z_full = disp_to_depth(d_full, K[:, 0, 0], 0.54)
    z_half = disp_to_depth(d_full * 0.5, K_half[:, 0, 0], 0.54)
    torch.testing.assert_close(z_full, z_half)


def test_scale_intrinsics_maps_pixel_centres():
    """A 3-D point projects to u in the original image and to sx (u + 0.5) - 0.5 in the resized one."""
    K = make_K(2, 9, 13)
    sx, sy = 0.5, 0.25
    K_s = scale_intrinsics(K, sx, sy)
    pts = torch.tensor([1.0, -0.5, 4.0], dtype=torch.float64).view(1, 3, 1, 1).expand(2, 3, 1, 1)
    uv, _ = project(pts, K)
    uv_s, _ = project(pts, K_s)
    expect = torch.stack([sx * (uv[:, 0] + 0.5) - 0.5, sy * (uv[:, 1] + 0.5) - 0.5], dim=1)
    torch.testing.assert_close(uv_s, expect, atol=1e-12, rtol=0)
    # unbatched 3 x 3 works and does not modify its input
    K0 = K[0].clone()
    out = scale_intrinsics(K0, 2.0, 2.0)
    assert out.shape == (3, 3) and torch.equal(K0, K[0])
    assert out[0, 0].item() == pytest.approx(2 * K0[0, 0].item())
    assert out[2, 2].item() == 1.0


def test_project_flags_points_behind_camera_with_finite_coordinates():
    pts = torch.tensor([[1.0, 1.0, -2.0], [1.0, 1.0, 0.0], [1.0, 1.0, 2.0]], dtype=torch.float64)
    pts = pts.T.reshape(1, 3, 1, 3)
    uv, z = project(pts, make_K(1, 4, 4))
    assert torch.isfinite(uv).all()
    assert z.flatten().tolist() == [-2.0, 0.0, 2.0]


# ----------------------------------------------------------------------------------------------
# oracles


def test_eq1_closed_form():
    f, b = 721.5377, 0.54
    disp = torch.tensor([1.0, 10.0, 38.96, 100.0], dtype=torch.float64).view(1, 1, 1, 4)
    expect = torch.tensor([f * b / 1.0, f * b / 10.0, f * b / 38.96, f * b / 100.0], dtype=torch.float64)
    torch.testing.assert_close(disp_to_depth(disp, f, b).flatten(), expect)
    assert disp_to_depth(disp, f, b)[0, 0, 0, 1].item() == pytest.approx(38.96, abs=0.01)


def test_eq1_per_batch_focal_and_baseline():
    disp = torch.full((3, 1, 2, 2), 10.0, dtype=torch.float64)
    focal = torch.tensor([100.0, 200.0, 300.0], dtype=torch.float64)
    baseline = torch.tensor([0.5, 0.5, 1.0], dtype=torch.float64).view(3, 1, 1, 1)
    depth = disp_to_depth(disp, focal, baseline)
    assert depth[:, 0, 0, 0].tolist() == pytest.approx([5.0, 10.0, 30.0])
    assert depth_to_disp(depth, focal, baseline)[:, 0, 1, 1].tolist() == pytest.approx([10.0] * 3)


@pytest.mark.parametrize("angle", [-1.2, 0.3, 2.5])
def test_single_axis_rotations_closed_form(angle):
    c, s = math.cos(angle), math.sin(angle)
    closed = {
        3: [[1, 0, 0], [0, c, -s], [0, s, c]],  # rx
        4: [[c, 0, s], [0, 1, 0], [-s, 0, c]],  # ry
        5: [[c, -s, 0], [s, c, 0], [0, 0, 1]],  # rz
    }
    for index, R in closed.items():
        vec = torch.zeros(1, 6, dtype=torch.float64)
        vec[0, index] = angle
        torch.testing.assert_close(pose_vec2mat(vec)[0, :3, :3], torch.tensor(R, dtype=torch.float64))


def test_euler_order_is_z_y_x():
    """R = R_z(rz) R_y(ry) R_x(rx): compose single-axis matrices and compare."""
    def single(index, a):
        v = torch.zeros(1, 6, dtype=torch.float64)
        v[0, index] = a
        return pose_vec2mat(v)[0, :3, :3]

    rx, ry, rz = 0.2, -0.4, 0.7
    vec = torch.tensor([[0, 0, 0, rx, ry, rz]], dtype=torch.float64)
    expect = single(5, rz) @ single(4, ry) @ single(3, rx)
    torch.testing.assert_close(pose_vec2mat(vec)[0, :3, :3], expect)


def test_yaw_turns_forward_axis_towards_x():
    """A positive ry (about the down-pointing y axis) rotates the z axis towards +x (to the right)."""
    vec = torch.tensor([[0, 0, 0, 0, math.pi / 2, 0]], dtype=torch.float64)
    z_axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(pose_vec2mat(vec)[0, :3, :3] @ z_axis,
                               torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0)


def test_stereo_baseline_kitti_closed_form():
    b = stereo_baseline(P_RECT_02, P_RECT_03)
    expect = 4.485728e01 / 7.215377e02 + 3.395242e02 / 7.215377e02
    assert b == pytest.approx(expect, rel=1e-12)
    assert abs(b - 0.54) < 0.01
    # accepts numpy arrays and float32
    assert stereo_baseline(P_RECT_02.numpy(), P_RECT_03.float()) == pytest.approx(expect, rel=1e-6)


def parse_kitti_calib(path: Path) -> dict[str, torch.Tensor]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        if key.startswith("P_rect_"):
            out[key] = torch.tensor([float(x) for x in value.split()], dtype=torch.float64).view(3, 4)
    return out


@pytest.mark.kitti
@pytest.mark.skipif(not os.environ.get("VDEPTH_KITTI_ROOT"), reason="VDEPTH_KITTI_ROOT not set: no real KITTI calibration")
def test_stereo_baseline_real_calibration():
    root = Path(os.environ["VDEPTH_KITTI_ROOT"])
    files = sorted(root.glob("*/calib_cam_to_cam.txt"))
    assert files, f"no */calib_cam_to_cam.txt under {root}"
    for path in files:
        P = parse_kitti_calib(path)
        b = stereo_baseline(P["P_rect_02"], P["P_rect_03"])
        assert abs(b - 0.54) < 0.01, f"{path}: baseline {b:.4f} m"


# ----------------------------------------------------------------------------------------------
# gradcheck (float64)


def test_gradcheck_backproject_project():
    gen = torch.Generator().manual_seed(6)
    depth = (torch.rand(2, 1, 3, 4, generator=gen, dtype=torch.float64) + 1.0).requires_grad_()
    K = make_K(2, 3, 4).requires_grad_()
    assert torch.autograd.gradcheck(lambda d, k: backproject(d, k), (depth, K))
    pts = torch.randn(2, 3, 3, 4, generator=gen, dtype=torch.float64)
    pts[:, 2] = pts[:, 2].abs() + 1.0
    pts.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, k: project(p, k), (pts, K))


def test_gradcheck_pose_chain():
    gen = torch.Generator().manual_seed(7)
    vec = random_pose_vec(2, gen).requires_grad_()
    pts = torch.randn(2, 3, 2, 3, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda v, p: transform(pose_vec2mat(v), p), (vec, pts))
    assert torch.autograd.gradcheck(lambda v: mat2pose_vec(pose_vec2mat(v)), (vec,))
    assert torch.autograd.gradcheck(lambda v: invert_pose(pose_vec2mat(v)), (vec,))


def test_gradcheck_disparity_depth():
    disp = (torch.rand(2, 1, 2, 3, dtype=torch.float64) + 0.5).requires_grad_()
    focal = torch.tensor([700.0, 350.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, f: disp_to_depth(d, f, 0.54), (disp, focal))
    assert torch.autograd.gradcheck(lambda d, f: depth_to_disp(d, f, 0.54, eps=1e-3), (disp, focal))


# ----------------------------------------------------------------------------------------------
# exceptions


def test_check_shape_message_names_argument_and_shapes():
    with pytest.raises(ValueError, match=r"depth: expected shape B x 1 x H x W, got 2 x 3 x 4"):
        check_shape("depth", torch.zeros(2, 3, 4), ("B", 1, "H", "W"))
    with pytest.raises(ValueError, match=r"img: expected shape B x 3 .*got 1 x 4 x 2 x 2"):
        check_shape("img", torch.zeros(1, 4, 2, 2), ("B", 3, "H", "W"))
    with pytest.raises(TypeError, match="K: expected a torch.Tensor"):
        check_shape("K", [[1.0]], (3, 3))
    check_shape("ok", torch.zeros(5, 1, 2, 2), ("B", 1, None, "W"))  # passes


def test_non_positive_disparity_raises_without_eps_and_is_floored_with_eps():
    disp = torch.tensor([[[[10.0, 0.0, -1.0]]]])
    with pytest.raises(ValueError, match="disp: all values must be > 0"):
        disp_to_depth(disp, 700.0, 0.5)
    with pytest.raises(ValueError, match="depth: all values must be > 0"):
        depth_to_disp(disp, 700.0, 0.5)
    depth = disp_to_depth(disp, 700.0, 0.5, eps=0.01)
    assert torch.isfinite(depth).all()
    assert depth.flatten().tolist() == pytest.approx([35.0, 35000.0, 35000.0])


@pytest.mark.parametrize("fn", [disp_to_depth, depth_to_disp])
def test_bad_focal_or_baseline_shape_raises(fn):
    x = torch.ones(2, 1, 3, 3)
    with pytest.raises(ValueError, match="focal"):
        fn(x, torch.ones(3), 0.5)
    with pytest.raises(ValueError, match="baseline"):
        fn(x, 700.0, torch.ones(2, 2))


def test_bad_baseline_raises():
    with pytest.raises(ValueError, match="right camera must lie to the right"):
        stereo_baseline(P_RECT_03, P_RECT_02)  # swapped cameras
    with pytest.raises(ValueError, match="right camera must lie to the right"):
        stereo_baseline(P_RECT_02, P_RECT_02)  # zero baseline
    with pytest.raises(ValueError, match="P_right: expected shape 3 x 4"):
        stereo_baseline(P_RECT_02, P_RECT_03[:, :3])


def test_geometry_shape_errors_name_the_argument():
    K = make_K(2, 3, 4)
    with pytest.raises(ValueError, match="depth: expected shape B x 1 x H x W"):
        backproject(torch.ones(2, 3, 4), K)
    with pytest.raises(ValueError, match="K: expected shape 2 x 3 x 3"):
        backproject(torch.ones(2, 1, 3, 4, dtype=torch.float64), K[:1])
    with pytest.raises(ValueError, match="points: expected shape B x 3 x H x W"):
        transform(torch.eye(4).expand(2, 4, 4), torch.ones(2, 4, 3, 4))
    with pytest.raises(ValueError, match="T: expected shape 2 x 4 x 4"):
        transform(torch.eye(3).expand(2, 3, 3), torch.ones(2, 3, 3, 4))
    with pytest.raises(ValueError, match="K: expected shape 2 x 3 x 3"):
        project(torch.ones(2, 3, 3, 4), torch.eye(3).expand(1, 3, 3))
    with pytest.raises(ValueError, match="vec: expected shape B x 6"):
        pose_vec2mat(torch.zeros(2, 7))
    with pytest.raises(ValueError, match="T: expected shape B x 4 x 4"):
        mat2pose_vec(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="T: expected shape B x 4 x 4"):
        invert_pose(torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match="K: expected shape 3 x 3 or B x 3 x 3"):
        scale_intrinsics(torch.zeros(3, 4), 0.5, 0.5)
