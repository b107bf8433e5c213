"""``vdepth demo`` (``make demo``): the main job, end to end, on a fresh machine.

Stages, each done once (``<out>/state.json`` records what finished, so a rerun after an
interruption does not redo it):

1. **prepare**: the data. Without ``VDEPTH_KITTI_ROOT`` the synthetic world
   (:func:`vdepth.synthetic.make_world`, exact depth and poses); with it, the real KITTI subset
   (checked: the training drives 0001 and 0009 with both cameras, the evaluation drives 0016 and ``sfnd``
   with their scans).
2. **train**: the CPU preset (``configs/kitti_subset_cpu.toml`` or ``configs/synthetic_cpu.toml``)
   within its time budget (``--budget-minutes`` for longer runs), by :func:`vdepth.train.fit`;
   an interrupted run resumes from ``last.pt`` with the budget that is left
   (:func:`vdepth.runs.train_within_budget`). With ``runtime.members`` > 1 (the KITTI preset: 2) that many
   networks of different seeds train side by side, one process each (:func:`vdepth.members.train_members`;
   member 0 in ``<out>/train``, member k in ``<out>/train_member<k>``), and every later stage evaluates
   them as one, their depths averaged (:mod:`vdepth.ensemble`).
3. **evaluate** (sec. IV-B, :mod:`vdepth.demo_eval`): each evaluation drive alone (on the KITTI preset
   0016 and ``sfnd``, never seen by training; the synthetic world's last drive) in metres without any
   scaling (the paper's claim) and median-scaled, beside the constant handed each image's ground-truth
   median, the drive's row oracle and the untrained network; every flip post-processing variant; on
   KITTI also the held-out end of each training drive (LiDAR on 0009, SGBM on 0001), the Eigen test
   frames present here beside the paper's Table 2, and the pose ATE (scale-aligned, unscaled, scale
   ratio) on each drive with ground-truth poses.
4. **figures**: input / predicted depth / ground truth / error map for a few frames, disparity
   samples, loss curves per term of eq. 11 and validation curves from ``train_log.jsonl``.
5. **report**: ``<out>/report.md`` (:mod:`vdepth.demo_report`) and ``<out>/results.json`` (atomic), with
   the command, the hardware, the wall time and the peak resident memory (``resource.getrusage``).

Taught in ``06_evaluation``, which reads the demo's checkpoint and results when they exist.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .demo_eval import EVALUATION_PROTOCOL, evaluate_run
from .demo_report import TARGETS, write_report
from .inference import DEFAULT_POST_PROCESS, POST_PROCESS_MODES
from .members import member_configs, train_members
from .runs import (MEMORY_LIMIT_MB, Interrupted, JobError, StageState, budget_label, choose_data, command_line, config_fingerprint,
                   data_root, eval_device, evaluation_drives, hardware, peak_rss_mb, start_run_folder, training_drive_names,
                   write_json_atomic)

__all__ = ["TARGETS", "run_demo", "prepare_data", "make_figures", "write_report", "add_cli_arguments", "run_cli"]

_NOT_TERMS = {"step", "epoch", "learning_rate", "seconds", "samples_per_s", "nonfinite_steps", "kind"}


def _log(msg: str) -> None:
    print(f"[vdepth demo] {msg}", flush=True)


# --------------------------------------------------------------------------------------------
# Stage 1: data
# --------------------------------------------------------------------------------------------

def prepare_data(cfg, kind: str) -> dict:
    """Write the synthetic world (once) or check the KITTI subset; returns what was found.

    The world is the one :func:`vdepth.train.build_datasets` expects (same drives, frames, size and
    seed), so training reuses it. On the subset every training drive must have a right camera and
    every evaluation drive ground truth (Velodyne scans); the first frame of each is decoded, so an
    unreadable image fails here, naming its path, and not minutes into training.
    """
    from .data import kitti

    root, eval_names = evaluation_drives(cfg)
    if kind == "synthetic":
        from . import synthetic

        d = cfg.data
        # a spawned writer costs a second or two to start: worth it only for worlds that take longer
        big = d.synthetic_frames * d.synthetic_height * d.synthetic_width >= 100_000
        workers = max(1, min(2, os.cpu_count() or 1, d.synthetic_drives)) if big else 1
        t0 = time.time()
        synthetic.make_world(root, n_drives=d.synthetic_drives, n_frames=d.synthetic_frames,
                             height=d.synthetic_height, width=d.synthetic_width, seed=d.synthetic_seed,
                             workers=workers)
        seconds = time.time() - t0
    else:
        seconds = 0.0
    drives = kitti.find_drives(root)
    by_name = {dr.name: dr for dr in drives}
    missing = [n for n in eval_names if n not in by_name]
    if missing:
        raise JobError(f"{root}: evaluation drive(s) {missing} not found; found {sorted(by_name)}")
    no_gt = [n for n in eval_names if not by_name[n].has_gt]
    if no_gt:
        raise JobError(f"{root}: evaluation drive(s) {no_gt} have no ground truth (no velodyne_points, no exact depth)")
    train_names = training_drive_names(cfg)  # with data.synthetic_mix, the world's drives train too
    bad = [n for n in train_names if n not in by_name or not by_name[n].has_right]
    if bad or not train_names:
        raise JobError(f"{root}: training drive(s) {bad or '(none)'} missing or without a right camera (image_03); "
                       f"found {sorted(by_name)}")
    for name in dict.fromkeys(train_names + eval_names):
        dr = by_name[name]
        try:
            kitti.read_image_uint8(kitti.left_path(dr, dr.frames[0]))
        except (OSError, ValueError) as e:
            raise JobError(str(e)) from None
    gt_frames = {n: len(set(by_name[n].velodyne_frames) | set(by_name[n].gt_depth_frames)) for n in eval_names}
    return {"kind": kind, "root": str(root), "train_drives": train_names, "eval_drives": eval_names,
            "train_frames": {n: len(by_name[n].frames) for n in train_names}, "eval_gt_frames": gt_frames,
            "gt_source": "exact depth" if kind == "synthetic" else "Velodyne scans",
            "world_seconds": seconds}


# --------------------------------------------------------------------------------------------
# Stage 3: evaluation
# --------------------------------------------------------------------------------------------

def _evaluate(cfg, checkpoint: str, post_process: str) -> dict:
    """The model on the preset's protocol (:func:`vdepth.demo_eval.evaluate_run`)."""
    return evaluate_run(cfg, checkpoint, post_process)


