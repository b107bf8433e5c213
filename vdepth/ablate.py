"""``vdepth ablate``: the paper's ablations, each trained and evaluated with one budget and one seed,
compared at equal wall clock and at equal steps.

Variants (``--variants``, default the paper's four, in this order):

* ``temporal_only``: SfMLearner-style, eq. 7/9 with the explainability mask and no stereo term
  (``loss.use_stereo=false``). Nothing fixes its scale, so it is scored median-scaled; its metric
  number (``z = f b / d`` with the rig's baseline) is reported beside it.
* ``stereo_only``: monodepth-style, eq. 2-3 and smoothness, no temporal term (``loss.use_temporal=false``).
* ``full``: eq. 11, the disparity-consensus method.
* ``full_3of5``: eq. 11 on a seeded 3/5 of the training snippets (``data.train_fraction=0.6``).
* ``resnet18``, ``resnet50`` (on request): eq. 11 with the paper's ResNet encoders (``model.encoder``),
  compared with ``full`` (DispNetS).

The paper claims the full method beats both baselines and stays competitive with 3/5 of the data, and
finds "no significant improvement" from the ResNet encoders; ``ablation.md`` states what the runs show,
whichever way it comes out, for each evaluation drive on its own (beside the drive's constant and row
oracle), pooled only as an extra line.

**Equal wall clock and equal steps.** Every variant trains for the same budget (``--budget-minutes``),
with no step cap (a preset's ``optim.max_steps`` is lifted unless ``--set`` names one), so cheaper
variants take more steps; each keeps a weights-only snapshot every ``--snapshot-every``
steps (``runtime.snapshot_every``). Each comparison (the paper's four; DispNetS against the ResNets) is
then scored again at the largest snapshot step every one of its variants reached, or at the step
``--equal-steps N`` names (the same count across seeds or machines): equal steps.

Each variant trains in ``<out>/<variant>/`` and, once evaluated, records ``ablation_result.json`` there:
a rerun skips finished variants and resumes an interrupted one from its ``last.pt``
(:func:`vdepth.runs.train_within_budget`). On the synthetic world all variants share
``<out>/synthetic_world``. Taught in ``06_evaluation``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from .atomic import atomic_write_text
from .inference import DEFAULT_POST_PROCESS, POST_PROCESS_MODES
from .runs import (Interrupted, JobError, beats, verdict, choose_data, command_line, config_fingerprint, evaluate_checkpoint, fmt, hardware,
                   peak_rss_mb, eval_device, evaluation_drives, load_job_config, train_within_budget,
                   start_run_folder, write_json_atomic)

__all__ = ["Variant", "VARIANTS", "DEFAULT_VARIANTS", "COMPARISONS", "run_ablation", "write_ablation",
           "add_cli_arguments", "run_cli"]

RESULT_FILE = "ablation_result.json"
DEFAULT_SNAPSHOT_EVERY = 25  # steps between the snapshots the equal-step comparison picks from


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
    "resnet18": Variant(("model.encoder=resnet18",), "full method, ResNet-18 encoder", "metric"),
    "resnet50": Variant(("model.encoder=resnet50",), "full method, ResNet-50 encoder", "metric"),
}
DEFAULT_VARIANTS = ("temporal_only", "stereo_only", "full", "full_3of5")
# the comparisons scored at equal steps: each at the largest snapshot step all its variants reached
COMPARISONS = {"the paper's ablations": DEFAULT_VARIANTS, "encoders": ("full", "resnet18", "resnet50")}


def _log(msg: str) -> None:
    print(f"[vdepth ablate] {msg}", flush=True)


def _scores(name: str, cfg, checkpoint, post_process: str) -> dict:
    """The evaluation of one variant's ``checkpoint``: pooled numbers and ``by_drive`` (each drive's own)."""
    ev = evaluate_checkpoint(cfg, checkpoint, post_process)
    v = VARIANTS[name]
    by_drive = {d: {"n_frames": t["n_frames"], "frames": t["frames"], "median_ratio": t.get("median_ratio"),
                    **{k: t["mean"].get(k) for k in ("metric", "median_scaled", "constant_gt_median", "row_oracle")}}
                for d, t in ev["by_drive"].items()}
    return {
        "variant": name, "description": v.description, "overrides": list(v.overrides), "scored_as": v.scored_as,
        "abs_rel_metric": ev["mean"]["metric"]["abs_rel"], "abs_rel_median_scaled": ev["mean"]["median_scaled"]["abs_rel"],
        "scored": ev["mean"][v.scored_as], "metric": ev["mean"]["metric"], "median_scaled": ev["mean"]["median_scaled"],
        "constant_gt_median": ev["mean"]["constant_gt_median"], "median_ratio": ev["median_ratio"],
        "by_drive": by_drive, "pose_ate": (ev["pose"] or {}).get("mean"), "n_eval_frames": ev["n_frames"],
        "eval_drives": ev["drives"], "eval_seconds": ev["seconds"], "checkpoint": str(checkpoint),
    }


def _run_variant(name: str, cfg, post_process: str) -> dict:
    t0 = time.time()
    rec = train_within_budget(cfg)
    res = _scores(name, cfg, rec["checkpoints"]["last"], post_process)
    res.update({"status": rec["status"], "steps": rec["step"], "epochs": rec["epoch"],
                "train_seconds": rec["train_seconds"], "wall_seconds": rec["train_seconds"] + res["eval_seconds"],
                "train_fraction": cfg.data.train_fraction, "this_call_seconds": time.time() - t0})
    return res


def _on_drive(r: dict, drive: str) -> dict:
    """``r`` (a variant's result) with the pooled numbers replaced by those of ``drive`` alone."""
    d = r["by_drive"][drive]
    return {**r, "abs_rel_metric": d["metric"]["abs_rel"], "abs_rel_median_scaled": d["median_scaled"]["abs_rel"],
            "metric": d["metric"], "median_scaled": d["median_scaled"], "scored": d[r["scored_as"]],
            "constant_gt_median": d["constant_gt_median"], "row_oracle": d.get("row_oracle"),
            "median_ratio": d.get("median_ratio"), "n_eval_frames": d["n_frames"]}


def _claims(results: dict) -> list[str]:
    """The paper's claims against what the runs measured (each only when both variants ran), for one
    evaluation (one drive, or all pooled): ``{variant: result}``."""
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
    for enc in ("resnet18", "resnet50"):
        if results.get(enc) is not None:
            a, b = results[enc]["abs_rel_metric"], full["abs_rel_metric"]
            lines.append(f"- {VARIANTS[enc].description.split(', ')[1]} vs DispNetS (metric): Abs Rel {a:.3f} vs "
                         f"{b:.3f}: the ResNet {verdict(a, b)} DispNetS.")
    const = full["constant_gt_median"]["abs_rel"]
    beaten = [n for n, r in results.items() if beats(r["scored"]["abs_rel"], const)]
    lines.append(f"- Constant-depth predictor handed the GT median: Abs Rel {const:.3f}; beaten by "
                 f"{', '.join(beaten) if beaten else 'no variant'} (each on its own scale).")
    if full.get("row_oracle") is not None:
        oracle = full["row_oracle"]["abs_rel"]
        below = [n for n, r in results.items() if beats(r["scored"]["abs_rel"], oracle)]
        lines.append(f"- Row oracle of the drive (each row's median ground truth): Abs Rel {oracle:.3f}; beaten by "
                     f"{', '.join(below) if below else 'no variant'}.")
    return lines


HEADS = ["variant", "scored as", "Abs Rel metric", "Abs Rel median-scaled", "Sq Rel", "RMSE", "a1",
         "steps done", "wall time (min)"]


def _table(results: dict, names: list[str], with_pose: bool) -> list[str]:
    """One markdown table: a row per variant, then the constant (and the row oracle, when known)."""
    heads = HEADS + (["pose ATE (m)"] if with_pose else [])
    L = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for n in names:
        r = results[n]
        sc = r["scored"]
        row = [f"{n}: {r['description']}", "median-scaled" if r["scored_as"] == "median_scaled" else "metric",
               fmt(r["abs_rel_metric"]), fmt(r["abs_rel_median_scaled"]), fmt(sc["sq_rel"]), fmt(sc["rmse"]),
               fmt(sc["a1"]), str(r["steps"]), fmt(r["wall_seconds"] / 60, 1)]
        L.append("| " + " | ".join(row + ([fmt(r.get("pose_ate"), 4)] if with_pose else [])) + " |")
    first = results[names[0]]
    for label, base in (("constant depth = GT median", first["constant_gt_median"]),
                        ("row oracle (each row's median GT)", first.get("row_oracle"))):
        if base is not None:
            row = [label, "(GT)", "-", fmt(base["abs_rel"]), fmt(base["sq_rel"]), fmt(base["rmse"]), fmt(base["a1"]),
                   "-", "-"]
            L.append("| " + " | ".join(row + (["-"] if with_pose else [])) + " |")
    return L


def _by_drive(results: dict, names: list[str]) -> dict[str, dict]:
    drives = list(results[names[0]].get("by_drive", {})) if names else []
    return {d: {n: _on_drive(results[n], d) for n in names} for d in drives}


def write_ablation(out: Path, results: dict, settings: dict, at_steps: dict | None = None) -> str:
    """``ablation.md`` (per-drive tables at equal wall clock and at equal steps, the claims, the pooled
    table, settings), ``ablation.png`` (bar chart) and ``ablation.json``, atomically."""
    from . import viz

    at_steps = at_steps or {}
    names = [n for n in VARIANTS if n in results]
    has_pose = any(results[n].get("pose_ate") is not None for n in names)
    L = [f"# Ablation on {settings['data_label']}", "",
         f"Each variant trained with the same budget ({settings['budget_label']}) and seed ({settings['seed']}), then "
         f"evaluated on {settings['eval_label']} with flip post-processing `{settings['post_process']}` "
         f"(Garg crop, depth in [1e-3, 80] m), each drive on its own. The `scored as` column says which "
         f"Abs Rel is the variant's own (the temporal-only baseline has no metric scale); Sq Rel, RMSE and a1 "
         f"are those of that evaluation. Wall time: training (all invocations) plus evaluation.", "",
         "```", settings["command"], "```", ""]
    per_drive = _by_drive(results, names)
    if names:
        L += [f"## At equal wall clock: {settings['budget_label']} each", ""]
        for d, view in per_drive.items():
            L += [f"### {d} ({view[names[0]]['n_eval_frames']} frames)", "", *_table(view, names, has_pose), ""]
    for label, group in at_steps.items():
        members = [n for n in VARIANTS if n in group["results"]]
        steps = f"{group['steps']} step{'' if group['steps'] == 1 else 's'}"
        L += [f"## At equal steps: {label}, {steps} each", "",
              "The snapshot of that step of every variant (wall time: the training seconds it took to get there).", ""]
        for d, view in _by_drive(group["results"], members).items():
            L += [f"### {d}", "", *_table(view, members, False), ""]
    L += ["## The paper's claims, as measured here", ""]
    for d, view in per_drive.items():
        L += [f"### {d}", "", f"At equal wall clock ({settings['budget_label']}):", "", *_claims(view), ""]
        for label, group in at_steps.items():
            sub = _by_drive(group["results"], [n for n in VARIANTS if n in group["results"]]).get(d)
            if sub:
                L += [f"At equal steps ({label}, {group['steps']} steps):", "", *_claims(sub), ""]
    if not names:
        L += [*_claims({}), ""]
    missing = [n for n in settings["variants"] if n not in results]
    if missing:
        L += [f"Not run yet: {', '.join(missing)}.", ""]
    if names:
        L += ["## All evaluation frames pooled", "",
              "An extra line, not the headline: it weighs the drives by their frame counts.", "",
              *_table(results, names, has_pose), "", "![ablation](ablation.png)", ""]
    hw, mem = settings["hardware"], peak_rss_mb()
    L += ["## Run", "", f"- Hardware: {hw['cpu_model']}; {hw['cpu_cores_usable']} usable of {hw['cpu_cores']} cores; "
          f"torch {hw['torch']}; device {hw['device']}" + (f" ({hw['gpu']})" if hw.get("gpu") else "") + ".",
          f"- Config: `{settings['config_path']}`" + (f" with `--set {' '.join(settings['overrides'])}`"
                                                       if settings["overrides"] else ""),
          f"- Peak resident memory of this invocation: {fmt(mem['self'], 0)} MiB "
          f"(largest child {fmt(mem['children'], 0)} MiB).", ""]
    text = "\n".join(L)
    if names:
        series = {f"{d}: Abs Rel (scored)": [view[n]["scored"]["abs_rel"] for n in names] for d, view in per_drive.items()}
        refs = {f"{d}: row oracle": view[names[0]]["row_oracle"]["abs_rel"] for d, view in per_drive.items()
                if view[names[0]].get("row_oracle") is not None}
        fig = viz.plot_metric_bars(names, series or {"Abs Rel (scored)": [results[n]["scored"]["abs_rel"] for n in names]},
                                   references=refs, title=f"ablation on {settings['data_label']} "
                                   f"({settings['budget_label']} each)", figsize=(10.0, 4.0))
        viz.save_figure(fig, out / "ablation.png")
    write_json_atomic({"settings": settings, "variants": results, "at_equal_steps": at_steps, "peak_rss_mb": mem},
                      out / "ablation.json")
    atomic_write_text(out / "ablation.md", text)
    return text


def _at_equal_steps(out: Path, configs: dict, results: dict, post_process: str,
                    equal_steps: int | None = None) -> dict:
    """``{comparison: {"steps", "results": {variant: scores}}}``: each comparison of :data:`COMPARISONS`
    with two or more finished variants, scored on the snapshots of the largest step all of them reached
    (a multiple of ``runtime.snapshot_every``; none when it is 0), or of step ``equal_steps`` when given
    (every variant must have reached it). Cached in ``<variant>/at_step_N.json``."""
    from .checkpoint import load_checkpoint, snapshot_path

    found = {}
    for label, members in COMPARISONS.items():
        ran = [n for n in members if n in results]
        every = configs[ran[0]].runtime.snapshot_every if ran else 0
        if len(ran) < 2 or not every:
            continue
        steps = min(int(results[n]["steps"]) for n in ran) // every * every
        if equal_steps is not None:
            short = {n: int(results[n]["steps"]) for n in ran if int(results[n]["steps"]) < equal_steps}
            if short:
                raise JobError(f"--equal-steps {equal_steps}: " + ", ".join(f"{n} reached only {k} steps"
                                                                           for n, k in short.items())
                               + f" (at most {steps} for {label})")
            steps = equal_steps
        if steps == 0:
            continue
        group = {}
        for n in ran:
            cache, key = out / n / f"at_step_{steps:07d}.json", _key(configs[n], post_process)
            if cache.is_file() and json.loads(cache.read_text()).get("key") == key:
                group[n] = json.loads(cache.read_text())["result"]
                continue
            path = snapshot_path(out / n, steps)
            if not path.is_file():
                raise JobError(f"{path}: no snapshot of step {steps} (runtime.snapshot_every={every}); "
                               f"rerun the variant in a fresh --out to score it at equal steps")
            _log(f"{n}: scoring its step-{steps} snapshot ({label} at equal steps) ...")
            seconds = float(load_checkpoint(path).get("elapsed_s", 0.0))
            r = _scores(n, configs[n], path, post_process)
            r.update({"steps": steps, "train_seconds": seconds, "wall_seconds": seconds})
            group[n] = json.loads(json.dumps(r, default=str))
            write_json_atomic({"key": key, "result": group[n]}, cache)
        found[label] = {"steps": steps, "results": group}
    return found


def run_ablation(out_dir: str | None = None, data: str = "auto", config: str | None = None,
                 overrides: list[str] | None = None, budget_minutes: float | None = None,
                 variants: list[str] | None = None, post_process: str = DEFAULT_POST_PROCESS,
                 command: str | None = None, snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
                 overwrite: bool = False, equal_steps: int | None = None) -> dict:
    """Train and evaluate ``variants`` (default :data:`DEFAULT_VARIANTS`) in ``out_dir`` (default
    ``runs/ablate_<kind>``), then score each comparison at equal steps (``snapshot_every`` > 0: the largest
    snapshot step all its variants reached, or ``equal_steps``, a multiple of ``snapshot_every``); returns
    ``{variant: result}`` and writes ``ablation.md``/``.png``/``.json`` after every variant.
    A rerun resumes; ``overwrite`` deletes the previous run first (:func:`vdepth.runs.start_run_folder`)."""
    variants = list(variants or DEFAULT_VARIANTS)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise JobError(f"--variants: unknown {unknown}; expected some of {list(VARIANTS)}")
    if post_process not in POST_PROCESS_MODES:
        raise JobError(f"--post-process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    if not isinstance(snapshot_every, int) or snapshot_every < 0:
        raise JobError(f"--snapshot-every: expected a step count >= 0 (0 = no equal-step comparison), got {snapshot_every!r}")
    if equal_steps is not None and (not isinstance(equal_steps, int) or equal_steps < 1 or not snapshot_every
                                    or equal_steps % snapshot_every):
        raise JobError(f"--equal-steps: expected a positive multiple of --snapshot-every ({snapshot_every}), "
                       f"got {equal_steps!r}")
    overrides = list(overrides or [])
    kind, config_path = choose_data(data, config)
    out = Path(out_dir or f"runs/ablate_{kind}")
    # equal wall clock: no variant stops at the preset's step cap (before the overrides, so a --set cap wins)
    snap = ["optim.max_steps=none"] + ([f"runtime.snapshot_every={snapshot_every}"] if snapshot_every else [])
    configs = {n: load_job_config(config_path, kind, snap + overrides + list(VARIANTS[n].overrides), out / n,
                                  budget_minutes, synthetic_dir=out / "synthetic_world") for n in variants}
    first = configs[variants[0]]
    root, eval_names = evaluation_drives(first)
    budget = first.optim.time_budget_s
    settings = {
        "command": command or "vdepth ablate", "kind": kind, "config_path": str(config_path), "overrides": overrides,
        "variants": variants, "post_process": post_process, "seed": first.runtime.seed, "budget_s": budget,
        "snapshot_every": snapshot_every, "equal_steps": equal_steps,
        "budget_label": "no time limit" if budget is None else f"{budget / 60:.1f} min of training",
        "data_label": "the synthetic world" if kind == "synthetic" else "the real KITTI subset",
        "eval_label": f"{', '.join(eval_names)} ({'exact depth' if kind == 'synthetic' else 'Velodyne ground truth'})",
        "hardware": hardware(str(eval_device(first)), first.runtime.num_threads),
    }
    start_run_folder(out, configs.values(), overwrite)  # after every check; another config fails here
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    for n in variants:  # finished variants first, so the table shows them while the others run
        path = out / n / RESULT_FILE
        if path.is_file():
            saved = json.loads(path.read_text())
            if saved.get("key") == _key(configs[n], post_process) and "by_drive" in saved["result"]:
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
    done = {k: results[k] for k in variants if k in results}
    write_ablation(out, done, settings, _at_equal_steps(out, configs, done, post_process, equal_steps))
    _log(f"wrote {out / 'ablation.md'}, {out / 'ablation.png'} and {out / 'ablation.json'}")
    return results


def _key(cfg, post_process: str) -> dict:
    return json.loads(json.dumps({"config": config_fingerprint(cfg), "budget_s": cfg.optim.time_budget_s,
                                  "max_steps": cfg.optim.max_steps, "post_process": post_process}, default=str))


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
                        help="training budget of EACH variant in minutes (default: the config's optim.time_budget_s); "
                             "variants train without the config's step cap unless --set names optim.max_steps")
    parser.add_argument("--out", default=None, help="output folder (default runs/ablate_<kind>); rerun to resume")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the previous run in --out and start afresh (default: a rerun resumes it)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=None,
                        help=f"variants to run (default: {' '.join(DEFAULT_VARIANTS)}; the encoders: full resnet18 resnet50)")
    parser.add_argument("--snapshot-every", type=int, default=DEFAULT_SNAPSHOT_EVERY,
                        help=f"steps between the weights-only snapshots the equal-step comparison uses (default "
                             f"{DEFAULT_SNAPSHOT_EVERY}; 0: compare at equal wall clock only)")
    parser.add_argument("--equal-steps", type=int, default=None, metavar="N",
                        help="score the equal-step comparison at step N (a multiple of --snapshot-every that every "
                             "variant reached; default: the largest such step); a rerun rescores without training")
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
                               post_process=args.post_process, command=command_line(),
                               snapshot_every=args.snapshot_every, overwrite=args.overwrite,
                               equal_steps=args.equal_steps)
    except (Interrupted, KeyboardInterrupt) as e:
        print(f"vdepth ablate: interrupted ({e or 'KeyboardInterrupt'}); run the same command again to resume",
              file=sys.stderr)
        return 143 if "SIGTERM" in str(e) else 130  # 128 + the signal's number
    print(json.dumps({n: {"abs_rel_metric": r["abs_rel_metric"], "abs_rel_median_scaled": r["abs_rel_median_scaled"],
                          "steps": r["steps"]} for n, r in results.items()}))
    return 0
