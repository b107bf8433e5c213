"""How close SGBM's stereo hints are to the LiDAR, matched on the training pair or on the pair as stored.

For each frame of a KITTI drive with Velodyne scans, the hint of ``vdepth.data.hints`` at a training size
(``--height x --width``) two ways: ``stereo_hint`` on the pair resized to that size (``data.hint_resolution =
"training"``) and ``hints_at_original_resolution`` (``"original"``), both against the LiDAR depth read at the
same pixel centres (the field's projection, ``vdepth.data.kitti.load_gt_depth``). Prints one line per way:
the share of LiDAR pixels with a hint, the median disparity error in pixels of the training width, the
median relative depth error and the shares off by more than 25% and 100%. Choose the frames on a training
drive; an evaluation drive chooses nothing.

    python docs/hint_accuracy.py --data $VDEPTH_KITTI_ROOT --drive 2011_09_26_drive_0009_sync --frames 0-36 --every 3
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from vdepth.data.hints import centre_pixels, hints_at_original_resolution, stereo_hint
from vdepth.data.kitti import camera_path, find_drives, get_drive, load_gt_depth, read_calib, read_image_uint8
from vdepth.image import resize_image
from vdepth.data.splits import parse_frame_range


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="KITTI raw root")
    ap.add_argument("--drive", required=True, help="a drive with velodyne_points, e.g. 2011_09_26_drive_0009_sync")
    ap.add_argument("--frames", required=True, help="FIRST-LAST frame numbers (a training drive's frames)")
    ap.add_argument("--every", type=int, default=1, help="every n-th frame of the range")
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=192)
    args = ap.parse_args(argv)
    drive = get_drive(find_drives(args.data), args.drive)
    calib = read_calib(Path(args.data) / drive.date)
    first, last = parse_frame_range(args.frames)
    H, W = args.height, args.width
    stats = {"training": [], "original": []}
    for f in range(first, last + 1, max(1, args.every)):
        fid = f"{f:010d}"
        left, right = (read_image_uint8(camera_path(drive, fid, cam)) for cam in (2, 3))
        H0, W0 = left.shape[:2]
        gt = load_gt_depth(drive, fid, calib, cam=2)
        if gt is None:
            raise SystemExit(f"{camera_path(drive, fid, 2)}: no Velodyne scan for frame {fid}")
        gt_z = gt[np.ix_(*centre_pixels((H0, W0), H, W))]  # the LiDAR at the pixels the hint is read at
        small = [torch.from_numpy(resize_image(im, H, W).transpose(2, 0, 1).copy()).float() / 255.0 for im in (left, right)]
        hints = {"training": stereo_hint(*small)[0].numpy(),
                 "original": hints_at_original_resolution(left, right, H, W, with_right=False)[0][0].numpy()}
        fb = calib.K_02[0, 0] * calib.baseline_m / W0  # depth = fb / (disparity as a width fraction)
        has_gt = gt_z > 0
        for name, frac in hints.items():
            both = has_gt & (frac > 0)
            rel = np.abs(fb / frac[both] - gt_z[both]) / gt_z[both]
            disp_err_px = np.abs(frac[both] - fb / gt_z[both]) * W
            stats[name].append((both.sum() / has_gt.sum(), np.median(disp_err_px), np.median(rel),
                                np.mean(rel > 0.25), np.mean(rel > 1.0)))
    n = len(stats["training"])
    print(f"{drive.rel} frames {first}-{last} every {args.every} ({n} frames), hints at {W}x{H}, mean over frames:")
    for name, rows in stats.items():
        cov, d_px, rel, off25, off100 = np.mean(np.array(rows), axis=0)
        print(f"  matched on the {name:8s} pair: LiDAR pixels with a hint {cov:.3f}, median disparity error "
              f"{d_px:.3f} px (of {W}), median relative depth error {rel:.3f}, off by >25% {off25:.3f}, >100% {off100:.3f}")


if __name__ == "__main__":
    main()
