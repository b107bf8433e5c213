"""``vdepth ablate``: the paper's ablations, each trained and evaluated with one budget and one seed.

Variants (``--variants``, default all four, in this order):

* ``temporal_only``: SfMLearner-style, eq. 7/9 with the explainability mask and no stereo term
  (``loss.use_stereo=false``). Nothing fixes its scale, so it is scored median-scaled; its metric
  number (``z = f b / d`` with the rig's baseline) is reported beside it.
* ``stereo_only``: monodepth-style, eq. 2-3 and smoothness, no temporal term (``loss.use_temporal=false``).
* ``full``: eq. 11, the disparity-consensus method.
* ``full_3of5``: eq. 11 on a seeded 3/5 of the training snippets (``data.train_fraction=0.6``).

The paper claims the full method beats both baselines and stays competitive with 3/5 of the data;
``ablation.md`` states what the runs show, whichever way it comes out. Each variant trains in
``<out>/<variant>/`` and, once evaluated, records ``ablation_result.json`` there: a rerun skips
finished variants and resumes an interrupted one from its ``last.pt`` (:func:`vdepth.runs.train_within_budget`).
On the synthetic world all variants share ``<out>/synthetic_world``. Taught in ``06_evaluation``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from .inference import DEFAULT_POST_PROCESS, POST_PROCESS_MODES
from .runs import (Interrupted, JobError, beats, verdict, choose_data, command_line, config_fingerprint, evaluate_checkpoint, fmt, hardware,
                   peak_rss_mb, eval_device, evaluation_drives, load_job_config, train_within_budget,
                   start_run_folder, write_json_atomic, write_text_atomic)

__all__ = ["Variant", "VARIANTS", "run_ablation", "write_ablation", "add_cli_arguments", "run_cli"]

RESULT_FILE = "ablation_result.json"


@dataclasses.dataclass(frozen=True)
class Variant:
    """One ablation: its config overrides, a description and which evaluation scores it."""

    overrides: tuple[str, ...]  # --set overrides on top of the preset
    description: str            # what it is, for the table
    scored_as: str              # "metric" (no scaling) or "median_scaled" (no metric scale of its own)


VARIANTS: dict[str, Variant] = {
    "temporal_only": Variant(("loss.use_stereo=false",), "temporal only (SfMLearner-style)", "median_scaled"),
    "stereo_only": Variant(("loss.use_temporal=false",), "stereo only (monodepth-style)", "metric"),
    "full": Variant((), "full method (eq. 11)", "metric"),
    "full_3of5": Variant(("data.train_fraction=0.6",), "full method, 3/5 of the training snippets", "metric"),
}


def _log(msg: str) -> None:
    print(f"[vdepth ablate] {msg}", flush=True)


def _run_variant(name: str, cfg, post_process: str) -> dict:
    t0 = time.time()
    rec = train_within_budget(cfg)
    ev = evaluate_checkpoint(cfg, rec["checkpoints"]["last"], post_process)
    v = VARIANTS[name]
    scored = ev["mean"][v.scored_as]
    return {
        "variant": name, "description": v.description, "overrides": list(v.overrides), "scored_as": v.scored_as,
        "abs_rel_metric": ev["mean"]["metric"]["abs_rel"], "abs_rel_median_scaled": ev["mean"]["median_scaled"]["abs_rel"],
        "scored": scored, "metric": ev["mean"]["metric"], "median_scaled": ev["mean"]["median_scaled"],
        "constant_gt_median": ev["mean"]["constant_gt_median"], "median_ratio": ev["median_ratio"],
        "pose_ate": (ev["pose"] or {}).get("mean"), "n_eval_frames": ev["n_frames"], "eval_drives": ev["drives"],
        "status": rec["status"], "steps": rec["step"], "epochs": rec["epoch"], "train_seconds": rec["train_seconds"],
        "eval_seconds": ev["seconds"], "wall_seconds": rec["train_seconds"] + ev["seconds"],
        "train_fraction": cfg.data.train_fraction, "checkpoint": rec["checkpoints"]["last"],
        "this_call_seconds": time.time() - t0,
    }


def _claims(results: dict) -> list[str]:
    """The paper's three claims against what the runs measured (each only when both variants ran)."""
    lines = []
    full = results.get("full")
    if full is None:
        return ["- The full method was not run: no claim can be checked."]
    t, s, f35 = results.get("temporal_only"), results.get("stereo_only"), results.get("full_3of5")
    if t is not None:
        a, b = full["abs_rel_median_scaled"], t["abs_rel_median_scaled"]
        lines.append(f"- Full vs temporal only (both median-scaled, the only fair scale for the temporal baseline): "
                     f"Abs Rel {a:.3f} vs {b:.3f}: the full method {verdict(a, b)} it. "
                     f"Without scaling the temporal baseline scores {t['abs_rel_metric']:.3f}, the full method "
                     f"{full['abs_rel_metric']:.3f}.")
    if s is not None:
        a, b = full["abs_rel_metric"], s["abs_rel_metric"]
        lines.append(f"- Full vs stereo only (metric, no scaling): Abs Rel {a:.3f} vs {b:.3f}: the full method "
                     f"{verdict(a, b)} it.")
    if f35 is not None:
        a, b = full["abs_rel_metric"], f35["abs_rel_metric"]
        rel = (b - a) / a * 100 if a > 0 else float("nan")
        lines.append(f"- Full on 3/5 of the snippets vs all of them (metric): Abs Rel {b:.3f} vs {a:.3f} "
                     f"({rel:+.1f}% relative).")
    const = full["constant_gt_median"]["abs_rel"]
    beaten = [n for n, r in results.items() if beats(r["scored"]["abs_rel"], const)]
    lines.append(f"- Constant-depth predictor handed the GT median: Abs Rel {const:.3f}; beaten by "
                 f"{', '.join(beaten) if beaten else 'no variant'} (each on its own scale).")
    return lines


