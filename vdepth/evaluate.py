"""Evaluation of sec. IV-B on KITTI-layout drives, and the ``vdepth evaluate`` command.

:func:`evaluate_drives` runs a depth network over the frames of a split (or every frame with ground
truth), turns its disparity into metric depth at the ground truth's resolution
(:func:`vdepth.inference.disparity_to_gt_depth`) and scores it with the Eigen metrics of
:mod:`vdepth.metrics`, metric and median-scaled, beside the constant-depth baseline;
:func:`vdepth.pose_eval.evaluate_pose` (re-exported here) scores a pose network's snippet trajectories
with the ATE of :func:`vdepth.metrics.pose_ate`. Taught in ``06_evaluation``.

The metrics (:mod:`vdepth.metrics`) and prediction helpers (:mod:`vdepth.inference`) this module
used to define are re-exported here, so ``from vdepth.evaluate import depth_metrics`` keeps working.
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .atomic import write_json_atomic
from .data.splits import frame_span_error, parse_frame_range
from .errors import CheckpointError, DataError
from .image import resize_image, shift_down
from .inference import (DEFAULT_POST_PROCESS, POST_PROCESS_MODES, config_input_size, disparity_to_gt_depth,
                        flip_blend_masks, image_tensor, load_for_inference, net_device_dtype, predict_disparity,
                        predict_snippet_trajectory)
from .metrics import (CROPS, METRIC_NAMES, constant_depth_baseline, crop_mask, depth_ceiling, depth_metrics,
                      image_depth_metrics, mean_metrics, mean_pose_ate, pose_ate, pose_scale_ratio, ratio_by_depth_band,
                      row_oracle_baseline, row_oracle_depth, summary, valid_pairs)
from .nets import disparity_to_depth_m
from .per_drive import format_metrics_table
from .pose_eval import (add_pose_cli_arguments, check_pose_cli_values, evaluate_pose, evaluate_pose_by_drive,
                        pose_line, pose_net_for_cli, read_poses, run_pose_cli)
from .stereo_reference import run_against_sgbm

__all__ = [
    # re-exported from vdepth.metrics
    "METRIC_NAMES", "CROPS", "crop_mask", "image_depth_metrics", "depth_metrics", "constant_depth_baseline",
    "row_oracle_depth", "row_oracle_baseline", "pose_ate", "pose_scale_ratio", "mean_pose_ate",
    # re-exported from vdepth.inference and vdepth.image
    "POST_PROCESS_MODES", "DEFAULT_POST_PROCESS", "flip_blend_masks", "predict_disparity", "disparity_to_gt_depth",
    "predict_snippet_trajectory", "config_input_size", "load_for_inference", "resize_image",
    # re-exported from vdepth.pose_eval
    "read_poses", "evaluate_pose", "evaluate_pose_by_drive", "pose_line",
    # this module
    "resolve_split",
    "evaluate_drives",
    "format_table",
    "write_json_atomic",
    "add_cli_arguments",
    "run_cli",
]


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


def _evaluation_entries(root, drives, split, max_frames, split_present: bool = False, info: dict | None = None,
                        frame_span: tuple[int, int] | None = None):
    """List of ``(Drive, frame_id, cam)`` (cam 2 left, 3 right) to evaluate, from a split file or from the drives with GT.

    A split frame that is not under ``root`` is an error, unless ``split_present``: then the frames
    that are present are kept and ``info`` (a dict) gets ``split_total`` and ``split_missing``.
    ``frame_span`` ``(first, last)``: only frame numbers in it, inclusive (before ``max_frames`` thins them)."""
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
                raise DataError(f"split {split}: side must be 'l' or 'r', got {side!r} for {drive_rel} {frame}")
            cam = 2 if side == "l" else 3
            d = by_rel.get(str(drive_rel).strip("/")) or by_name.get(Path(str(drive_rel)).name)
            frame = f"{int(frame):010d}"
            if d is None or frame not in (d.frames if cam == 2 else getattr(d, "right_frames", d.frames)):
                missing.append(f"{drive_rel} {frame} {side}")
                continue
            entries.append((d, frame, cam))
        if info is not None:
            info.update(split_total=len(split_entries), split_missing=len(missing))
        if missing and not (split_present and entries):
            raise FileNotFoundError(
                f"split {split}: {len(missing)} of {len(split_entries)} frames are not under {root}, e.g. "
                + ", ".join(missing[:5]) + ("" if split_present else "; --split-present scores the frames that are there"))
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
    if frame_span is not None and entries:
        first, last = frame_span
        kept = [e for e in entries if first <= int(e[1]) <= last]
        if not kept:
            numbers: dict = {}
            for d, f, _ in entries:
                numbers.setdefault(d.name, []).append(int(f))
            raise frame_span_error(frame_span, numbers, "frame with ground truth")
        entries = kept
    if not entries:
        raise DataError("evaluate: nothing to evaluate (empty selection of frames)")
    if max_frames is not None and max_frames < len(entries):
        idx = np.unique(np.linspace(0, len(entries) - 1, int(max_frames)).round().astype(int))
        entries = [entries[i] for i in idx]
    return entries


def evaluate_drives(depth_net: torch.nn.Module, root, drives: Sequence[str] | None = None, split=None, *,
                    height: int, width: int, post_process: str = DEFAULT_POST_PROCESS,
                    median_scaling: bool | str = "both", max_frames: int | None = None,
                    crop: str | Sequence[float] | None = "garg", min_depth: float = 1e-3, max_depth: float = 80.0,
                    batch_size: int = 4, keep_examples: int = 0, progress: bool = False,
                    split_present: bool = False, shift_rows: int = 0, image_gain: float = 1.0,
                    depth_bands: Sequence[float] | None = None, frame_span: tuple[int, int] | None = None) -> dict:
    """Evaluate a depth network on KITTI-layout drives with ground truth (sec. IV-B; ``06_evaluation``).

    Frames: ``split`` (a split file, ``date/drive frame side`` lines, e.g. the 697-frame Eigen test
    split) or every frame with ground truth of ``drives`` (names; None = all drives that have it:
    Velodyne scans on real KITTI, exact depth on the synthetic world), evenly thinned to
    ``max_frames``; ``frame_span`` ``(first, last)`` keeps only those frame numbers, inclusive (e.g. the held-out
    end of a training drive). Each left image is resized to ``height x width`` for the network; the predicted
    disparity is post-processed (``post_process``), resized to the ground truth's resolution and
    converted with the calibration's focal length (at that resolution) and baseline.
    ``split_present``: score the split's frames that exist under ``root`` (a subset of KITTI raw) instead
    of failing on the missing ones; ``settings`` then say how many of the split's frames were scored
    (``split_total``, ``split_missing``). ``shift_rows``: a probe of how much the depth is read from the
    image row (the ground plane's cue): each image and its ground truth moved that many rows down (up
    when negative) at the ground truth's resolution, as a camera whose principal point sits that much
    lower would see the scene (the image's edge row repeated, the ground truth's uncovered rows empty).
    ``image_gain``: a probe of exposure: each image, in [0, 1], multiplied by this gain and clipped to [0, 1]
    before the network (the ground truth untouched), as a darker or brighter exposure of the same scene.
    ``depth_bands`` (depth edges in metres, e.g. ``(0, 8, 15, 25, 40, 80)``): also ``"depth_bands"``, the
    metric prediction's :func:`vdepth.metrics.ratio_by_depth_band` over every scored pixel of every frame,
    and ``"depth_ceiling"``, :func:`vdepth.metrics.depth_ceiling` over every pixel of the prediction at the
    network's resolution (where a depth the network cannot pass shows as a share piled up at its largest).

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
    split_info: dict = {}
    shift_rows = int(shift_rows)
    image_gain = float(image_gain)
    if not (image_gain > 0 and math.isfinite(image_gain)):
        raise ValueError(f"image_gain: expected a gain > 0, got {image_gain}")
    entries = _evaluation_entries(root, drives, split, max_frames, split_present, split_info, frame_span)
    device, dtype = net_device_dtype(depth_net)
    calibs: dict = {}
    frames_out, examples, skipped = [], [], []
    band_gt, band_pred, whole_depths = [], [], []

    def flush(batch):
        # resized as uint8, then scaled to [0, 1]: exactly what SnippetDataset feeds the network in training
        imgs = image_tensor([resize_image(b["image"], height, width).astype(np.float32) / 255.0 for b in batch],
                             device, dtype)
        if image_gain != 1.0:
            imgs = (imgs * image_gain).clamp(0.0, 1.0)
        disp = predict_disparity(depth_net, imgs, post_process)
        for b, d in zip(batch, disp):
            if not torch.isfinite(d).all():  # a diverged network: name the frame, not a metric's internals
                raise CheckpointError(f"{b['drive']} frame {b['frame']}: the network's disparity is not finite at "
                                      f"{int((~torch.isfinite(d)).sum())} pixels")
            gt = b["gt"]
            depth = disparity_to_gt_depth(d[None].float(), gt.shape, b["focal"], b["baseline"])[0, 0].cpu().numpy()
            rec = {"drive": b["drive"], "frame": b["frame"], "cam": b["cam"]}
            if "metric" in modes:
                rec["metric"] = image_depth_metrics(gt, depth, min_depth, max_depth, crop, False)
            if depth_bands is not None:
                g_valid, p_valid = valid_pairs(gt, depth, min_depth, max_depth, crop)
                band_gt.append(g_valid)
                band_pred.append(p_valid)
                # the whole prediction before resizing: f b / (d W) with the focal length at the network's width
                focal_net = b["focal"] * d.shape[-1] / gt.shape[1]
                whole_depths.append(disparity_to_depth_m(d[None].float(), focal_net, b["baseline"]).cpu().numpy())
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
        if gt is None or not (np.asarray(gt) > 0).any():  # no scan, or an empty one: skipped, and named
            skipped.append(f"{drive.name} {frame}")
            continue
        gt = np.asarray(gt, dtype=np.float32)
        image = kitti.read_image_uint8(kitti.camera_path(drive, frame, cam))
        if shift_rows:
            if abs(shift_rows) >= min(gt.shape[0], image.shape[0]):
                raise DataError(f"shift_rows: {shift_rows} rows is not less than the image's {image.shape[0]}")
            image, gt = shift_down(image, shift_rows, repeat_edge=True), shift_down(gt, shift_rows, repeat_edge=False)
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
        raise DataError(f"evaluate: none of the {len(entries)} selected frames has ground truth")

    mean = {m: mean_metrics([f[m] for f in frames_out]) for m in (*modes, "constant_gt_median")}
    result = {
        "settings": {"root": str(root), "drives": sorted({f["drive"] for f in frames_out}),
                     "split": None if split is None else str(split), "height": int(height), "width": int(width),
                     "post_process": post_process, "crop": crop, "min_depth": min_depth, "max_depth": max_depth,
                     "n_frames": len(frames_out), "frame_span": None if frame_span is None else list(frame_span),
                     "skipped": skipped, "shift_rows": shift_rows, "image_gain": image_gain,
                     **split_info},
        "mean": mean,
        "frames": frames_out,
    }
    if "median_scaled" in modes:
        result["median_ratio"] = summary(f["median_scaled"]["ratio"] for f in frames_out)
    if depth_bands is not None:
        result["depth_bands"] = ratio_by_depth_band(band_gt, band_pred, depth_bands)
        result["depth_ceiling"] = depth_ceiling(whole_depths)
    if keep_examples:
        result["examples"] = examples
    return result


