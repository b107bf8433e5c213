"""vdepth.stereo_reference: SGBM recovers a known disparity, eq. 1 turns it into depth, bad input is named."""
from __future__ import annotations

import numpy as np
import pytest

from vdepth.stereo_reference import depth_against_sgbm, sgbm_depth, sgbm_disparity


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