def write_ablation(out: Path, results: dict, settings: dict) -> str:
    """``ablation.md`` (table, claims, settings), ``ablation.png`` (bar chart) and ``ablation.json``, atomically."""
    from . import viz

    names = [n for n in VARIANTS if n in results]
    heads = ["variant", "scored as", "Abs Rel metric", "Abs Rel median-scaled", "Sq Rel", "RMSE", "a1",
             "steps done", "wall time (min)"]
    has_pose = any(results[n].get("pose_ate") is not None for n in names)
    if has_pose:
        heads.append("pose ATE (m)")
    L = [f"# Ablation on {settings['data_label']}", "",
         f"Each variant trained with the same budget ({settings['budget_label']}) and seed ({settings['seed']}), then "
         f"evaluated on {settings['eval_label']} with flip post-processing `{settings['post_process']}` "
         f"(Garg crop, depth in [1e-3, 80] m).", "", "```", settings["command"], "```", "",
         "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for n in names:
        r = results[n]
        sc = r["scored"]
        row = [f"{n}: {r['description']}", "median-scaled" if r["scored_as"] == "median_scaled" else "metric",
               fmt(r["abs_rel_metric"]), fmt(r["abs_rel_median_scaled"]), fmt(sc["sq_rel"]), fmt(sc["rmse"]),
               fmt(sc["a1"]), str(r["steps"]), fmt(r["wall_seconds"] / 60, 1)]
        if has_pose:
            row.append(fmt(r.get("pose_ate"), 4))
        L.append("| " + " | ".join(row) + " |")
    if names:
        c = results[names[0]]["constant_gt_median"]
        row = ["constant depth = GT median", "(GT median)", "-", fmt(c["abs_rel"]), fmt(c["sq_rel"]), fmt(c["rmse"]),
               fmt(c["a1"]), "-", "-"] + (["-"] if has_pose else [])
        L.append("| " + " | ".join(row) + " |")
    L += ["", "Sq Rel, RMSE and a1 are those of the `scored as` evaluation. Wall time: training (all invocations) "
              "plus evaluation.", "", "## The paper's claims, as measured here", "", *_claims(results), ""]
    missing = [n for n in settings["variants"] if n not in results]
    if missing:
        L += [f"Not run yet: {', '.join(missing)}.", ""]
    if names:
        L += ["![ablation](ablation.png)", ""]
    hw, mem = settings["hardware"], peak_rss_mb()
    L += ["## Run", "", f"- Hardware: {hw['cpu_model']}; {hw['cpu_cores_usable']} usable of {hw['cpu_cores']} cores; "
          f"torch {hw['torch']}; device {hw['device']}" + (f" ({hw['gpu']})" if hw.get("gpu") else "") + ".",
          f"- Config: `{settings['config_path']}`" + (f" with `--set {' '.join(settings['overrides'])}`"
                                                       if settings["overrides"] else ""),
          f"- Peak resident memory of this invocation: {fmt(mem['self'], 0)} MiB "
          f"(largest child {fmt(mem['children'], 0)} MiB).", ""]
    text = "\n".join(L)
    if names:
        fig = viz.plot_metric_bars(
            names, {"Abs Rel metric (no scaling)": [results[n]["abs_rel_metric"] for n in names],
                    "Abs Rel median-scaled": [results[n]["abs_rel_median_scaled"] for n in names]},
            references={"constant = GT median": results[names[0]]["constant_gt_median"]["abs_rel"]},
            title=f"ablation on {settings['data_label']} ({settings['budget_label']} each)")
        viz.save_figure(fig, out / "ablation.png")
    write_json_atomic({"settings": settings, "variants": results, "peak_rss_mb": mem}, out / "ablation.json")
    write_text_atomic(out / "ablation.md", text)
    return text


def run_ablation(out_dir: str | None = None, data: str = "auto", config: str | None = None,
                 overrides: list[str] | None = None, budget_minutes: float | None = None,
                 variants: list[str] | None = None, post_process: str = DEFAULT_POST_PROCESS,
                 command: str | None = None, overwrite: bool = False) -> dict:
    """Train and evaluate ``variants`` (default all) in ``out_dir`` (default ``runs/ablate_<kind>``);
    returns ``{variant: result}`` and writes ``ablation.md``/``.png``/``.json`` after every variant.
    A rerun resumes; ``overwrite`` deletes the previous run first (:func:`vdepth.runs.start_run_folder`)."""
    variants = list(variants or VARIANTS)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise JobError(f"--variants: unknown {unknown}; expected some of {list(VARIANTS)}")
    if post_process not in POST_PROCESS_MODES:
        raise JobError(f"--post-process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    overrides = list(overrides or [])
    kind, config_path = choose_data(data, config)
    out = Path(out_dir or f"runs/ablate_{kind}")
    configs = {n: load_job_config(config_path, kind, overrides + list(VARIANTS[n].overrides), out / n, budget_minutes,
                                  synthetic_dir=out / "synthetic_world") for n in variants}
    first = configs[variants[0]]
    root, eval_names = evaluation_drives(first)
    budget = first.optim.time_budget_s
    settings = {
        "command": command or "vdepth ablate", "kind": kind, "config_path": str(config_path), "overrides": overrides,
        "variants": variants, "post_process": post_process, "seed": first.runtime.seed, "budget_s": budget,
        "budget_label": "no time limit" if budget is None else f"{budget / 60:.1f} min of training",
        "data_label": "the synthetic world" if kind == "synthetic" else "the real KITTI subset",
        "eval_label": f"{', '.join(eval_names)} ({'exact depth' if kind == 'synthetic' else 'Velodyne ground truth'})",
        "hardware": hardware(str(eval_device(first))),
    }
    start_run_folder(out, configs.values(), overwrite)  # after every check; another config fails here
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    for n in variants:  # finished variants first, so the table shows them while the others run
        path = out / n / RESULT_FILE
        if path.is_file():
            saved = json.loads(path.read_text())
            if saved.get("key") == _key(configs[n], post_process):
                results[n] = saved["result"]
    for n in variants:
        if n in results:
            _log(f"{n}: already done (Abs Rel metric {results[n]['abs_rel_metric']:.3f}), skipped")
            continue
        _log(f"{n}: training ({settings['budget_label']}) and evaluating ...")
        results[n] = json.loads(json.dumps(_run_variant(n, configs[n], post_process), default=str))
        write_json_atomic({"key": _key(configs[n], post_process), "result": results[n]}, out / n / RESULT_FILE)
        _log(f"{n}: Abs Rel metric {results[n]['abs_rel_metric']:.3f}, median-scaled "
             f"{results[n]['abs_rel_median_scaled']:.3f} after {results[n]['steps']} steps")
        write_ablation(out, {k: results[k] for k in variants if k in results}, settings)
    write_ablation(out, {k: results[k] for k in variants if k in results}, settings)
    _log(f"wrote {out / 'ablation.md'}, {out / 'ablation.png'} and {out / 'ablation.json'}")
    return results


def _key(cfg, post_process: str) -> dict:
    return json.loads(json.dumps({"config": config_fingerprint(cfg), "budget_s": cfg.optim.time_budget_s,
                                  "post_process": post_process}, default=str))


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth ablate``."""
    parser.add_argument("--config", default=None,
                        help="TOML config of every variant (default: the CPU preset of --data)")
    parser.add_argument("--data", choices=["auto", "kitti", "synthetic"], default="auto",
                        help="auto (default): the KITTI subset when VDEPTH_KITTI_ROOT is set, else the synthetic world")
    parser.add_argument("--budget-minutes", type=float, default=None,
                        help="training budget of EACH variant in minutes (default: the config's optim.time_budget_s)")
    parser.add_argument("--out", default=None, help="output folder (default runs/ablate_<kind>); rerun to resume")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the previous run in --out and start afresh (default: a rerun resumes it)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=None,
                        help=f"variants to run (default all: {' '.join(VARIANTS)})")
    parser.add_argument("--set", dest="overrides", action="append", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override a config field of every variant, e.g. optim.lr=2e-4")
    parser.add_argument("--post-process", choices=POST_PROCESS_MODES, default=DEFAULT_POST_PROCESS,
                        help=f"flip post-processing for the evaluation (default {DEFAULT_POST_PROCESS})")


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth ablate``: 0 when the table is written, 130 when interrupted (rerun to resume); bad input
    (a :class:`~vdepth.runs.JobError`) is reported by ``vdepth`` as one line and exit status 2."""
    overrides = [o for group in args.overrides for o in group]
    try:
        results = run_ablation(args.out, data=args.data, config=args.config, overrides=overrides,
                               budget_minutes=args.budget_minutes, variants=args.variants,
                               post_process=args.post_process, command=command_line(), overwrite=args.overwrite)
    except (Interrupted, KeyboardInterrupt) as e:
        print(f"vdepth ablate: interrupted ({e or 'KeyboardInterrupt'}); run the same command again to resume",
              file=sys.stderr)
        return 143 if "SIGTERM" in str(e) else 130  # 128 + the signal's number
    print(json.dumps({n: {"abs_rel_metric": r["abs_rel_metric"], "abs_rel_median_scaled": r["abs_rel_median_scaled"],
                          "steps": r["steps"]} for n, r in results.items()}))
    return 0
