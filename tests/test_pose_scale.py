"""The depth-consensus pose scale (vdepth.pose_scale) on a scene whose motion and depth are known exactly."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vdepth.geometry import pose_vec2mat
from vdepth.pose_scale import (DEFAULT_SCALES, FLAT_ATOL, _best_neighbour_errors, consensus_scale, moving_with_camera_mask,
                               rescale_translations, snippet_reconstruction_error)

H, W, FOCAL_PX, DEPTH_M, STEP_M = 24, 48, 40.0, 8.0, 0.6  # a plane 8 m ahead; the camera slides 0.6 m right per frame
SHIFT_PX = FOCAL_PX * STEP_M / DEPTH_M  # 3 px: the scene moves left by this much per frame


def _sliding_snippet(n: int = 5, seed: int = 0):
    """``n`` frames of a smooth random texture on a fronto-parallel plane, the camera moving along +x:
    frame i is the texture seen ``i * SHIFT_PX`` further right; its exact depth, K and trajectory ``T_0_i``."""
    g = torch.Generator().manual_seed(seed)
    wide = F.interpolate(torch.rand(1, 3, H // 3, (W + int(SHIFT_PX) * n + 8) // 3, generator=g),
                         size=(H, W + int(SHIFT_PX) * n + 8), mode="bicubic", align_corners=False)
    frames = torch.stack([wide[0, :, :, int(i * SHIFT_PX): int(i * SHIFT_PX) + W] for i in range(n)])
    K = torch.tensor([[FOCAL_PX, 0.0, (W - 1) / 2], [0.0, FOCAL_PX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    T_0_i = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T_0_i[:, 0, 3] = STEP_M * torch.arange(n, dtype=torch.float64)  # camera i sits i * 0.6 m right of camera 0
    return frames, torch.full((n, 1, H, W), DEPTH_M), K, T_0_i


def test_the_true_motion_reconstructs_best():
    frames, depth, K, T = _sliding_snippet()
    errors = {s: snippet_reconstruction_error(frames, depth, T, K, s) for s in (0.8, 1.0, 1.25)}
    assert errors[1.0] < 0.2 * min(errors[0.8], errors[1.25])


@pytest.mark.parametrize("predicted_fraction", [0.6, 1.0, 1.5])
def test_consensus_scale_undoes_a_wrong_translation_scale(predicted_fraction):
    """A pose network that says ``predicted_fraction`` of the true motion: the factor is its inverse."""
    frames, depth, K, T = _sliding_snippet()
    factor, errors = consensus_scale(frames, depth, rescale_translations(T, predicted_fraction), K)
    assert factor == pytest.approx(1.0 / predicted_fraction, rel=0.02)
    assert errors.shape == (len(DEFAULT_SCALES),) and np.isfinite(errors).all()


def test_consensus_scale_follows_the_depth():
    """The depth's scale is what it hands on: depth said 1.5x as far, the motion must be 1.5x as long."""
    frames, depth, K, T = _sliding_snippet(seed=3)
    factor, _ = consensus_scale(frames, 1.5 * depth, T, K)
    assert factor == pytest.approx(1.5, rel=0.02)
    # a motion off by more than the range (3x): the minimum sits at its end, and the factor stays 1
    assert consensus_scale(frames, depth, rescale_translations(T, 1 / 3), K)[0] == 1.0


def test_a_scene_that_cannot_tell_keeps_the_networks_scale():
    """A uniform grey scene reconstructs equally well at every factor: the factor is 1, not a grid end."""
    frames, depth, K, T = _sliding_snippet()
    factor, errors = consensus_scale(torch.full_like(frames, 0.4), depth, rescale_translations(T, 0.6), K)
    assert factor == 1.0 and np.ptp(errors) < FLAT_ATOL
    # a camera standing still: every factor scales a zero translation
    still = T.clone()
    still[:, :3, 3] = 0.0
    assert consensus_scale(frames, depth, still, K)[0] == 1.0


