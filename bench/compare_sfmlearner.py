"""vdepth beside SfmLearner-Pytorch, measured alternately on one machine; one JSON line per measurement.

    python bench/compare_sfmlearner.py --anchor /path/to/SfmLearner-Pytorch
    python bench/compare_sfmlearner.py --anchor DIR --rounds 7 --tasks train --threads 1
    python bench/compare_sfmlearner.py --anchor DIR --tasks inference --backend onnxruntime

The anchor is a checkout of ClementPinard/SfmLearner-Pytorch: its own ``models.DispNetS``,
``models.PoseExpNet`` and ``loss_functions`` are imported from ``--anchor DIR`` (nothing of it lives in
this repository). Its training step is the one its README trains with (``train.py -b4 -m0.2 -s0.1
--sequence-length 3``, 416 x 128): DispNetS and PoseExpNet with the explainability mask, the
photometric loss over 4 scales with the mask, ``0.2 x`` the explainability loss, ``0.1 x`` the smoothness of
depth, Adam (lr 2e-4, betas 0.9/0.999). vdepth's step is ``bench/train_step.py``'s: both networks,
eq. 11 (``vdepth.losses.total``) with ``--config`` / ``--set``, Adam. Inference: DispNetS against
DepthNet, eval mode, no gradients, ``--infer-batch`` images per call (``--backend onnxruntime`` runs
vdepth's network exported by ``vdepth.export``).

Each measurement runs in a fresh child process (so its ``peak_rss_mb`` is its own), with
``--threads`` intra-op threads; the parent alternates anchor, vdepth, anchor, vdepth, ... for
``--rounds`` rounds of each task, then prints one ``"bench": "compare_sfmlearner"`` summary line per
task: the median over rounds of the vdepth / anchor ratio of wall time (``ratio_median``) and of
process CPU time (``cpu_ratio_median``), with the 1-minute load average before and after.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ANCHOR_NAMES = {  # file of the anchor checkout -> the names the bench imports from it
    "models/__init__.py": ("models", ("DispNetS", "PoseExpNet")),
    "loss_functions.py": ("loss_functions", ("photometric_reconstruction_loss", "explainability_loss", "smooth_loss")),
    "inverse_warp.py": ("inverse_warp", ("inverse_warp",)),
}
# the anchor's README training command: train.py DIR -b4 -m0.2 -s0.1 --sequence-length 3 (416 x 128), Adam 2e-4
ANCHOR_SETTINGS = {"photo_weight": 1.0, "mask_weight": 0.2, "smooth_weight": 0.1, "lr": 2e-4, "betas": (0.9, 0.999),
                   "rotation_mode": "euler", "padding_mode": "zeros", "sequence_length": 3}


class AnchorError(RuntimeError):
    pass


def load_anchor(anchor_dir: str | os.PathLike) -> dict:
    """Import the anchor's modules from ``anchor_dir``; :class:`AnchorError` names what is missing."""
    d = Path(anchor_dir).expanduser().resolve()
    if not d.is_dir():
        raise AnchorError(f"--anchor {anchor_dir}: not a directory (expected a checkout of "
                          "ClementPinard/SfmLearner-Pytorch)")
    for rel in ANCHOR_NAMES:
        if not (d / rel).is_file():
            raise AnchorError(f"--anchor {d}: {rel} not found (expected a checkout of ClementPinard/SfmLearner-Pytorch)")
    sys.path.insert(0, str(d))
    found = {}
    for rel, (module_name, names) in ANCHOR_NAMES.items():
        try:
            module = importlib.import_module(module_name)
        except Exception as e:  # noqa: BLE001 - report any import failure with the file that caused it
            raise AnchorError(f"--anchor {d}: importing {rel} failed: {type(e).__name__}: {e}") from None
        if not str(Path(module.__file__).resolve()).startswith(str(d)):
            raise AnchorError(f"--anchor {d}: '{module_name}' resolved to {module.__file__}, not to {d / rel}")
        for name in names:
            if not hasattr(module, name):
                raise AnchorError(f"--anchor {d}: {rel} has no '{name}'")
            found[name] = getattr(module, name)
    return found


def anchor_commit(anchor_dir) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(anchor_dir), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
    except OSError:
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _intrinsics(batch: int, height: int, width: int):
    import torch
    K = torch.tensor([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1.0]])
    return K.expand(batch, 3, 3).clone()


