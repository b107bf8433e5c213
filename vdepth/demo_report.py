"""``<out>/report.md`` of ``vdepth demo``: the metrics tables, the verdicts against the baselines and the
targets, the training run, the figures and the machine (stage 5 of :mod:`vdepth.demo`)."""
from __future__ import annotations

from pathlib import Path

from .metrics import METRIC_NAMES
from .per_drive import PAPER_TABLE2_OURS
from .atomic import atomic_write_text
from .runs import beats, fmt, verdict

__all__ = ["TARGETS", "write_report", "drive_verdicts"]

# The targets set for the CPU presets, stated beside the result. The KITTI preset's are per drive
# (the cross-drive protocol): drive 0016 metric Abs Rel <= 0.195 with d<1.25 above its row oracle's, sfnd below its constant.
TARGETS = {
    "synthetic": [("metric Abs Rel <= 0.10", 0.10)],
    "kitti": [("2011_09_30_drive_0016: metric Abs Rel <= 0.195 and d<1.25 above the row oracle's", 0.195),
              ("each evaluation drive: metric Abs Rel below its row oracle's", None),
              ("2011_09_26_drive_sfnd: metric Abs Rel below its constant's", None)],
}
TARGET_DRIVE_0016 = "2011_09_30_drive_0016_sync"

_TABLE_HEADS = ["", "Abs Rel", "Sq Rel", "RMSE", "RMSE log", "d<1.25", "d<1.25^2", "d<1.25^3"]


def _metric_row(label: str, m: dict) -> str:
    return "| " + " | ".join([label] + [fmt(m[k]) for k in METRIC_NAMES]) + " |"


def _verdicts(kind: str, evaluation: dict) -> list[str]:
    mean = evaluation["model"]["mean"]
    metric, med, const = mean["metric"]["abs_rel"], mean["median_scaled"]["abs_rel"], mean["constant_gt_median"]["abs_rel"]
    untrained = evaluation["untrained"]["mean"]["metric"]["abs_rel"]
    lines = [
        f"- Metric depth (no scaling) {verdict(metric, const)} the constant-depth predictor "
        f"handed each image's ground-truth median: Abs Rel {metric:.3f} vs {const:.3f} (median-scaled: {med:.3f}).",
        f"- Training {'improved on' if beats(metric, untrained) else 'did NOT improve on'} the untrained network: "
        f"metric Abs Rel {metric:.3f} vs {untrained:.3f}.",
    ]
    for text, thr in TARGETS.get(kind, []):
        if thr is None:
            continue
        lines.append(f"- Target ({text}): {'reached' if metric <= thr else 'not reached'} ({metric:.3f}).")
    ratio = evaluation["model"].get("median_ratio")
    if ratio:
        lines.append(f"- Median-scaling ratio median(gt)/median(pred) per frame: {ratio['mean']:.3f} +- {ratio['std']:.3f} "
                     f"(1.0 = the network's own metric scale).")
    return lines


def _beyond_paper_line(config: dict) -> str:
    """The report's line on the training choices that are not the paper's (zoom, occluders, depth hints,
    weight average)."""
    d, o, lo = config["data"], config["optim"], config.get("loss", {})
    parts = [f"zoom-in p {d.get('zoom_prob', 0)} (up to {d.get('zoom_max', 1.3)}x)" if d.get("zoom_prob") else None,
             f"occluders p {d.get('occluder_prob', 0)}" if d.get("occluder_prob") else None,
             f"SGBM depth hints (weight {lo.get('hint_weight', 0)})" if lo.get("hint_weight") else None,
             f"weights evaluated as their moving average (decay {o.get('ema_decay', 0)})" if o.get("ema_decay") else None]
    parts = [p for p in parts if p]
    return "- Beyond the paper: " + ("; ".join(parts) if parts else "none") + "."


def _table(rows: list[tuple[str, dict]]) -> list[str]:
    return ["| " + " | ".join(_TABLE_HEADS) + " |", "|" + "---|" * len(_TABLE_HEADS)] + [_metric_row(l, m) for l, m in rows]


