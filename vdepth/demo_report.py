"""``<out>/report.md`` of ``vdepth demo``: the metrics tables, the verdicts against the baselines and the
targets, the training run, the figures and the machine (stage 5 of :mod:`vdepth.demo`)."""
from __future__ import annotations

from pathlib import Path

from .metrics import METRIC_NAMES
from .runs import beats, fmt, verdict, write_text_atomic

__all__ = ["TARGETS", "write_report"]

# The issue's targets for the CPU presets (metric Abs Rel, no scaling), stated beside the result.
TARGETS = {
    "synthetic": [("metric Abs Rel <= 0.10", 0.10)],
    "kitti": [("beats the constant-depth predictor handed the GT median", None),
              ("metric Abs Rel <= 0.25", 0.25)],
}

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


def write_report(out: Path, results: dict) -> str:
    """``out/report.md`` from the demo's results (atomic); returns the text."""
    ev, tr, prep, hw = results["evaluation"], results["train"], results["data"], results["hardware"]
    mean = ev["model"]["mean"]
    pp = ev["model"]["post_process"]
    L = ["# vdepth demo report", ""]
    L += [f"Unsupervised depth from ego-motion and disparity consensus (eq. 11), trained on "
          f"{'the synthetic world' if prep['kind'] == 'synthetic' else 'the real KITTI subset'} "
          + ("without a time limit" if tr["budget_s"] is None else f"within a {fmt(tr['budget_s'] / 60, 1)}-minute budget")
          + " and evaluated on held-out frames.", ""]
    L += ["```", results["command"], "```", ""]
    L += ["## Metrics", "",
          f"{ev['model']['n_frames']} frames of {', '.join(ev['model']['drives'])} against {prep['gt_source']}; "
          f"depth capped to [1e-3, 80] m, Garg crop, disparity resized to the ground truth's resolution; "
          f"flip post-processing `{pp}`; checkpoint `{Path(ev['model']['checkpoint']).name}` (step {tr['step']}).", ""]
    L += ["| " + " | ".join(_TABLE_HEADS) + " |", "|" + "---|" * len(_TABLE_HEADS)]
    L.append(_metric_row("**model, metric (no scaling)**", mean["metric"]))
    L.append(_metric_row("model, median-scaled", mean["median_scaled"]))
    L.append(_metric_row("constant depth = GT median", mean["constant_gt_median"]))
    L.append(_metric_row("untrained network, metric", ev["untrained"]["mean"]["metric"]))
    L.append(_metric_row("untrained network, median-scaled", ev["untrained"]["mean"]["median_scaled"]))
    L += ["", *_verdicts(prep["kind"], ev), ""]
    for name, h in (ev.get("holdout_sgbm") or {}).get("drives", {}).items():
        L += ["### The held-out end of the training drive, against classical stereo", "",
              f"Frames {int(h['frames'][0])}-{int(h['frames'][1])} of {name}, which no training snippet touched "
              f"(`data.holdout_frames`), against the depth of OpenCV's SGBM on the full-size stereo pair "
              f"(`vdepth.stereo_reference`: a classical reference with holes and its own errors, not ground truth). "
              f"It tells how well the network learned depth on the road it was trained on; the LiDAR clip above "
              f"tells how well that transfers to another scene.", "",
              "| " + " | ".join(_TABLE_HEADS) + " |", "|" + "---|" * len(_TABLE_HEADS),
              _metric_row("model, metric (no scaling)", h["model"]["metric"]),
              _metric_row("model, median-scaled", h["model"]["median_scaled"]),
              _metric_row("constant depth = SGBM median", h["model"]["constant_ref_median"]),
              _metric_row("untrained network, metric", h["untrained"]["metric"]), ""]
    L += ["### Flip post-processing (sec. IV-B, GUIDE sec. 4)", "",
          "| post-processing | Abs Rel metric | Abs Rel median-scaled | d<1.25 metric |", "|---|---|---|---|"]
    for mode, v in ev["post_process_variants"].items():
        label = f"`{mode}`" + (" (used above)" if mode == pp else "")
        L.append(f"| {label} | {fmt(v['metric']['abs_rel'])} | {fmt(v['median_scaled']['abs_rel'])} | {fmt(v['metric']['a1'])} |")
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
          f"evaluated on {', '.join(f'{n} ({c} frames with ground truth)' for n, c in prep['eval_gt_frames'].items())}.",
          f"- Input {results['config']['data']['width']}x{results['config']['data']['height']}, batch "
          f"{results['config']['optim']['batch_size']}, lr {results['config']['optim']['lr']}, DepthNet base channels "
          f"{results['config']['model']['base_channels']}, SSIM weight {results['config']['loss']['ssim_weight']}.",
          _beyond_paper_line(results["config"]),
          f"- Stopped: `{tr['status']}` after {tr['step']} steps ({tr['epoch']} epochs) and "
          f"{fmt(tr['train_seconds'] / 60, 1)} minutes of training"
          + (f" (resumed from step {tr['resumed_from_step']})" if tr.get("resumed_from_step") else "")
          + (f"; {tr['nonfinite_steps']} non-finite steps skipped" if tr.get("nonfinite_steps") else "") + ".", ""]
    figs = results["figures"]["figures"]
    captions = {"depth_panels": "Input, predicted metric depth, ground truth (LiDAR points grown for display, or exact "
                                "depth) and the Abs Rel error (green 0, red >= 0.5), one colour scale per row.",
                "disparity": "Input and the network's left disparity (fraction of width, bright = near) at the network's "
                             "resolution. Watch the upper part of the image: a band saturated at the largest disparity "
                             "is the failure GUIDE sec. 8 describes.",
                "loss_curves": "Training loss per term of eq. 11 from train_log.jsonl (unweighted, summed over scales).",
                "val_curves": "Held-out metrics at each validation: on the evaluation drive itself (so they are not "
                              "used to pick the evaluated checkpoint unless --checkpoint best) and, as holdout_*, on "
                              "the held-out end of the training drive (data.holdout_frames).",
                "training_sample": "fit()'s last disparity sample of a fixed validation frame."}
    L += ["## Figures", ""]
    for name, file in figs.items():
        L += [f"![{name}]({file})", "", captions.get(name, ""), ""]
    mem = results["peak_rss_mb"]
    L += ["## Run", "",
          f"- Hardware: {hw['cpu_model']}; {hw['cpu_cores_usable']} usable of {hw['cpu_cores']} cores; "
          f"torch {hw['torch']} ({hw['torch_threads']} threads); device {hw['device']}"
          + (f" ({hw['gpu']})" if hw.get("gpu") else "") + f"; Python {hw['python']}.",
          f"- Wall time: {fmt(results['wall_time_s'] / 60, 1)} minutes over {len(results['invocations'])} "
          f"invocation(s) of the command (stages: "
          + ", ".join(f"{k} {fmt(v, 0)} s" for k, v in results["stage_seconds"].items()) + ").",
          f"- Peak resident memory: {fmt(mem['self'], 0)} MiB (largest child process {fmt(mem['children'], 0)} MiB); "
          f"{'under' if results['memory_under_limit'] else 'OVER'} the 3 GB limit.",
          "- All numbers in `results.json` beside this file.", ""]
    text = "\n".join(L)
    write_text_atomic(out / "report.md", text)
    return text
