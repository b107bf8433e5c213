"""Tests for vdepth.warp (eq. 7 temporal warp, eq. 2-3 stereo warp), grouped smoke / shape /
invariants / oracles / gradcheck / exceptions."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from vdepth.geometry import backproject, pose_vec2mat, project, transform
from vdepth.warp import inverse_warp, sample_pixels, shift_horizontal

DTYPES = [torch.float32, torch.float64]
BATCHES = [1, 3]
SIZES = [(7, 9), (11, 16)]  # odd sizes included
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def make_K(batch: int, height: int, width: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    K = torch.tensor([[0.9 * width, 0.0, 0.5 * (width - 1)],
                      [0.0, 0.9 * width, 0.5 * (height - 1)],
                      [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    return K.expand(batch, 3, 3).clone()


def rand_image(batch, height, width, dtype=torch.float64, channels=3, seed=0, device="cpu"):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, channels, height, width, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)


def identity(batch, dtype=torch.float64, device="cpu"):
    return torch.eye(4, dtype=dtype, device=device).expand(batch, 4, 4).clone()


def x_translation(batch, tx, dtype=torch.float64):
    T = identity(batch, dtype)
    T[:, 0, 3] = tx
    return T


# ----------------------------------------------------------------------------------------------
# smoke


def test_smoke_both_warps_run():
    src = rand_image(2, 6, 8, torch.float32)
    depth = torch.full((2, 1, 6, 8), 5.0)
    warped, valid = inverse_warp(src, depth, identity(2, torch.float32), make_K(2, 6, 8, torch.float32))
    assert torch.isfinite(warped).all() and valid.min() >= 0 and valid.max() <= 1
    warped, valid = shift_horizontal(src, torch.zeros(2, 1, 6, 8))
    assert torch.isfinite(warped).all()


# ----------------------------------------------------------------------------------------------
# shape (batch, image size, dtype, device agnostic)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("hw", SIZES)
def test_shapes_dtypes_devices(device, dtype, batch, hw):
    H, W = hw
    src = rand_image(batch, H, W, dtype, channels=3, device=device)
    depth = torch.full((batch, 1, H, W), 4.0, dtype=dtype, device=device)
    T = pose_vec2mat(torch.tensor([[0.1, 0.0, 0.2, 0.0, 0.02, 0.0]], dtype=dtype, device=device).expand(batch, 6))
    warped, valid = inverse_warp(src, depth, T, make_K(batch, H, W, dtype, device))
    for out, channels in ((warped, 3), (valid, 1)):
        assert out.shape == (batch, channels, H, W)
        assert out.dtype == dtype and out.device.type == device
    warped, valid = shift_horizontal(src, torch.full((batch, 1, H, W), -1.5, dtype=dtype, device=device))
    assert warped.shape == (batch, 3, H, W) and valid.shape == (batch, 1, H, W)
    assert warped.dtype == dtype and valid.dtype == dtype and warped.device.type == device
    # sample_pixels may produce an output of a different size than its source
    uv = torch.rand(batch, 2, 4, 5, dtype=dtype, device=device) * 3
    sampled, valid = sample_pixels(src, uv)
    assert sampled.shape == (batch, 3, 4, 5) and valid.shape == (batch, 1, 4, 5)


def test_any_number_of_channels():
    src = rand_image(2, 5, 7, channels=1)
    warped, _ = shift_horizontal(src, torch.zeros(2, 1, 5, 7, dtype=torch.float64))
    assert warped.shape == (2, 1, 5, 7)
    src = rand_image(2, 5, 7, channels=6)
    warped, _ = inverse_warp(src, torch.ones(2, 1, 5, 7, dtype=torch.float64), identity(2), make_K(2, 5, 7))
    assert warped.shape == (2, 6, 5, 7)


# ----------------------------------------------------------------------------------------------
# invariants


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("hw", SIZES)
def test_identity_pose_returns_source(dtype, batch, hw):
    H, W = hw
    src = rand_image(batch, H, W, dtype, seed=1)
    gen = torch.Generator().manual_seed(1)
    depth = (torch.rand(batch, 1, H, W, generator=gen, dtype=torch.float64) * 20 + 1).to(dtype)
    warped, valid = inverse_warp(src, depth, identity(batch, dtype), make_K(batch, H, W, dtype))
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    # interior exactly; the border too, since the valid-mask tolerance absorbs round-off
    torch.testing.assert_close(warped[..., 1:-1, 1:-1], src[..., 1:-1, 1:-1], atol=tol, rtol=0)
    assert valid.min().item() == 1.0
    torch.testing.assert_close(warped, src, atol=tol, rtol=0)


def test_zero_shift_returns_source():
    src = rand_image(3, 7, 9)
    warped, valid = shift_horizontal(src, torch.zeros(3, 1, 7, 9, dtype=torch.float64))
    torch.testing.assert_close(warped, src)
    assert valid.min().item() == 1.0


@pytest.mark.parametrize("shift", [-3, -1, 2, 4])
@pytest.mark.parametrize("dtype", DTYPES)
def test_integer_shift_equals_pixel_roll(shift, dtype):
    B, H, W = 2, 5, 11
    src = rand_image(B, H, W, dtype, seed=2)
    warped, valid = shift_horizontal(src, torch.full((B, 1, H, W), float(shift), dtype=dtype))
    rolled = torch.roll(src, shifts=-shift, dims=3)  # warped(x) = src(x + shift)
    cols = slice(0, W - shift) if shift > 0 else slice(-shift, W)
    torch.testing.assert_close(warped[..., cols], rolled[..., cols], atol=1e-6, rtol=0)
    # the valid mask is exactly the columns whose source column exists
    expect_valid = torch.zeros(B, 1, H, W, dtype=dtype)
    expect_valid[..., cols] = 1
    assert torch.equal(valid, expect_valid)
    # zeros padding outside
    assert warped[(valid == 0).expand_as(warped)].abs().max().item() < 1e-6  # round-off at u = -1


@pytest.mark.parametrize("dtype", DTYPES)
def test_fronto_parallel_plane_x_translation_is_closed_form_shift(dtype):
    """A plane at depth z seen after moving the camera by tx along x: u_src = u_tgt + f tx / z."""
    B, H, W = 2, 9, 15
    K = make_K(B, H, W, dtype)
    z = torch.tensor([6.0, 9.0], dtype=dtype).view(B, 1, 1, 1)
    tx = torch.tensor([0.5, -0.8], dtype=dtype)
    depth = z.expand(B, 1, H, W).clone()
    T = identity(B, dtype)
    T[:, 0, 3] = tx
    src = rand_image(B, H, W, dtype, seed=3)
    warped, valid = inverse_warp(src, depth, T, K)
    shift_px = (K[:, 0, 0] * tx / z.view(B)).view(B, 1, 1, 1)  # closed form f tx / z
    expect, expect_valid = shift_horizontal(src, shift_px.expand(B, 1, H, W))
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(warped, expect, atol=tol, rtol=0)
    assert torch.equal(valid, expect_valid)
    # and the projected coordinates themselves follow the closed form
    uv, _ = project(transform(T, backproject(depth, K)), K)
    u = torch.arange(W, dtype=dtype).view(1, 1, W)
    torch.testing.assert_close(uv[:, 0], (u + shift_px.view(B, 1, 1)).expand(B, H, W), atol=tol, rtol=0)
    torch.testing.assert_close(uv[:, 1], torch.arange(H, dtype=dtype).view(1, H, 1).expand(B, H, W), atol=tol, rtol=0)


def test_integer_translation_shift_equals_roll():
    """f tx / z chosen to be exactly 3 pixels: inverse_warp is a pure roll in the valid region."""
    B, H, W = 1, 6, 13
    K = make_K(B, H, W)
    f = K[0, 0, 0].item()
    z = 5.0
    T = x_translation(B, 3.0 * z / f)
    src = rand_image(B, H, W, seed=4)
    warped, valid = inverse_warp(src, torch.full((B, 1, H, W), z, dtype=torch.float64), T, K)
    torch.testing.assert_close(warped[..., : W - 3], src[..., 3:], atol=1e-9, rtol=0)
    assert valid[..., : W - 3].min() == 1 and valid[..., W - 3:].max() == 0


def test_stereo_sign_convention_left_from_right():
    """A left pixel x with disparity d appears at x - d in the right image: left = shift(right, -d)."""
    B, H, W, d = 1, 4, 12, 2
    left = rand_image(B, H, W, seed=5)
    right = torch.zeros_like(left)
    right[..., : W - d] = left[..., d:]  # right(x) = left(x + d)
    left_hat, valid = shift_horizontal(right, torch.full((B, 1, H, W), -float(d), dtype=torch.float64))
    torch.testing.assert_close(left_hat[..., d:], left[..., d:])
    assert valid[..., :d].max() == 0 and valid[..., d:].min() == 1
    # and the right view back from the left one with +d
    right_hat, _ = shift_horizontal(left, torch.full((B, 1, H, W), float(d), dtype=torch.float64))
    torch.testing.assert_close(right_hat[..., : W - d], right[..., : W - d])


def test_forward_motion_expands_about_principal_point():
    """Moving the camera forward (source ahead of target: T_src_tgt has tz < 0) makes target pixels
    project further from the principal point in the source: u_src - cx = (u - cx) z / (z - |tz|)."""
    B, H, W = 1, 9, 11
    K = make_K(B, H, W)
    z, tz = 8.0, -2.0
    T = identity(B)
    T[:, 2, 3] = tz
    depth = torch.full((B, 1, H, W), z, dtype=torch.float64)
    uv, zs = project(transform(T, backproject(depth, K)), K)
    cx = K[0, 0, 2].item()
    u = torch.arange(W, dtype=torch.float64)
    torch.testing.assert_close(uv[0, 0, 0], cx + (u - cx) * z / (z + tz))
    assert torch.allclose(zs, torch.full_like(zs, z + tz))


def test_points_behind_source_camera_are_invalid():
    B, H, W = 1, 5, 7
    T = identity(B)
    T[:, 2, 3] = -10.0  # every point at depth 5 ends up 5 m behind the source camera
    src = rand_image(B, H, W)
    _, valid = inverse_warp(src, torch.full((B, 1, H, W), 5.0, dtype=torch.float64), T, make_K(B, H, W))
    assert valid.max().item() == 0.0


def test_valid_mask_matches_projected_coordinates():
    B, H, W = 2, 8, 10
    gen = torch.Generator().manual_seed(6)
    uv = torch.rand(B, 2, H, W, generator=gen, dtype=torch.float64) * torch.tensor([W + 4.0, H + 4.0]).view(1, 2, 1, 1) - 2
    _, valid = sample_pixels(rand_image(B, H, W), uv)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    assert torch.equal(valid[:, 0].bool(), inside)


def test_padding_border_keeps_valid_mask_and_repeats_edge():
    B, H, W = 1, 4, 6
    src = rand_image(B, H, W, seed=7)
    shift = torch.full((B, 1, H, W), 3.0, dtype=torch.float64)
    warped_z, valid_z = shift_horizontal(src, shift)
    warped_b, valid_b = shift_horizontal(src, shift, padding_mode="border")
    assert torch.equal(valid_z, valid_b)
    torch.testing.assert_close(warped_b[..., -1], src[..., -1])  # x + 3 beyond the edge -> last column
    assert warped_z[..., -1].abs().max() == 0


def test_sampling_at_pixel_centres_is_exact_align_corners():
    """Integer coordinates hit pixel centres exactly (align_corners=True); half-integers average."""
    B, H, W = 1, 5, 7
    src = rand_image(B, H, W, seed=8)
    grid = torch.stack(torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                      indexing="ij")[::-1], dim=0).unsqueeze(0)
    sampled, _ = sample_pixels(src, grid)
    torch.testing.assert_close(sampled, src, atol=1e-12, rtol=0)
    half = torch.tensor([2.5, 1.0], dtype=torch.float64).view(1, 2, 1, 1)
    value, _ = sample_pixels(src, half)
    torch.testing.assert_close(value[..., 0, 0], 0.5 * (src[..., 1, 2] + src[..., 1, 3]))


# ----------------------------------------------------------------------------------------------
# oracles: OpenCV remap (INTER_LINEAR, BORDER_CONSTANT 0)


def _cv2_remap(img_chw: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = cv2.remap(np.ascontiguousarray(img_chw.transpose(1, 2, 0)), u.astype(np.float32), v.astype(np.float32),
                    interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(u.shape + (-1,)).transpose(2, 0, 1)


def test_sample_pixels_matches_cv2_remap_on_fixed_point_grid():
    """OpenCV quantises coordinates to 1/32 pixel (INTER_TAB_SIZE); on that grid both are exact."""
    H, W = 13, 17
    src = rand_image(1, H, W, torch.float32, seed=9)
    gen = torch.Generator().manual_seed(9)
    # coordinates on multiples of 1/32, including up to 1.5 pixels outside the image (zero border)
    u = torch.randint(-48, 32 * (W - 1) + 48, (1, 20, 25), generator=gen).double() / 32
    v = torch.randint(-48, 32 * (H - 1) + 48, (1, 20, 25), generator=gen).double() / 32
    ours, _ = sample_pixels(src, torch.stack([u, v], dim=1))
    ref = _cv2_remap(src[0].numpy(), u[0].numpy(), v[0].numpy())
    np.testing.assert_allclose(ours[0].numpy(), ref, atol=1e-5, rtol=0)


def test_sample_pixels_matches_cv2_remap_on_arbitrary_coordinates():
    """Off the 1/32 grid OpenCV rounds the sub-pixel position by up to 1/64 pixel on each axis: the
    difference is at most (|du| + |dv|) times the neighbour spread; for values in [0, 1], 1/32."""
    H, W = 20, 31
    src = rand_image(1, H, W, torch.float32, seed=10)
    gen = torch.Generator().manual_seed(10)
    u = torch.rand(1, 30, 40, generator=gen, dtype=torch.float64) * (W + 1) - 1
    v = torch.rand(1, 30, 40, generator=gen, dtype=torch.float64) * (H + 1) - 1
    ours, _ = sample_pixels(src, torch.stack([u, v], dim=1))
    ref = _cv2_remap(src[0].numpy(), u[0].numpy(), v[0].numpy())
    diff = np.abs(ours[0].numpy() - ref)
    assert diff.max() <= 1 / 32 + 1e-4, diff.max()
    assert diff.mean() < 4e-3  # typical error is far below the bound
    # a smooth image makes the bound tight: spread between neighbours ~ 1/W
    smooth = torch.linspace(0, 1, W, dtype=torch.float32).view(1, 1, 1, W).expand(1, 1, H, W).contiguous()
    ours, _ = sample_pixels(smooth, torch.stack([u, v], dim=1))
    ref = _cv2_remap(smooth[0].numpy(), u[0].numpy(), v[0].numpy())
    inside = (u[0] >= 0) & (u[0] <= W - 1) & (v[0] >= 0) & (v[0] <= H - 1)
    assert np.abs(ours[0].numpy() - ref)[:, inside.numpy()].max() <= 1 / (64 * (W - 1)) + 1e-5


def test_inverse_warp_matches_cv2_remap_with_projected_maps():
    B, H, W = 1, 15, 21
    K = make_K(B, H, W)
    src = rand_image(B, H, W, seed=11)
    gen = torch.Generator().manual_seed(11)
    depth = torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64) * 10 + 3
    T = pose_vec2mat(torch.tensor([[0.2, -0.05, 0.4, 0.01, -0.03, 0.02]], dtype=torch.float64))
    warped, _ = inverse_warp(src, depth, T, K)
    uv, _ = project(transform(T, backproject(depth, K)), K)
    u = np.round(uv[0, 0].numpy() * 32) / 32  # snap to OpenCV's 1/32 grid so the oracle is exact
    v = np.round(uv[0, 1].numpy() * 32) / 32
    ref = _cv2_remap(src[0].numpy(), u, v)
    ours, _ = sample_pixels(src, torch.from_numpy(np.stack([u, v])[None]))
    np.testing.assert_allclose(ours[0].numpy(), ref, atol=1e-5, rtol=0)
    # unsnapped: within the fixed-point bound (1/64 px per axis, values in [0, 1]) of the snapped result
    assert (warped - ours).abs().max().item() <= 1 / 32 + 1e-6


def test_shift_horizontal_matches_cv2_remap():
    B, H, W = 1, 9, 19
    src = rand_image(B, H, W, torch.float32, seed=12)
    gen = torch.Generator().manual_seed(12)
    shift = torch.randint(-96, 96, (B, 1, H, W), generator=gen).float() / 32  # on the 1/32 grid
    ours, _ = shift_horizontal(src, shift)
    u = np.arange(W, dtype=np.float32)[None, :] + shift[0, 0].numpy()
    v = np.repeat(np.arange(H, dtype=np.float32)[:, None], W, axis=1)
    np.testing.assert_allclose(ours[0].numpy(), _cv2_remap(src[0].numpy(), u, v), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------
# gradcheck (float64): image, depth / shift and pose


def test_gradcheck_inverse_warp():
    B, H, W = 2, 5, 6
    gen = torch.Generator().manual_seed(13)
    src = torch.rand(B, 2, H, W, generator=gen, dtype=torch.float64).requires_grad_()
    depth = (torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64) * 3 + 2).requires_grad_()
    vec = torch.tensor([[0.13, -0.07, 0.21, 0.02, -0.05, 0.03],
                        [-0.11, 0.04, -0.17, -0.03, 0.04, -0.02]], dtype=torch.float64, requires_grad=True)
    K = make_K(B, H, W)

    def warped_only(s, d, v):
        return inverse_warp(s, d, pose_vec2mat(v), K)[0]

    assert torch.autograd.gradcheck(warped_only, (src, depth, vec), eps=1e-6, atol=1e-5)
    # the gradient w.r.t. depth and pose is not trivially zero
    out = warped_only(src, depth, vec).sum()
    g_depth, g_vec = torch.autograd.grad(out, (depth, vec))
    assert g_depth.abs().sum() > 0 and g_vec.abs().sum() > 0


def test_gradcheck_shift_horizontal():
    B, H, W = 2, 4, 7
    gen = torch.Generator().manual_seed(14)
    src = torch.rand(B, 3, H, W, generator=gen, dtype=torch.float64).requires_grad_()
    # non-integer shifts: bilinear sampling is not differentiable exactly at pixel centres
    shift = (torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64) * 4 - 2 + 0.37).requires_grad_()

    def warped_only(s, d):
        return shift_horizontal(s, d)[0]

    assert torch.autograd.gradcheck(warped_only, (src, shift), eps=1e-6, atol=1e-5)
    g_shift, = torch.autograd.grad(warped_only(src, shift).sum(), (shift,))
    assert g_shift.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# exceptions: wrong shapes name the argument


def test_inverse_warp_shape_errors_name_the_argument():
    B, H, W = 2, 5, 6
    src, K = rand_image(B, H, W), make_K(B, H, W)
    depth = torch.ones(B, 1, H, W, dtype=torch.float64)
    with pytest.raises(ValueError, match="src: expected shape B x C x H x W"):
        inverse_warp(src[0], depth, identity(B), K)
    with pytest.raises(ValueError, match="tgt_depth: expected shape 2 x 1 x 5 x 6, got 2 x 1 x 5 x 5"):
        inverse_warp(src, depth[..., :5], identity(B), K)
    with pytest.raises(ValueError, match="tgt_depth: expected shape 2 x 1 x 5 x 6"):
        inverse_warp(src, depth.expand(B, 2, H, W), identity(B), K)
    with pytest.raises(ValueError, match="T_src_tgt: expected shape 2 x 4 x 4"):
        inverse_warp(src, depth, identity(B)[:, :3], K)
    with pytest.raises(ValueError, match="T_src_tgt: expected shape 2 x 4 x 4"):
        inverse_warp(src, depth, identity(1), K)
    with pytest.raises(ValueError, match="K: expected shape 2 x 3 x 3"):
        inverse_warp(src, depth, identity(B), K[0])
    with pytest.raises(TypeError, match="src: expected a torch.Tensor"):
        inverse_warp(src.numpy(), depth, identity(B), K)


def test_shift_and_sample_shape_errors_name_the_argument():
    B, H, W = 2, 5, 6
    src = rand_image(B, H, W)
    with pytest.raises(ValueError, match="shift: expected shape 2 x 1 x 5 x 6, got 2 x 5 x 6"):
        shift_horizontal(src, torch.zeros(B, H, W, dtype=torch.float64))
    with pytest.raises(ValueError, match="shift: expected shape 2 x 1 x 5 x 6"):
        shift_horizontal(src, torch.zeros(1, 1, H, W, dtype=torch.float64))
    with pytest.raises(ValueError, match="src: expected shape B x C x H x W"):
        shift_horizontal(src[:, 0], torch.zeros(B, 1, H, W, dtype=torch.float64))
    with pytest.raises(ValueError, match="uv: expected shape 2 x 2 x h x w"):
        sample_pixels(src, torch.zeros(B, 3, H, W, dtype=torch.float64))
    with pytest.raises(ValueError, match="uv: expected shape 2 x 2 x h x w"):
        sample_pixels(src, torch.zeros(3, 2, H, W, dtype=torch.float64))


# ----------------------------------------------------------------------------------------------
# the batched fast paths used by vdepth.losses.total equal the per-call warps


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_inverse_warp_sources_equals_one_inverse_warp_per_source(dtype, padding_mode):
    from vdepth.warp import inverse_warp_sources

    B, S, H, W = 2, 3, 11, 16
    srcs = torch.stack([rand_image(B, H, W, dtype, seed=s) for s in range(S)], dim=1)
    depth = (2.0 + 8.0 * rand_image(B, H, W, dtype, channels=1, seed=9)).requires_grad_()
    vec = (0.05 * (torch.rand(B * S, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64) - 0.5)).to(dtype)
    vec.requires_grad_()
    T = pose_vec2mat(vec).view(B, S, 4, 4)
    K = make_K(B, H, W, dtype)
    fast = inverse_warp_sources(srcs, depth, T, K, padding_mode)
    ref = torch.stack([inverse_warp(srcs[:, s], depth, T[:, s], K, padding_mode)[0] for s in range(S)], dim=1)
    assert torch.equal(fast, ref)  # same operations in the same order: the same bits
    g = torch.rand_like(ref)
    g_fast = torch.autograd.grad(fast, (depth, vec), g, retain_graph=True)  # T is shared by both graphs
    g_ref = torch.autograd.grad(ref, (depth, vec), g)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for a, b in zip(g_fast, g_ref):
        assert torch.allclose(a, b, rtol=tol, atol=tol)
    with pytest.raises(ValueError, match="T_src_tgt"):
        inverse_warp_sources(srcs, depth, T[:, :2], K)


@pytest.mark.parametrize("dtype", DTYPES)
def test_shift_horizontal_grid_equals_shift_horizontal(dtype):
    from vdepth.warp import sample_grid, shift_horizontal_grid

    src = rand_image(3, 7, 9, dtype, channels=4)
    shift = 3.0 * (rand_image(3, 7, 9, dtype, channels=1, seed=2) - 0.5)
    for padding_mode in ("zeros", "border"):
        assert torch.equal(sample_grid(src, shift_horizontal_grid(shift), padding_mode),
                           shift_horizontal(src, shift, padding_mode)[0])
    with pytest.raises(ValueError, match="shift"):
        shift_horizontal_grid(shift[:, 0])
