"""Evaluation of sec. IV-B: Eigen depth metrics, crops, metric vs median-scaled depth, flip
post-processing, pose ATE, and the ``vdepth evaluate`` command. Taught in ``06_evaluation``.

Depth metrics (Eigen et al. 2014, as every KITTI paper reports them): for the valid pixels of one
image (ground truth inside ``(min_depth, max_depth)`` and inside the crop)::

    abs_rel  = mean(|gt - pred| / gt)          sq_rel = mean((gt - pred)^2 / gt)
    rmse     = sqrt(mean((gt - pred)^2))       rmse_log = sqrt(mean((log gt - log pred)^2))
    a_k      = mean(max(gt / pred, pred / gt) < 1.25^k),  k = 1, 2, 3

computed per image, then averaged over images. The prediction is first (optionally) median
scaled, ``pred *= median(gt) / median(pred)`` over the valid pixels (scale-less methods), and then
clamped to ``[min_depth, max_depth]``.

Metric depth (the paper's claim: no scaling needed). The network predicts a disparity ``d`` as a
fraction of image width; that fraction is resized (bilinear) to the ground truth's resolution
``H0 x W0`` -- the disparity, not the depth, as sec. IV-B says -- and converted with eq. 1 at that
resolution: ``z = f0 b / (d W0)``, ``f0`` the focal length in pixels of the ``W0``-wide image.

Flip post-processing (sec. IV-B, GUIDE sec. 4): the network also sees the mirrored image; its
disparity, mirrored back, has its disocclusion ramps on the other side. The two are blended with
monodepth's ramp masks: a pure 5% band at each border, a linear 5% transition, the mean in the
middle. ``"paper"`` keeps the *original* disparity in the left band (the text's assignment);
``"swapped"`` keeps the *mirrored-back* one there (monodepth's code; a left disparity's ramps lie
on its left side, so this is the assignment that removes them); ``"mean"`` is the plain average.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .geometry import check_shape
from .nets import disparity_to_depth_m
from .atomic import atomic_write_text

__all__ = [
    "METRIC_NAMES",
    "CROPS",
    "POST_PROCESS_MODES",
    "DEFAULT_POST_PROCESS",
    "crop_mask",
    "image_depth_metrics",
    "depth_metrics",
    "constant_depth_baseline",
    "flip_blend_masks",
    "predict_disparity",
    "disparity_to_gt_depth",
    "resize_image",
    "resolve_split",
    "evaluate_drives",
    "read_poses",
    "pose_ate",
    "mean_pose_ate",
    "predict_snippet_trajectory",
    "evaluate_pose",
    "config_input_size",
    "format_table",
    "write_json_atomic",
    "add_cli_arguments",
    "run_cli",
]

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")

# Crops as fractions (top, bottom, left, right) of the ground truth's height and width,
# applied like monodepth/monodepth2: rows int(top H):int(bottom H), cols int(left W):int(right W).
CROPS = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}

POST_PROCESS_MODES = ("none", "paper", "swapped", "mean")
# GUIDE sec. 4: default to the variant that measures better. Until the measurement of notebook 06
# says otherwise, the one that by construction removes left-side disocclusion ramps.
DEFAULT_POST_PROCESS = "swapped"


# --------------------------------------------------------------------------------------------
# Depth metrics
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
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=np.float64)
    return arr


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
    valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth) & crop_mask(*gt.shape, crop)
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
    p = np.clip(p, min_depth, max_depth)
    p = np.maximum(p, 1e-12)  # min_depth may be 0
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


def _mean_metrics(per_image: list[dict]) -> dict:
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
    out = _mean_metrics(per)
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
# Prediction and flip post-processing
# --------------------------------------------------------------------------------------------

def flip_blend_masks(width: int, device=None, dtype=None) -> tuple[torch.Tensor, torch.Tensor]:
    """monodepth's ramp masks ``(left, right)``, each of shape ``width``.

    ``left`` is 1 on the leftmost 5% of columns, falls linearly to 0 at 10%, 0 beyond;
    ``right`` is its mirror image. The blend is ``left * A + right * B + (1 - left - right) * mean``.
    """
    x = torch.linspace(0.0, 1.0, int(width), device=device, dtype=dtype)
    left = 1.0 - torch.clamp(20.0 * (x - 0.05), 0.0, 1.0)
    return left, left.flip(0)


@torch.no_grad()
def predict_disparity(depth_net: torch.nn.Module, images: torch.Tensor, post_process: str = "none") -> torch.Tensor:
    """Left disparity (fraction of image width), ``B x 1 x H x W``, of ``B x 3 x H x W`` images.

    Any input size (the network pads internally). The network is run in evaluation mode (its
    training flag is restored afterwards) without gradients. ``post_process`` (sec. IV-B, module
    docstring): ``"none"``, ``"paper"`` (original disparity in the left 5%, mirrored-back in the
    right 5%), ``"swapped"`` (the opposite), ``"mean"`` (plain average); the flip variants cost a
    second forward pass (done in one batch with the first). Taught in ``06_evaluation``.
    """
    check_shape("images", images, ("B", 3, "H", "W"))
    if post_process not in POST_PROCESS_MODES:
        raise ValueError(f"post_process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    was_training = depth_net.training
    depth_net.eval()
    try:
        if post_process == "none":
            return depth_net(images).disp_left[0]
        B = images.shape[0]
        both = depth_net(torch.cat([images, images.flip(-1)], dim=0)).disp_left[0]
        disp, disp_flipped_back = both[:B], both[B:].flip(-1)
    finally:
        depth_net.train(was_training)
    mean = 0.5 * (disp + disp_flipped_back)
    if post_process == "mean":
        return mean
    left, right = flip_blend_masks(disp.shape[-1], disp.device, disp.dtype)
    left, right = left.view(1, 1, 1, -1), right.view(1, 1, 1, -1)
    if post_process == "paper":
        on_left, on_right = disp, disp_flipped_back
    else:  # swapped
        on_left, on_right = disp_flipped_back, disp
    return left * on_left + right * on_right + (1.0 - left - right) * mean


def disparity_to_gt_depth(disp_frac: torch.Tensor, gt_hw: tuple[int, int], focal_px_gt, baseline_m,
                          min_disp_px: float = 1e-3) -> torch.Tensor:
    """Metric depth at the ground truth's resolution from a network disparity (sec. IV-B, eq. 1).

    ``disp_frac`` (``B x 1 x h x w``, fraction of width) is resized bilinearly to ``gt_hw`` --
    the disparity, not the depth -- then ``z = f0 b / (d W0)`` with ``f0 = focal_px_gt`` the focal
    length in pixels of the ``W0``-wide ground-truth image. Returns ``B x 1 x H0 x W0`` metres.
    """
    check_shape("disp_frac", disp_frac, ("B", 1, "h", "w"))
    H0, W0 = int(gt_hw[0]), int(gt_hw[1])
    if tuple(disp_frac.shape[-2:]) != (H0, W0):
        disp_frac = F.interpolate(disp_frac, size=(H0, W0), mode="bilinear", align_corners=False)
    return disparity_to_depth_m(disp_frac, focal_px_gt, baseline_m, min_disp_px=min_disp_px)


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``H x W x 3`` image (uint8 or float) resized to ``height x width``: area interpolation when
    shrinking, bilinear otherwise (the rule of ``vdepth.data.snippets.resize_image``)."""
    import cv2

    if image.shape[:2] == (height, width):
        return image
    shrink = height <= image.shape[0] and width <= image.shape[1]
    return cv2.resize(image, (int(width), int(height)), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _image_tensor(images: Sequence[np.ndarray], device, dtype) -> torch.Tensor:
    arr = np.stack([np.ascontiguousarray(im, dtype=np.float32) for im in images])
    return torch.from_numpy(arr).permute(0, 3, 1, 2).to(device=device, dtype=dtype)


def _net_device_dtype(net: torch.nn.Module):
    for p in net.parameters():
        return p.device, p.dtype
    return torch.device("cpu"), torch.float32


# --------------------------------------------------------------------------------------------
# Evaluation of drives
# --------------------------------------------------------------------------------------------

def _gt_frames(drive) -> list[str]:
    ids = set(getattr(drive, "gt_depth_frames", None) or []) | set(getattr(drive, "velodyne_frames", None) or [])
    return sorted(ids)


def resolve_split(split) -> Path:
    """A split file path; a bare name (``"eigen"``, ``"eigen_test_files.txt"``) that is not a file here is
    looked up in ``$VDEPTH_SPLITS_DIR`` (``eigen`` -> ``eigen_test_files.txt``, the 697 Eigen test frames)."""
    path = Path(split)
    if path.is_file() or os.sep in str(split):
        return path
    splits_dir = os.environ.get("VDEPTH_SPLITS_DIR")
    if splits_dir:
        for name in (str(split), f"{split}.txt", f"{split}_test_files.txt"):
            if (Path(splits_dir) / name).is_file():
                return Path(splits_dir) / name
    raise FileNotFoundError(f"split {split!r}: not a file, and not found in VDEPTH_SPLITS_DIR={splits_dir!r} "
                            f"(as {split}, {split}.txt or {split}_test_files.txt)")


def _evaluation_entries(root, drives, split, max_frames):
    """List of ``(Drive, frame_id, cam)`` (cam 2 left, 3 right) to evaluate, from a split file or from the drives with GT."""
    from .data import kitti

    found = kitti.find_drives(root)
    by_name = {d.name: d for d in found}
    by_rel = {f"{d.date}/{d.name}": d for d in found}
    entries = []
    if split is not None:
        split_entries = kitti.read_split(resolve_split(split)) if isinstance(split, (str, os.PathLike)) else list(split)
        missing = []
        for drive_rel, frame, side in split_entries:
            if side not in ("l", "r"):
                raise ValueError(f"split {split}: side must be 'l' or 'r', got {side!r} for {drive_rel} {frame}")
            cam = 2 if side == "l" else 3
            d = by_rel.get(str(drive_rel).strip("/")) or by_name.get(Path(str(drive_rel)).name)
            frame = f"{int(frame):010d}"
            if d is None or frame not in (d.frames if cam == 2 else getattr(d, "right_frames", d.frames)):
                missing.append(f"{drive_rel} {frame} {side}")
                continue
            entries.append((d, frame, cam))
        if missing:
            raise FileNotFoundError(
                f"split {split}: {len(missing)} of {len(split_entries)} frames are not under {root}, e.g. "
                + ", ".join(missing[:5]))
        if drives is not None:
            wanted = set(drives)
            entries = [e for e in entries if e[0].name in wanted or f"{e[0].date}/{e[0].name}" in wanted]
    else:
        if drives is None:
            chosen = [d for d in found if _gt_frames(d)]
            if not chosen:
                raise FileNotFoundError(f"evaluate: no drive under {root} has ground truth (velodyne scans or exact depth)")
        else:
            chosen = []
            for name in drives:
                d = by_name.get(name) or by_rel.get(str(name).strip("/"))
                if d is None:
                    raise FileNotFoundError(f"evaluate: drive {name!r} not found under {root}; found {sorted(by_name)}")
                if not _gt_frames(d):
                    raise FileNotFoundError(f"evaluate: drive {name!r} under {root} has no ground truth (no velodyne scans, no exact depth)")
                chosen.append(d)
        entries = [(d, f, 2) for d in chosen for f in _gt_frames(d)]
    if not entries:
        raise ValueError("evaluate: nothing to evaluate (empty selection of frames)")
    if max_frames is not None and max_frames < len(entries):
        idx = np.unique(np.linspace(0, len(entries) - 1, int(max_frames)).round().astype(int))
        entries = [entries[i] for i in idx]
    return entries


def _summary(values: Iterable[float]) -> dict:
    v = np.asarray(list(values), dtype=np.float64)
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v)),
            "min": float(v.min()), "max": float(v.max())}


