#!/usr/bin/env python
"""The README's picture: one real KITTI frame, its predicted depth and its LiDAR ground truth.

    python docs/make_figure.py --checkpoint runs/demo/train/last.pt runs/demo/train_member1/last.pt \
        --data $VDEPTH_KITTI_ROOT --drive 2011_09_30_drive_0016_sync --frame 22 --out docs/kitti_depth.png

(the demo's two members, evaluated as one as ``vdepth demo`` does; one checkpoint works too).

The disparity is converted to metres with the calibration of the drive's own date folder (eq. 1,
``z = f b / d``), at the ground truth's resolution, as ``vdepth evaluate`` does. Both depth panels
share one colour range (the 5th to 95th percentile of the frame's LiDAR depths), coloured linearly
in inverse depth, with the colour bar labelled in metres. Prints the frame's metric Abs Rel (Garg
crop, ground truth in 1e-3..80 m, no scaling). The PNG is written with a 256-colour palette.
"""
from __future__ import annotations

import argparse
import io
import os
import sys
from pathlib import Path

import numpy as np
import torch

from vdepth.data.kitti import camera_path, find_drives, get_drive, load_gt_depth, read_calib, read_image_uint8
from vdepth.evaluate import (DEFAULT_POST_PROCESS, disparity_to_gt_depth, image_depth_metrics, load_for_inference,
                             predict_disparity, resize_image)
from vdepth.atomic import atomic_write_bytes
from vdepth.viz import splat_sparse_depth

MIN_DEPTH_M, MAX_DEPTH_M = 1e-3, 80.0


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, nargs="+", metavar="PT",
                   help="checkpoint (.pt) written by vdepth train or vdepth demo; several: their ensemble, depths "
                        "averaged, as vdepth demo evaluates its members (runs/demo/train/last.pt "
                        "runs/demo/train_member1/last.pt)")
    p.add_argument("--data", default=os.environ.get("VDEPTH_KITTI_ROOT"),
                   help="KITTI raw root (default: $VDEPTH_KITTI_ROOT)")
    p.add_argument("--drive", default="2011_09_30_drive_0016_sync", help="drive with Velodyne scans")
    p.add_argument("--frame", type=int, default=22, help="frame number")
    p.add_argument("--post-process", default=DEFAULT_POST_PROCESS, choices=("none", "paper", "swapped", "mean"))
    p.add_argument("--out", default="docs/kitti_depth.png", help="output PNG")
    p.add_argument("--dpi", type=int, default=100)
    args = p.parse_args(argv)
    if not args.data:
        p.error("--data: no KITTI root given and VDEPTH_KITTI_ROOT is unset")
    return args


def predict_depth_m(checkpoint, image_rgb: np.ndarray, gt_hw, focal_px: float, baseline_m: float,
                    post_process: str) -> np.ndarray:
    """Metric depth ``H x W`` at the ground truth's resolution of one uint8 RGB image (eq. 1)."""
    net, _, height, width = load_for_inference(checkpoint, device="cpu")
    x = resize_image(image_rgb, height, width).astype(np.float32) / 255.0
    x = torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1)[None]
    with torch.no_grad():
        disp = predict_disparity(net, x, post_process)
        depth = disparity_to_gt_depth(disp.float(), gt_hw, focal_px, baseline_m)
    return depth[0, 0].numpy()


