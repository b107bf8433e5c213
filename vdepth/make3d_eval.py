"""Cross-dataset evaluation on Make3D (the paper's Fig. 7, "Generalizing to Make3D dataset"):
a KITTI-trained depth network on Make3D photographs, never trained on them.

The field's Make3D protocol (Godard et al. 2017, following Karsch et al. 2014: "C1"), as done here:

- *Central crop.* The 2272 x 1704 portrait photograph is cut to the 2:1 band around its centre, image
  rows ``h/2 - w/4 .. h/2 + w/4`` (:func:`central_band`); on the 55-row laser grid that is rows 17..38
  (21 rows), and the image band taken is exactly the rows those grid rows cover (702..1570), so
  photograph and ground truth stay aligned.
- *Network input.* That band resized (area interpolation) to the network's input size, e.g. the
  checkpoint's training size. A network trained at 2:1 (the paper's 512 x 256) sees it undistorted;
  one trained at another aspect ratio (the CPU presets' 416 x 128) sees it squeezed vertically.
  ``aspect=None`` instead cuts the band at the network's own aspect ratio (Godard et al.'s choice, a
  crop matching the training images), which is then not the protocol's crop: say so when reporting.
- *Resizing.* The predicted disparity is resized (bilinear) to the ground truth's grid of the band,
  21 x 305 -- the disparity, not the depth, as for KITTI (``vdepth.evaluate``) -- and inverted.
- *Scale.* Make3D has no stereo baseline and no calibration, so each prediction is median scaled,
  ``pred *= median(gt) / median(pred)`` over the valid pixels, then clamped to ``(1e-3, 70]`` m.
- *Metrics,* over ground truth ``0 < gt < 70`` m, per image, then averaged: Abs Rel, Sq Rel, RMSE and
  ``log10 = mean |log10 gt - log10 pred|``. Beside them, the constant baseline: each image's
  ground-truth median everywhere (median scaling of a constant map), the floor a network must clear.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .data.make3d import find_make3d_pairs, read_make3d_depth, read_make3d_image
from .atomic import write_json_atomic
from .checkpoint import checkpoint_label
from .errors import DataError, InputError
from .image import resize_image
from .inference import DEFAULT_POST_PROCESS, predict_disparity

__all__ = ["MAKE3D_MAX_DEPTH", "MAKE3D_METRICS", "central_band", "make3d_metrics", "evaluate_make3d",
           "format_make3d_table", "run_make3d_cli"]

MAKE3D_MAX_DEPTH = 70.0  # metres: the protocol evaluates laser depth below this
MAKE3D_METRICS = ("abs_rel", "sq_rel", "rmse", "log10")
_PROTOCOL_ASPECT = 2.0  # width : height of the protocol's central band


def central_band(grid_hw: tuple[int, int], image_hw: tuple[int, int], aspect: float = _PROTOCOL_ASPECT
                 ) -> tuple[slice, slice]:
    """``(grid rows, image rows)`` of the central band of width : height ``aspect`` (module docstring).

    The band ``h/2 -+ w / (2 aspect)`` is rounded to whole rows of the (coarser) depth grid, and the
    image rows are the ones those grid rows cover, so both slices show the same part of the scene.
    """
    gh, (ih, iw) = int(grid_hw[0]), (int(image_hw[0]), int(image_hw[1]))
    if not aspect > 0:
        raise ValueError(f"aspect: expected a width : height ratio > 0, got {aspect}")
    half = min(iw / (2.0 * aspect), ih / 2.0)
    top = int(round(gh * (ih / 2.0 - half) / ih))
    bottom = int(round(gh * (ih / 2.0 + half) / ih))
    if bottom <= top:
        raise ValueError(f"central_band: a {aspect}:1 band of a {iw} x {ih} image covers no row of a {gh}-row grid")
    return slice(top, bottom), slice(int(round(top * ih / gh)), int(round(bottom * ih / gh)))


def make3d_metrics(gt, pred, max_depth: float = MAKE3D_MAX_DEPTH, median_scaling: bool = True) -> dict:
    """Abs Rel, Sq Rel, RMSE and log10 of one prediction (same shape as ``gt``, metres or any scale
    with ``median_scaling``), over ground truth in ``(0, max_depth)``; also ``n_valid`` and ``ratio``."""
    gt, pred = np.asarray(gt, dtype=np.float64), np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape or gt.ndim != 2:
        raise ValueError(f"make3d_metrics: gt and pred must be H x W maps of one shape, got {gt.shape} and {pred.shape}")
    valid = np.isfinite(gt) & (gt > 0) & (gt < max_depth)
    if not valid.any():
        raise DataError(f"make3d_metrics: no ground-truth pixel in (0, {max_depth}) m")
    g, p = gt[valid], pred[valid]
    if not np.all(np.isfinite(p)) or not np.all(p > 0):
        raise ValueError("make3d_metrics: the prediction has non-finite or non-positive depths at valid pixels")
    ratio = float(np.median(g) / np.median(p)) if median_scaling else None
    p = np.clip(p * (ratio or 1.0), 1e-3, max_depth)
    diff = g - p
    return {"abs_rel": float(np.mean(np.abs(diff) / g)), "sq_rel": float(np.mean(diff ** 2 / g)),
            "rmse": float(np.sqrt(np.mean(diff ** 2))), "log10": float(np.mean(np.abs(np.log10(g) - np.log10(p)))),
            "n_valid": int(valid.sum()), "ratio": ratio}


def _mean(rows: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in rows])) for k in MAKE3D_METRICS}


@torch.no_grad()
def evaluate_make3d(depth_net: torch.nn.Module, root, height: int, width: int, *,
                    post_process: str = DEFAULT_POST_PROCESS, aspect: float | None = _PROTOCOL_ASPECT,
                    max_depth: float = MAKE3D_MAX_DEPTH, names: Sequence[str] | None = None,
                    examples_width: int = 320, progress: bool = False) -> dict:
    """Median-scaled metrics of ``depth_net`` on the Make3D pairs under ``root`` (module docstring).

    ``height`` x ``width``: the network input size; ``aspect``: the central band's width : height (2.0,
    the protocol's; None = ``width / height``); ``names``: a subset of the pairs. Returns ``{"mean":
    {"median_scaled", "constant_gt_median"}, "per_image": {name: {...}}, "settings", "examples"}``;
    each example holds the band of the photograph (``examples_width`` wide), the median-scaled
    prediction at the network's resolution and the laser depth of the band, for :func:`vdepth.viz.plot_make3d`.
    """
    pairs = find_make3d_pairs(root)
    if names is not None:
        by_name = {p.name: p for p in pairs}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise InputError(f"{root}: Make3D images {unknown} not found; found {sorted(by_name)}")
        pairs = [by_name[n] for n in names]
    band_aspect = float(width) / float(height) if aspect is None else float(aspect)
    device = next(iter(depth_net.parameters())).device
    per_image, examples, scaled, constant = {}, [], [], []
    for i, pair in enumerate(pairs):
        image, gt = read_make3d_image(pair.image_path), read_make3d_depth(pair.depth_path)
        grid_rows, image_rows = central_band(gt.shape, image.shape[:2], band_aspect)
        band, gt_band = image[image_rows], gt[grid_rows]
        x = torch.from_numpy(resize_image(band, int(height), int(width))).to(device, torch.float32)
        disp = predict_disparity(depth_net, x.permute(2, 0, 1)[None] / 255.0, post_process)
        disp_grid = F.interpolate(disp, size=gt_band.shape, mode="bilinear", align_corners=False)[0, 0]
        pred_grid = 1.0 / disp_grid.clamp(min=1e-6).double().cpu().numpy()  # depth up to scale
        m = make3d_metrics(gt_band, pred_grid, max_depth)
        c = make3d_metrics(gt_band, np.ones_like(gt_band), max_depth)
        per_image[pair.name] = {"median_scaled": m, "constant_gt_median": c}
        scaled.append(m)
        constant.append(c)
        ex_h = max(1, int(round(band.shape[0] * examples_width / band.shape[1])))
        examples.append({"name": pair.name, "image": resize_image(band, ex_h, examples_width),
                         "pred_depth": m["ratio"] / disp[0, 0].clamp(min=1e-6).cpu().numpy(),
                         "gt_depth": gt_band})
        if progress:
            print(f"make3d {i + 1}/{len(pairs)} {pair.name}: abs_rel {m['abs_rel']:.3f} "
                  f"(constant {c['abs_rel']:.3f})", file=sys.stderr, flush=True)
    ratios = [m["ratio"] for m in scaled]
    return {"mean": {"median_scaled": _mean(scaled), "constant_gt_median": _mean(constant)},
            "per_image": per_image,
            "median_ratio": {"mean": float(np.mean(ratios)), "std": float(np.std(ratios))},
            "settings": {"root": str(root), "n_images": len(pairs), "names": [p.name for p in pairs],
                         "height": int(height), "width": int(width), "post_process": post_process,
                         "band_aspect": band_aspect, "protocol_crop": aspect == _PROTOCOL_ASPECT,
                         "grid_rows": [grid_rows.start, grid_rows.stop] if pairs else None,
                         "image_rows": [image_rows.start, image_rows.stop] if pairs else None,
                         "max_depth": max_depth, "median_scaling": True},
            "examples": examples}


_LABELS = {"median_scaled": "network (median-scaled)", "constant_gt_median": "constant (GT median)"}


def format_make3d_table(mean: dict) -> str:
    """A text table of Abs Rel, Sq Rel, RMSE and log10, one row per entry of ``mean``."""
    heads = ["", "Abs Rel", "Sq Rel", "RMSE", "log10"]
    rows = [[_LABELS.get(k, k)] + [f"{v[m]:.3f}" for m in MAKE3D_METRICS] for k, v in mean.items()]
    w0 = max(len(r[0]) for r in rows + [heads])
    fmt = f"{{:<{w0}}}" + "  {:>8}" * len(MAKE3D_METRICS)
    return "\n".join([fmt.format(*heads)] + [fmt.format(*r) for r in rows])


def run_make3d_cli(args: argparse.Namespace, depth_net: torch.nn.Module, height: int, width: int) -> int:
    """``vdepth evaluate --make3d DIR --checkpoint CKPT [--figure PNG] [--out JSON]``."""
    kitti_only = [flag for flag, on in (("--data", args.data), ("--split", args.split), ("--drives", args.drives),
                                        ("--pose", args.pose), ("--reference sgbm", args.reference != "gt"),
                                        ("--frames", args.frames), ("--metric-only", args.metric_only))
                  if on]
    if kitti_only:
        raise InputError(f"--make3d: {', '.join(kitti_only)} apply to KITTI evaluation only "
                         f"(Make3D is scored median-scaled on its central crop below {MAKE3D_MAX_DEPTH:g} m)")
    result = evaluate_make3d(depth_net, args.make3d, height, width, post_process=args.post_process, progress=True)
    examples = result.pop("examples")
    result["settings"]["checkpoint"] = checkpoint_label(args.checkpoint)
    result["settings"]["zoomed_views"] = getattr(args, "zoomed_views", None)
    s = result["settings"]
    print(f"{s['n_images']} Make3D images of {s['root']}; central {s['band_aspect']:g}:1 band (laser rows "
          f"{s['grid_rows'][0]}..{s['grid_rows'][1]}, image rows {s['image_rows'][0]}..{s['image_rows'][1]}); input "
          f"{width}x{height}; post-processing {s['post_process']}; depth < {s['max_depth']:g} m, median scaling")
    print(format_make3d_table(result["mean"]))
    r = result["median_ratio"]
    print(f"median-scaling ratio: {r['mean']:.3f} +- {r['std']:.3f}")
    if args.figure:
        from .viz import plot_make3d, save_figure

        save_figure(plot_make3d(examples), args.figure)
        print(f"wrote {args.figure}")
    if args.out:
        write_json_atomic(result, args.out)
        print(f"wrote {args.out}")
    return 0
