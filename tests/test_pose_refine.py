"""Photometric pose refinement (vdepth.pose_refine) on the procedural world: exact depth, poses and images."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from vdepth.geometry import pose_vec2mat
from vdepth.metrics import pose_ate
from vdepth.pose_refine import refine_motions, refine_trajectory
from vdepth.pose_scale import rescale_translations


@pytest.fixture(scope="module")
def snippet():
    """Five consecutive frames of the synthetic world at 64 x 192: images, exact depth, K, T_0_i."""
    from vdepth.synthetic import render_sequence

    seq = render_sequence(n_frames=12, height=64, width=192, seed=0, frames=[3, 4, 5, 6, 7])
    frames = torch.stack([torch.from_numpy(np.ascontiguousarray(a)).float().permute(2, 0, 1) for a in seq.image_02])
    depth = torch.stack([torch.from_numpy(d).float()[None] for d in seq.depth_02])
    T_0_i = torch.from_numpy(np.stack([seq.T_src_tgt(0, i) for i in range(5)])).double()
    return frames, depth, torch.from_numpy(seq.K).float(), T_0_i


@pytest.mark.parametrize("predicted_fraction,lr_decay", [(0.7, False), (1.4, False), (0.7, True)])
def test_refinement_undoes_a_wrong_translation_scale(snippet, predicted_fraction, lr_decay):
    """A pose network that says 0.7 or 1.4 of the true motion: the refined trajectory is metric again
    (with the learning rates fixed, and decayed along a half cosine)."""
    frames, depth, K, T = snippet
    start = rescale_translations(T, predicted_fraction)
    refined = refine_trajectory(frames, depth, start, K, lr_decay=lr_decay)
    before = pose_ate(start.numpy(), T.numpy(), align_scale=False)
    after = pose_ate(refined.numpy(), T.numpy(), align_scale=False)
    assert before > 0.25 and after < 0.03 and after < 0.1 * before
    travelled = lambda X: float((X[1:, :3, 3] - X[:-1, :3, 3]).norm(dim=1).sum())  # noqa: E731
    assert travelled(refined) == pytest.approx(travelled(T), rel=0.03)


def test_refinement_corrects_a_rotation(snippet):
    """A yaw error of 1 degree on every motion: the refined rotations are within a tenth of it."""
    frames, depth, K, T = snippet
    T_next_cur = torch.linalg.inv(T[1:]) @ T[:-1]
    yaw = pose_vec2mat(torch.tensor([[0, 0, 0, 0, np.radians(1.0), 0]], dtype=torch.float64))
    start = yaw @ T_next_cur
    refined = refine_motions(frames[:-1], frames[1:], depth[:-1], start, K)
    angle = lambda A, B: torch.arccos(((A[:, :3, :3].transpose(1, 2) @ B[:, :3, :3]).diagonal(dim1=1, dim2=2).sum(-1) - 1)  # noqa: E731
                                      .div(2).clamp(-1, 1))
    assert float(angle(start, T_next_cur).max()) == pytest.approx(np.radians(1.0), rel=1e-3)
    assert float(angle(refined, T_next_cur).max()) < np.radians(0.1)


@pytest.mark.parametrize("option", [{"automask": True}, {"max_depth_m": 25.0}, {"crop": "garg"}])
def test_a_sticker_that_moves_with_the_camera_pulls_the_motion_short_unless_left_out(snippet, option):
    """A textured band over the top 20 rows of every frame, the same pixels in each (as the sky or a car
    driving along does), given a finite depth of 30 m: scored, it pulls the refined translations towards
    standing still; the auto-mask (it fits best unwarped), a 25 m depth limit and the Garg crop (rows from
    40.8% of the height down) leave it out, and the
    refined trajectory is metric again. On the clean snippet neither option costs accuracy."""
    frames, depth, K, T = snippet
    stuck, stuck_depth = frames.clone(), depth.clone()
    stuck[:, :, :20] = torch.rand(3, 20, frames.shape[-1], generator=torch.Generator().manual_seed(0))
    stuck_depth[:, :, :20] = 30.0
    start = rescale_translations(T, 0.8)
    unscaled = lambda X: pose_ate(X.numpy(), T.numpy(), align_scale=False)  # noqa: E731
    assert unscaled(refine_trajectory(stuck, stuck_depth, start, K)) > 0.3          # pulled short
    assert unscaled(refine_trajectory(stuck, stuck_depth, start, K, **option)) < 0.03
    assert unscaled(refine_trajectory(frames, depth, start, K, **option)) < 0.03


def test_trimming_leaves_out_a_patch_of_wrong_depth(snippet):
    """A textured patch (a tenth of each frame) given half its true depth pulls the refinement off; dropping
    each pair's worst-fitting 20% of pixels halfway brings it back to within a third of that error, and on
    the clean snippet trimming costs nothing."""
    frames, depth, K, T = snippet
    wrong = depth.clone()
    wrong[:, :, 5:25, 20:80] *= 0.5
    start = rescale_translations(T, 0.8)
    unscaled = lambda X: pose_ate(X.numpy(), T.numpy(), align_scale=False)  # noqa: E731
    plain, trimmed = (unscaled(refine_trajectory(frames, wrong, start, K, trim=f)) for f in (0.0, 0.2))
    assert plain > 0.04 and trimmed < plain / 3
    assert unscaled(refine_trajectory(frames, depth, start, K, trim=0.2)) < 0.015
    with pytest.raises(ValueError, match="trim"):
        refine_motions(frames[:-1], frames[1:], depth[:-1], T[1:], K, trim=1.0)


def test_several_starts_keep_each_pairs_best_fitting_refinement(snippet):
    """With starts (1, 2) each pair's motion is the one of the two single-start refinements (each scored on
    the pixel set of the motion as given) whose error over that set is lower; from half the true motion with too few steps to
    get there, the start twice as far reaches the truth and is kept."""
    from vdepth.losses import photometric_error
    from vdepth.warp import inverse_warp

    frames, depth, K, T = snippet
    T_next_cur = (torch.linalg.inv(T[1:]) @ T[:-1]).float()
    start = T_next_cur.clone()
    start[:, :3, 3] *= 0.5
    args = (frames[:-1], frames[1:], depth[:-1])
    one, two = (refine_motions(*args, start, K, steps=10, starts=(f,)) for f in (1.0, 2.0))
    both = refine_motions(*args, start, K, steps=10, starts=(1.0, 2.0))
    Kb = K.expand(len(start), 3, 3)
    _, valid = inverse_warp(frames[1:], depth[:-1], start, Kb)

    def error(M):
        warped, _ = inverse_warp(frames[1:], depth[:-1], M, Kb, padding_mode="border")
        return (photometric_error(frames[:-1], warped, 0.85) * valid).flatten(1).sum(1) / valid.flatten(1).sum(1)

    expected = torch.where((error(one) <= error(two))[:, None, None], one, two)
    torch.testing.assert_close(both, expected)
    off = lambda M: float((M[:, :3, 3] - T_next_cur[:, :3, 3]).norm(dim=1).max())  # noqa: E731
    assert off(one) > 0.2 and off(both) < 0.05
    with pytest.raises(ValueError, match="starts"):
        refine_motions(*args, start, K, starts=())


def test_zero_steps_and_a_textureless_scene_keep_the_networks_motion(snippet):
    frames, depth, K, T = snippet
    start = rescale_translations(T, 0.8)
    torch.testing.assert_close(refine_trajectory(frames, depth, start, K, steps=0), start)
    grey = torch.full_like(frames, 0.4)  # no image gradient: nothing moves the motion
    torch.testing.assert_close(refine_trajectory(grey, depth, start, K), start, atol=1e-6, rtol=0)


def test_bad_inputs_are_refused(snippet):
    frames, depth, K, T = snippet
    with pytest.raises(ValueError, match="at least 2 frames"):
        refine_trajectory(frames[:1], depth[:1], T[:1], K)
    with pytest.raises(ValueError, match="depth_m"):
        refine_trajectory(frames, depth[:, :, :-1], T, K)
    with pytest.raises(ValueError, match="steps"):
        refine_motions(frames[:-1], frames[1:], depth[:-1], T[1:], K, steps=-1)
    with pytest.raises(ValueError, match="crop"):
        refine_motions(frames[:-1], frames[1:], depth[:-1], T[1:], K, crop="sky")
    for bad in (0.0, -3.0, float("inf")):
        with pytest.raises(ValueError, match="max_depth_m"):
            refine_motions(frames[:-1], frames[1:], depth[:-1], T[1:], K, max_depth_m=bad)