def _with_a_patch_that_moves_with_the_camera(frames: torch.Tensor, seed: int = 5) -> torch.Tensor:
    """The snippet with the middle half of every frame covered by one texture at one place: a car
    driving ahead at the camera's speed, which the unwarped neighbour reconstructs exactly."""
    g = torch.Generator().manual_seed(seed)
    patch = F.interpolate(torch.rand(1, 3, 4, 6, generator=g), size=(H, W // 2), mode="bicubic", align_corners=False)[0]
    out = frames.clone()
    out[:, :, :, W // 4: W // 4 + W // 2] = patch
    return out


def test_the_auto_mask_leaves_out_what_moves_with_the_camera():
    """Half the image moving with the camera pulls the plain consensus towards standing still; the
    auto-mask leaves those pixels out and the factor is the true one again."""
    frames, depth, K, T = _sliding_snippet(seed=2)
    moving = _with_a_patch_that_moves_with_the_camera(frames)
    plain = consensus_scale(moving, depth, T, K, automask=False)[0]
    masked = consensus_scale(moving, depth, T, K, automask=True)[0]
    assert plain < 0.9  # biased by the patch
    assert masked == pytest.approx(1.0, rel=0.02)
    keep = moving_with_camera_mask(moving, [_best_neighbour_errors(moving, depth, T, K, s, 0.85) for s in DEFAULT_SCALES])
    assert keep.shape == (3, H, W) and keep.dtype == torch.bool
    patch_cols = slice(W // 4 + 1, W // 4 + W // 2 - 1)  # SSIM's 3x3 window blurs one column at each edge
    assert not keep[:, :, patch_cols].any()  # the patch is out
    assert keep[:, :, 4:W // 4 - 1].float().mean() > 0.9  # the sliding background, away from the image edge, is in
    # on the scene without the patch the mask changes nothing that matters
    assert consensus_scale(frames, depth, rescale_translations(T, 0.7), K, automask=True)[0] == pytest.approx(1 / 0.7, rel=0.02)


def test_the_auto_mask_on_a_camera_standing_still_keeps_the_networks_scale():
    """Every pixel moves with a camera that stands still: the mask leaves none, and the factor is 1."""
    frames, depth, K, T = _sliding_snippet()
    still = T.clone()
    still[:, :3, 3] = 0.0
    factor, errors = consensus_scale(frames[:1].expand_as(frames).contiguous(), depth, still, K, automask=True)
    assert factor == 1.0 and not np.isfinite(errors).any()


def test_max_depth_leaves_out_the_far_pixels():
    """Half the image said twice as far as it is pulls the factor up (a pixel that seems further must
    move further); scoring only the pixels said nearer than 12 m leaves that half out."""
    frames, depth, K, T = _sliding_snippet(seed=4)
    wrong = depth.clone()
    wrong[..., W // 2:] = 2 * DEPTH_M
    plain = consensus_scale(frames, wrong, T, K)[0]
    near = consensus_scale(frames, wrong, T, K, max_depth_m=12.0)[0]
    assert plain > 1.1
    assert near == pytest.approx(1.0, rel=0.02)
    # every pixel at or beyond the limit: nothing is scored, and the factor is the network's
    factor, errors = consensus_scale(frames, depth, rescale_translations(T, 0.7), K, max_depth_m=DEPTH_M)
    assert factor == 1.0 and not np.isfinite(errors).any()
    with pytest.raises(ValueError, match="max_depth_m"):
        consensus_scale(frames, depth, T, K, max_depth_m=0.0)


def test_rescaled_trajectory_is_the_chain_of_rescaled_motions():
    g = torch.Generator().manual_seed(1)
    motions = pose_vec2mat(0.3 * torch.randn(4, 6, generator=g, dtype=torch.float64))  # T_i_{i+1}
    chain = [torch.eye(4, dtype=torch.float64)]
    chain_scaled = [torch.eye(4, dtype=torch.float64)]
    for M in motions:
        chain.append(chain[-1] @ M)
        chain_scaled.append(chain_scaled[-1] @ rescale_translations(M, 1.7))
    torch.testing.assert_close(rescale_translations(torch.stack(chain), 1.7), torch.stack(chain_scaled))


def test_bad_inputs_are_refused():
    frames, depth, K, T = _sliding_snippet(n=5)
    with pytest.raises(ValueError, match="at least 3 frames"):
        snippet_reconstruction_error(frames[:2], depth[:2], T[:2], K)
    with pytest.raises(ValueError, match="depth_m"):
        snippet_reconstruction_error(frames, depth[:, :, :-1], T, K)
    with pytest.raises(ValueError, match="positive"):
        consensus_scale(frames, depth, T, K, scales=[1.0, -2.0])
    far = T.clone()
    far[:, 0, 3] *= 1e4  # every neighbour's pixels land outside the target at every candidate
    with pytest.raises(ValueError, match="no pixel"):
        consensus_scale(frames, depth, far, K, scales=[1.0, 2.0])
