"""Where one training step's time goes, by part of the model and loss (torch.profiler); one JSON line per part.

    python bench/profile_step.py --height 128 --width 416 --batch 4 --threads 1
    python bench/profile_step.py ... --config configs/kitti_subset_cpu.toml --markdown   # + a table

The step is ``bench/train_step.py``'s (both networks, ``vdepth.losses.total``, backward, Adam). Parts are
profiler regions opened around the networks' stages (forward hooks) and around the loss helpers
(``vdepth.losses``' module functions, wrapped in this process only); an op belongs to the innermost
region open when it runs. Backward ops are charged to the region of the forward op that created
them (the autograd sequence number links the two). The profiler times ops in wall-clock ms, so on a
busy machine every part grows; ``share`` is the stabler number. ``outside any op`` is the profiled
step's wall time minus the time of every op: the interpreter, dispatch and the profiler's own cost.
Each line: ``{"bench": "profile_step", "part", "forward_ms", "backward_ms", "total_ms", "share"}``, with the
step's CPU ms measured without the profiler (``step_cpu_ms``).
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.autograd.profiler import record_function
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from vdepth import losses, train  # noqa: E402
from train_step import LOSSES, random_batch  # noqa: E402
from vdepth.training.step import forward_nets  # noqa: E402

PREFIX = "part:"
# vdepth.losses helpers -> part name (missing names are skipped: the list outlives refactors)
LOSS_PARTS = {
    "total": "loss: other (mask reg, hints, sums)",
    "stereo_errors": "loss: stereo (eq. 2-3: warps, L_ap, L_lr)",
    "lr_consistency": "loss: stereo (eq. 2-3: warps, L_ap, L_lr)",
    "shift_horizontal": "loss: stereo (eq. 2-3: warps, L_ap, L_lr)",
    "_stereo_terms": "loss: stereo (eq. 2-3: warps, L_ap, L_lr)",
    "inverse_warp": "loss: temporal (eq. 4-7, 9: warps, L_vs)",
    "inverse_warp_sources": "loss: temporal (eq. 4-7, 9: warps, L_vs)",
    "temporal_photometric": "loss: temporal (eq. 4-7, 9: warps, L_vs)",
    "_temporal_errors": "loss: temporal (eq. 4-7, 9: warps, L_vs)",
    "photometric_error": "loss: photometric error (L1 / SSIM mix)",
    "ssim": "loss: SSIM",
    "smoothness": "loss: smoothness (eq. 10)",
    "_resize": "loss: interpolation (resize)",
}


def _region_hooks(module: torch.nn.Module, name: str):
    def pre(_m, _inp):
        rf = record_function(PREFIX + name)
        rf.__enter__()
        stack.append(rf)

    def post(_m, _inp, _out):
        stack.pop().__exit__(None, None, None)

    stack: list = []
    return [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]


def _wrap(fn, name):
    @functools.wraps(fn)
    def wrapped(*a, **k):
        with record_function(PREFIX + name):
            return fn(*a, **k)
    return wrapped


def instrument(depth_net, pose_net):
    """Open a region per network stage and per loss helper; returns an undo function."""
    handles = _region_hooks(depth_net, "DepthNet: decoder, heads, padding")
    for stage in depth_net.enc:
        handles += _region_hooks(stage, "DepthNet: encoder")
    if pose_net is not None:
        handles += _region_hooks(pose_net, "PoseMaskNet: mask decoder")
        for m in [*pose_net.enc, pose_net.pose_pred]:
            handles += _region_hooks(m, "PoseMaskNet: encoder + pose head")
    saved = {}
    for fn_name, part in LOSS_PARTS.items():
        if hasattr(losses, fn_name):
            saved[fn_name] = getattr(losses, fn_name)
            setattr(losses, fn_name, _wrap(saved[fn_name], part))

    def undo():
        for h in handles:
            h.remove()
        for fn_name, fn in saved.items():
            setattr(losses, fn_name, fn)
    return undo


def attribute(prof, step_wall_ms: float) -> dict[str, dict[str, float]]:
    """Per part: forward and backward CPU ms (see the module docstring for the rules)."""
    events = prof.events()
    parts: dict[str, dict[str, float]] = defaultdict(lambda: {"forward_ms": 0.0, "backward_ms": 0.0})
    seq_part: dict[int, str] = {}

    def ancestors(e):
        p = e.cpu_parent
        while p is not None:
            yield p
            p = p.cpu_parent

    def region_of(e):
        return next((p.name[len(PREFIX):] for p in ancestors(e) if p.name.startswith(PREFIX)), None)

    op_ms = 0.0
    for e in events:  # forward (and optimizer) ops: the outermost op under the regions
        if e.name.startswith(PREFIX) or e.name.startswith("autograd::"):
            continue
        part = region_of(e)
        if part is not None and e.sequence_nr is not None and e.sequence_nr >= 0:
            seq_part.setdefault(e.sequence_nr, part)
        if all(p.name.startswith(PREFIX) for p in ancestors(e)):
            ms = e.cpu_time_total / 1000
            op_ms += ms
            parts[part or "other forward ops (zero_grad, sums)"]["forward_ms"] += ms
    for e in events:  # backward: one evaluate_function per autograd node, charged to its forward op's part
        if e.name.startswith("autograd::engine::evaluate_function") and not any(
                p.name.startswith("autograd::engine::evaluate_function") for p in ancestors(e)):
            ms = e.cpu_time_total / 1000
            op_ms += ms
            parts[seq_part.get(e.sequence_nr, "backward: gradient accumulation, other")]["backward_ms"] += ms
    parts["outside any op (Python, dispatch, profiler)"]["forward_ms"] = max(0.0, step_wall_ms - op_ms)
    return parts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=416)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--loss", default="full", choices=sorted(LOSSES))
    p.add_argument("--config", default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--channels-last", action="store_true")
    p.add_argument("--steps", type=int, default=3, help="profiled steps (parts: the median over them)")
    p.add_argument("--markdown", action="store_true", help="also print a markdown table")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    cfg = train.load_config(args.config, [*LOSSES[args.loss], *args.overrides])
    device = torch.device("cpu")
    torch.manual_seed(0)
    depth_net, pose_net = train.build_models(cfg)
    depth_net.train()
    if pose_net is not None:
        pose_net.train()
    cl = args.channels_last or cfg.runtime.channels_last
    if cl:
        depth_net.to(memory_format=torch.channels_last)
        if pose_net is not None:
            pose_net.to(memory_format=torch.channels_last)
    params = list(depth_net.parameters()) + (list(pose_net.parameters()) if pose_net is not None else [])
    opt = train.make_optimizer(params, cfg.optim, device) if hasattr(train, "make_optimizer") else \
        torch.optim.Adam(params, lr=cfg.optim.lr)
    batch = random_batch(args.batch, args.height, args.width, cfg.data.snippet_length - 1, device)

    def step():
        opt.zero_grad(set_to_none=True)
        depth, pose = forward_nets(depth_net, pose_net, batch, False, cl)
        loss = losses.total(batch, depth, pose, cfg.loss)["total"]
        loss.backward()
        with record_function(PREFIX + "optimizer (Adam)"):
            opt.step()

    for _ in range(2):
        step()
    cpu_ms = []
    for _ in range(args.steps):
        c = time.process_time()
        step()
        cpu_ms.append(1000 * (time.process_time() - c))
    step_cpu_ms = statistics.median(cpu_ms)
    undo = instrument(depth_net, pose_net)
    runs = []
    for _ in range(args.steps):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t = time.perf_counter()
            step()
            wall_ms = 1000 * (time.perf_counter() - t)
        runs.append(attribute(prof, wall_ms))
    undo()
    names = sorted({k for r in runs for k in r})
    rows = []
    for n in names:
        f = statistics.median(r.get(n, {}).get("forward_ms", 0.0) for r in runs)
        b = statistics.median(r.get(n, {}).get("backward_ms", 0.0) for r in runs)
        rows.append((n, f, b))
    total_ms = sum(f + b for _, f, b in rows)
    rows.sort(key=lambda r: -(r[1] + r[2]))
    meta = {"height": args.height, "width": args.width, "batch": args.batch, "threads": torch.get_num_threads(),
            "config": args.config, "overrides": args.overrides, "channels_last": cl,
            "step_cpu_ms": round(step_cpu_ms, 1), "load_avg_1m": round(os.getloadavg()[0], 2), "torch": torch.__version__}
    for n, f, b in rows:
        print(json.dumps({"bench": "profile_step", "part": n, "forward_ms": round(f, 1), "backward_ms": round(b, 1),
                          "total_ms": round(f + b, 1), "share": round((f + b) / total_ms, 3), **meta}), flush=True)
    if args.markdown:
        print(f"\n| part | forward ms | backward ms | share |\n|---|---|---|---|")
        for n, f, b in rows:
            print(f"| {n} | {f:.0f} | {b:.0f} | {100 * (f + b) / total_ms:.0f} % |")
        print(f"| **sum (profiled wall ms)** | {sum(f for _, f, _ in rows):.0f} | {sum(b for _, _, b in rows):.0f} | |")
        print(f"\nstep CPU ms without the profiler: {step_cpu_ms:.0f}; load average {meta['load_avg_1m']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