def drive_verdicts(name: str, mean: dict) -> list[str]:
    """The verdicts of one drive's table: metric depth against its constant and its row oracle, and the
    the target for drive 0016."""
    m = mean["metric"]
    lines = [f"- {name}: metric Abs Rel {m['abs_rel']:.3f} {verdict(m['abs_rel'], mean['constant_gt_median']['abs_rel'])} "
             f"the constant ({mean['constant_gt_median']['abs_rel']:.3f})"]
    if "row_oracle" in mean:
        ro = mean["row_oracle"]
        lines[0] += (f" and {verdict(m['abs_rel'], ro['abs_rel'])} the row oracle ({ro['abs_rel']:.3f}; d<1.25 "
                     f"{m['a1']:.3f} vs {ro['a1']:.3f}).")
        if name == TARGET_DRIVE_0016:
            ok = m["abs_rel"] <= 0.195 and m["a1"] > ro["a1"]
            lines.append(f"- Target (drive 0016 metric Abs Rel <= 0.195 with d<1.25 above the row oracle's): "
                         f"{'reached' if ok else 'not reached'} (Abs Rel {m['abs_rel']:.3f}, d<1.25 {m['a1']:.3f} vs {ro['a1']:.3f}).")
    return lines


def _kitti_sections(ev: dict, untrained: dict) -> list[str]:
    """Cross-drive tables, the in-domain held-out frames, the Eigen subset and the pose, per drive."""
    L = ["### Cross-drive: drives training never saw", "",
         "Each drive alone (adding a drive adds a table and changes no other number), against its LiDAR; beside "
         "the model, the constant handed each image's LiDAR median and the row oracle (each image row's median "
         "LiDAR depth over the drive's frames: knows the road, nothing of the scene).", ""]
    for name, t in ev["model"]["by_drive"].items():
        rows = [("**model, metric (no scaling)**", t["mean"]["metric"]), ("model, median-scaled", t["mean"]["median_scaled"]),
                ("constant = LiDAR median", t["mean"]["constant_gt_median"])]
        if "row_oracle" in t["mean"]:
            rows.append(("row oracle (drive's row medians)", t["mean"]["row_oracle"]))
        if name in untrained.get("by_drive", {}):
            rows.append(("untrained network, metric", untrained["by_drive"][name]["mean"]["metric"]))
        L += [f"**{name}**: {t['n_frames']} frames with a LiDAR scan; median-scaling ratio "
              f"{fmt((t.get('median_ratio') or {}).get('mean'))}.", "", *_table(rows), "", *drive_verdicts(name, t["mean"]), ""]
    pooled = ev["model"]["mean"]
    L += [f"Pooled over all {ev['model']['n_frames']} frames (an extra line: it weighs drives by frame count):", "",
          *_table([("pooled, metric", pooled["metric"]), ("pooled, median-scaled", pooled["median_scaled"])]), ""]
    held = ev.get("in_domain") or {}
    if held:
        L += ["### In-domain: the held-out end of each training drive", "",
              "Frames no training snippet touched (`data.holdout_frames`); validation and `best.pt` use these only. "
              "Against LiDAR where the drive has scans; drive 0001 has none, so it is scored against the depth of "
              "OpenCV's SGBM on the full-size stereo pair (a classical reference with holes, not ground truth).", ""]
        for name, h in held.items():
            m = h["mean"]
            rows = [("model, metric (no scaling)", m["metric"]), ("model, median-scaled", m["median_scaled"])]
            if h["reference"] == "lidar":
                rows += [("constant = LiDAR median", m["constant_gt_median"])]
                rows += [("row oracle (these frames)", m["row_oracle"])] if "row_oracle" in m else []
            else:
                rows += [("constant = SGBM median", m["constant_ref_median"])]
            rows.append(("untrained network, metric", h["untrained"]["metric"]))
            ref = "LiDAR" if h["reference"] == "lidar" else "SGBM (not ground truth)"
            L += [f"**{name}**, frames {int(h['frames'][0])}-{int(h['frames'][1])}, against {ref}:", "", *_table(rows), ""]
    eig = ev.get("eigen") or {}
    if "error" in eig:
        L += ["### Eigen test split", "", f"Not scored: {eig['error']}", ""]
    elif eig:
        L += [f"### The paper's Table 2 layout: {eig['n_frames']} of {eig['split_total']} Eigen test frames", "",
              f"The frames of `{eig['split']}` present here on drives not trained on ({', '.join(eig['drives'])}); "
              f"{eig['present_on_training_drives']} more are present on training drives and left out. "
              f"{eig['n_frames']} frames of one drive, not the paper's 697 of 28 drives: a sanity check, not a reproduction.", "",
              *_table([("**model, metric (no scaling)**", eig["mean"]["metric"]), ("model, median-scaled", eig["mean"]["median_scaled"]),
                       ("constant = LiDAR median", eig["mean"]["constant_gt_median"])]
                      + [("row oracle (these frames)", t["mean"]["row_oracle"]) for t in eig["by_drive"].values()
                         if "row_oracle" in t["mean"]][:1]
                      + [("paper, Table 2 \"Ours\" (697 frames)", PAPER_TABLE2_OURS)]), ""]
    L += pose_section(ev.get("pose_by_drive") or {})
    return L