# --------------------------------------------------------------------------------------------
# Stage 4: figures
# --------------------------------------------------------------------------------------------

def _loss_terms(records: list[dict]) -> list[str]:
    keys = []
    for r in records:
        for k, v in r.items():
            if k not in _NOT_TERMS and k not in keys and isinstance(v, (int, float)) and not isinstance(v, bool):
                keys.append(k)
    # a term that is zero throughout is switched off (e.g. L_reg without the mask): no curve
    return [k for k in keys if any(abs(float(r.get(k, 0.0))) > 0 for r in records)]


def make_figures(cfg, evaluation: dict, train_rec: dict, out: Path, n_examples: int = 3) -> dict:
    """PNG files in ``out``: ``depth_panels.png`` (input / prediction / ground truth / Abs Rel error of
    ``n_examples`` frames spread over the evaluation drive, at the ground truth's resolution),
    ``disparity.png`` (input beside its network disparity, at the network's resolution),
    ``loss_curves.png`` (every non-zero term of eq. 11 per logged step), ``val_curves.png``
    (held-out metrics per validation). Training's own samples stay in ``train/samples/``: they carry no
    colour bar, so the report shows the final disparity of ``disparity.png`` instead."""
    from . import viz
    from .checkpoint import load_depth_net
    from .evaluate import evaluate_drives

    model = evaluation["model"]
    figures: dict[str, str] = {}
    frames = model["frames"]
    idx = np.unique(np.linspace(0, len(frames) - 1, max(1, min(n_examples, len(frames)))).round().astype(int))
    entries = [(frames[i]["drive"], frames[i]["frame"], "l") for i in idx]
    net, _ = load_depth_net(model["checkpoint"])
    net = net.to(eval_device(cfg))
    res = evaluate_drives(net, model["root"], split=entries, height=cfg.data.height, width=cfg.data.width,
                          post_process=model["post_process"], median_scaling=False, keep_examples=len(entries))
    examples = res["examples"]
    titles = [f"{e['drive'].replace('_sync', '')} frame {int(e['frame'])}: Abs Rel {f['metric']['abs_rel']:.3f}"
              for e, f in zip(examples, res["frames"])]
    rows = [dict(image=e["image"], pred_depth=e["depth"], gt_depth=e["gt"]) for e in examples]
    viz.save_figure(viz.plot_depth_panels(rows, titles), out / "depth_panels.png")
    figures["depth_panels"] = "depth_panels.png"

    viz.save_figure(viz.plot_disparity_pairs([dict(image=e["image"], disp=e["disp"]) for e in examples], titles),
                    out / "disparity.png")
    figures["disparity"] = "disparity.png"

    log_path = Path(train_rec["log_path"])
    if log_path.is_file():
        records = viz.read_train_log(log_path)
        train_recs = [r for r in records if r.get("kind") == "train"]
        terms = _loss_terms(train_recs)
        val_recs = [r for r in records if r.get("kind") == "val"]
        val_keys = [k for k in ("abs_rel", "abs_rel_med", "photometric", "photo_temporal", "photo_stereo",
                                "holdout_abs_rel", "holdout_abs_rel_med", "holdout_photo_stereo", "holdout_photo_temporal")
                    if any(k in r for r in val_recs)]
        for name, recs, keys, title in (
                ("loss_curves", train_recs, terms,
                 "training loss per term (unweighted, summed over scales); lr = L_lr of eq. 3"),
                ("val_curves", val_recs, val_keys,
                 "validation (abs_rel: metric; _med: median-scaled; holdout_: end of the training drive)")):
            if recs and keys:
                fig = viz.plot_loss_curves(recs, keys=keys)
                fig.axes[0].set_title(title, fontsize=9)
                viz.save_figure(fig, out / f"{name}.png")
                figures[name] = f"{name}.png"
    return {"figures": figures, "examples": [{"drive": e["drive"], "frame": e["frame"],
                                              "abs_rel_metric": f["metric"]["abs_rel"]}
                                             for e, f in zip(examples, res["frames"])]}


