#!/usr/bin/env python
"""Resize KITTI drives to the training resolution: KITTI-layout frames, rescaled calibration, snippets.txt.

    python data_prep/prepare_kitti.py --root ~/kitti_raw --out data/kitti_512x256 --height 256 --width 512

Same as ``vdepth prepare kitti``; the work is :func:`vdepth.data.prepare.prepare_kitti`.
Idempotent and resumable: rerun it after an interruption and it continues where it stopped.
"""
import sys

from vdepth.data.prepare import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:], action="kitti"))
