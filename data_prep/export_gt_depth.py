#!/usr/bin/env python
"""Velodyne -> ground-truth depth for every entry of an evaluation split, into one compressed .npz.

    python data_prep/export_gt_depth.py --root ~/kitti_raw --split splits/eigen_test_files.txt --out gt_depths.npz

Same as ``vdepth prepare gt``; the work is :func:`vdepth.data.prepare.export_gt_depth`
(read it back with :func:`vdepth.data.prepare.load_gt_depths`).
"""
import sys

from vdepth.data.prepare import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:], action="gt"))