def pose_section(poses: dict) -> list[str]:
    """The pose table: one row per drive with ground-truth poses, and for a training drive its held-out
    frames at frame steps 1 and 2 (``vdepth.demo_eval.pose_by_drive``)."""
    if not poses:
        return []
    L = ["### Pose", "", "Absolute trajectory error of 5-frame snippets (metres; SfMLearner's protocol) against "
          "each drive's ground-truth poses: scale-aligned, and unscaled (the network's own metric scale) with the "
          "scale ratio median(gt . pred / pred . pred) (1.0 = metric). Depth consensus: unscaled again after each "
          "snippet's translations are multiplied by the factor with which the metric depth reconstructs its frames "
          "from their neighbours best (`vdepth.pose_scale`; images only, no ground truth), and the ratio left. "
          "Refined, the headline (chosen on drive 0009's held-out frames): each consecutive motion refined, all six "
          "degrees of freedom, by aligning the next frame to the current one with its metric depth "
          "(`vdepth.pose_refine`; images only), both ATEs and the ratio left.", "",
          "| drive | poses | snippets | ATE scale-aligned | ATE unscaled | scale ratio | ATE unscaled, depth consensus "
          "| scale ratio after | **refined**: ATE scale-aligned | **refined**: ATE unscaled | **refined**: scale ratio |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, p in poses.items():
        L.append(f"| {name}{' (a training drive)' if p.get('trained_on') else ''} | {_pose_cells(p)} |")
        for step, q in (p.get("held_out") or {}).get("by_step", {}).items():
            L.append(f"| {name}, held-out frames from {int(p['held_out']['first_frame'])}, "
                     f"{'consecutive' if step == '1' else f'{step} apart'} | {_pose_cells(q)} |")
    L.append("")
    return L


def _pose_cells(p: dict) -> str:
    """The cells of one pose row after the drive's name (``-`` where no depth consensus or refinement was
    computed)."""
    c, r = p.get("consensus"), p.get("refined")
    after = (f"{c['mean_unscaled']:.4f} +- {c['std_unscaled']:.4f} | {c['scale_ratio']['median']:.3f}" if c else "- | -")
    refined = (f"{r['mean']:.4f} +- {r['std']:.4f} | **{r['mean_unscaled']:.4f}** +- {r['std_unscaled']:.4f} | "
               f"{r['scale_ratio']['median']:.3f}" if r else "- | - | -")
    return (f"{', '.join(p['pose_sources'].values())} | {p['n']} | {p['mean']:.4f} +- {p['std']:.4f} | "
            f"{p['mean_unscaled']:.4f} +- {p['std_unscaled']:.4f} | {p['scale_ratio']['median']:.3f} | {after} | {refined}")


def _checkpoint_words(checkpoint, tr: dict) -> str:
    """Which weights the numbers are of: one checkpoint and its step, or an ensemble's members."""
    if isinstance(checkpoint, list):
        steps = ", ".join(str(m["step"]) for m in tr.get("members", []))
        return (f"the ensemble of {len(checkpoint)} members' `{Path(checkpoint[0]).name}` (steps {steps}), their "
                f"metric depths averaged (`vdepth.ensemble`)")
    return f"checkpoint `{Path(checkpoint).name}` (step {tr['step']})"


def _budget_words(tr: dict) -> str:
    """How long training was allowed: its step cap (``optim.max_steps``) and its time budget."""
    limit = "without a time limit" if tr["budget_s"] is None else f"within a {fmt(tr['budget_s'] / 60, 1)}-minute budget"
    return limit if tr.get("max_steps") is None else f"for {tr['max_steps']} steps per network ({limit})"


def write_report(out: Path, results: dict) -> str:
    """``out/report.md`` from the demo's results (atomic); returns the text."""
    ev, tr, prep, hw = results["evaluation"], results["train"], results["data"], results["hardware"]
    members = tr.get("members") or [tr]
    mean = ev["model"]["mean"]
    pp = ev["model"]["post_process"]
    L = ["# vdepth demo report", ""]
    L += [f"Unsupervised depth from ego-motion and disparity consensus (eq. 11), trained on "
          f"{'the synthetic world' if prep['kind'] == 'synthetic' else 'the real KITTI subset'} "
          + _budget_words(tr) + " and evaluated on held-out frames.", ""]
    L += ["```", results["command"], "```", ""]
    L += ["## Metrics", "",
          f"Against {prep['gt_source']}; depth capped to [1e-3, 80] m, Garg crop, disparity resized to the ground "
          f"truth's resolution; flip post-processing `{pp}`; {_checkpoint_words(ev['model']['checkpoint'], tr)}.", ""]
    if prep["kind"] == "synthetic":
        L += [f"{ev['model']['n_frames']} frames of {', '.join(ev['model']['drives'])}:", "",
              *_table([("**model, metric (no scaling)**", mean["metric"]), ("model, median-scaled", mean["median_scaled"]),
                       ("constant depth = GT median", mean["constant_gt_median"]),
                       ("untrained network, metric", ev["untrained"]["mean"]["metric"]),
                       ("untrained network, median-scaled", ev["untrained"]["mean"]["median_scaled"])]),
              "", *_verdicts(prep["kind"], ev), ""]
    else:
        L += [f"- Training {'improved on' if beats(mean['metric']['abs_rel'], ev['untrained']['mean']['metric']['abs_rel']) else 'did NOT improve on'} "
              f"the untrained network on the evaluation drives (pooled metric Abs Rel {mean['metric']['abs_rel']:.3f} vs "
              f"{ev['untrained']['mean']['metric']['abs_rel']:.3f}).", ""]
        L += _kitti_sections(ev, ev["untrained"])
    names = list(ev["model"].get("by_drive", {}))
    L += ["### Flip post-processing (sec. IV-B)", "",
          "| post-processing | Abs Rel metric (pooled) | Abs Rel median-scaled (pooled) | d<1.25 metric (pooled) | "
          + " | ".join(f"Abs Rel metric, {n}" for n in names) + " |", "|---|---|---|---|" + "---|" * len(names)]
    for mode, v in ev["post_process_variants"].items():
        label = f"`{mode}`" + (" (used above)" if mode == pp else "")
        per = [fmt(v.get("by_drive", {}).get(n, {}).get("mean", {}).get("metric", {}).get("abs_rel")) for n in names]
        L.append(f"| {label} | {fmt(v['mean']['metric']['abs_rel'])} | {fmt(v['mean']['median_scaled']['abs_rel'])} | "
                 f"{fmt(v['mean']['metric']['a1'])} | " + " | ".join(per) + " |")
    L.append("")
    pose = ev["model"].get("pose")
    if pose and "mean" in pose:
        L += ["### Pose", "", f"Absolute trajectory error over {pose['n']} snippet(s) of {pose['snippet_length']} frames "
              f"against the exact poses (scale-aligned, SfMLearner's protocol, metres): "
              f"{pose['mean']:.4f} +- {pose['std']:.4f}.", ""]
    L += ["## Training", "",
          f"- Config: `{results['config_path']}`" + (f" with `--set {' '.join(results['overrides'])}`" if results["overrides"] else ""),
          f"- Data: trained on {', '.join(f'{n} ({c} frames)' for n, c in prep['train_frames'].items())}"
          + (f" but the last {results['config']['data']['holdout_frames']} of each, held out"
             if results["config"]["data"].get("holdout_frames") else "") + "; "
          f"evaluated on {', '.join(f'{n} ({c} frames with ground truth)' for n, c in prep['eval_gt_frames'].items())}"
          + (", which training never saw" if prep["kind"] != "synthetic" else "") + ".",
          f"- Input {results['config']['data']['width']}x{results['config']['data']['height']}, batch "
          f"{results['config']['optim']['batch_size']}, lr {results['config']['optim']['lr']}, DepthNet base channels "
          f"{results['config']['model']['base_channels']}, SSIM weight {results['config']['loss']['ssim_weight']}.",
          _beyond_paper_line(results["config"]),
          *[f"- {'Member ' + str(k) + ' (seed ' + str(results['config']['runtime']['seed'] + k) + '): s' if len(members) > 1 else 'S'}"
            f"topped: `{m['status']}` after {m['step']} steps ({m['epoch']} epochs) and "
            f"{fmt(m['train_seconds'] / 60, 1)} minutes of training"
            + (f" (resumed from step {m['resumed_from_step']})" if m.get("resumed_from_step") else "")
            + (f"; {m['nonfinite_steps']} non-finite steps skipped" if m.get("nonfinite_steps") else "") + "."
            for k, m in enumerate(members)], ""]
    figs = results["figures"]["figures"]
    captions = {"depth_panels": "Input, predicted metric depth, ground truth (LiDAR points grown for display, or exact "
                                "depth) and the Abs Rel error (green 0, red >= 0.5), one colour scale per row.",
                "disparity": "Input and the network's left disparity (fraction of width, bright = near) at the network's "
                             "resolution. Watch the upper part of the image: a band saturated at the largest disparity "
                             "is the row-prior failure (far everywhere above the road).",
                "loss_curves": "Training loss per term of eq. 11 from train_log.jsonl (unweighted, summed over scales).",
                "val_curves": "Validation metrics at each validation (holdout_*: the held-out end of the training "
                              "drives, data.holdout_frames, the only frames validation and best.pt use; abs_rel "
                              "there is against drive 0009's LiDAR)."}
    L += ["## Figures", ""]
    for name, file in figs.items():
        L += [f"![{name}]({file})", "", captions.get(name, ""), ""]
    mem = results["peak_rss_mb"]
    L += ["## Run", "",
          f"- Hardware: {hw['cpu_model']}; {hw['cpu_cores_usable']} usable of {hw['cpu_cores']} cores; "
          f"torch {hw['torch']} (training threads: {hw['torch_threads']}); device {hw['device']}"
          + (f" ({hw['gpu']})" if hw.get("gpu") else "") + f"; Python {hw['python']}.",
          f"- Wall time: {fmt(results['wall_time_s'] / 60, 1)} minutes over {len(results['invocations'])} "
          f"invocation(s) of the command (stages: "
          + ", ".join(f"{k} {fmt(v, 0)} s" for k, v in results["stage_seconds"].items()) + ").",
          f"- Peak resident memory: {fmt(mem['self'], 0)} MiB (largest child process {fmt(mem['children'], 0)} MiB"
          + (f"; with the members training at once {fmt(mem['with_members'], 0)} MiB" if "with_members" in mem else "")
          + "); "
          f"{'under' if results['memory_under_limit'] else 'OVER'} the 3 GB limit.",
          "- All numbers in `results.json` beside this file.", ""]
    text = "\n".join(L)
    atomic_write_text(out / "report.md", text)
    return text
