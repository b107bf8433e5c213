"""Milliseconds per image for DepthNet at batch 1 (eval mode, no gradients); one JSON line per size.

    python bench/inference.py --height 128 --width 416 --device cpu
    python bench/inference.py --sizes 128x416,256x512 --base-channels 32 --threads 2
    python bench/inference.py --checkpoint runs/kitti_subset_cpu/best.pt      # that network's size and width

``--flip`` times the flip post-processing of sec. IV-B (a batch of the image and its mirror).
Peak memory as in ``bench/train_step.py``; ``load_avg_1m`` records how busy the machine was.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vdepth import train  # noqa: E402
from vdepth.nets import DepthNet  # noqa: E402
from vdepth.training.distributed import select_device  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_step import peak_memory_mb  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=416)
    p.add_argument("--sizes", default=None, help="comma-separated HxW list, e.g. 128x416,256x512 (overrides --height/--width)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--base-channels", type=int, default=32)
    p.add_argument("--checkpoint", default=None, help="time this checkpoint's DepthNet instead")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--flip", action="store_true", help="image + mirrored image in one batch (post-processing)")
    p.add_argument("--channels-last", action="store_true")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (CUDA)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--runs", type=int, default=20)
    args = p.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    device = select_device(args.device)
    if args.checkpoint:
        net, cfg = train.load_depth_net(args.checkpoint)
        base = cfg.model.base_channels
    else:
        torch.manual_seed(0)
        net, base = DepthNet(base_channels=args.base_channels), args.base_channels
    net.to(device).eval()
    if args.channels_last:
        net.to(memory_format=torch.channels_last)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")] if args.sizes \
        else [(args.height, args.width)]
    bf16 = args.bf16 and device.type == "cuda"
    for h, w in sizes:
        img = torch.rand(2 if args.flip else 1, 3, h, w, device=device)
        if args.channels_last:
            img = img.contiguous(memory_format=torch.channels_last)

        def run():
            with torch.inference_mode(), torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
                out = net(img).disp_left[0]
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            return out

        for _ in range(args.warmup):
            run()
        times = []
        for _ in range(args.runs):
            t = time.perf_counter()
            run()
            times.append(1000 * (time.perf_counter() - t))
        mem_key, mem = peak_memory_mb(device)
        print(json.dumps({"bench": "inference", "device": str(device), "height": h, "width": w, "flip": args.flip,
                          "base_channels": base, "params_m": round(sum(p.numel() for p in net.parameters()) / 1e6, 2),
                          "threads": torch.get_num_threads(), "runs": args.runs,
                          "ms_per_image": round(statistics.median(times), 2), "ms_min": round(min(times), 2),
                          mem_key: round(mem, 1), "load_avg_1m": round(os.getloadavg()[0], 2),
                          "torch": torch.__version__}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