def anchor_train_step(anchor: dict, batch: int, height: int, width: int):
    """The anchor's training step, built from its own functions (its train.py's loop body)."""
    import torch
    s = ANCHOR_SETTINGS
    torch.manual_seed(0)
    disp_net = anchor["DispNetS"]()
    pose_exp_net = anchor["PoseExpNet"](nb_ref_imgs=s["sequence_length"] - 1, output_exp=s["mask_weight"] > 0)
    disp_net.init_weights()
    pose_exp_net.init_weights()
    disp_net.train()
    pose_exp_net.train()
    opt = torch.optim.Adam([{"params": disp_net.parameters(), "lr": s["lr"]},
                            {"params": pose_exp_net.parameters(), "lr": s["lr"]}], betas=s["betas"], weight_decay=0)
    g = torch.Generator().manual_seed(0)
    tgt = 2 * torch.rand(batch, 3, height, width, generator=g) - 1  # its images are normalised to [-1, 1]
    refs = [2 * torch.rand(batch, 3, height, width, generator=g) - 1 for _ in range(s["sequence_length"] - 1)]
    K = _intrinsics(batch, height, width)

    def step():
        disparities = disp_net(tgt)
        depth = [1 / disp for disp in disparities]
        mask, pose = pose_exp_net(tgt, refs)
        loss_1 = anchor["photometric_reconstruction_loss"](tgt, refs, K, depth, mask, pose,
                                                           s["rotation_mode"], s["padding_mode"])[0]
        loss_2 = anchor["explainability_loss"](mask) if s["mask_weight"] > 0 else 0
        loss_3 = anchor["smooth_loss"](depth)
        loss = s["photo_weight"] * loss_1 + s["mask_weight"] * loss_2 + s["smooth_weight"] * loss_3
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def vdepth_train_step(args, batch: int, height: int, width: int):
    import torch
    sys.path.insert(0, str(ROOT / "bench"))
    sys.path.insert(0, str(ROOT))
    from train_step import build_step
    from vdepth import train
    cfg = train.load_config(args.config, args.overrides)
    step, _ = build_step(cfg, batch, height, width, torch.device("cpu"), channels_last=args.channels_last)
    return lambda: step(False)


def anchor_inference(anchor: dict, batch: int, height: int, width: int):
    import torch
    torch.manual_seed(0)
    net = anchor["DispNetS"]()
    net.init_weights()
    net.eval()
    img = 2 * torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(0)) - 1

    def run():
        with torch.inference_mode():
            net(img)
    return run


def vdepth_inference(args, batch: int, height: int, width: int):
    import torch
    sys.path.insert(0, str(ROOT))
    from vdepth import train
    cfg = train.load_config(args.config, args.overrides)
    torch.manual_seed(0)
    net, _ = train.build_models(cfg)
    net.eval()
    img = torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(0))
    if args.backend == "onnxruntime":
        from vdepth import export, onnx_backend
        path = Path(tempfile.mkdtemp(prefix="vdepth_bench_")) / "depth.onnx"
        export.export_onnx(net, path, height, width)
        session = onnx_backend.OnnxDepthNet(path, threads=args.threads)
        arr = img.numpy()
        return lambda: session.disparity(arr)
    if args.channels_last:
        net.to(memory_format=torch.channels_last)
        img = img.contiguous(memory_format=torch.channels_last)

    def run():
        with torch.inference_mode():
            net(img)
    return run


def child(args) -> int:
    """One measurement in this process: build, warm up, time, print one JSON line."""
    import torch
    torch.set_num_threads(args.threads)
    anchor = load_anchor(args.anchor) if args.child == "anchor" else None
    h, w = args.height, args.width
    if args.task == "train":
        fn = anchor_train_step(anchor, args.batch, h, w) if anchor else vdepth_train_step(args, args.batch, h, w)
        per, n_warm, n_runs = 1, args.warmup, args.steps
    else:
        fn = anchor_inference(anchor, args.infer_batch, h, w) if anchor else vdepth_inference(args, args.infer_batch, h, w)
        per, n_warm, n_runs = args.infer_batch, 3, args.runs
    for _ in range(n_warm):
        fn()
    wall, cpu = [], []
    for _ in range(n_runs):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(1000 * (time.perf_counter() - t) / per)
        cpu.append(1000 * (time.process_time() - c) / per)
    unit = "ms_per_step" if args.task == "train" else "ms_per_image"
    rec = {"side": args.child, "task": args.task, unit: round(statistics.median(wall), 2),
           "ms_min": round(min(wall), 2), "cpu_" + unit: round(statistics.median(cpu), 2),
           "peak_rss_mb": round(_peak_rss_mb(), 1), "threads": torch.get_num_threads(),
           "load_avg_1m": round(os.getloadavg()[0], 2)}
    if args.child == "vdepth" and args.task == "inference":
        rec["backend"] = args.backend
    print(json.dumps(rec), flush=True)
    return 0


