"""Milliseconds per image for DepthNet (eval mode, no gradients); one JSON line per size.

    python bench/inference.py --height 128 --width 416 --device cpu
    python bench/inference.py --sizes 128x416,256x512 --base-channels 32 --threads 2
    python bench/inference.py --checkpoint runs/kitti_subset_cpu/best.pt      # that network's size and width
    python bench/inference.py --batch 8 --backend onnxruntime                 # vdepth.export + ONNX Runtime
    python bench/inference.py --optimize --channels-last                      # torch, vdepth.inference_net rewrites
    python bench/inference.py --optimize --jit                                # + TorchScript: traced, frozen, optimize_for_inference

``--batch`` images per call (1: single images; 8: video frames in batches); ``ms_per_image`` divides
by it. ``--backend onnxruntime`` exports the network (``vdepth.export.export_onnx``) per size and runs
it with ``--threads`` intra-op threads; ``max_abs_diff`` is its largest difference to the torch
network's disparity on the timed batch.

``--flip`` times the flip post-processing of sec. IV-B (a batch of the image and its mirror).
Peak memory as in ``bench/train_step.py``; ``load_avg_1m`` records how busy the machine was;
``cpu_ms_per_image`` (process CPU time) moves less with the load than the wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vdepth import train  # noqa: E402
from vdepth.inference_net import inference_copy  # noqa: E402
from vdepth.nets import DepthNet  # noqa: E402
from vdepth.training.distributed import select_device  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_step import peak_memory_mb  # noqa: E402


class _LeftDisparity(torch.nn.Module):
    """``image -> disp_left[0]``: a traceable output (DepthOutput is a dataclass)."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net(image).disp_left[0]


def _jit_disparity(net, example):
    """The network traced at ``example``'s size, frozen and passed through ``optimize_for_inference``."""
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape arithmetic: the size is fixed
        traced = torch.jit.trace(_LeftDisparity(net).eval(), example)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))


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
    p.add_argument("--batch", type=int, default=1, help="images per call")
    p.add_argument("--backend", default="torch", choices=["torch", "onnxruntime"])
    p.add_argument("--optimize", action="store_true", help="torch: run vdepth.inference_net.inference_copy of the network")
    p.add_argument("--jit", action="store_true", help="torch: trace the network per size, torch.jit.freeze it and "
                   "run torch.jit.optimize_for_inference (oneDNN fusions)")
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
    torch_net = inference_copy(net) if args.optimize else net
    if args.channels_last:
        torch_net.to(memory_format=torch.channels_last)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")] if args.sizes \
        else [(args.height, args.width)]
    bf16 = args.bf16 and device.type == "cuda"
    for h, w in sizes:
        n_img = args.batch * (2 if args.flip else 1)
        img = torch.rand(n_img, 3, h, w, device=device, generator=torch.Generator(device).manual_seed(0))
        if args.channels_last:
            img = img.contiguous(memory_format=torch.channels_last)
        extra = {}
        if args.backend == "onnxruntime":
            from vdepth.export import export_onnx
            from vdepth.onnx_backend import OnnxDepthNet
            onnx_path = Path(tempfile.mkdtemp(prefix="vdepth_bench_")) / "depth.onnx"
            export_onnx(net.cpu(), onnx_path, h, w)
            session = OnnxDepthNet(onnx_path, threads=torch.get_num_threads())
            arr = img.cpu().numpy()

            def run():
                return session.disparity(arr)[0]
            with torch.inference_mode():
                ref = net(img).disp_left[0].cpu().numpy()
            extra["max_abs_diff"] = float(abs(run() - ref).max())
        else:
            timed_net = _jit_disparity(torch_net, img) if args.jit else (lambda x: torch_net(x).disp_left[0])

            def run():
                with torch.inference_mode(), torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
                    out = timed_net(img)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                return out
            if args.optimize or args.jit:
                with torch.inference_mode():
                    extra["max_abs_diff"] = float((run() - net(img).disp_left[0]).abs().max())

        for _ in range(args.warmup):
            run()
        times, cpu_times = [], []
        for _ in range(args.runs):
            t, c = time.perf_counter(), time.process_time()
            run()
            times.append(1000 * (time.perf_counter() - t) / args.batch)
            cpu_times.append(1000 * (time.process_time() - c) / args.batch)
        mem_key, mem = peak_memory_mb(device)
        print(json.dumps({"bench": "inference", "device": str(device), "height": h, "width": w, "flip": args.flip,
                          "batch": args.batch, "backend": args.backend, "optimize": args.optimize, "jit": args.jit,
                          "channels_last": args.channels_last, **extra,
                          "base_channels": base, "params_m": round(sum(p.numel() for p in net.parameters()) / 1e6, 2),
                          "threads": torch.get_num_threads(), "runs": args.runs,
                          "ms_per_image": round(statistics.median(times), 2), "ms_min": round(min(times), 2),
                          "cpu_ms_per_image": round(statistics.median(cpu_times), 2), mem_key: round(mem, 1), "load_avg_1m": round(os.getloadavg()[0], 2),
                          "torch": torch.__version__}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