def evaluate_drives(depth_net: torch.nn.Module, root, drives: Sequence[str] | None = None, split=None, *,
                    height: int, width: int, post_process: str = DEFAULT_POST_PROCESS,
                    median_scaling: bool | str = "both", max_frames: int | None = None,
                    crop: str | Sequence[float] | None = "garg", min_depth: float = 1e-3, max_depth: float = 80.0,
                    batch_size: int = 4, keep_examples: int = 0, progress: bool = False) -> dict:
    """Evaluate a depth network on KITTI-layout drives with ground truth (sec. IV-B; ``06_evaluation``).

    Frames: ``split`` (a split file, ``date/drive frame side`` lines, e.g. the 697-frame Eigen test
    split) or every frame with ground truth of ``drives`` (names; None = all drives that have it:
    Velodyne scans on real KITTI, exact depth on the synthetic world), evenly thinned to
    ``max_frames``. Each left image is resized to ``height x width`` for the network; the predicted
    disparity is post-processed (``post_process``), resized to the ground truth's resolution and
    converted with the calibration's focal length (at that resolution) and baseline.

    ``median_scaling``: False = metric depth only (the full method's claim), True = median-scaled
    only (scale-less baselines), ``"both"`` = both side by side. The constant-depth baseline (each
    image's GT median) is always reported. Returns a JSON-ready dict::

        {"settings": {...}, "mean": {"metric": {...}, "median_scaled": {...}, "constant_gt_median": {...}},
         "median_ratio": {"mean", "std", "median", "min", "max"}, "frames": [{"drive", "frame", "metric": {...}, ...}]}

    plus ``"examples"`` (not JSON: the first ``keep_examples`` frames' image, disparity, metric
    depth and ground truth as numpy arrays) when ``keep_examples > 0``.
    """
    from .data import kitti

    if post_process not in POST_PROCESS_MODES:
        raise ValueError(f"post_process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    if median_scaling not in (True, False, "both"):
        raise ValueError(f"median_scaling: expected True, False or 'both', got {median_scaling!r}")
    modes = {"both": ("metric", "median_scaled"), True: ("median_scaled",), False: ("metric",)}[median_scaling]
    entries = _evaluation_entries(root, drives, split, max_frames)
    device, dtype = _net_device_dtype(depth_net)
    calibs: dict = {}
    frames_out, examples, skipped = [], [], []

    def flush(batch):
        # resized as uint8, then scaled to [0, 1]: exactly what SnippetDataset feeds the network in training
        imgs = _image_tensor([resize_image(b["image"], height, width).astype(np.float32) / 255.0 for b in batch],
                             device, dtype)
        disp = predict_disparity(depth_net, imgs, post_process)
        for b, d in zip(batch, disp):
            gt = b["gt"]
            depth = disparity_to_gt_depth(d[None].float(), gt.shape, b["focal"], b["baseline"])[0, 0].cpu().numpy()
            rec = {"drive": b["drive"], "frame": b["frame"], "cam": b["cam"]}
            if "metric" in modes:
                rec["metric"] = image_depth_metrics(gt, depth, min_depth, max_depth, crop, False)
            if "median_scaled" in modes:
                rec["median_scaled"] = image_depth_metrics(gt, depth, min_depth, max_depth, crop, True)
            rec["constant_gt_median"] = image_depth_metrics(gt, np.ones_like(gt), min_depth, max_depth, crop, True)
            frames_out.append(rec)
            if len(examples) < keep_examples:
                examples.append({"drive": b["drive"], "frame": b["frame"], "image": b["image"].astype(np.float32) / 255.0,
                                 "disp": d[0].float().cpu().numpy(), "depth": depth, "gt": gt})

    iterator = entries
    if progress:
        from tqdm import tqdm
        iterator = tqdm(entries, desc="evaluate", unit="frame")
    batch = []
    for drive, frame, cam in iterator:
        date_dir = Path(drive.path).parent
        if date_dir not in calibs:
            calibs[date_dir] = kitti.read_calib(date_dir)
        calib = calibs[date_dir]
        gt = kitti.load_gt_depth(drive, frame, calib, cam=cam)
        if gt is None:
            skipped.append(f"{drive.name} {frame}")
            continue
        gt = np.asarray(gt, dtype=np.float32)
        image = kitti.read_image_uint8(kitti.camera_path(drive, frame, cam))
        size_hw = calib.image_size_hw if cam == 2 or not calib.image_size_hw_03 else calib.image_size_hw_03
        # focal length in pixels of the ground truth's resolution (the calibration's, unless resized)
        focal = float(calib.K(cam)[0, 0]) * gt.shape[1] / float(size_hw[1])
        batch.append({"drive": drive.name, "frame": frame, "cam": cam, "image": image, "gt": gt,
                      "focal": focal, "baseline": float(calib.baseline_m)})
        if len(batch) == batch_size:
            flush(batch)
            batch = []
    if batch:
        flush(batch)
    if not frames_out:
        raise ValueError(f"evaluate: none of the {len(entries)} selected frames has ground truth")

    mean = {m: _mean_metrics([f[m] for f in frames_out]) for m in (*modes, "constant_gt_median")}
    result = {
        "settings": {"root": str(root), "drives": sorted({f["drive"] for f in frames_out}),
                     "split": None if split is None else str(split), "height": int(height), "width": int(width),
                     "post_process": post_process, "crop": crop, "min_depth": min_depth, "max_depth": max_depth,
                     "n_frames": len(frames_out), "skipped": skipped},
        "mean": mean,
        "frames": frames_out,
    }
    if "median_scaled" in modes:
        result["median_ratio"] = _summary(f["median_scaled"]["ratio"] for f in frames_out)
    if keep_examples:
        result["examples"] = examples
    return result


# --------------------------------------------------------------------------------------------
# Pose: absolute trajectory error on snippets (Zhou et al. 2017, SfMLearner's protocol)
# --------------------------------------------------------------------------------------------

def read_poses(path) -> np.ndarray:
    """``N x 4 x 4`` camera poses ``T_world_cam`` from a KITTI-odometry pose file (12 floats a line)."""
    path = Path(path)
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read poses ({exc}); expected lines of 12 floats (row-major 3 x 4 T_world_cam)") from exc
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 floats per line (row-major 3 x 4 T_world_cam), got {rows.shape[1]}")
    T = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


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


def pose_ate(pred_T, gt_T) -> float:
    """Absolute trajectory error of one snippet with scale alignment (Zhou et al. 2017, Table 3).

    ``pred_T``, ``gt_T``: ``N x 4 x 4`` camera poses ``T_ref_cam_i`` (camera i -> any common frame,
    e.g. KITTI's ``T_world_cam``; each trajectory may use its own reference frame). Both are
    re-expressed in the first camera's frame (this aligns the first frames), the predicted
    positions are scaled by the least-squares factor ``s = sum(gt . pred) / sum(pred . pred)``, and
    the error is SfMLearner's ``sqrt(sum_i |s pred_i - gt_i|^2) / N`` in the ground truth's units
    (note: divided by N outside the root, exactly as SfMLearner's ``compute_ate``, so that numbers
    compare with the literature). Taught in ``06_evaluation``.
    """
    pred_T, gt_T = _as_poses(pred_T, "pred_T"), _as_poses(gt_T, "gt_T")
    if pred_T.shape != gt_T.shape:
        raise ValueError(f"pose_ate: pred_T and gt_T must have the same number of poses, got {pred_T.shape[0]} and {gt_T.shape[0]}")
    gt_xyz = _positions_in_first_frame(gt_T)
    pred_xyz = _positions_in_first_frame(pred_T)
    denom = float(np.sum(pred_xyz ** 2))
    scale = float(np.sum(gt_xyz * pred_xyz)) / denom if denom > 0 else 0.0
    err = scale * pred_xyz - gt_xyz
    return float(np.sqrt(np.sum(err ** 2)) / gt_xyz.shape[0])


def mean_pose_ate(pred_snippets, gt_snippets) -> dict:
    """:func:`pose_ate` over ``S`` snippets (``S x N x 4 x 4`` or lists): ``mean``, ``std``, ``n``, ``per_snippet``."""
    if len(pred_snippets) != len(gt_snippets) or len(pred_snippets) == 0:
        raise ValueError(f"mean_pose_ate: expected the same non-zero number of snippets, got {len(pred_snippets)} and {len(gt_snippets)}")
    errs = [pose_ate(p, g) for p, g in zip(pred_snippets, gt_snippets)]
    return {"mean": float(np.mean(errs)), "std": float(np.std(errs)), "n": len(errs), "per_snippet": errs}


@torch.no_grad()
def predict_snippet_trajectory(pose_net: torch.nn.Module, frames: torch.Tensor) -> torch.Tensor:
    """Camera poses ``T_0_i`` (``N x 4 x 4``, camera i -> camera 0) of an ``N x 3 x H x W`` snippet.

    A pose network over ``N`` frames (``pose_net.n_src == N - 1``) sees the snippet at once with the
    middle frame as target. A 3-frame network is run on every triple centred inside the snippet and
    its frame-to-frame motions are chained: ``T_0_i = T_0_1 T_1_2 ... T_{i-1}_i``, taking
    ``T_{j}_{j+1}`` from the triple centred at ``j+1`` (source ``t-1``) and, for the last pair, the
    inverse of ``T_{j+1}_{j}`` from the triple centred at ``j`` (source ``t+1``).
    """
    from .geometry import invert_pose, pose_vec2mat

    check_shape("frames", frames, ("N", 3, "H", "W"))
    N = frames.shape[0]
    n_src = int(getattr(pose_net, "n_src", 2))
    was_training = pose_net.training
    pose_net.eval()
    try:
        eye = torch.eye(4, dtype=torch.float64)
        if n_src == N - 1:
            m = (N - 1) // 2
            srcs = torch.cat([frames[:m], frames[m + 1:]])[None]
            T_src_tgt = pose_vec2mat(pose_net(frames[m:m + 1], srcs).pose[0].double())
            T_i_m = [*T_src_tgt[:m], eye, *T_src_tgt[m:]]
            T_0_m = T_i_m[0]
            return torch.stack([T_0_m @ invert_pose(T[None])[0] for T in T_i_m])
        if n_src != 2:
            raise ValueError(f"predict_snippet_trajectory: the pose network takes {n_src + 1} frames; snippets must have 3 or {n_src + 1} frames, got {N}")
        if N < 3:
            raise ValueError(f"predict_snippet_trajectory: a snippet needs at least 3 frames, got {N}")
        centres = list(range(1, N - 1))
        tgt = frames[centres]
        srcs = torch.stack([torch.stack([frames[c - 1], frames[c + 1]]) for c in centres])
        T = pose_vec2mat(pose_net(tgt, srcs).pose.reshape(-1, 6).double()).view(len(centres), 2, 4, 4)
        # T[k, 0] = T_{c-1}_c, T[k, 1] = T_{c+1}_c for centre c = k + 1.
        chain = [eye]
        for j in range(N - 1):
            if j + 1 <= N - 2:
                step = T[j, 0]  # centre j+1: T_j_{j+1}
            else:
                step = invert_pose(T[j - 1, 1][None])[0]  # centre j: T_{j+1}_j, inverted
            chain.append(chain[-1] @ step)
        return torch.stack(chain)
    finally:
        pose_net.train(was_training)


def evaluate_pose(pose_net: torch.nn.Module, root, drives: Sequence[str] | None = None, *, height: int, width: int,
                  snippet_length: int = 5, stride: int | None = None, max_snippets: int | None = None,
                  pose_file: str = "poses_02.txt") -> dict:
    """ATE (:func:`pose_ate`) of a pose network on ``snippet_length``-frame snippets of drives that
    have a pose file (``<drive>/poses_02.txt``: the synthetic world's exact ``T_world_cam``, or
    KITTI odometry poses converted to camera 2). Snippets start every ``stride`` frames
    (default: ``snippet_length``, non-overlapping). Returns :func:`mean_pose_ate`'s dict and ``drives``.
    """
    from .data import kitti

    found = kitti.find_drives(root)
    chosen = [d for d in found if (Path(d.path) / pose_file).is_file() and (drives is None or d.name in drives)]
    if not chosen:
        raise FileNotFoundError(f"evaluate_pose: no drive under {root} has {pose_file}" + (f" among {list(drives)}" if drives else ""))
    device, dtype = _net_device_dtype(pose_net)
    stride = stride or snippet_length
    preds, gts = [], []
    for d in chosen:
        T_world_cam = read_poses(Path(d.path) / pose_file)
        if T_world_cam.shape[0] != len(d.frames):
            raise ValueError(f"{Path(d.path) / pose_file}: {T_world_cam.shape[0]} poses for {len(d.frames)} frames")
        for start in range(0, len(d.frames) - snippet_length + 1, stride):
            ids = d.frames[start:start + snippet_length]
            imgs = _image_tensor([resize_image(kitti.load_image(kitti.left_path(d, f)), height, width) for f in ids], device, dtype)
            preds.append(predict_snippet_trajectory(pose_net, imgs).cpu().numpy())
            gts.append(T_world_cam[start:start + snippet_length])
            if max_snippets is not None and len(preds) >= max_snippets:
                break
        if max_snippets is not None and len(preds) >= max_snippets:
            break
    out = mean_pose_ate(preds, gts)
    out["drives"] = [d.name for d in chosen]
    out["snippet_length"] = snippet_length
    return out


# --------------------------------------------------------------------------------------------
# Reporting and the command line
# --------------------------------------------------------------------------------------------

_ROW_LABELS = {"metric": "metric (no scaling)", "median_scaled": "median-scaled", "constant_gt_median": "constant = GT median",
               "constant_ref_median": "constant = SGBM median"}


def format_table(mean: dict, markdown: bool = False) -> str:
    """A table of the 7 metrics, one row per entry of ``mean`` (e.g. ``evaluate_drives(...)["mean"]``)."""
    heads = ["", "Abs Rel", "Sq Rel", "RMSE", "RMSE log", "d<1.25", "d<1.25^2", "d<1.25^3"]
    rows = [[_ROW_LABELS.get(k, k)] + [f"{v[m]:.3f}" for m in METRIC_NAMES] for k, v in mean.items()]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    w0 = max(len(r[0]) for r in rows)
    fmt = f"{{:<{w0}}}" + "  {:>9}" * len(METRIC_NAMES)
    return "\n".join([fmt.format(*heads)] + [fmt.format(*r) for r in rows])


def write_json_atomic(obj, path) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def _config_get(config, key, default=None):
    if config is None:
        return default
    if isinstance(config, dict):
        return config.get(key, default)
    return getattr(config, key, default)


def config_input_size(config) -> tuple[int | None, int | None]:
    """Training ``(height, width)`` of a ``vdepth.train.Config`` (``data.height``, ``data.width``) or a flat dict."""
    data = _config_get(config, "data")
    h = _config_get(data, "height") or _config_get(config, "height")
    w = _config_get(data, "width") or _config_get(config, "width")
    return (int(h) if h else None), (int(w) if w else None)


def load_for_inference(checkpoint, device=None, height=None, width=None):
    """The depth network of ``checkpoint`` on ``device`` and the input size to run it at.

    ``height``/``width`` default to the training size in the checkpoint's config. Returns
    ``(net, config, height, width)``; a missing or unreadable checkpoint, or no size anywhere, raises
    ``ValueError`` with a message naming the file. Shared by ``vdepth evaluate`` and ``vdepth predict``.
    """
    from .train import load_depth_net

    ckpt = Path(checkpoint)
    if not ckpt.is_file():
        raise ValueError(f"checkpoint {ckpt} not found")
    try:
        net, config = load_depth_net(ckpt)
    except (OSError, ValueError) as exc:
        raise ValueError(str(exc)) from exc
    net = net.to(torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu")))
    cfg_h, cfg_w = config_input_size(config)
    height, width = height or cfg_h, width or cfg_w
    if not height or not width:
        raise ValueError(f"{ckpt}: the checkpoint's config has no height/width; pass --height and --width")
    return net, config, int(height), int(width)


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth evaluate``."""
    parser.add_argument("--checkpoint", required=True, help="checkpoint (.pt) written by vdepth train")
    parser.add_argument("--data", default=None, help="KITTI-layout root (real KITTI raw or the synthetic world); required unless --make3d")
    parser.add_argument("--make3d", default=None, metavar="DIR",
                        help="instead of KITTI: the cross-dataset test on the Make3D pairs in DIR (vdepth.make3d_eval)")
    parser.add_argument("--figure", default=None, metavar="PNG", help="with --make3d: photograph / predicted / laser depth figure")
    parser.add_argument("--drives", nargs="+", default=None, help="drive names to evaluate (default: all with ground truth)")
    parser.add_argument("--split", default=None,
                        help="split file of 'date/drive frame side' lines, or a name in $VDEPTH_SPLITS_DIR "
                             "('eigen' = eigen_test_files.txt, the 697 Eigen test frames; needs the full KITTI raw)")
    parser.add_argument("--post-process", choices=POST_PROCESS_MODES, default=DEFAULT_POST_PROCESS,
                        help=f"flip post-processing (sec. IV-B; default {DEFAULT_POST_PROCESS})")
    parser.add_argument("--median-scaling", action="store_true",
                        help="report median-scaled metrics only (default: metric and median-scaled side by side)")
    parser.add_argument("--metric-only", action="store_true", help="report metric (unscaled) depth only")
    parser.add_argument("--height", type=int, default=None, help="network input height (default: the checkpoint's config)")
    parser.add_argument("--width", type=int, default=None, help="network input width (default: the checkpoint's config)")
    parser.add_argument("--crop", choices=["garg", "eigen", "none"], default="garg", help="evaluation crop (default garg)")
    parser.add_argument("--min-depth", type=float, default=1e-3)
    parser.add_argument("--max-depth", type=float, default=80.0)
    parser.add_argument("--max-frames", type=int, default=None, help="evaluate at most this many frames (evenly spaced)")
    parser.add_argument("--pose", action="store_true",
                        help="also report the pose network's ATE on 5-frame snippets of drives with poses_02.txt (synthetic world)")
    parser.add_argument("--reference", choices=["gt", "sgbm"], default="gt",
                        help="gt (default): LiDAR or exact depth; sgbm: OpenCV's semi-global matching on the full-size "
                             "stereo pair of drives with a right camera (a classical reference, not ground truth), "
                             "e.g. the held-out end of a training drive (vdepth.stereo_reference)")
    parser.add_argument("--frames", default=None, metavar="FIRST-LAST",
                        help="with --reference sgbm: frame numbers to score, inclusive (default: all), e.g. 92-107")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--out", default=None, help="write the results as JSON here")


def _frame_range(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    parts = text.split("-")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts) or int(parts[0]) > int(parts[1]):
        raise ValueError(f"--frames: expected FIRST-LAST frame numbers, FIRST <= LAST (e.g. 92-107), got {text!r}")
    return int(parts[0]), int(parts[1])


def _run_against_sgbm(args: argparse.Namespace, net, height: int, width: int) -> dict:
    """``vdepth evaluate --reference sgbm``: per drive with a right camera, the network's depth against SGBM's."""
    from .data.kitti import find_drives
    from .stereo_reference import drive_against_sgbm

    if args.split or args.pose or args.median_scaling or args.metric_only or args.crop != "garg" \
            or (args.min_depth, args.max_depth) != (1e-3, 80.0):
        raise ValueError("--reference sgbm: scored with the Garg crop in [1e-3, 80] m, metric and median-scaled; "
                         "--split, --pose, --median-scaling, --metric-only, --crop and the depth range do not apply")
    span = _frame_range(args.frames)
    drives = find_drives(args.data)
    by_name = {d.name: d for d in drives}
    names = args.drives or [d.name for d in drives if d.has_right]
    unknown = [n for n in names if n not in by_name]
    if unknown or not names:
        raise ValueError(f"{args.data}: drive(s) {unknown or '(none with a right camera)'} not found; "
                         f"found {sorted(by_name)}")
    out = {"reference": "sgbm", "drives": {},
           "settings": {"checkpoint": str(args.checkpoint), "height": height, "width": width,
                        "post_process": args.post_process, "crop": "garg", "frames": args.frames}}
    for name in names:
        drive = by_name[name]
        frames = [f for f in drive.frames if span is None or span[0] <= int(f) <= span[1]]
        if not frames:
            raise ValueError(f"{drive.path}: no frame in --frames {args.frames} ({drive.frames[0]}..{drive.frames[-1]})")
        if args.max_frames and len(frames) > args.max_frames:
            frames = [frames[i] for i in np.linspace(0, len(frames) - 1, args.max_frames).round().astype(int)]
        res = drive_against_sgbm(net, drive, frames, height, width, args.post_process)
        out["drives"][name] = res
        print(f"{res['n_frames']} frames {res['frames'][0]}..{res['frames'][-1]} of {name} against SGBM (a classical "
              f"reference, not ground truth); input {width}x{height}; post-processing {args.post_process}; crop garg")
        print(format_table({k: res[k] for k in ("metric", "median_scaled", "constant_ref_median")}))
        ratio = res["median_scaled"].get("ratios")
        if ratio:
            print(f"median-scaling ratio: {np.mean(ratio):.3f} +- {np.std(ratio):.3f} (1.0 = metric scale)")
    return out


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth evaluate``: print a table of the metrics and optionally write them as JSON."""
    if args.median_scaling and args.metric_only:
        print("vdepth evaluate: --median-scaling and --metric-only exclude each other", file=sys.stderr)
        return 2
    if args.make3d is None and (args.data is None or args.figure):
        print("vdepth evaluate: needs --data ROOT (or --make3d DIR); --figure applies to --make3d", file=sys.stderr)
        return 2
    try:
        net, config, height, width = load_for_inference(args.checkpoint, args.device, args.height, args.width)
    except ValueError as exc:
        print(f"vdepth evaluate: {exc}", file=sys.stderr)
        return 2
    if args.make3d is not None:
        from .make3d_eval import run_make3d_cli

        return run_make3d_cli(args, net, int(height), int(width))
    if args.reference == "sgbm":
        try:
            result = _run_against_sgbm(args, net, int(height), int(width))
        except (OSError, ValueError) as exc:
            print(f"vdepth evaluate: {exc}", file=sys.stderr)
            return 2
        if args.out:
            write_json_atomic(result, args.out)
            print(f"wrote {args.out}")
        return 0
    if args.frames is not None:
        print("vdepth evaluate: --frames applies to --reference sgbm only", file=sys.stderr)
        return 2
    scaling = True if args.median_scaling else (False if args.metric_only else "both")
    try:
        result = evaluate_drives(net, args.data, drives=args.drives, split=args.split, height=int(height),
                                 width=int(width), post_process=args.post_process, median_scaling=scaling,
                                 max_frames=args.max_frames, crop=None if args.crop == "none" else args.crop,
                                 min_depth=args.min_depth, max_depth=args.max_depth, progress=True)
    except (OSError, ValueError) as exc:  # missing data, drives or split frames; no ground truth
        print(f"vdepth evaluate: {exc}", file=sys.stderr)
        return 2
    result["settings"]["checkpoint"] = str(args.checkpoint)
    s = result["settings"]
    print(f"{s['n_frames']} frames of {', '.join(s['drives'])}; input {s['width']}x{s['height']}; "
          f"post-processing {s['post_process']}; crop {s['crop']}")
    print(format_table(result["mean"]))
    if "median_ratio" in result:
        r = result["median_ratio"]
        print(f"median-scaling ratio: {r['mean']:.3f} +- {r['std']:.3f} (1.0 = metric scale)")
    if args.pose:
        from .train import build_models, inference_state, load_checkpoint

        state = inference_state(load_checkpoint(args.checkpoint), "pose_net")
        _, pose_net = build_models(config)
        if state is None or pose_net is None:
            print("vdepth evaluate: --pose: the checkpoint has no pose network", file=sys.stderr)
            return 2
        pose_net.load_state_dict(state)
        result["pose"] = evaluate_pose(pose_net.to(next(net.parameters()).device), args.data, drives=args.drives, height=int(height),
                                       width=int(width), snippet_length=5, max_snippets=args.max_frames)
        p = result["pose"]
        print(f"pose ATE (5-frame snippets, scale-aligned): {p['mean']:.4f} +- {p['std']:.4f} over {p['n']} snippets")
    if args.out:
        write_json_atomic(result, args.out)
        print(f"wrote {args.out}")
    return 0
