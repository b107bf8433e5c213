"""``vdepth crossval``: leave one stereo drive out, with one budget and one seed per fold.

Each fold trains on all stereo drives but one (the preset's recipe: stereo and temporal, the last
``data.holdout_frames`` of each training drive held out for validation and ``best.pt``) and scores
``last.pt`` on the drive it left out, and on the extra drives (default: the preset's evaluation drives
without a right camera, ``sfnd``), which no fold trains on. A test drive with LiDAR is scored against it,
beside the constant (each image's LiDAR median) and its row oracle (:mod:`vdepth.per_drive`); a test
drive without (KITTI raw 0001 here) against SGBM's depth of its stereo pairs, which the table says
(a classical reference, not ground truth; no row oracle). Folds mix dates (2011_09_26 and 2011_09_30:
other image sizes and calibrations), which :func:`vdepth.data.snippets.collate_snippets` batches.

Each fold trains in ``<out>/test_<drive>/`` and records ``fold_result.json`` there once scored: a rerun
skips finished folds and resumes an interrupted one from its ``last.pt``. Writes ``crossval.md`` (the
table), ``crossval.png`` (bar chart: the model's metric Abs Rel per test drive, with the row oracle and
the constant as reference marks) and ``crossval.json``.

``--members N`` trains N networks per fold side by side (seeds ``runtime.seed`` to ``+ N - 1``, one process
each, :func:`vdepth.members.train_members`) and scores their ensemble, as ``vdepth demo`` does; by
default a fold is one network, whatever the preset's ``runtime.members``.

``--validate`` rotates the preset's training drives only and scores no other drive: a validation on a
road left out of training that touches no evaluation drive, for choosing settings (docs/results.md).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .atomic import atomic_write_text
from .inference import DEFAULT_POST_PROCESS, POST_PROCESS_MODES
from .runs import (Interrupted, JobError, budget_label, choose_data, command_line, config_fingerprint, data_root,
                   eval_device, evaluation_drives, fmt, hardware, load_job_config, start_run_folder, train_within_budget,
                   verdict, write_json_atomic)

__all__ = ["folds", "run_crossval", "write_crossval", "add_cli_arguments", "run_cli"]

RESULT_FILE = "fold_result.json"


def _log(msg: str) -> None:
    print(f"[vdepth crossval] {msg}", flush=True)


def folds(stereo_drives: list[str]) -> list[tuple[str, list[str]]]:
    """``(test drive, training drives)`` for each stereo drive left out; the test drive is never trained on."""
    if len(stereo_drives) < 2:
        raise JobError(f"crossval: needs at least 2 stereo drives, got {stereo_drives}")
    out = [(t, [d for d in stereo_drives if d != t]) for t in stereo_drives]
    for test, train in out:
        assert test not in train
    return out


def _score_drive(cfg, net, name: str, post_process: str) -> dict:
    """One drive's table: against LiDAR (with the constant and the row oracle) or, without, against SGBM."""
    from .data.kitti import find_drives, get_drive
    from .evaluate import evaluate_drives
    from .per_drive import tables_by_drive
    from .stereo_reference import drive_against_sgbm

    root = data_root(cfg)
    drive = get_drive(find_drives(root), name)
    if drive.has_gt:
        res = evaluate_drives(net.to(eval_device(cfg)), root, drives=[name], height=cfg.data.height,
                              width=cfg.data.width, post_process=post_process, median_scaling="both")
        t = tables_by_drive(res)[drive.name]
        return {"reference": "lidar", "n_frames": t["n_frames"], "mean": t["mean"]}
    if not drive.has_right:
        raise JobError(f"{drive.path}: neither LiDAR nor a right camera: nothing to score it against")
    r = drive_against_sgbm(net.cpu(), drive, drive.frames, cfg.data.height, cfg.data.width, post_process)
    return {"reference": "sgbm", "n_frames": r["n_frames"],
            "mean": {"metric": r["metric"], "median_scaled": r["median_scaled"], "constant_gt_median": r["constant_ref_median"]}}


