"""Time and peak memory of generating the synthetic world (vdepth.synthetic); one JSON line per measurement.

    nice -n 15 .venv/bin/python bench/synthetic_world.py                 # 2 drives x 100 frames, 128 x 416
    nice -n 15 .venv/bin/python bench/synthetic_world.py --frames 10     # a quick look

Measurements:
  render_view     median wall / CPU milliseconds of one camera view (ray casting + shading)
  make_world      the whole world written to a temporary folder: wall and CPU seconds, views per
                  second, bytes written, and the process's peak resident memory (ru_maxrss)
  peak_memory     tracemalloc peak of Python/numpy allocations: make_world of one drive (frames are
                  streamed to disk, so it does not grow with the frame count) and render_sequence
                  (holds every frame in memory: grows with the frame count)
Wall time depends on what else runs on the machine; CPU time is the steadier number.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from vdepth.synthetic import build_drive, make_world, render_sequence, render_view


def emit(**record) -> None:
    print(json.dumps({"bench": "synthetic_world", **record}), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=2)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=20, help="views timed one by one for render_view")
    parser.add_argument("--workers", type=int, default=1, help="make_world(workers=...): drives in parallel processes")
    args = parser.parse_args(argv)
    size = {"height": args.height, "width": args.width}
    host = {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine()}

    scene = build_drive(args.seed, 0, max(args.frames, 2))
    render_view(scene, 0, 2, args.height, args.width)  # warm-up
    walls, cpus = [], []
    for k in range(args.views):
        frame = (k * 7) % scene.n_frames
        w0, c0 = time.perf_counter(), time.process_time()
        render_view(scene, frame, 2 + k % 2, args.height, args.width)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    emit(measure="render_view", **size, views=args.views, wall_ms_median=round(1e3 * statistics.median(walls), 2),
         cpu_ms_median=round(1e3 * statistics.median(cpus), 2), **host)

    with tempfile.TemporaryDirectory(prefix="vdepth_bench_synth_") as tmp:
        w0, c0 = time.perf_counter(), time.process_time()
        paths = make_world(tmp, n_drives=args.drives, n_frames=args.frames, seed=args.seed, workers=args.workers, **size)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0  # cpu: this process only (workers=1)
        n_bytes = sum(f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file())
        views = 2 * args.drives * args.frames
        maxrss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
        emit(measure="make_world", **size, drives=len(paths), frames_per_drive=args.frames, views=views,
             workers=args.workers, wall_s=round(wall, 2), views_per_s_wall=round(views / wall, 1),
             **({"cpu_s": round(cpu, 2), "views_per_s_cpu": round(views / cpu, 1)} if args.workers == 1 else {}),
             bytes_written=n_bytes, process_maxrss_mb=round(maxrss_kb / 1024, 1), **host)

    with tempfile.TemporaryDirectory(prefix="vdepth_bench_synth_") as tmp:
        tracemalloc.start()
        make_world(tmp, n_drives=1, n_frames=min(args.frames, 10), seed=args.seed, **size)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        emit(measure="peak_memory", what="make_world (streams frames to disk)", **size,
             frames=min(args.frames, 10), tracemalloc_peak_mb=round(peak / 2**20, 1))
    tracemalloc.start()
    seq = render_sequence(n_frames=args.frames, seed=args.seed, **size)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    held = sum(a.nbytes for a in (seq.image_02, seq.image_03, seq.depth_02, seq.depth_03, seq.mask_02, seq.mask_03))
    emit(measure="peak_memory", what="render_sequence (all frames in memory)", **size, frames=args.frames,
         tracemalloc_peak_mb=round(peak / 2**20, 1), arrays_held_mb=round(held / 2**20, 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
