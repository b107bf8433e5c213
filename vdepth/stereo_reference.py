"""A classical stereo reference: a network's depth against OpenCV's semi-global matching (:mod:`vdepth.data.sgbm`).

Frames with a right image but no LiDAR (the held-out end of a training drive) have no ground truth;
SGBM's disparity, turned into depth with eq. 1 (``z = f b / d``), is an independent *reference* there:
not ground truth (it has holes, fattened edges and errors on untextured surfaces), but computed from
both images and owing nothing to the network. ``vdepth demo`` reports the network's depth against it
beside the LiDAR numbers, which separates "the network learned depth on the road it trained on" from
"it transfers to another scene". Notebook ``01_stereo_geometry`` shows SGBM's output on KITTI.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .checkpoint import checkpoint_label
from .errors import DataError, InputError

from .data.sgbm import sgbm_depth, sgbm_disparity  # re-exported: the matcher lives in the data layer
from .data.splits import frame_span_error, parse_frame_range

__all__ = ["sgbm_disparity", "sgbm_depth", "depth_against_sgbm", "drive_against_sgbm", "run_against_sgbm"]


def depth_against_sgbm(depth_net, images_left: Sequence[np.ndarray], images_right: Sequence[np.ndarray],
                       focal_px: float, baseline_m: float, height: int, width: int,
                       post_process: str = "swapped") -> dict:
    """Eigen metrics (Garg crop, [1e-3, 80] m) of the network's metric depth against SGBM's on full-size
    rectified pairs (``H0 x W0 x 3`` RGB uint8): ``{"metric": ..., "median_scaled": ...,
    "constant_ref_median": ..., "n_frames"}``. The disparity is predicted at ``height x width``, resized to
    ``H0 x W0`` and converted with ``focal_px`` (at ``W0``), as :func:`vdepth.evaluate.evaluate_drives` does."""
    import torch

    from .image import resize_image
    from .inference import disparity_to_gt_depth, predict_disparity
    from .metrics import constant_depth_baseline, depth_metrics

    if len(images_left) != len(images_right) or not images_left:
        raise ValueError(f"depth_against_sgbm: expected matching, non-empty lists of left and right images, got "
                         f"{len(images_left)} and {len(images_right)}")
    refs, preds = [], []
    for left, right in zip(images_left, images_right):
        refs.append(sgbm_depth(left, right, focal_px, baseline_m))
        x = torch.from_numpy(resize_image(left, height, width).astype(np.float32) / 255.0).permute(2, 0, 1)[None]
        disp = predict_disparity(depth_net, x, post_process)
        preds.append(disparity_to_gt_depth(disp, refs[-1].shape, focal_px, baseline_m)[0, 0].numpy())
    return {"metric": depth_metrics(refs, preds), "median_scaled": depth_metrics(refs, preds, median_scaling=True),
            "constant_ref_median": constant_depth_baseline(refs), "n_frames": len(refs)}


def drive_against_sgbm(depth_net, drive, frames: Sequence[str], height: int, width: int,
                       post_process: str = "swapped") -> dict:
    """:func:`depth_against_sgbm` on ``frames`` (10-digit ids) of a KITTI-layout ``drive``
    (:class:`vdepth.data.kitti.Drive` with a right camera), with its date folder's calibration (focal
    length of camera 2 at the images' width, the rig's baseline). Adds ``"frames": [first, last]``.
    ``vdepth demo`` scores the held-out end of drive 0001 with it, ``vdepth evaluate --reference sgbm``
    any frames of a stereo drive."""
    from pathlib import Path

    from .data.kitti import left_path, read_calib, read_image_uint8, right_path

    if not drive.has_right:
        raise DataError(f"{drive.path}: no right camera (image_03/data), so no SGBM reference")
    unknown = [f for f in frames if f not in set(drive.frames)]
    if unknown or not frames:
        raise InputError(f"{drive.path}: frames {unknown[:3] or '(none)'} not in the drive "
                         f"({drive.frames[0]}..{drive.frames[-1]})")
    calib = read_calib(Path(drive.path).parent)
    lefts = [read_image_uint8(left_path(drive, f)) for f in frames]
    rights = [read_image_uint8(right_path(drive, f)) for f in frames]
    focal = float(calib.K(2)[0, 0]) * lefts[0].shape[1] / float(calib.image_size_hw[1])
    result = depth_against_sgbm(depth_net, lefts, rights, focal, float(calib.baseline_m), height, width, post_process)
    return {"frames": [frames[0], frames[-1]], **result}


def run_against_sgbm(args, net, height: int, width: int) -> dict:
    """``vdepth evaluate --reference sgbm``: per drive with a right camera, the network's depth against SGBM's."""
    from .data.kitti import find_drives
    from .per_drive import format_metrics_table

    if args.split or args.pose or args.median_scaling or args.metric_only or args.crop != "garg" \
            or (args.min_depth, args.max_depth) != (1e-3, 80.0):
        raise InputError("--reference sgbm: scored with the Garg crop in [1e-3, 80] m, metric and median-scaled; "
                         "--split, --pose, --median-scaling, --metric-only, --crop and the depth range do not apply")
    span = parse_frame_range(args.frames)
    drives = find_drives(args.data)
    by_name = {d.name: d for d in drives}
    names = args.drives or [d.name for d in drives if d.has_right]
    unknown = [n for n in names if n not in by_name]
    if unknown or not names:
        raise InputError(f"{args.data}: drive(s) {unknown or '(none with a right camera)'} not found; "
                         f"found {sorted(by_name)}")
    out = {"reference": "sgbm", "drives": {},
           "settings": {"checkpoint": checkpoint_label(args.checkpoint), "height": height, "width": width,
                        "post_process": args.post_process, "crop": "garg", "frames": args.frames,
                        "zoomed_views": getattr(args, "zoomed_views", None)}}
    for name in names:
        drive = by_name[name]
        frames = [f for f in drive.frames if span is None or span[0] <= int(f) <= span[1]]
        if not frames:
            raise frame_span_error(span, {drive.name: drive.frames}, "stereo frame")
        if args.max_frames and len(frames) > args.max_frames:
            frames = [frames[i] for i in np.linspace(0, len(frames) - 1, args.max_frames).round().astype(int)]
        res = drive_against_sgbm(net, drive, frames, height, width, args.post_process)
        out["drives"][name] = res
        print(f"{res['n_frames']} frames {res['frames'][0]}..{res['frames'][-1]} of {name} against SGBM (a classical "
              f"reference, not ground truth); input {width}x{height}; post-processing {args.post_process}; crop garg")
        print(format_metrics_table({k: res[k] for k in ("metric", "median_scaled", "constant_ref_median")}))
        ratio = res["median_scaled"].get("ratios")
        if ratio:
            print(f"median-scaling ratio: {np.mean(ratio):.3f} +- {np.std(ratio):.3f} (1.0 = metric scale)")
    return out