def _run_fold(cfg, test: str, train: list[str], extra: list[str], post_process: str, members: int | None) -> dict:
    from .checkpoint import checkpoint_label, load_depth_net
    from .members import train_members

    assert test not in train and not set(extra) & set(train)
    t0 = time.time()
    recs = [train_within_budget(cfg)] if members is None else train_members(cfg)
    lasts = [r["checkpoints"]["last"] for r in recs]
    net, _ = load_depth_net(lasts)
    net.eval()
    scores = {n: _score_drive(cfg, net, n, post_process) for n in [test, *extra]}
    rec = recs[0]
    out = {"test_drive": test, "train_drives": train, "extra_drives": extra, "scores": scores,
           "steps": rec["step"], "status": rec["status"], "train_seconds": rec["train_seconds"],
           "checkpoint": checkpoint_label(lasts), "seconds": time.time() - t0}
    if len(recs) > 1:
        out["member_steps"] = [r["step"] for r in recs]
    return out


def write_crossval(out: Path, results: dict, settings: dict) -> str:
    """``crossval.md``, ``crossval.png`` and ``crossval.json`` (atomic); returns the markdown."""
    from . import viz

    title = "Leave-one-training-drive-out validation" if settings.get("validate") else "Leave-one-drive-out"
    n, seed = int(settings.get("members", 1)), settings["seed"]
    who = (f"seed {seed}" if n == 1 else f"{n} networks side by side, seeds {seed}-{seed + n - 1}")
    scored = "`last.pt`" if n == 1 else f"the {n} networks' `last.pt` as one (depths averaged)"
    L = [f"# {title} on {settings['data_label']}", "",
         f"Each fold trains on the other stereo drives ({settings['budget_label']}, {who}, the "
         f"last {settings['holdout_frames']} frames of each training drive held out for validation) and scores "
         f"{scored} on the drive it left out and on {', '.join(settings['extra']) or 'no extra drive'} (never trained "
         f"on); flip post-processing `{settings['post_process']}`, Garg crop, depth in [1e-3, 80] m.", "",
         "```", settings["command"], "```", "",
         "| fold: test drive | trained on | scored on | reference | frames | Abs Rel metric | Abs Rel median-scaled | "
         "d<1.25 metric | constant | row oracle (d<1.25) | verdict | steps |", "|" + "---|" * 12]
    labels, model, const, oracle = [], [], [], []
    for test, r in results.items():
        for name, s in r["scores"].items():
            m, ro = s["mean"], s["mean"].get("row_oracle")
            ref = "LiDAR" if s["reference"] == "lidar" else "SGBM (no LiDAR; not ground truth)"
            base = ro["abs_rel"] if ro else m["constant_gt_median"]["abs_rel"]
            v = f"{verdict(m['metric']['abs_rel'], base)} the {'row oracle' if ro else 'constant'}"
            L.append(f"| {test} | {', '.join(r['train_drives'])} | {name}{' (left out)' if name == test else ''} | {ref} | "
                     f"{s['n_frames']} | {fmt(m['metric']['abs_rel'])} | {fmt(m['median_scaled']['abs_rel'])} | "
                     f"{fmt(m['metric']['a1'])} | {fmt(m['constant_gt_median']['abs_rel'])} | "
                     f"{fmt(ro['abs_rel']) + ' (' + fmt(ro['a1']) + ')' if ro else '-'} | {v} | {r['steps']} |")
            labels.append(f"{name.replace('_sync', '').replace('_drive_', ' ')}\n(fold {test.replace('_sync', '')[-4:]})")
            model.append(m["metric"]["abs_rel"])
            const.append(m["constant_gt_median"]["abs_rel"])
            oracle.append(ro["abs_rel"] if ro else None)
    L += ["", "Constant: each image's median of the reference (LiDAR, or SGBM where marked); row oracle: each image "
          "row's median LiDAR depth over the drive's frames (a drive without LiDAR has none).", "",
          "![crossval](crossval.png)", "",
          f"- Hardware: {settings['hardware']['cpu_model']}; torch {settings['hardware']['torch']} "
          f"(training threads: {settings['hardware']['torch_threads']}).", ""]
    fig = viz.plot_metric_bars(labels, {"model, metric": model, "constant (reference median)": const,
                                        "row oracle": oracle}, ylabel="Abs Rel, metric depth (lower is better)",
                               title="leave-one-drive-out: each bar group one drive of one fold", figsize=(8.0, 3.6))
    fig.axes[0].set_xlabel("scored drive (fold: the drive left out of training)")
    viz.save_figure(fig, out / "crossval.png")
    text = "\n".join(L)
    atomic_write_text(out / "crossval.md", text)
    write_json_atomic({"settings": settings, "folds": results}, out / "crossval.json")
    return text


