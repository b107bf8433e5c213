"""Property-based tests (hypothesis, seeded: ``derandomize=True``) of the geometry round trips of eq. 1
and 4-6 and of the invariants of the Eigen metrics.

Each property holds for every input in its domain, and the domains are the physical ones: positive
depths, focal lengths and baselines; rotations with ``|ry| < pi/2`` (where the Euler angles of
:func:`vdepth.geometry.mat2pose_vec` are unique); points in front of the camera.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from vdepth import geometry as G  # noqa: E402
from vdepth import metrics as M  # noqa: E402

FAST = settings(max_examples=50, deadline=None, derandomize=True)
positive = st.floats(min_value=1e-2, max_value=1e3, allow_nan=False, allow_infinity=False)
seeds = st.integers(min_value=0, max_value=2**31 - 1)


@FAST
@given(focal=positive, baseline=st.floats(0.05, 2.0), seed=seeds)
def test_depth_disparity_round_trip(focal, baseline, seed):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(2, 1, 3, 4, generator=g, dtype=torch.float64) * 80 + 0.1
    disp = G.depth_to_disp(depth, focal, baseline)
    assert torch.allclose(disp, focal * baseline / depth)
    assert torch.allclose(G.disp_to_depth(disp, focal, baseline), depth, rtol=1e-10)


@FAST
@given(bad=st.sampled_from([0.0, -1.0, -700.0, math.nan, math.inf]), which=st.sampled_from(["focal", "baseline", "disp"]))
def test_eq1_rejects_impossible_values(bad, which):
    disp = torch.full((1, 1, 2, 2), 3.0, dtype=torch.float64)
    focal, baseline = 700.0, 0.54
    if which == "disp":
        disp[0, 0, 0, 0] = bad
    elif which == "focal":
        focal = bad
    else:
        baseline = bad
    with pytest.raises(ValueError, match=which):
        G.disp_to_depth(disp, focal, baseline)
    if which == "disp" and not math.isfinite(bad):  # a NaN disparity is not floored into a depth
        with pytest.raises(ValueError, match="not finite"):
            G.disp_to_depth(disp, focal, baseline, eps=1e-3)


@FAST
@given(t=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
       rx=st.floats(-3.1, 3.1), ry=st.floats(-1.5, 1.5), rz=st.floats(-3.1, 3.1))
def test_pose_vector_matrix_round_trip(t, rx, ry, rz):
    vec = torch.tensor([[*t, rx, ry, rz]], dtype=torch.float64)
    T = G.pose_vec2mat(vec)
    R = T[0, :3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(G.mat2pose_vec(T), vec, atol=1e-9)
    assert torch.allclose(G.invert_pose(T) @ T, torch.eye(4, dtype=torch.float64)[None], atol=1e-9)


@FAST
@given(fx=st.floats(50, 2000), fy=st.floats(50, 2000), cx=st.floats(0, 60), cy=st.floats(0, 40), seed=seeds)
def test_backproject_then_project_is_the_identity(fx, fy, cx, cy, seed):
    K = torch.tensor([[[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]], dtype=torch.float64)
    depth = torch.rand(1, 1, 5, 7, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 50 + 0.5
    uv, z = G.project(G.backproject(depth, K), K)
    grid = G.pixel_grid(1, 5, 7, dtype=torch.float64)[:, :2]
    assert torch.allclose(uv, grid, atol=1e-8)
    assert torch.allclose(z, depth, rtol=1e-12)


@FAST
@given(bad=st.sampled_from([0.0, math.nan]))
def test_stereo_baseline_rejects_degenerate_matrices(bad):
    P = torch.full((3, 4), bad, dtype=torch.float64)
    with pytest.raises(ValueError, match="P_left"):
        G.stereo_baseline(P, P)


def _depth_pair(seed: int):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 70.0, (12, 20))
    gt[rng.random(gt.shape) < 0.3] = 0.0  # pixels without a measurement
    gt[0, 0] = 10.0
    pred = gt * rng.uniform(0.7, 1.4, gt.shape) + 0.5
    return gt, pred


@FAST
@given(seed=seeds)
def test_metrics_are_zero_on_the_ground_truth_itself(seed):
    gt, _ = _depth_pair(seed)
    m = M.image_depth_metrics(gt, gt, crop=None)
    assert m["abs_rel"] == m["sq_rel"] == m["rmse"] == m["rmse_log"] == 0.0
    assert m["a1"] == m["a2"] == m["a3"] == 1.0


@FAST
@given(seed=seeds, k=st.floats(0.05, 20.0))
def test_median_scaling_removes_a_global_scale(seed, k):
    gt, pred = _depth_pair(seed)
    base = M.image_depth_metrics(gt, pred, crop=None, median_scaling=True)
    scaled = M.image_depth_metrics(gt, k * pred, crop=None, median_scaling=True)
    assert scaled["ratio"] == pytest.approx(base["ratio"] / k, rel=1e-9)
    for name in ("abs_rel", "rmse", "a1"):
        assert scaled[name] == pytest.approx(base[name], rel=1e-7, abs=1e-9)
    # without median scaling a scale is an error the metrics see (unless the prediction was already exact)
    assert M.image_depth_metrics(gt, 2.0 * gt, crop=None, max_depth=1000.0)["abs_rel"] == pytest.approx(1.0)


@FAST
@given(seed=seeds, bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_metrics_reject_non_finite_predictions(seed, bad):
    gt, pred = _depth_pair(seed)
    pred[0, 0] = bad  # gt[0, 0] is a valid pixel
    with pytest.raises(ValueError, match="non-finite"):
        M.image_depth_metrics(gt, pred, crop=None)