def _child_argv(args, side: str, task: str) -> list[str]:
    argv = [sys.executable, str(Path(__file__).resolve()), "--child", side, "--task", task, "--anchor", str(args.anchor),
            "--height", str(args.height), "--width", str(args.width), "--batch", str(args.batch),
            "--infer-batch", str(args.infer_batch), "--threads", str(args.threads), "--warmup", str(args.warmup),
            "--steps", str(args.steps), "--runs", str(args.runs), "--backend", args.backend]
    if args.config:
        argv += ["--config", args.config]
    for o in args.overrides:
        argv += ["--set", o]
    if args.channels_last:
        argv.append("--channels-last")
    return argv


def parent(args) -> int:
    try:
        load_anchor(args.anchor)  # fail here, before any child, when DIR is not the anchor
    except AnchorError as e:
        print(f"compare_sfmlearner: {e}", file=sys.stderr)
        return 2
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    common = {"height": args.height, "width": args.width, "threads": args.threads, "cpu": cpu_model(),
              "cpu_count": os.cpu_count(), "anchor_commit": anchor_commit(args.anchor)}
    import torch
    common["torch"] = torch.__version__
    for task in tasks:
        load_start = os.getloadavg()[0]
        results = {"anchor": [], "vdepth": []}
        for r in range(args.rounds):
            for side in ("anchor", "vdepth"):
                out = subprocess.run(_child_argv(args, side, task), capture_output=True, text=True, env=env)
                if out.returncode != 0:
                    print(f"compare_sfmlearner: the {side} {task} child failed:\n{out.stderr[-3000:]}", file=sys.stderr)
                    return 1
                rec = json.loads(out.stdout.strip().splitlines()[-1])
                rec = {"bench": "compare_sfmlearner_run", "round": r, **rec,
                       "batch": args.batch if task == "train" else args.infer_batch, **common}
                print(json.dumps(rec), flush=True)
                results[side].append(rec)
        unit = "ms_per_step" if task == "train" else "ms_per_image"
        ratios = [v[unit] / a[unit] for a, v in zip(results["anchor"], results["vdepth"])]
        cpu_ratios = [v["cpu_" + unit] / a["cpu_" + unit] for a, v in zip(results["anchor"], results["vdepth"])]
        summary = {"bench": "compare_sfmlearner", "task": task, "rounds": args.rounds,
                   "batch": args.batch if task == "train" else args.infer_batch,
                   "ratio_median": round(statistics.median(ratios), 3),
                   "cpu_ratio_median": round(statistics.median(cpu_ratios), 3),
                   "ratios": [round(x, 3) for x in ratios],
                   f"anchor_{unit}_median": round(statistics.median(a[unit] for a in results["anchor"]), 1),
                   f"vdepth_{unit}_median": round(statistics.median(v[unit] for v in results["vdepth"]), 1),
                   "anchor_peak_rss_mb": max(a["peak_rss_mb"] for a in results["anchor"]),
                   "vdepth_peak_rss_mb": max(v["peak_rss_mb"] for v in results["vdepth"]),
                   "load_avg_1m_start": round(load_start, 2), "load_avg_1m_end": round(os.getloadavg()[0], 2),
                   "config": args.config, "overrides": args.overrides, "channels_last": args.channels_last, **common}
        if task == "inference":
            summary["backend"] = args.backend
        print(json.dumps(summary), flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--anchor", required=True, help="a checkout of ClementPinard/SfmLearner-Pytorch")
    p.add_argument("--tasks", default="train,inference", help="comma-separated: train, inference")
    p.add_argument("--rounds", type=int, default=5, help="anchor/vdepth pairs per task")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=416)
    p.add_argument("--batch", type=int, default=4, help="training batch (the anchor's README: 4)")
    p.add_argument("--infer-batch", type=int, default=1, help="images per inference call")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads of each side")
    p.add_argument("--warmup", type=int, default=2, help="untimed training steps per child")
    p.add_argument("--steps", type=int, default=3, help="timed training steps per child (median)")
    p.add_argument("--runs", type=int, default=10, help="timed inference calls per child (median)")
    p.add_argument("--config", default=None, help="vdepth TOML preset (default: Config(), the full loss)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--channels-last", action="store_true", help="vdepth's networks in channels_last")
    p.add_argument("--backend", default="torch", choices=["torch", "onnxruntime"], help="vdepth's inference backend")
    p.add_argument("--child", choices=["anchor", "vdepth"], help=argparse.SUPPRESS)
    p.add_argument("--task", choices=["train", "inference"], help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    bad = [t for t in args.tasks.split(",") if t.strip() and t.strip() not in ("train", "inference")]
    if bad:
        p.error(f"--tasks: expected 'train' and/or 'inference', got {bad}")
    if args.child:
        try:
            return child(args)
        except AnchorError as e:
            print(f"compare_sfmlearner: {e}", file=sys.stderr)
            return 2
    return parent(args)


if __name__ == "__main__":
    raise SystemExit(main())