def run_crossval(out_dir: str | None = None, data: str = "auto", config: str | None = None,
                 overrides: list[str] | None = None, budget_minutes: float | None = None,
                 drives: list[str] | None = None, extra: list[str] | None = None,
                 post_process: str = DEFAULT_POST_PROCESS, command: str | None = None, overwrite: bool = False,
                 validate: bool = False, members: int | None = None) -> dict:
    """Train and score every fold in ``out_dir`` (default ``runs/crossval``); returns ``{test drive: result}``.
    A rerun resumes; ``overwrite`` deletes the previous run first (:func:`vdepth.runs.start_run_folder`).

    ``drives``: the stereo drives to rotate (default: the preset's training drives and its evaluation
    drives with a right camera); ``extra``: drives scored by every fold and never trained on (default:
    the preset's evaluation drives without a right camera). ``validate``: rotate the preset's training drives
    only (``data.train_drives``) and score no extra drive, so that no evaluation drive is trained on,
    scored or chosen by. ``members``: networks per fold, trained side by side and scored as one
    (:mod:`vdepth.members`; default one network, whatever ``runtime.members`` says)."""
    from .data.kitti import find_drives

    if post_process not in POST_PROCESS_MODES:
        raise JobError(f"--post-process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    kind, config_path = choose_data(data, config)
    out = Path(out_dir or "runs/crossval")
    base = load_job_config(config_path, kind, list(overrides or []), out / "base", budget_minutes)
    root, eval_names = evaluation_drives(base)
    if kind == "synthetic" and not Path(root).is_dir():  # crossval rotates the drives of a world that exists
        raise JobError(f"--data synthetic: {root} holds no synthetic world; write one first (vdepth prepare synthetic "
                       f"DIR) and pass --set data.synthetic_dir=DIR, or use --data kitti")
    found = {d.name: d for d in find_drives(root)}
    names = lambda xs: [x.strip("/").split("/")[-1] for x in xs]  # noqa: E731
    if validate:
        if drives is not None or extra:
            raise JobError("--validate rotates the preset's training drives (data.train_drives) and scores no other "
                           f"drive: drop --drives and --extra (got {drives}, {extra})")
        drives, extra = names(base.data.train_drives), []
    if drives is None:
        drives = list(dict.fromkeys(names(base.data.train_drives) + [n for n in eval_names if n in found and found[n].has_right]))
    if extra is None:
        extra = [n for n in eval_names if n in found and not found[n].has_right]
    drives, extra = names(drives), names(extra)
    unknown = [n for n in drives + extra if n not in found]
    if unknown:
        raise JobError(f"{root}: drive(s) {unknown} not found; found {sorted(found)}")
    no_right = [n for n in drives if not found[n].has_right]
    if no_right:
        raise JobError(f"--drives: {no_right} have no right camera (image_03): a fold cannot train on them")
    if set(drives) & set(extra):
        raise JobError(f"--extra: {sorted(set(drives) & set(extra))} are also rotated drives (--drives)")
    if members is not None and int(members) < 1:
        raise JobError(f"--members: expected at least 1 network per fold, got {members}")
    settings = {"command": command or "vdepth crossval", "kind": kind, "config_path": str(config_path),
                "overrides": list(overrides or []), "drives": drives, "extra": extra, "post_process": post_process,
                "validate": bool(validate), "members": int(members or 1),
                "seed": base.runtime.seed, "budget_s": base.optim.time_budget_s, "max_steps": base.optim.max_steps,
                "holdout_frames": base.data.holdout_frames,
                "budget_label": budget_label(base.optim) + " of training per fold",
                "data_label": "the synthetic world" if kind == "synthetic" else "the real KITTI subset",
                "hardware": hardware(str(eval_device(base)), base.runtime.num_threads)}
    fold_cfgs = {}
    for test, train in folds(drives):
        sets = list(overrides or []) + [f"data.train_drives={json.dumps(train)}", f"data.eval_drives={json.dumps([test, *extra])}",
                                        "data.val_drives=[]"] + ([f"runtime.members={int(members)}"] if members else [])
        fold_cfgs[test] = (train, load_job_config(config_path, kind, sets, out / f"test_{test}", budget_minutes))
    start_run_folder(out, [cfg for _, cfg in fold_cfgs.values()], overwrite)  # after every check
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    for test, (train, cfg) in fold_cfgs.items():
        key = json.loads(json.dumps({"config": config_fingerprint(cfg), "budget_s": cfg.optim.time_budget_s,
                                     "max_steps": cfg.optim.max_steps, "post_process": post_process}, default=str))
        path = out / f"test_{test}" / RESULT_FILE
        if path.is_file():
            saved = json.loads(path.read_text())
            if saved.get("key") == key:
                _log(f"fold {test}: already done, skipped")
                results[test] = saved["result"]
                continue
        _log(f"fold {test}: training on {train} ({settings['budget_label']}) and scoring ...")
        results[test] = json.loads(json.dumps(_run_fold(cfg, test, train, extra, post_process, members), default=str))
        write_json_atomic({"key": key, "result": results[test]}, path)
        write_crossval(out, results, settings)
    write_crossval(out, results, settings)
    _log(f"wrote {out / 'crossval.md'}, {out / 'crossval.png'} and {out / 'crossval.json'}")
    return results


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth crossval``."""
    parser.add_argument("--config", default=None, help="TOML config of every fold (default: the CPU preset of --data)")
    parser.add_argument("--data", choices=["auto", "kitti", "synthetic"], default="auto",
                        help="auto (default): the KITTI subset when VDEPTH_KITTI_ROOT is set, else the synthetic world")
    parser.add_argument("--budget-minutes", type=float, default=None,
                        help="training budget of EACH fold in minutes (default: the config's optim.time_budget_s "
                             "and step cap); lifts the config's optim.max_steps unless --set names one")
    parser.add_argument("--out", default=None, help="output folder (default runs/crossval); rerun to resume")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the previous run in --out and start afresh (default: a rerun resumes it)")
    parser.add_argument("--drives", nargs="+", default=None,
                        help="stereo drives to rotate (default: the preset's training drives and its evaluation drives with a right camera)")
    parser.add_argument("--extra", nargs="*", default=None,
                        help="drives every fold scores and none trains on (default: the preset's evaluation drives without a right camera)")
    parser.add_argument("--members", type=int, default=None, metavar="N",
                        help="networks per fold, trained side by side (seeds runtime.seed ..) and scored as one, as "
                             "vdepth demo does (default: one network per fold, whatever runtime.members says)")
    parser.add_argument("--validate", action="store_true",
                        help="rotate the preset's training drives only and score no evaluation drive: a validation "
                             "on a road left out of training, for choosing settings")
    parser.add_argument("--set", dest="overrides", action="append", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override a config field of every fold, e.g. optim.lr=2e-4")
    parser.add_argument("--post-process", choices=POST_PROCESS_MODES, default=DEFAULT_POST_PROCESS,
                        help=f"flip post-processing for the scoring (default {DEFAULT_POST_PROCESS})")


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth crossval``: 0 when the table is written, 130 on SIGINT and 143 on SIGTERM (rerun to resume);
    bad input (a :class:`~vdepth.runs.JobError`) is reported by ``vdepth`` as one line and exit status 2."""
    overrides = [o for group in args.overrides for o in group]
    try:
        results = run_crossval(args.out, data=args.data, config=args.config, overrides=overrides,
                               budget_minutes=args.budget_minutes, drives=args.drives, extra=args.extra,
                               post_process=args.post_process, command=command_line(), overwrite=args.overwrite,
                               validate=args.validate, members=args.members)
    except (Interrupted, KeyboardInterrupt) as e:
        print(f"vdepth crossval: interrupted ({e or 'KeyboardInterrupt'}); run the same command again to resume",
              file=sys.stderr)
        return 143 if "SIGTERM" in str(e) else 130  # 128 + the signal's number, as demo and ablate
    print(json.dumps({t: {n: {"reference": s["reference"], "abs_rel_metric": s["mean"]["metric"]["abs_rel"]}
                          for n, s in r["scores"].items()} for t, r in results.items()}))
    return 0
