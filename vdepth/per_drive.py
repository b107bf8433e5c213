"""Per-drive tables of a depth evaluation (sec. IV-B), each beside the two floors a drive sets.

An evaluation over several drives (:func:`vdepth.evaluate.evaluate_drives`) scores every frame on its
own; :func:`tables_by_drive` groups those frame scores by drive, so that one drive's table is the
table of evaluating that drive alone, and adding a drive adds a table and changes no other number.
Beside the model's metric and median-scaled rows each table has:

* the constant predictor handed each image's ground-truth median (``constant_gt_median``), and
* the row oracle (:func:`vdepth.metrics.row_oracle_baseline`): each image row's median ground truth
  over the drive's evaluated frames, a predictor that knows the road's depth per row and nothing of
  the scene. A network below it has learned something a row prior does not know.

The mean over all frames of all drives (``pooled``) is an extra line, never the headline: it weighs
drives by their frame counts. Taught in ``06_evaluation``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import DataError
from .metrics import METRIC_NAMES, mean_metrics, row_oracle_baseline, summary

__all__ = ["ROW_LABELS", "drive_ground_truth", "drive_row_oracle", "tables_by_drive", "format_metrics_table",
           "format_drive_tables", "PAPER_TABLE2_OURS"]

# Table 2 of the paper, its own row ("Ours"): the Eigen test split, 697 frames, cap 80 m.
PAPER_TABLE2_OURS = {"abs_rel": 0.195, "sq_rel": 1.754, "rmse": 6.505, "rmse_log": 0.271,
                     "a1": 0.717, "a2": 0.898, "a3": 0.961}

ROW_LABELS = {"metric": "model, metric (no scaling)", "median_scaled": "model, median-scaled",
              "constant_gt_median": "constant = GT median", "row_oracle": "row oracle (drive's row medians)",
              "constant_ref_median": "constant = SGBM median", "paper": "paper, Table 2 (697 frames)"}

_HEADS = ["", "Abs Rel", "Sq Rel", "RMSE", "RMSE log", "d<1.25", "d<1.25^2", "d<1.25^3"]


def drive_ground_truth(root, drive_name: str, frames: Sequence[str], cam: int = 2) -> list[np.ndarray]:
    """The ground-truth depth maps (metres, 0 = none) of ``frames`` of one drive under ``root``."""
    from .data import kitti

    drive = kitti.get_drive(kitti.find_drives(root), drive_name)
    calib = kitti.read_calib(Path(drive.path).parent)
    maps = []
    for f in frames:
        gt = kitti.load_gt_depth(drive, f, calib, cam=cam)
        if gt is None:
            raise DataError(f"{drive.path}: frame {f} has no ground truth (no Velodyne scan, no exact depth)")
        maps.append(np.asarray(gt, dtype=np.float32))
    return maps


def drive_row_oracle(root, drive_name: str, frames: Sequence[str], crop="garg", min_depth: float = 1e-3,
                     max_depth: float = 80.0) -> dict:
    """:func:`vdepth.metrics.row_oracle_baseline` over ``frames`` of one drive: its mean metrics."""
    res = row_oracle_baseline(drive_ground_truth(root, drive_name, frames), min_depth, max_depth, crop)
    return {k: float(res[k]) for k in METRIC_NAMES}


def tables_by_drive(result: dict, row_oracle: bool = True) -> dict:
    """``{drive: {"n_frames", "frames", "mean": {metric, median_scaled, constant_gt_median, row_oracle},
    "median_ratio"}}`` from :func:`vdepth.evaluate.evaluate_drives`'s ``result``, in the order the drives
    first appear. ``row_oracle`` adds the drive's row oracle over the same frames (its ground truth is
    read again from ``result["settings"]["root"]``; left camera frames only)."""
    s = result["settings"]
    groups: dict[str, list[dict]] = {}
    for f in result["frames"]:
        groups.setdefault(f["drive"], []).append(f)
    out = {}
    for name, frames in groups.items():
        modes = [m for m in ("metric", "median_scaled", "constant_gt_median") if m in frames[0]]
        mean = {m: mean_metrics([f[m] for f in frames]) for m in modes}
        if row_oracle:
            ids = [f["frame"] for f in frames if f.get("cam", 2) == 2]
            if ids:
                mean["row_oracle"] = drive_row_oracle(s["root"], name, ids, s.get("crop", "garg"),
                                                      s.get("min_depth", 1e-3), s.get("max_depth", 80.0))
        table = {"n_frames": len(frames), "frames": [f["frame"] for f in frames], "mean": mean}
        if "median_scaled" in frames[0]:
            table["median_ratio"] = summary(f["median_scaled"]["ratio"] for f in frames)
        out[name] = table
    return out


def format_metrics_table(rows: dict, markdown: bool = False, labels: dict | None = None) -> str:
    """A table of the 7 metrics, one row per ``{key: metrics}`` entry (labels from :data:`ROW_LABELS`)."""
    labels = {**ROW_LABELS, **(labels or {})}
    body = [[labels.get(k, k)] + [f"{float(v[m]):.3f}" for m in METRIC_NAMES] for k, v in rows.items()]
    if markdown:
        return "\n".join(["| " + " | ".join(_HEADS) + " |", "|" + "---|" * len(_HEADS)]
                         + ["| " + " | ".join(r) + " |" for r in body])
    w0 = max(len(r[0]) for r in body)
    line = f"{{:<{w0}}}" + "  {:>9}" * len(METRIC_NAMES)
    return "\n".join([line.format(*_HEADS)] + [line.format(*r) for r in body])


def format_drive_tables(tables: dict, pooled: dict | None = None, markdown: bool = False,
                        heading: str = "{name}: {n} frames with ground truth") -> str:
    """One table per drive of :func:`tables_by_drive`, then the pooled model rows (``pooled``: the
    evaluation's ``mean``) as an extra line."""
    parts = []
    for name, t in tables.items():
        title = heading.format(name=name, n=t["n_frames"])
        parts.append(("### " if markdown else "") + title)
        if markdown:
            parts.append("")
        parts.append(format_metrics_table(t["mean"], markdown))
        if "median_ratio" in t:
            r = t["median_ratio"]
            parts.append(("\n" if markdown else "") + f"median-scaling ratio median(gt)/median(pred): "
                         f"{r['mean']:.3f} +- {r['std']:.3f} (1.0 = the network's own metric scale)")
        parts.append("")
    if pooled and len(tables) > 1:
        n = sum(t["n_frames"] for t in tables.values())
        parts.append(("**Pooled** " if markdown else "pooled ") + f"mean over all {n} frames of the {len(tables)} "
                     f"drives (weighs drives by their frame counts; an extra line, not a headline):")
        if markdown:
            parts.append("")
        parts.append(format_metrics_table({k: v for k, v in pooled.items() if k in ("metric", "median_scaled")},
                                          markdown, labels={"metric": "pooled, metric", "median_scaled": "pooled, median-scaled"}))
        parts.append("")
    return "\n".join(parts)
