"""Benchmark the data path: prepare_kitti frames per second, and SnippetDataset items per second.

    .venv/bin/python bench/prepare.py [--root KITTI_ROOT] [--drive NAME] [--height 256 --width 512] [--workers 1 2]

Prints one JSON line per measurement: wall time, rate, peak resident memory of this process in MiB
(prepare_kitti's workers are threads), and the load average. Reads one named stereo drive of a KITTI raw
tree (``--root``, default ``VDEPTH_KITTI_ROOT``; drive 0001 by default, so that adding drives to the tree
does not change what is measured) and writes into a temporary folder that is removed afterwards.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

from vdepth.data.prepare import prepare_kitti
from vdepth.data.snippets import SnippetDataset


def peak_rss_mib(who: int = resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # Linux reports KiB


def emit(record: dict) -> None:
    # the load average says how much of the machine others were using meanwhile
    record.update(cpu_count=os.cpu_count(), load_avg_1min=round(os.getloadavg()[0], 2),
                  python=platform.python_version())
    print(json.dumps(record), flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default=os.environ.get("VDEPTH_KITTI_ROOT", ""), help="KITTI raw root")
    p.add_argument("--drive", default="2011_09_26_drive_0001_sync", help="the stereo drive to prepare and read")
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--ext", default=".png")
    args = p.parse_args(argv)
    if not args.root or not Path(args.root).is_dir():
        print(f"bench/prepare.py: KITTI root {args.root} not found (set VDEPTH_KITTI_ROOT)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="vdepth-bench-") as tmp:
        for w in args.workers:
            out = Path(tmp) / f"prep_w{w}"
            t0 = time.perf_counter()
            stats = prepare_kitti(args.root, out, args.height, args.width, workers=w, ext=args.ext, progress=False,
                                  drives=[args.drive])
            dt = time.perf_counter() - t0
            rerun = prepare_kitti(args.root, out, args.height, args.width, workers=w, ext=args.ext, progress=False,
                                  drives=[args.drive])
            emit({"bench": "prepare_kitti", "drive": args.drive, "height": args.height, "width": args.width, "ext": args.ext, "workers": w,
                   "frames": stats["written"], "seconds": round(dt, 3), "frames_per_s": round(stats["written"] / dt, 1),
                   "rerun_seconds": round(rerun["seconds"], 3),
                   "peak_rss_mib": round(peak_rss_mib(resource.RUSAGE_SELF), 1)})
        for name, root in (("raw", args.root), ("prepared", str(Path(tmp) / f"prep_w{args.workers[0]}"))):
            ds = SnippetDataset(root, args.height, args.width, drives=[args.drive])
            for phase in ("cold", "cached"):
                t0 = time.perf_counter()
                for i in range(len(ds)):
                    ds[i]
                dt = time.perf_counter() - t0
                emit({"bench": "snippet_dataset", "source": name, "phase": phase, "height": args.height,
                      "width": args.width, "items": len(ds), "seconds": round(dt, 3),
                      "items_per_s": round(len(ds) / dt, 1),
                      "peak_rss_mib": round(peak_rss_mib(resource.RUSAGE_SELF), 1)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
