"""Milliseconds per training step (eq. 11, forward + backward + Adam) on random inputs; one JSON line each.

    python bench/train_step.py --height 128 --width 416 --batch 4 --device cpu
    python bench/train_step.py --height 128 --width 416 --batch 4 --loss temporal   # SfMLearner's losses only
    python bench/train_step.py --height 256 --width 512 --config configs/paper_kitti.toml --device cuda --bf16
    python bench/train_step.py ... --breakdown      # + ms of depth fwd / pose fwd / loss / backward / Adam
    python bench/train_step.py ... --profile        # + the 15 most expensive ops (torch.profiler), one line each
    python bench/train_step.py ... --loss-only      # eq. 11 forward + backward alone, on fixed network outputs

The networks and loss are the ones ``vdepth.train.fit`` runs (``build_models``, ``losses.total``),
configured from ``--config`` and ``--set section.key=value``. Peak memory: ``torch.cuda.max_memory_allocated``
on CUDA, the process's peak resident set (``getrusage``, includes PyTorch itself) on CPU.
``load_avg_1m`` records how busy the machine was (timings on a shared CPU move with it);
``cpu_ms_per_step`` (process CPU time, all threads) moves less with the load than the wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vdepth import train  # noqa: E402
from vdepth.losses import total  # noqa: E402
from vdepth.nets import PoseMaskOutput  # noqa: E402
from vdepth.training.distributed import select_device  # noqa: E402
from vdepth.training.step import forward_nets  # noqa: E402

LOSSES = {"full": [], "temporal": ["loss.use_stereo=false"], "stereo": ["loss.use_temporal=false"],
          "temporal_nomask": ["loss.use_stereo=false", "loss.use_mask=false"]}


def random_batch(batch: int, height: int, width: int, n_src: int, device, seed: int = 0) -> dict:
    """Images in [0, 1] and a KITTI-like camera (fx ~ 0.58 W, fy ~ 1.92 H, baseline 0.54 m)."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1.0]])
    b = {"tgt": torch.rand(batch, 3, height, width, generator=g), "srcs": torch.rand(batch, n_src, 3, height, width, generator=g),
         "right": torch.rand(batch, 3, height, width, generator=g), "K": K.expand(batch, 3, 3).clone(),
         "baseline": torch.full((batch,), 0.54), "focal": torch.full((batch,), 0.58 * width)}
    # a hint (vdepth.data.hints) of 5-45 px with a quarter of holes, read only when loss.hint_weight > 0
    hint_px = 5 + 40 * torch.rand(batch, 1, height, width, generator=g)
    b["hint_disp"] = hint_px * (torch.rand(batch, 1, height, width, generator=g) > 0.25) / width
    b["hint_exact"] = torch.zeros(batch, 1, height, width)
    return {k: v.to(device) for k, v in b.items()}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def peak_memory_mb(device) -> tuple[str, float]:
    if device.type == "cuda":
        return "peak_cuda_allocated_mb", torch.cuda.max_memory_allocated(device) / 2 ** 20
    return "peak_rss_mb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def build_step(cfg, batch_size: int, height: int, width: int, device, bf16: bool = False,
               channels_last: bool = False):
    """``(step, phases)``: ``step(timed)`` runs one training step of ``cfg`` (both networks, eq. 11, backward,
    Adam) on a fixed random batch; with ``timed`` it appends each phase's ms to ``phases``. As ``train.fit``:
    its optimizer (``train.make_optimizer``) and memory format (``runtime.channels_last``, or ``channels_last``)."""
    channels_last = channels_last or cfg.runtime.channels_last
    torch.manual_seed(0)
    depth_net, pose_net = train.build_models(cfg)
    depth_net.to(device).train()
    if pose_net is not None:
        pose_net.to(device).train()
    if channels_last:
        depth_net.to(memory_format=torch.channels_last)
        if pose_net is not None:
            pose_net.to(memory_format=torch.channels_last)
    params = list(depth_net.parameters()) + (list(pose_net.parameters()) if pose_net is not None else [])
    opt = train.make_optimizer(params, cfg.optim, device)
    batch = random_batch(batch_size, height, width, cfg.data.snippet_length - 1, device)
    phases = {"depth_forward": [], "pose_forward": [], "loss": [], "backward": [], "optimizer": []}

    def step(timed: bool):
        marks = [time.perf_counter()]

        def mark():
            if timed:
                _sync(device)
                marks.append(time.perf_counter())

        opt.zero_grad(set_to_none=True)
        depth, _ = forward_nets(depth_net, None, batch, bf16, channels_last)
        mark()
        pose = None
        if pose_net is not None:
            tgt = batch["tgt"].contiguous(memory_format=torch.channels_last) if channels_last else batch["tgt"]
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):  # as vdepth.training.step.forward_nets
                pose = pose_net(tgt, batch["srcs"])
            if bf16:
                pose = PoseMaskOutput(pose.pose.float(), None if pose.masks is None else [m.float() for m in pose.masks])
        mark()
        loss = total(batch, depth, pose, cfg.loss)["total"]
        mark()
        loss.backward()
        mark()
        opt.step()
        mark()
        if timed:
            for name, a, b in zip(phases, marks[:-1], marks[1:]):
                phases[name].append(1000 * (b - a))

    step.params = {"depth_params": sum(p.numel() for p in depth_net.parameters()),
                   "pose_params": sum(p.numel() for p in pose_net.parameters()) if pose_net is not None else 0}
    return step, phases