# --------------------------------------------------------------------------------------------
# Reporting and the command line
# --------------------------------------------------------------------------------------------

def format_table(mean: dict, markdown: bool = False) -> str:
    """A table of the 7 metrics, one row per entry of ``mean`` (e.g. ``evaluate_drives(...)["mean"]``)."""
    return format_metrics_table(mean, markdown)


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth evaluate``."""
    parser.add_argument("--checkpoint", required=True, nargs="+", metavar="PT",
                        help="checkpoint (.pt) written by vdepth train; several: their ensemble, depths (and poses) "
                             "averaged (vdepth.ensemble), e.g. runs/demo/train/last.pt runs/demo/train_member1/last.pt")
    parser.add_argument("--data", default=None, help="KITTI-layout root (real KITTI raw or the synthetic world); required unless --make3d")
    parser.add_argument("--make3d", default=None, metavar="DIR",
                        help="instead of KITTI: the cross-dataset test on the Make3D pairs in DIR (vdepth.make3d_eval)")
    parser.add_argument("--figure", default=None, metavar="PNG", help="with --make3d: photograph / predicted / laser depth figure")
    parser.add_argument("--drives", nargs="+", default=None, help="drive names to evaluate (default: all with ground truth)")
    parser.add_argument("--split", default=None,
                        help="split file of 'date/drive frame side' lines, or a name in $VDEPTH_SPLITS_DIR "
                             "('eigen' = eigen_test_files.txt, the 697 Eigen test frames; needs the full KITTI raw)")
    parser.add_argument("--split-present", action="store_true",
                        help="with --split: score the split's frames that are under --data (a subset of KITTI raw, "
                             "e.g. 5 of the 697 Eigen test frames) and say how many, instead of failing on the others")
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
    add_pose_cli_arguments(parser)
    parser.add_argument("--reference", choices=["gt", "sgbm"], default="gt",
                        help="gt (default): LiDAR or exact depth; sgbm: OpenCV's semi-global matching on the full-size "
                             "stereo pair of drives with a right camera (a classical reference, not ground truth), "
                             "e.g. the held-out end of a training drive (vdepth.stereo_reference)")
    parser.add_argument("--frames", default=None, metavar="FIRST-LAST",
                        help="frame numbers to score, inclusive (default: all), e.g. 39-50: the held-out end of a "
                             "training drive, against LiDAR or (--reference sgbm) SGBM")
    parser.add_argument("--shift-rows", type=int, default=0, metavar="N",
                        help="a probe of the ground-plane cue: every image and its ground truth moved N rows down (up "
                             "when negative), as a camera with its principal point N rows lower sees the scene; the "
                             "row oracle is left out (it belongs to the unshifted drive)")
    parser.add_argument("--gain", type=float, default=1.0, metavar="G",
                        help="a probe of exposure: every image multiplied by G and clipped to [0, 1] before the network, "
                             "the ground truth untouched (e.g. 0.5: a darker exposure of the same scene)")
    parser.add_argument("--depth-bands", default=None, metavar="EDGES",
                        help="also print where along the depth range the scale is off: median of LiDAR / predicted depth "
                             "over all scored pixels, per band of LiDAR depth between these comma-separated metres, "
                             "e.g. 0,8,15,25,40,80 (vdepth.metrics.ratio_by_depth_band); and the largest predicted "
                             "depth with the share of all pixels at it, where a ceiling shows (vdepth.metrics.depth_ceiling)")
    parser.add_argument("--zoomed-views", type=float, default=None, metavar="ZOOM",
                        help="beyond the paper: fuse each image's depth with the network's depths of its four corner "
                             "zoom-ins by ZOOM (e.g. 1.25), the zoom-ins training showed it (vdepth.zoomed_views)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--out", default=None, help="write the results as JSON here")


def _depth_band_edges(value: str | None) -> list[float] | None:
    """``--depth-bands`` as a list of metres (None when not given), or an :class:`~vdepth.errors.InputError`."""
    from .errors import InputError

    if value is None:
        return None
    try:
        edges = [float(v) for v in value.split(",")]
    except ValueError:
        edges = []
    if len(edges) < 2 or not all(0 <= a < b < float("inf") for a, b in zip(edges, edges[1:])):
        raise InputError(f"--depth-bands: expected at least two increasing depths in metres, comma-separated "
                         f"(e.g. 0,8,15,25,40,80), got {value!r}")
    return edges


def _check_cli_values(args: argparse.Namespace) -> None:
    """An :class:`~vdepth.errors.InputError` naming the option of an impossible value."""
    from .errors import InputError, OutputError, check_finite, writable_folder

    lo, hi = check_finite("--min-depth", args.min_depth), check_finite("--max-depth", args.max_depth)
    if not 0 <= lo < hi:
        raise InputError(f"--min-depth, --max-depth: expected 0 <= min < max metres, got {lo}, {hi}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames: expected an integer >= 1, got {args.max_frames}")
    check_pose_cli_values(args)
    if not check_finite("--gain", args.gain) > 0:
        raise InputError(f"--gain: expected a gain > 0, got {args.gain}")
    parse_frame_range(args.frames)
    _depth_band_edges(args.depth_bands)
    if args.zoomed_views is not None and not check_finite("--zoomed-views", args.zoomed_views) > 1.0:
        raise InputError(f"--zoomed-views: expected a zoom factor > 1, got {args.zoomed_views}")
    for option, path in (("--out", args.out), ("--figure", args.figure)):  # checked before minutes of evaluation
        if path is None:
            continue
        if Path(path).is_dir():
            raise OutputError(f"{option}: {path} is a folder; name the file to write")
        if problem := writable_folder(Path(path).parent, option):
            raise OutputError(problem)


def _check_cli_combination(args: argparse.Namespace) -> None:
    """An :class:`~vdepth.errors.InputError` naming the options that do not go together."""
    from .errors import InputError

    if args.median_scaling and args.metric_only:
        raise InputError("--median-scaling and --metric-only exclude each other")
    if args.make3d is None and (args.data is None or args.figure):
        raise InputError("needs --data ROOT (or --make3d DIR); --figure applies to --make3d")
    for option, given in (("--shift-rows", args.shift_rows), ("--depth-bands", args.depth_bands),
                          ("--gain", args.gain != 1.0)):
        if given and (args.make3d is not None or args.reference == "sgbm"):
            raise InputError(f"{option} applies to KITTI-layout ground truth (not --make3d or --reference sgbm)")
    if args.frames is not None and (args.make3d is not None or args.pose):
        raise InputError("--frames selects KITTI-layout frames of the depth evaluation (not --make3d or --pose)")
    if args.make3d is None and args.reference != "sgbm":
        if args.split_present and not args.split:
            raise InputError("--split-present applies to --split")


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth evaluate``: print a table of the metrics and optionally write them as JSON. A bad input
    raises one of the project's errors (:mod:`vdepth.errors`): ``vdepth`` reports it as one line, exit 2."""
    from .checkpoint import checkpoint_label

    _check_cli_combination(args)
    _check_cli_values(args)  # before the checkpoint is loaded
    net, config, height, width = load_for_inference(args.checkpoint, args.device, args.height, args.width)
    if args.zoomed_views is not None:
        from .zoomed_views import ZoomedViews

        net = ZoomedViews(net, args.zoomed_views)
        print(f"each image's depth fused with its four corner zoom-ins by {args.zoomed_views:g} (--zoomed-views)")
    if args.make3d is not None:
        from .make3d_eval import run_make3d_cli

        return run_make3d_cli(args, net, int(height), int(width))
    if args.reference == "sgbm":
        result = run_against_sgbm(args, net, int(height), int(width))
        if args.out:
            write_json_atomic(result, args.out)
            print(f"wrote {args.out}")
        return 0
    scaling = True if args.median_scaling else (False if args.metric_only else "both")
    pose_net = pose_net_for_cli(args) if args.pose else None  # before the depth metrics: fail early
    result = evaluate_drives(net, args.data, drives=args.drives, split=args.split, height=int(height),
                             width=int(width), post_process=args.post_process, median_scaling=scaling,
                             max_frames=args.max_frames, crop=None if args.crop == "none" else args.crop,
                             min_depth=args.min_depth, max_depth=args.max_depth, progress=True,
                             split_present=args.split_present, shift_rows=args.shift_rows, image_gain=args.gain,
                             depth_bands=_depth_band_edges(args.depth_bands), frame_span=parse_frame_range(args.frames))
    result["settings"]["checkpoint"] = checkpoint_label(args.checkpoint)
    result["settings"]["zoomed_views"] = args.zoomed_views
    s = result["settings"]
    from .per_drive import format_drive_tables, tables_by_drive

    if s.get("split_total"):
        other = s["split_total"] - s["split_missing"] - s["n_frames"] - len(s["skipped"])  # --drives left them out
        print(f"split {args.split}: {s['n_frames']} of {s['split_total']} frames scored ({s['split_missing']} not under "
              f"{args.data}" + (f"; {other} on drives not in --drives" if other else "") + ")")
    print(f"scoring {len(s['drives'])} drive(s), one table each: {', '.join(s['drives'])}; input {s['width']}x{s['height']}; "
          f"post-processing {s['post_process']}; crop {s['crop']}")
    result["by_drive"] = tables_by_drive(result, row_oracle=not args.shift_rows)
    if args.shift_rows:
        print(f"images and ground truth moved {args.shift_rows} rows {'down' if args.shift_rows > 0 else 'up'} "
              f"(--shift-rows); no row oracle")
    if args.gain != 1.0:
        print(f"every image multiplied by {args.gain:g} and clipped to [0, 1] before the network (--gain)")
    if s["skipped"]:  # frames without a scan, or with an empty one
        print(f"skipped {len(s['skipped'])} frame(s) without ground truth: {', '.join(s['skipped'][:5])}"
              + (" ..." if len(s["skipped"]) > 5 else ""))
    print(format_drive_tables(result["by_drive"], result["mean"]))
    if bands := result.get("depth_bands"):
        print(f"LiDAR / predicted depth, median over {bands['n_pixels']} pixels of all frames: "
              f"{bands['pooled_median_ratio']:.3f} (above 1: the prediction too near)")
        for b in bands["bands"]:
            ratio = "no pixels" if b["median_ratio"] is None else f"{b['median_ratio']:.3f}"
            print(f"  LiDAR {b['lo_m']:g}-{b['hi_m']:g} m: {ratio} ({100 * b['share']:.0f}% of the pixels)")
        top = result["depth_ceiling"]
        print(f"largest predicted depth {top['largest_m']:.1f} m over all {top['n_pixels']} pixels at the network's "
              f"resolution; {100 * top['share_within']:.1f}% of them within {100 * top['within']:g}% of it "
              f"(a large share would be a ceiling the prediction piles up at)")
    if pose_net is not None:
        result.update(run_pose_cli(args, pose_net, net, int(height), int(width)))
    if args.out:
        write_json_atomic(result, args.out)
        print(f"wrote {args.out}")
    return 0