def draw(image_rgb, pred_m, gt_m, title: str, vmin_m: float, vmax_m: float):
    """Three panels: the frame, the predicted depth, the LiDAR points over a dimmed frame; one depth range."""
    from matplotlib.figure import Figure

    cmap = "magma"
    inv_lo, inv_hi = 1.0 / vmax_m, 1.0 / vmin_m  # colours linear in inverse depth: near bright
    fig = Figure(figsize=(14, 1.75))
    axes = fig.subplots(1, 3, gridspec_kw={"wspace": 0.12, "left": 0.0, "right": 0.96, "top": 0.84, "bottom": 0.0})
    axes[0].imshow(image_rgb)
    axes[0].set_title("input: left camera", fontsize=9)
    im = axes[1].imshow(1.0 / np.maximum(pred_m, 1e-6), cmap=cmap, vmin=inv_lo, vmax=inv_hi)
    axes[1].set_title("predicted depth (metric, no scaling)", fontsize=9)
    grey = image_rgb.astype(np.float32).mean(axis=2, keepdims=True) / 255.0
    axes[2].imshow(np.repeat(0.35 * grey, 3, axis=2))
    gt_big = splat_sparse_depth(gt_m, radius=1)
    inv_gt = np.where(gt_big > 0, 1.0 / np.maximum(gt_big, 1e-6), np.nan)
    axes[2].imshow(np.ma.masked_invalid(inv_gt), cmap=cmap, vmin=inv_lo, vmax=inv_hi)
    axes[2].set_title("LiDAR ground truth (Velodyne points)", fontsize=9)
    for ax in axes:
        ax.set_axis_off()
    ticks_m = [t for t in (2, 3, 5, 7, 10, 15, 20, 30, 40, 60, 80) if vmin_m <= t <= vmax_m]
    for ax in axes[1:]:
        bar = fig.colorbar(im, cax=ax.inset_axes([1.015, 0.0, 0.025, 1.0]), ticks=[1.0 / t for t in ticks_m])
        bar.ax.set_yticklabels([f"{t:g} m" for t in ticks_m], fontsize=7)
    fig.suptitle(title, fontsize=9, y=1.02)
    return fig


def save_png_256_colours(fig, path, dpi: int) -> Path:
    """Save ``fig`` as a 256-colour PNG (a third of the RGB file's size), atomically."""
    from PIL import Image  # a dependency of matplotlib

    rgb = io.BytesIO()
    fig.savefig(rgb, format="png", dpi=dpi, bbox_inches="tight")
    rgb.seek(0)
    out = io.BytesIO()
    Image.open(rgb).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT).save(out, format="png", optimize=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, out.getvalue())
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    drive = get_drive(find_drives(args.data), args.drive)
    calib = read_calib(Path(drive.path).parent)
    gt = load_gt_depth(drive, args.frame, calib, cam=2)
    if gt is None:
        raise SystemExit(f"{drive.path}: frame {args.frame} has no Velodyne scan (velodyne_points/data)")
    image = read_image_uint8(camera_path(drive, args.frame, 2))
    # focal length in pixels at the ground truth's resolution, from this date's calibration
    focal_px = float(calib.K(2)[0, 0]) * gt.shape[1] / float(calib.image_size_hw[1])
    try:
        pred = predict_depth_m(args.checkpoint, image, gt.shape, focal_px, float(calib.baseline_m), args.post_process)
    except ValueError as exc:  # a missing or unreadable checkpoint, named in the message
        raise SystemExit(f"make_figure: {exc}") from None
    m = image_depth_metrics(gt, pred, MIN_DEPTH_M, MAX_DEPTH_M, crop="garg", median_scaling=False)
    valid = gt[(gt > MIN_DEPTH_M) & (gt < MAX_DEPTH_M)]
    vmin_m, vmax_m = (float(v) for v in np.percentile(valid, [5, 95]))
    title = (f"{drive.name}, frame {args.frame}: Abs Rel {m['abs_rel']:.3f} (metric, Garg crop, "
             f"{m['n_valid']} LiDAR points); one colour range, {vmin_m:.1f}-{vmax_m:.1f} m")
    out = save_png_256_colours(draw(image, pred, gt, title, vmin_m, vmax_m), args.out, args.dpi)
    print(f"{drive.name} frame {args.frame}: focal {focal_px:.2f} px, baseline {calib.baseline_m:.3f} m, "
          f"colour range {vmin_m:.1f}-{vmax_m:.1f} m")
    print(f"Abs Rel {m['abs_rel']:.3f} (metric, Garg crop, {MIN_DEPTH_M:g}..{MAX_DEPTH_M:g} m, "
          f"{m['n_valid']} points), d<1.25 {m['a1']:.3f}; wrote {out} ({out.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