def loss_only(cfg, args, device) -> int:
    """``--loss-only``: CPU and wall ms of ``total`` forward + backward on fixed network outputs (leaves)."""
    torch.manual_seed(0)
    depth_net, pose_net = train.build_models(cfg)
    batch = random_batch(args.batch, args.height, args.width, cfg.data.snippet_length - 1, device)
    with torch.no_grad():
        d0 = depth_net.to(device)(batch["tgt"])
        p0 = pose_net.to(device)(batch["tgt"], batch["srcs"]) if pose_net is not None else None

    def leaf(x):
        return x.detach().clone().requires_grad_()

    def step():
        depth = train.DepthOutput([leaf(x) for x in d0.disp_left], [leaf(x) for x in d0.disp_right])
        pose = None if p0 is None else train.PoseMaskOutput(leaf(p0.pose), None if p0.masks is None else [leaf(m) for m in p0.masks])
        total(batch, depth, pose, cfg.loss)["total"].backward()
        _sync(device)

    for _ in range(args.warmup):
        step()
    wall, cpu = [], []
    for _ in range(args.steps):
        t, c = time.perf_counter(), time.process_time()
        step()
        wall.append(1000 * (time.perf_counter() - t))
        cpu.append(1000 * (time.process_time() - c))
    print(json.dumps({"bench": "loss_step", "device": str(device), "height": args.height, "width": args.width,
                      "batch": args.batch, "loss": args.loss, "scale_mode": cfg.loss.scale_mode,
                      "ssim_weight": cfg.loss.ssim_weight, "threads": torch.get_num_threads(), "steps": args.steps,
                      "ms_per_step": round(statistics.median(wall), 1), "cpu_ms_per_step": round(statistics.median(cpu), 1),
                      "load_avg_1m": round(os.getloadavg()[0], 2), "torch": torch.__version__}), flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=416)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--loss", default="full", choices=sorted(LOSSES), help="which terms (ablations of vdepth.losses)")
    p.add_argument("--config", default=None, help="TOML preset for model/loss settings (default: Config())")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--base-channels", type=int, default=None, help="model.base_channels (default: the config's)")
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: PyTorch's default)")
    p.add_argument("--encoder", choices=["dispnet", "resnet18", "resnet50"], default=None,
                   help="model.encoder (default: the config's)")
    p.add_argument("--bf16", action="store_true", help="networks under bf16 autocast (CUDA)")
    p.add_argument("--channels-last", action="store_true", help="force channels_last (default: runtime.channels_last)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--breakdown", action="store_true", help="also time each phase (synchronised, slightly slower)")
    p.add_argument("--profile", action="store_true", help="also print the top ops of one step (torch.profiler)")
    p.add_argument("--loss-only", action="store_true",
                   help="time losses.total forward + backward alone, on outputs of the untrained networks")
    args = p.parse_args(argv)

    overrides = [*LOSSES[args.loss], *args.overrides]
    if args.base_channels is not None:
        overrides.append(f"model.base_channels={args.base_channels}")
    if args.encoder is not None:
        overrides.append(f"model.encoder={args.encoder}")
    cfg = train.load_config(args.config, overrides)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = select_device(args.device)
    bf16 = args.bf16 and device.type == "cuda"
    if args.loss_only:
        return loss_only(cfg, args, device)
    step, phases = build_step(cfg, args.batch, args.height, args.width, device, bf16, args.channels_last)

    for _ in range(args.warmup):
        step(False)
    times, cpu_times = [], []
    for _ in range(args.steps):
        _sync(device)
        t, c = time.perf_counter(), time.process_time()
        step(False)
        _sync(device)
        times.append(1000 * (time.perf_counter() - t))
        cpu_times.append(1000 * (time.process_time() - c))
    mem_key, mem = peak_memory_mb(device)
    record = {"bench": "train_step", "device": str(device), "height": args.height, "width": args.width,
              "batch": args.batch, "loss": args.loss, "scale_mode": cfg.loss.scale_mode,
              "base_channels": cfg.model.base_channels, "encoder": cfg.model.encoder, **step.params, "bf16": bf16, "channels_last": args.channels_last or cfg.runtime.channels_last,
              "threads": torch.get_num_threads(), "steps": args.steps,
              "ms_per_step": round(statistics.median(times), 1), "ms_min": round(min(times), 1),
              "ms_mean": round(statistics.mean(times), 1),
              "cpu_ms_per_step": round(statistics.median(cpu_times), 1), mem_key: round(mem, 1),
              "load_avg_1m": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(), "torch": torch.__version__}
    if args.breakdown:
        for _ in range(args.steps):
            step(True)
        record["breakdown_ms"] = {k: round(statistics.median(v), 1) for k, v in phases.items() if v}
    print(json.dumps(record), flush=True)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with profile(activities=acts) as prof:
            step(False)
            _sync(device)
        key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
        events = sorted(prof.key_averages(), key=lambda e: getattr(e, key), reverse=True)[:15]
        for e in events:
            print(json.dumps({"bench": "train_step_profile", "op": e.key, "self_ms": round(getattr(e, key) / 1000, 2),
                              "calls": e.count}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