# --------------------------------------------------------------------------------------------
# The whole job
# --------------------------------------------------------------------------------------------

def run_demo(out_dir: str | os.PathLike = "runs/demo", data: str = "auto", config: str | None = None,
             overrides: list[str] | None = None, budget_minutes: float | None = None,
             post_process: str = DEFAULT_POST_PROCESS, checkpoint: str = "last", n_examples: int = 3,
             command: str | None = None, overwrite: bool = False, train_only: bool = False) -> dict:
    """Run (or finish) the demo in ``out_dir``; returns the results written to ``results.json``.

    A rerun resumes; ``overwrite`` deletes the previous run in ``out_dir`` first and starts afresh
    (:func:`vdepth.runs.start_run_folder`, after the arguments and the config are checked).
    ``train_only``: prepare and train, then stop before any evaluation, so that a setting can be judged
    on its training drives' held-out frames before a number of an evaluation drive exists; returns
    ``{"train_only": True, "checkpoints", "steps"}`` and writes no report. A rerun without it evaluates.

    Raises :class:`vdepth.runs.JobError` for bad input (a clear message) and
    :class:`vdepth.runs.Interrupted` when training was stopped by a signal (rerun to resume).
    """
    t_start = time.time()
    if post_process not in POST_PROCESS_MODES:
        raise JobError(f"--post-process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    if checkpoint not in ("last", "best"):
        raise JobError(f"--checkpoint: expected last or best, got {checkpoint!r}")
    if isinstance(n_examples, bool) or not isinstance(n_examples, int) or n_examples < 1:
        raise JobError(f"--examples: expected a number of frames >= 1 for the depth figure, got {n_examples!r}")
    overrides = list(overrides or [])
    out = Path(out_dir)
    kind, config_path = choose_data(data, config)
    cfg = load_config_for(out, config_path, kind, overrides, budget_minutes)
    start_run_folder(out, member_configs(cfg), overwrite)  # a folder of another config fails before anything is written
    out.mkdir(parents=True, exist_ok=True)
    state = StageState(out)
    invocation = {"started": datetime.datetime.now().isoformat(timespec="seconds"), "command": command,
                  "stages_run": []}
    state.data["invocations"].append(invocation)
    stage_seconds = state.data.setdefault("stage_seconds", {})

    def stage(name: str, key, work):
        found = state.get(name, key)
        if found is not None:
            _log(f"{name}: already done, skipped")
            return found
        _log(f"{name} ...")
        t0 = time.time()
        result = work()
        stage_seconds[name] = stage_seconds.get(name, 0.0) + time.time() - t0
        invocation["stages_run"].append(name)
        state.put(name, key, result)
        return state.get(name, key)

    try:
        prep = stage("prepare", {"kind": kind, "root": data_root(cfg), "data": dataclasses.asdict(cfg.data),
                                 "seed": cfg.runtime.seed}, lambda: prepare_data(cfg, kind))
        _log(f"train: {config_path.name}, budget {budget_label(cfg.optim)}, device {eval_device(cfg)} ...")
        if cfg.runtime.members > 1:
            _log(f"train: {cfg.runtime.members} members side by side (seeds {cfg.runtime.seed}.."
                 f"{cfg.runtime.seed + cfg.runtime.members - 1}), evaluated as one (vdepth.ensemble)")
        t0 = time.time()
        member_recs = train_members(cfg)
        train_rec = member_recs[0] if len(member_recs) == 1 else {**member_recs[0], "members": member_recs}
        if not all(r.get("skipped") for r in member_recs):
            stage_seconds["train"] = stage_seconds.get("train", 0.0) + time.time() - t0
            invocation["stages_run"].append("train")
        else:
            _log("train: already done, skipped")
        if len(member_recs) > 1:
            invocation["members_peak_rss_mb"] = [r.get("peak_rss_mb") for r in member_recs]
        ckpts = [r["checkpoints"][checkpoint] for r in member_recs]
        if any(c is None for c in ckpts):
            raise JobError(f"--checkpoint best: the run wrote no best.pt (no validation metric); use --checkpoint last")
        ckpt = ckpts[0] if len(ckpts) == 1 else ckpts
        steps = [r["step"] for r in member_recs]
        if train_only:
            _log("stopped after training (--train-only): nothing evaluated; run again without it to evaluate")
            return {"train_only": True, "checkpoints": [str(c) for c in ckpts], "steps": steps}
        seconds = [r["train_seconds"] for r in member_recs]
        eval_key = {"config": config_fingerprint(cfg), "step": steps[0] if len(steps) == 1 else steps,
                    "protocol": EVALUATION_PROTOCOL, "train_seconds": seconds[0] if len(seconds) == 1 else seconds,
                    "checkpoint": checkpoint, "post_process": post_process}
        evaluation = stage("evaluate", eval_key, lambda: _evaluate(cfg, ckpt, post_process))
        figures = stage("figures", {**eval_key, "n_examples": n_examples},
                        lambda: make_figures(cfg, evaluation, train_rec, out, n_examples))
        mem = peak_rss_mb()
        invocation["peak_rss_mb"] = mem
        invocation["wall_s"] = time.time() - t_start
        peak = {k: max(float((inv.get("peak_rss_mb") or {}).get(k, 0.0)) for inv in state.data["invocations"])
                for k in ("self", "children")}
        # members train at once: their peaks add up, with this process's beside them
        together = max(float((inv.get("peak_rss_mb") or {}).get("self", 0.0))
                       + sum(float(m or 0.0) for m in inv.get("members_peak_rss_mb") or [])
                       for inv in state.data["invocations"])
        if cfg.runtime.members > 1:
            peak["with_members"] = together
        results = {
            "command": command or "vdepth demo", "kind": kind, "config_path": str(config_path), "overrides": overrides,
            "config": dataclasses.asdict(cfg), "data": prep, "train": {k: v for k, v in train_rec.items() if k != "config"},
            "evaluation": evaluation, "figures": figures, "hardware": hardware(str(eval_device(cfg)), member_configs(cfg)[0].runtime.num_threads),
            "wall_time_s": sum(float(inv.get("wall_s", 0.0)) for inv in state.data["invocations"]),
            "invocations": state.data["invocations"], "stage_seconds": dict(stage_seconds),
            "peak_rss_mb": peak, "memory_under_limit": max(peak.values()) < MEMORY_LIMIT_MB,
            "targets": TARGETS.get(kind, []),
        }
        write_json_atomic(results, out / "results.json")
        write_report(out, results)
        _log(f"wrote {out / 'report.md'} and {out / 'results.json'}")
        return results
    finally:
        invocation.setdefault("wall_s", time.time() - t_start)
        invocation.setdefault("peak_rss_mb", peak_rss_mb())
        state.save()


def load_config_for(out: Path, config_path: Path, kind: str, overrides: list[str], budget_minutes: float | None):
    """The demo's config: the preset with ``overrides``, training under ``out/train``, the synthetic
    world under ``out/synthetic_world`` (unless the config names one)."""
    from .runs import load_job_config

    return load_job_config(config_path, kind, overrides, out / "train", budget_minutes,
                           synthetic_dir=out / "synthetic_world")


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth demo``."""
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo); rerun to resume")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the previous run in --out and start afresh (default: a rerun resumes it)")
    parser.add_argument("--budget-minutes", type=float, default=None,
                        help="training budget in minutes (default: the preset's optim.time_budget_s and step cap); "
                             "lifts the preset's optim.max_steps unless --set names one; a larger budget on a "
                             "finished demo continues its training")
    parser.add_argument("--data", choices=["auto", "kitti", "synthetic"], default="auto",
                        help="auto (default): the KITTI subset when VDEPTH_KITTI_ROOT is set, else the synthetic world")
    parser.add_argument("--config", default=None,
                        help="TOML config instead of the CPU preset (configs/kitti_subset_cpu.toml or synthetic_cpu.toml)")
    parser.add_argument("--set", dest="overrides", action="append", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. optim.lr=2e-4 (as in vdepth train)")
    parser.add_argument("--post-process", choices=POST_PROCESS_MODES, default=DEFAULT_POST_PROCESS,
                        help=f"flip post-processing of the headline numbers (default {DEFAULT_POST_PROCESS}; "
                             f"every variant is reported)")
    parser.add_argument("--checkpoint", choices=["last", "best"], default="last",
                        help="evaluate last.pt (default) or best.pt (chosen on the validation metric: on the KITTI "
                             "preset the held-out end of the training drives, never an evaluation drive)")
    parser.add_argument("--examples", type=int, default=3, help="frames shown in the depth figure (>= 1, default 3)")
    parser.add_argument("--train-only", action="store_true",
                        help="prepare and train, then stop before any evaluation (judge the held-out frames of the "
                             "training drives first); the same command without it evaluates and writes the report")


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth demo``: 0 when the report is written, 130 when interrupted (rerun to resume); bad input
    (a :class:`~vdepth.runs.JobError`) is reported by ``vdepth`` as one line and exit status 2."""
    overrides = [o for group in args.overrides for o in group]
    try:
        results = run_demo(args.out, data=args.data, config=args.config, overrides=overrides,
                           budget_minutes=args.budget_minutes, post_process=args.post_process,
                           checkpoint=args.checkpoint, n_examples=args.examples, command=command_line(),
                           overwrite=args.overwrite, train_only=args.train_only)
    except (Interrupted, KeyboardInterrupt) as e:
        print(f"vdepth demo: interrupted ({e or 'KeyboardInterrupt'}); run the same command again to resume",
              file=sys.stderr)
        return 143 if "SIGTERM" in str(e) else 130  # 128 + the signal's number
    if results.get("train_only"):
        print(json.dumps(results))
        return 0
    m = results["evaluation"]["model"]["mean"]
    print(json.dumps({"report": str(Path(args.out) / "report.md"),
                      "abs_rel_metric": m["metric"]["abs_rel"], "abs_rel_median_scaled": m["median_scaled"]["abs_rel"],
                      "abs_rel_constant_gt_median": m["constant_gt_median"]["abs_rel"],
                      "abs_rel_untrained": results["evaluation"]["untrained"]["mean"]["metric"]["abs_rel"],
                      "steps": results["train"]["step"], "wall_time_s": round(results["wall_time_s"], 1),
                      "peak_rss_mb": round(max(results["peak_rss_mb"].values()), 1)}))
    return 0
