"""Depth and pose metrics of sec. IV-B, in plain numpy (no torch import). Taught in ``06_evaluation``.

Depth metrics (Eigen et al. 2014, as every KITTI paper reports them): for the valid pixels of one
image (ground truth inside ``(min_depth, max_depth)`` and inside the crop)::

    abs_rel  = mean(|gt - pred| / gt)          sq_rel = mean((gt - pred)^2 / gt)
    rmse     = sqrt(mean((gt - pred)^2))       rmse_log = sqrt(mean((log gt - log pred)^2))
    a_k      = mean(max(gt / pred, pred / gt) < 1.25^k),  k = 1, 2, 3

computed per image, then averaged over images. The prediction is first (optionally) median
scaled, ``pred *= median(gt) / median(pred)`` over the valid pixels (scale-less methods), and then
clamped to ``[min_depth, max_depth]``.

Pose: the absolute trajectory error of a snippet after scale alignment (Zhou et al. 2017,
SfMLearner's protocol), :func:`pose_ate`.

Inputs may be numpy arrays, lists of them, or torch tensors (converted with ``.detach().cpu().numpy()``).
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "CROPS",
    "crop_mask",
    "image_depth_metrics",
    "depth_metrics",
    "valid_pairs",
    "ratio_by_depth_band",
    "depth_ceiling",
    "mean_metrics",
    "constant_depth_baseline",
    "row_oracle_depth",
    "row_oracle_baseline",
    "pose_ate",
    "pose_scale_ratio",
    "mean_pose_ate",
    "summary",
]

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")

# Crops as fractions (top, bottom, left, right) of the ground truth's height and width,
# applied like monodepth/monodepth2: rows int(top H):int(bottom H), cols int(left W):int(right W).
CROPS = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


# --------------------------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------------------------

def crop_mask(height: int, width: int, crop: str | Sequence[float] | None = "garg") -> np.ndarray:
    """Boolean ``height x width`` mask of the evaluation crop (sec. IV-B; ``06_evaluation``).

    ``crop`` is ``"garg"`` (Garg et al. 2016, the crop of the Eigen-split tables), ``"eigen"``
    (Eigen et al. 2014), a tuple of fractions ``(top, bottom, left, right)``, or None (all pixels).
    """
    mask = np.zeros((int(height), int(width)), dtype=bool)
    if crop is None:
        mask[:] = True
        return mask
    if isinstance(crop, str):
        if crop not in CROPS:
            raise ValueError(f"crop: expected one of {sorted(CROPS)} or None or (top, bottom, left, right), got {crop!r}")
        crop = CROPS[crop]
    if len(crop) != 4 or not all(0.0 <= c <= 1.0 for c in crop):
        raise ValueError(f"crop: expected 4 fractions (top, bottom, left, right) in [0, 1], got {crop!r}")
    top, bottom, left, right = crop
    mask[int(top * height): int(bottom * height), int(left * width): int(right * width)] = True
    return mask


def _to_numpy(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor (this module does not import torch)
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _as_image_list(x, name: str) -> list[np.ndarray]:
    """One image (H x W), a batch (N x H x W or N x 1 x H x W) or a list of images -> list of H x W."""
    if isinstance(x, (list, tuple)):
        out = []
        for i, item in enumerate(x):
            arr = np.squeeze(_to_numpy(item, name))
            if arr.ndim != 2:
                raise ValueError(f"{name}[{i}]: expected an H x W depth map, got shape {np.shape(item)}")
            out.append(arr)
        return out
    arr = _to_numpy(x, name)
    if arr.ndim == 2:
        return [arr]
    if arr.ndim == 3:
        return list(arr)
    if arr.ndim == 4 and arr.shape[1] == 1:
        return list(arr[:, 0])
    raise ValueError(f"{name}: expected H x W, N x H x W, N x 1 x H x W or a list of H x W maps, got shape {arr.shape}")


def valid_pairs(gt, pred, min_depth: float = 1e-3, max_depth: float = 80.0,
                crop: str | Sequence[float] | None = "garg") -> tuple[np.ndarray, np.ndarray]:
    """``(gt, pred)`` at the pixels :func:`image_depth_metrics` scores (ground truth in
    ``(min_depth, max_depth)`` inside the crop), the prediction clamped to the range as it is there."""
    gt, pred = np.asarray(_to_numpy(gt, "gt")), np.asarray(_to_numpy(pred, "pred"))
    if gt.ndim != 2 or gt.shape != pred.shape:
        raise ValueError(f"valid_pairs: gt and pred must be H x W maps of one shape, got gt {gt.shape} and pred {pred.shape}")
    valid = _scored_pixels(gt, min_depth, max_depth, crop)
    return gt[valid], _clamped(pred[valid], min_depth, max_depth)


def _scored_pixels(gt: np.ndarray, min_depth: float, max_depth: float, crop) -> np.ndarray:
    """The pixels the metrics score: finite ground truth in ``(min_depth, max_depth)`` inside the crop."""
    return np.isfinite(gt) & (gt > min_depth) & (gt < max_depth) & crop_mask(*gt.shape, crop)


def _clamped(pred: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    """The prediction clamped to the depth range, kept above 0 (``min_depth`` may be 0)."""
    return np.maximum(np.clip(pred, min_depth, max_depth), 1e-12)


def ratio_by_depth_band(gt_values, pred_values, edges: Sequence[float]) -> dict:
    """Where along the depth range the scale is off: the median of ``gt / pred`` over the pixels of every
    image pooled (``gt_values``, ``pred_values``: lists of 1-D arrays, e.g. :func:`valid_pairs` of each
    image), overall and per band of ground-truth depth ``[edges[k], edges[k + 1])`` metres, with each
    band's share of the pixels. 1.0 = right; above 1, the prediction is too near there. Returns
    ``{"pooled_median_ratio", "n_pixels", "bands": [{"lo_m", "hi_m", "median_ratio", "share"}]}`` (a band
    without pixels: ``median_ratio`` None)."""
    edges = [float(e) for e in edges]
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])) or edges[0] < 0:
        raise ValueError(f"ratio_by_depth_band: edges must be at least two increasing depths >= 0 m, got {edges}")
    g = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in gt_values]) if len(gt_values) else np.zeros(0)
    p = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in pred_values]) if len(pred_values) else np.zeros(0)
    if g.shape != p.shape or g.size == 0:
        raise ValueError(f"ratio_by_depth_band: expected as many ground-truth as predicted values, at least one, "
                         f"got {g.size} and {p.size}")
    r = g / p
    bands = []
    for lo, hi in zip(edges, edges[1:]):
        s = (g >= lo) & (g < hi)
        bands.append({"lo_m": lo, "hi_m": hi, "median_ratio": float(np.median(r[s])) if s.any() else None,
                      "share": float(s.mean())})
    return {"pooled_median_ratio": float(np.median(r)), "n_pixels": int(g.size), "bands": bands}


def depth_ceiling(depth_values, within: float = 0.02) -> dict:
    """The largest predicted depth over every pixel of every image pooled (``depth_values``: a list of
    arrays in metres, the whole prediction, not only where there is ground truth) and the share of the
    pixels within ``within`` (a fraction) of it. A large share is a ceiling the prediction piles up at
    and does not pass, e.g. a ReLU decoder's untrained disparity where its last layer is off
    (``vdepth.nets.DepthNet``, ``decoder_activation``).
    Returns ``{"largest_m", "share_within", "within", "n_pixels"}``."""
    if not 0.0 < within < 1.0:
        raise ValueError(f"depth_ceiling: within must be a fraction in (0, 1), got {within}")
    z = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in depth_values]) if len(depth_values) else np.zeros(0)
    if z.size == 0 or not np.isfinite(z).all() or (z <= 0).any():
        raise ValueError(f"depth_ceiling: expected at least one depth, all finite and > 0 m, got {z.size} values")
    largest = float(z.max())
    return {"largest_m": largest, "share_within": float((z >= (1.0 - within) * largest).mean()), "within": float(within),
            "n_pixels": int(z.size)}


def image_depth_metrics(gt, pred, min_depth: float = 1e-3, max_depth: float = 80.0,
                        crop: str | Sequence[float] | None = "garg", median_scaling: bool = False,
                        index: int | None = None) -> dict:
    """Eigen metrics of one ``H x W`` prediction against its ground truth (module docstring).

    Returns the 7 metrics, ``n_valid`` (pixels used) and ``ratio`` (the median-scaling factor,
    or None without median scaling). Raises ``ValueError`` on shape mismatch, on an empty valid
    set and on non-finite predictions at valid pixels.
    """
    where = "" if index is None else f" (image {index})"
    gt = np.asarray(_to_numpy(gt, "gt"))
    pred = np.asarray(_to_numpy(pred, "pred"))
    if gt.ndim != 2 or gt.shape != pred.shape:
        raise ValueError(f"depth_metrics{where}: gt and pred must be H x W maps of one shape, got gt {gt.shape} and pred {pred.shape}")
    if not 0 <= min_depth < max_depth:
        raise ValueError(f"depth_metrics: expected 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
    valid = _scored_pixels(gt, min_depth, max_depth, crop)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise ValueError(
            f"depth_metrics{where}: no valid ground-truth pixel (gt in ({min_depth}, {max_depth}) m inside crop {crop!r}); "
            f"gt has {int((gt > 0).sum())} positive pixels of {gt.size}")
    g, p = gt[valid], pred[valid]
    if not np.all(np.isfinite(p)):
        raise ValueError(f"depth_metrics{where}: pred has {int((~np.isfinite(p)).sum())} non-finite values at valid pixels")
    ratio = None
    if median_scaling:
        med_p = float(np.median(p))
        if med_p <= 0:
            raise ValueError(f"depth_metrics{where}: median of pred over valid pixels is {med_p:.3g}; cannot median-scale")
        ratio = float(np.median(g)) / med_p
        p = p * ratio
    p = _clamped(p, min_depth, max_depth)
    thresh = np.maximum(g / p, p / g)
    diff = g - p
    out = {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff ** 2 / g)),
        "rmse": float(np.sqrt(np.mean(diff ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25 ** 2)),
        "a3": float(np.mean(thresh < 1.25 ** 3)),
        "n_valid": n_valid,
        "ratio": ratio,
    }
    return out


def summary(values: Iterable[float]) -> dict:
    """``mean``, ``std``, ``median``, ``min`` and ``max`` of ``values``."""
    v = np.asarray(list(values), dtype=np.float64)
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v)),
            "min": float(v.min()), "max": float(v.max())}


def mean_metrics(per_image: list[dict]) -> dict:
    """The mean over images of each of the 7 metrics of :func:`image_depth_metrics` dicts."""
    return {k: float(np.mean([m[k] for m in per_image])) for k in METRIC_NAMES}


def depth_metrics(gt, pred, min_depth: float = 1e-3, max_depth: float = 80.0,
                  crop: str | Sequence[float] | None = "garg", median_scaling: bool = False) -> dict:
    """Eigen depth metrics (sec. IV-B, Tables 1-2), per image and averaged over images.

    ``gt`` and ``pred``: depth in metres, one ``H x W`` map, a batch ``N x H x W`` /
    ``N x 1 x H x W`` (numpy or torch), or lists of maps (sizes may differ between images);
    ground truth 0 (or outside ``(min_depth, max_depth)``) means "no measurement".
    Returns ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` (means over images), ``n_images``,
    and with ``median_scaling`` also ``ratios`` (one ``median(gt) / median(pred)`` per image:
    their spread says how far a prediction is from one consistent metric scale).
    Taught in ``06_evaluation``.
    """
    gts, preds = _as_image_list(gt, "gt"), _as_image_list(pred, "pred")
    if len(gts) != len(preds):
        raise ValueError(f"depth_metrics: got {len(gts)} ground-truth maps but {len(preds)} predictions")
    if not gts:
        raise ValueError("depth_metrics: no images given")
    per = [image_depth_metrics(g, p, min_depth, max_depth, crop, median_scaling, index=i)
           for i, (g, p) in enumerate(zip(gts, preds))]
    out = mean_metrics(per)
    out["n_images"] = len(per)
    if median_scaling:
        out["ratios"] = [m["ratio"] for m in per]
    return out


def constant_depth_baseline(gt, min_depth: float = 1e-3, max_depth: float = 80.0,
                            crop: str | Sequence[float] | None = "garg") -> dict:
    """Metrics of a predictor handed each image's ground-truth median (over its valid pixels).

    A floor any depth network must clear: it knows the scale of every image exactly and nothing
    else (about 0.35 Abs Rel on the KITTI subset's LiDAR clip). Same inputs as :func:`depth_metrics`.
    """
    gts = _as_image_list(gt, "gt")
    return depth_metrics(gts, [np.ones_like(g) for g in gts], min_depth, max_depth, crop, median_scaling=True)


# --------------------------------------------------------------------------------------------
# Pose: absolute trajectory error on snippets (Zhou et al. 2017, SfMLearner's protocol)
def row_oracle_depth(gts, min_depth: float = 1e-3, max_depth: float = 80.0) -> np.ndarray:
    """``H x W`` depth that depends on the image row only: each row's median ground truth over all ``gts``.

    ``gts``: the ground-truth maps of one drive (one size). A row's value is the median of its valid
    depths (inside ``(min_depth, max_depth)``, every column) over all maps; a row with none takes
    the value of the nearest row that has one (the upper one on a tie). A floor for a network: it
    knows a drive's typical depth per row (road near at the bottom, far at the horizon) and nothing
    about the scene in front of it.
    """
    maps = _as_image_list(gts, "gts")
    if not maps or any(m.shape != maps[0].shape for m in maps):
        raise ValueError(f"row_oracle_depth: expected ground-truth maps of one size, got {[m.shape for m in maps]}")
    stack = np.stack(maps)
    valid = np.isfinite(stack) & (stack > min_depth) & (stack < max_depth)
    H = stack.shape[1]
    medians = np.full(H, np.nan)
    for r in range(H):
        v = stack[:, r][valid[:, r]]
        if v.size:
            medians[r] = np.median(v)
    have = np.flatnonzero(np.isfinite(medians))
    if have.size == 0:
        raise ValueError(f"row_oracle_depth: no valid ground-truth pixel in ({min_depth}, {max_depth}) m in {len(maps)} maps")
    nearest = have[np.argmin(np.abs(np.arange(H)[:, None] - have[None, :]), axis=1)]  # argmin: first (upper) on ties
    return np.repeat(medians[nearest][:, None], stack.shape[2], axis=1)


def row_oracle_baseline(gts, min_depth: float = 1e-3, max_depth: float = 80.0,
                        crop: str | Sequence[float] | None = "garg") -> dict:
    """:func:`depth_metrics` (no scaling) of :func:`row_oracle_depth` against each of ``gts`` (one drive, one size)."""
    maps = _as_image_list(gts, "gts")
    oracle = row_oracle_depth(maps, min_depth, max_depth)
    return depth_metrics(maps, [oracle] * len(maps), min_depth, max_depth, crop, median_scaling=False)


# --------------------------------------------------------------------------------------------

def _as_poses(T, name: str) -> np.ndarray:
    T = _to_numpy(T, name)
    if T.ndim != 3 or T.shape[1:] not in ((4, 4), (3, 4)) or T.shape[0] < 2:
        raise ValueError(f"{name}: expected N x 4 x 4 (or N x 3 x 4) camera poses with N >= 2, got shape {T.shape}")
    if T.shape[1] == 3:
        full = np.tile(np.eye(4), (T.shape[0], 1, 1))
        full[:, :3] = T
        T = full
    return T


def _positions_in_first_frame(T: np.ndarray) -> np.ndarray:
    """Camera centres of ``T_ref_cam_i`` expressed in camera 0's frame: translations of ``T_0_i``."""
    return (np.linalg.inv(T[0]) @ T)[:, :3, 3]


def pose_scale_ratio(pred_T, gt_T) -> float:
    """The least-squares factor ``s = sum(gt . pred) / sum(pred . pred)`` that scales the predicted
    positions (in the first camera's frame) onto the ground truth's: 1 for a metric trajectory,
    2 for a prediction at half the true scale (see :func:`pose_ate`)."""
    pred_T, gt_T = _as_poses(pred_T, "pred_T"), _as_poses(gt_T, "gt_T")
    if pred_T.shape != gt_T.shape:
        raise ValueError(f"pose_ate: pred_T and gt_T must have the same number of poses, got {pred_T.shape[0]} and {gt_T.shape[0]}")
    gt_xyz, pred_xyz = _positions_in_first_frame(gt_T), _positions_in_first_frame(pred_T)
    denom = float(np.sum(pred_xyz ** 2))
    return float(np.sum(gt_xyz * pred_xyz)) / denom if denom > 0 else 0.0


def pose_ate(pred_T, gt_T, align_scale: bool = True) -> float:
    """Absolute trajectory error of one snippet with scale alignment (Zhou et al. 2017, Table 3).

    ``pred_T``, ``gt_T``: ``N x 4 x 4`` camera poses ``T_ref_cam_i`` (camera i -> any common frame,
    e.g. KITTI's ``T_world_cam``; each trajectory may use its own reference frame). Both are
    re-expressed in the first camera's frame (this aligns the first frames), the predicted
    positions are scaled by the least-squares factor ``s = sum(gt . pred) / sum(pred . pred)``, and
    the error is SfMLearner's ``sqrt(sum_i |s pred_i - gt_i|^2) / N`` in the ground truth's units
    (note: divided by N outside the root, exactly as SfMLearner's ``compute_ate``, so that numbers
    compare with the literature). ``align_scale=False`` skips the scaling (``s = 1``): the error of a
    method that claims metric scale, as the paper's does. Taught in ``06_evaluation``.
    """
    pred_T, gt_T = _as_poses(pred_T, "pred_T"), _as_poses(gt_T, "gt_T")
    if pred_T.shape != gt_T.shape:
        raise ValueError(f"pose_ate: pred_T and gt_T must have the same number of poses, got {pred_T.shape[0]} and {gt_T.shape[0]}")
    scale = pose_scale_ratio(pred_T, gt_T) if align_scale else 1.0
    gt_xyz, pred_xyz = _positions_in_first_frame(gt_T), _positions_in_first_frame(pred_T)
    err = scale * pred_xyz - gt_xyz
    return float(np.sqrt(np.sum(err ** 2)) / gt_xyz.shape[0])


def mean_pose_ate(pred_snippets, gt_snippets) -> dict:
    """:func:`pose_ate` over ``S`` snippets (``S x N x 4 x 4`` or lists): scale-aligned ``mean``, ``std``,
    ``n``, ``per_snippet``; unscaled ``mean_unscaled``, ``std_unscaled``, ``per_snippet_unscaled``; and
    ``scale_ratio`` (:func:`pose_scale_ratio` per snippet: ``mean``, ``std``, ``median``, ``min``, ``max``)."""
    if len(pred_snippets) != len(gt_snippets) or len(pred_snippets) == 0:
        raise ValueError(f"mean_pose_ate: expected the same non-zero number of snippets, got {len(pred_snippets)} and {len(gt_snippets)}")
    errs = [pose_ate(p, g) for p, g in zip(pred_snippets, gt_snippets)]
    unscaled = [pose_ate(p, g, align_scale=False) for p, g in zip(pred_snippets, gt_snippets)]
    ratios = [pose_scale_ratio(p, g) for p, g in zip(pred_snippets, gt_snippets)]
    return {"mean": float(np.mean(errs)), "std": float(np.std(errs)), "n": len(errs), "per_snippet": errs,
            "mean_unscaled": float(np.mean(unscaled)), "std_unscaled": float(np.std(unscaled)),
            "per_snippet_unscaled": unscaled, "scale_ratio": summary(ratios)}
