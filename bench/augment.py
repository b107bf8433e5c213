"""Benchmark the training augmentation: milliseconds per SnippetDataset item, per Augment variant.

    .venv/bin/python bench/augment.py [--root KITTI_ROOT] [--height 96 --width 320] [--passes 3]

Frames are decoded once (the dataset's cache) before timing, so what is timed is building the item
and augmenting it: sec. IV-A's flip and colour alone, then with the zoom-ins, the occluders
(``vdepth.data.occluder``) and both, at the probabilities of the CPU presets (0.5), then the presets'
SGBM depth hints on top (``vdepth.data.hints``), and on a drive with LiDAR the same items with
the ground truth that training items no longer carry (``with_gt``, the scan projected per item:
``--drive 2011_09_26_drive_0009_sync``). One JSON line per
variant (median over passes of the mean ms per item, peak resident memory, load average); one thread.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import cv2
import torch

from prepare import emit, peak_rss_mib
from vdepth.data.augment import Augment
from vdepth.data.snippets import SnippetDataset

VARIANTS = {
    "flip_colour": {},
    "+zoom": {"zoom_prob": 0.5},
    "+occluder": {"occluder_prob": 0.5},
    "+zoom+occluder": {"zoom_prob": 0.5, "occluder_prob": 0.5},
    "+zoom+occluder+hints": {"zoom_prob": 0.5, "occluder_prob": 0.5, "stereo_hints": True},
    "+zoom+occluder+hints+gt": {"zoom_prob": 0.5, "occluder_prob": 0.5, "stereo_hints": True, "with_gt": True},
}
_DATASET_KEYS = ("stereo_hints", "with_gt")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default=os.environ.get("VDEPTH_KITTI_ROOT", ""), help="KITTI raw root")
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--drive", default="2011_09_26_drive_0001_sync")
    p.add_argument("--passes", type=int, default=3)
    args = p.parse_args(argv)
    if not args.root or not Path(args.root).is_dir():
        print(f"bench/augment.py: KITTI root {args.root} not found (set VDEPTH_KITTI_ROOT)", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # decoding and SGBM too, as runtime.num_threads=1 does in training
    for name, kwargs in VARIANTS.items():
        aug_kwargs = {k: v for k, v in kwargs.items() if k not in _DATASET_KEYS}
        ds = SnippetDataset(args.root, args.height, args.width, drives=[args.drive], augment=Augment(**aug_kwargs),
                            stereo_hints=kwargs.get("stereo_hints", False), with_gt=kwargs.get("with_gt", False))
        if kwargs.get("with_gt") and not ds.has_gt:
            continue  # the drive has no LiDAR: nothing to add
        for i in range(len(ds)):  # decode and cache every frame
            ds[i]
        per_item = []
        for epoch in range(args.passes):
            ds.set_epoch(epoch + 1)  # other draws each pass
            t0 = time.perf_counter()
            for i in range(len(ds)):
                ds[i]
            per_item.append((time.perf_counter() - t0) * 1000.0 / len(ds))
        emit({"bench": "augment", "variant": name, **kwargs, "height": args.height, "width": args.width,
              "items": len(ds), "passes": args.passes, "ms_per_item": round(statistics.median(per_item), 3),
              "ms_min": round(min(per_item), 3), "peak_rss_mib": round(peak_rss_mib(), 1), "threads": 1})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
