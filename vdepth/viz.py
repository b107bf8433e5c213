"""Colour maps and figures for reports and notebooks (the only vdepth module importing matplotlib).

Colourisers return ``H x W x 3`` uint8 RGB arrays (write them with OpenCV after ``[..., ::-1]``,
show them with ``imshow``). Figures are ``matplotlib.figure.Figure`` objects built without pyplot
(no global state, no GUI backend): save them with :func:`save_figure`; in a notebook ``display(fig)``
shows them once pyplot or ``%matplotlib inline`` is active. Used in ``06_evaluation`` and the demo report.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.figure import Figure

from .atomic import atomic_path

__all__ = [
    "colorize",
    "colorize_disparity",
    "colorize_depth",
    "colorize_error",
    "abs_rel_error_map",
    "splat_sparse_depth",
    "depth_panels",
    "plot_depth_panels",
    "add_depth_colorbar",
    "plot_disparity_pairs",
    "add_error_colorbar",
    "read_train_log",
    "plot_loss_curves",
    "plot_metric_bars",
    "plot_make3d",
    "save_figure",
    "show_map",
    "redraw_on_change",
]


def _as_map(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=np.float64)
    while arr.ndim > 2 and arr.shape[0] == 1:  # drop leading batch / channel dims of size 1
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected an H x W map (or 1 x H x W, 1 x 1 x H x W), got shape {np.shape(x)}")
    return arr


def colorize(values, vmin: float, vmax: float, cmap: str = "magma", invalid=None,
             invalid_rgb: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """``H x W`` values -> ``H x W x 3`` uint8 through ``cmap`` on ``[vmin, vmax]`` (clipped).

    ``invalid`` (bool ``H x W``) pixels, and non-finite values, get ``invalid_rgb``.
    """
    v = _as_map(values, "values")
    if not vmax > vmin:
        vmax = vmin + 1e-6
    bad = ~np.isfinite(v)
    if invalid is not None:
        bad |= np.asarray(invalid, dtype=bool)
    t = np.clip((np.nan_to_num(v, nan=vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    rgb = (colormaps[cmap](t)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[bad] = np.asarray(invalid_rgb, dtype=np.uint8)
    return rgb


def colorize_disparity(disp, vmax: float | None = None, percentile: float = 95.0, cmap: str = "magma") -> np.ndarray:
    """Disparity (any unit) -> uint8 RGB, 0 dark, near (large disparity) bright.

    ``vmax`` defaults to the ``percentile``-th percentile of the map (monodepth2's display rule), so
    a few saturated pixels do not wash the rest out.
    """
    d = _as_map(disp, "disp")
    finite = d[np.isfinite(d)]
    if vmax is None:
        vmax = float(np.percentile(finite, percentile)) if finite.size else 1.0
    return colorize(d, 0.0, vmax if vmax > 0 else 1.0, cmap)


def colorize_depth(depth, vmin: float | None = None, vmax: float | None = None, cmap: str = "magma",
                   invalid_rgb: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """Depth in metres -> uint8 RGB, near bright, far dark, colours linear in inverse depth.

    Pixels with depth <= 0 or non-finite (no ground truth) get ``invalid_rgb``. ``vmin``/``vmax``
    (metres) default to the 5th / 95th percentiles of the valid depths; pass the same values to
    colour a prediction and its ground truth alike.
    """
    z = _as_map(depth, "depth")
    valid = np.isfinite(z) & (z > 0)
    if vmin is None or vmax is None:
        vals = z[valid]
        lo, hi = (np.percentile(vals, [5, 95]) if vals.size else (1.0, 80.0))
        vmin = float(lo) if vmin is None else vmin
        vmax = float(hi) if vmax is None else vmax
    vmin = max(float(vmin), 1e-6)
    vmax = max(float(vmax), vmin * (1 + 1e-6))
    inv = np.where(valid, 1.0 / np.where(valid, z, 1.0), np.nan)
    return colorize(inv, 1.0 / vmax, 1.0 / vmin, cmap, invalid=~valid, invalid_rgb=invalid_rgb)


def abs_rel_error_map(gt, pred, min_depth: float = 1e-3, max_depth: float = 80.0) -> np.ndarray:
    """Per-pixel ``|pred - gt| / gt`` where the ground truth is valid, NaN elsewhere."""
    g, p = _as_map(gt, "gt"), _as_map(pred, "pred")
    if g.shape != p.shape:
        raise ValueError(f"abs_rel_error_map: gt {g.shape} and pred {p.shape} must have one shape")
    valid = np.isfinite(g) & (g > min_depth) & (g < max_depth)
    p = np.clip(p, min_depth, max_depth)
    return np.where(valid, np.abs(p - np.where(valid, g, 1.0)) / np.where(valid, g, 1.0), np.nan)


def colorize_error(error, vmax: float = 0.5, cmap: str = "RdYlGn_r", invalid_rgb: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """Relative error (e.g. :func:`abs_rel_error_map`) -> uint8 RGB: green 0, yellow ``vmax/2``, red ``>= vmax``; NaN -> ``invalid_rgb``."""
    e = _as_map(error, "error")
    return colorize(e, 0.0, vmax, cmap, invalid=~np.isfinite(e), invalid_rgb=invalid_rgb)


def splat_sparse_depth(depth, radius: int = 1) -> np.ndarray:
    """Sparse depth (LiDAR, 0 = none) with every point grown to a ``(2 r + 1)^2`` square for display.

    Where grown points overlap the nearer one wins (a max filter on inverse depth). Dense maps
    pass through unchanged apart from their empty pixels.
    """
    import cv2

    z = _as_map(depth, "depth").astype(np.float32)
    if radius <= 0:
        return z
    valid = np.isfinite(z) & (z > 0)
    inv = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0).astype(np.float32)
    inv = cv2.dilate(inv, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return np.where(inv > 0, 1.0 / np.maximum(inv, 1e-12), 0.0).astype(np.float32)


def _as_rgb_image(image) -> np.ndarray:
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    im = np.asarray(image)
    if im.ndim == 4 and im.shape[0] == 1:
        im = im[0]
    if im.ndim == 3 and im.shape[0] == 3 and im.shape[-1] != 3:
        im = np.transpose(im, (1, 2, 0))
    if im.ndim != 3 or im.shape[-1] != 3:
        raise ValueError(f"image: expected H x W x 3 or 3 x H x W, got shape {np.shape(image)}")
    if im.dtype != np.uint8:
        im = (np.clip(im, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return im


def _resize_rgb(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    if rgb.shape[:2] == tuple(hw):
        return rgb
    return cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def _depth_range(gt_depth, pred_depth, vmin: float | None, vmax: float | None) -> tuple[float, float]:
    """The colour range (metres) of a prediction and its ground truth: given values win, else the 5th-95th
    percentiles of the ground truth's valid depths (of the prediction's without ground truth)."""
    if vmin is not None and vmax is not None:
        return float(vmin), float(vmax)
    ref = _as_map(gt_depth if gt_depth is not None else pred_depth, "depth")
    vals = ref[np.isfinite(ref) & (ref > 0)]
    lo, hi = np.percentile(vals, [5, 95]) if vals.size else (1.0, 80.0)
    return (float(lo) if vmin is None else float(vmin)), (float(hi) if vmax is None else float(vmax))


def depth_panels(image, pred_depth, gt_depth=None, vmin: float | None = None, vmax: float | None = None,
                 error_vmax: float = 0.5, splat_radius: int = 1) -> dict[str, np.ndarray]:
    """The report's panels as uint8 RGB arrays at the prediction's resolution.

    ``{"input", "prediction", "ground truth", "abs rel error"}`` (the last two only with
    ``gt_depth``, which must have ``pred_depth``'s shape: evaluate at the GT resolution). Depths
    share one colour scale (``vmin``/``vmax`` default to the ground truth's 5th-95th percentiles);
    sparse LiDAR points are grown by ``splat_radius`` pixels to be visible.
    """
    pred = _as_map(pred_depth, "pred_depth")
    panels = {"input": _resize_rgb(_as_rgb_image(image), pred.shape)}
    if gt_depth is not None:
        gt = _as_map(gt_depth, "gt_depth")
        if gt.shape != pred.shape:
            raise ValueError(f"depth_panels: gt_depth {gt.shape} and pred_depth {pred.shape} must have one shape")
        vmin, vmax = _depth_range(gt, pred, vmin, vmax)
    panels["prediction"] = colorize_depth(pred, vmin, vmax)
    if gt_depth is not None:
        gt_shown = splat_sparse_depth(gt, splat_radius)
        panels["ground truth"] = colorize_depth(gt_shown, vmin, vmax)
        # error of the prediction against the (grown) ground truth, where there is ground truth
        panels["abs rel error"] = colorize_error(abs_rel_error_map(gt_shown, pred), error_vmax)
    return panels


DEPTH_TICKS_M = (1, 2, 3, 5, 7, 10, 15, 20, 30, 40, 60, 80)  # colour-bar ticks of depth maps, metres


def add_depth_colorbar(fig: Figure, ax, vmin_m: float, vmax_m: float, cmap: str = "magma", label: str = "depth (m)"):
    """A colour bar beside ``ax`` for :func:`colorize_depth`'s colours on ``[vmin_m, vmax_m]``: the scale is
    linear in inverse depth, the ticks are labelled in metres. Returns the colour bar."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    vmin_m = max(float(vmin_m), 1e-6)
    vmax_m = max(float(vmax_m), vmin_m * (1 + 1e-6))
    mappable = ScalarMappable(Normalize(1.0 / vmax_m, 1.0 / vmin_m), cmap)
    ticks = [t for t in DEPTH_TICKS_M if vmin_m <= t <= vmax_m] or [round(vmin_m, 1), round(vmax_m, 1)]
    bar = fig.colorbar(mappable, ax=ax, fraction=0.046, pad=0.02, ticks=[1.0 / t for t in ticks])
    bar.ax.set_yticklabels([f"{t:g}" for t in ticks])
    bar.set_label(label)
    return bar


def add_error_colorbar(fig: Figure, ax, vmax: float = 0.5, cmap: str = "RdYlGn_r",
                       label: str = "Abs Rel |pred - gt| / gt"):
    """A colour bar beside ``ax`` for :func:`colorize_error`'s colours (a fraction of the true depth, 0 to ``vmax``)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    bar = fig.colorbar(ScalarMappable(Normalize(0.0, float(vmax)), cmap), ax=ax, fraction=0.046, pad=0.02)
    bar.set_label(label)
    return bar


def plot_depth_panels(rows: Sequence[dict], titles: Sequence[str] | None = None, panel_width: float = 3.2,
                      dpi: int = 80) -> Figure:
    """A figure of one row per example, one column per panel (input / prediction / GT / error), with a
    colour bar in metres beside each depth panel and one in fractions beside the error panel.

    ``rows``: dicts of ``image``, ``pred_depth`` and optionally ``gt_depth`` (the keyword arguments
    of :func:`depth_panels`), e.g. the ``examples`` of ``evaluate_drives`` mapped as
    ``dict(image=e["image"], pred_depth=e["depth"], gt_depth=e["gt"])``. Four panels of the default
    ``panel_width`` make a figure about 1000 px wide at the default ``dpi``.
    """
    if not rows:
        raise ValueError("plot_depth_panels: no rows given")
    all_panels = [depth_panels(**r) for r in rows]
    n_cols = max(len(p) for p in all_panels)
    h, w = next(iter(all_panels[0].values())).shape[:2]
    fig = Figure(figsize=(panel_width * n_cols, panel_width * h / w * len(rows) + 0.5 * len(rows)), dpi=dpi,
                 layout="constrained")
    axes = fig.subplots(len(rows), n_cols, squeeze=False)
    for i, (row, panels) in enumerate(zip(rows, all_panels)):
        vmin, vmax = _depth_range(row.get("gt_depth"), row["pred_depth"], row.get("vmin"), row.get("vmax"))
        for j in range(n_cols):
            ax = axes[i, j]
            ax.set_axis_off()
            if j < len(panels):
                name, img = list(panels.items())[j]
                ax.imshow(img)
                label = name if titles is None or j else f"{titles[i]}: {name}"
                ax.set_title(label, fontsize=9)
                if name in ("prediction", "ground truth"):
                    add_depth_colorbar(fig, ax, vmin, vmax)
                elif name == "abs rel error":
                    add_error_colorbar(fig, ax, row.get("error_vmax", 0.5), label="Abs Rel")
    return fig


def plot_disparity_pairs(rows: Sequence[dict], titles: Sequence[str] | None = None, panel_width: float = 5.0,
                         dpi: int = 80, percentile: float = 95.0) -> Figure:
    """One row per example: the input beside its network disparity (a fraction of the image width, eq. 1),
    coloured as :func:`colorize_disparity` does, with a colour bar in that unit.

    ``rows``: dicts of ``image`` (any size; resized to the disparity's) and ``disp`` (``h x w``).
    """
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    if not rows:
        raise ValueError("plot_disparity_pairs: no rows given")
    h, w = _as_map(rows[0]["disp"], "disp").shape
    fig = Figure(figsize=(2 * panel_width, (panel_width * h / w + 0.5) * len(rows)), dpi=dpi, layout="constrained")
    axes = fig.subplots(len(rows), 2, squeeze=False)
    for i, row in enumerate(rows):
        d = _as_map(row["disp"], "disp")
        finite = d[np.isfinite(d)]
        vmax = float(np.percentile(finite, percentile)) if finite.size else 1.0
        vmax = vmax if vmax > 0 else 1.0
        axes[i, 0].imshow(_resize_rgb(_as_rgb_image(row["image"]), d.shape))
        axes[i, 1].imshow(colorize_disparity(d, vmax))
        for j, name in enumerate(("input", "disparity")):
            axes[i, j].set_axis_off()
            axes[i, j].set_title(name if titles is None or j else f"{titles[i]}: {name}", fontsize=9)
        bar = fig.colorbar(ScalarMappable(Normalize(0.0, vmax), "magma"), ax=axes[i, 1], fraction=0.046, pad=0.02)
        bar.set_label("disparity (fraction of width)")
    return fig


def read_train_log(path) -> list[dict]:
    """Records of a JSON-lines training log (one dict a line; blank lines skipped)."""
    path = Path(path)
    records = []
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.strip():
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{n}: not a JSON record ({exc.msg})") from exc
    return records


_X_KEYS = ("step", "iteration", "global_step", "epoch")
_SKIP_KEYS = {"step", "iteration", "global_step", "epoch", "time", "wall_s", "elapsed_s", "lr", "seconds", "kind",
              "n", "n_frames", "n_images", "samples_per_s", "steps_per_s"}


def plot_loss_curves(log, keys: Sequence[str] | None = None, x_key: str | None = None, log_y: bool = True,
                     dpi: int = 80, figsize=(6.0, 3.2)) -> Figure:
    """Loss curves from a training log (a ``train_log.jsonl`` path or its records).

    Plots every numeric field (or only ``keys``) against ``x_key`` (default: the first of step /
    iteration / global_step / epoch present, else the record index). Records with a ``"kind"``
    (``vdepth.train`` writes ``"train"`` and ``"val"``) give one curve per kind and field, labelled
    ``kind/field``; validation curves (kind ``val`` or a field starting with ``val``) are dashed with
    markers. Records missing a field are skipped for that curve.
    """
    records = read_train_log(log) if isinstance(log, (str, os.PathLike)) else list(log)
    if not records:
        raise ValueError("plot_loss_curves: the log has no records")
    if x_key is None:
        x_key = next((k for k in _X_KEYS if any(k in r for r in records)), None)
    series: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for i, r in enumerate(records):
        kind = str(r.get("kind", ""))
        for k, v in r.items():
            if (keys is not None and k not in keys) or (keys is None and k in _SKIP_KEYS):
                continue
            if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                series.setdefault((kind, k), []).append((r.get(x_key, i) if x_key else i, float(v)))
    if not series:
        raise ValueError(f"plot_loss_curves: no numeric field to plot (asked for {list(keys) if keys else 'all'})")
    fig = Figure(figsize=figsize, dpi=dpi)
    ax = fig.subplots()
    for (kind, k), pts in series.items():
        xs, ys = zip(*pts)
        is_val = kind == "val" or k.startswith("val")
        ax.plot(xs, ys, "--o" if is_val else "-", markersize=3, linewidth=1.2, label=f"{kind}/{k}" if kind else k)
    if log_y and all(y > 0 for pts in series.values() for _, y in pts):
        ax.set_yscale("log")
    ax.set_xlabel(x_key or "record")
    ax.set_ylabel("value")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=9, ncol=2)
    fig.tight_layout()
    return fig


def plot_metric_bars(labels: Sequence[str], values: dict[str, Sequence[float | None]],
                     references: dict[str, float] | None = None, ylabel: str = "Abs Rel (lower is better)",
                     title: str | None = None, dpi: int = 80, figsize=(8.0, 4.0)) -> Figure:
    """Grouped bar chart: one group per label (e.g. an ablation variant), one bar per series of ``values``.

    ``values[name][i]`` is series ``name``'s value for ``labels[i]`` (None or NaN: no bar). Each bar
    is annotated with its value; ``references`` (name -> value) are drawn as dotted horizontal lines,
    e.g. the constant-depth predictor every variant must beat. Used by ``vdepth ablate``.
    """
    labels = list(labels)
    if not labels or not values:
        raise ValueError("plot_metric_bars: expected at least one label and one series")
    for name, vals in values.items():
        if len(vals) != len(labels):
            raise ValueError(f"plot_metric_bars: series {name!r} has {len(vals)} values for {len(labels)} labels")
    fig = Figure(figsize=figsize, dpi=dpi)
    ax = fig.subplots()
    n = len(values)
    width = 0.8 / n
    x = np.arange(len(labels), dtype=np.float64)
    for k, (name, vals) in enumerate(values.items()):
        ys = np.array([np.nan if v is None else float(v) for v in vals])
        pos = x - 0.4 + width * (k + 0.5)
        bars = ax.bar(pos[np.isfinite(ys)], ys[np.isfinite(ys)], width, label=name)
        ax.bar_label(bars, fmt="%.3f", fontsize=9, padding=1, rotation=90)
    for j, (name, v) in enumerate((references or {}).items()):
        ax.axhline(float(v), color=f"C{n + j}", linestyle=":", linewidth=1.2, label=f"{name} ({float(v):.3f})")
    ax.set_xticks(x, labels, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.margins(y=0.25)
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=9, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return fig


def plot_make3d(examples: Sequence[dict], vmax: float | None = None, panel_width: float = 3.2, dpi: int = 80,
                cmap: str = "magma_r") -> Figure:
    """The paper's Fig. 7 layout: one row per Make3D image -- photograph, predicted depth, laser depth --
    the two depths on one colour scale with a colour bar in metres (near bright, far dark).

    ``examples``: dicts of ``image`` (H x W x 3), ``pred_depth`` and ``gt_depth`` (metres, any
    resolution: both are drawn over the photograph's extent), optionally ``name``, e.g. the
    ``examples`` of :func:`vdepth.make3d_eval.evaluate_make3d`. ``vmax`` defaults, per row, to the 95th
    percentile of the laser depth (Make3D caps it at 80 m).
    """
    if not examples:
        raise ValueError("plot_make3d: no examples given")
    h, w = np.asarray(examples[0]["image"]).shape[:2]
    fig = Figure(figsize=(3 * panel_width + 1.0, len(examples) * (panel_width * h / w + 0.45)), dpi=dpi)
    axes = fig.subplots(len(examples), 3, squeeze=False)
    for row, ex in zip(axes, examples):
        image = _as_rgb_image(ex["image"])
        pred, gt = _as_map(ex["pred_depth"], "pred_depth"), _as_map(ex["gt_depth"], "gt_depth")
        hi = vmax if vmax is not None else float(np.percentile(gt[np.isfinite(gt) & (gt > 0)], 95))
        extent = (0, image.shape[1], image.shape[0], 0)
        row[0].imshow(image, extent=extent)
        for ax, depth in ((row[1], pred), (row[2], gt)):
            shown = ax.imshow(depth, cmap=cmap, vmin=0.0, vmax=hi, extent=extent, interpolation="nearest")
        fig.colorbar(shown, ax=list(row[1:]), fraction=0.04, pad=0.02).set_label("depth (m)", fontsize=9)
        for ax, title in zip(row, (ex.get("name", "photograph"), "predicted (median-scaled)", "laser")):
            ax.set_axis_off()
            ax.set_title(title, fontsize=9)
    return fig


def show_map(ax, values, label: str, cmap: str = "magma", vmin: float | None = None, vmax: float | None = None,
             valid=None, title: str | None = None):
    """Draw one ``H x W`` map on ``ax`` with a colour bar labelled ``label`` (say the unit: m, px, ...).

    Pixels where ``valid`` is false (or that are NaN) are drawn light grey: "no value". Returns the image.
    """
    values = _as_map(values, "values").astype(np.float64)
    if valid is not None:
        values = np.where(_as_map(valid, "valid").astype(bool), values, np.nan)
    shown = ax.imshow(values, cmap=colormaps[cmap].with_extremes(bad="0.8"), vmin=vmin, vmax=vmax,
                      interpolation="nearest")
    ax.figure.colorbar(shown, ax=ax, fraction=0.025, pad=0.01, label=label)
    ax.set_axis_off()
    if title is not None:
        ax.set_title(title)
    return shown


def redraw_on_change(draw, **sliders):
    """Sliders that call ``draw(**values)`` when one moves, nothing before (the notebook draws the default above).

    ``sliders``: ipywidgets value widgets named like ``draw``'s arguments. Returns the widget box to display.
    """
    import ipywidgets

    out = ipywidgets.Output()

    def redraw(_change=None):
        with out:
            out.clear_output(wait=True)
            draw(**{name: slider.value for name, slider in sliders.items()})

    for slider in sliders.values():
        slider.observe(redraw, names="value")
    return ipywidgets.VBox([*sliders.values(), out])


def save_figure(fig: Figure, path, dpi: int | None = None) -> Path:
    """Save ``fig`` atomically (temporary file in the same folder, then ``os.replace``); returns the path."""
    path = Path(path)
    with atomic_path(path, suffix=path.suffix) as tmp:  # savefig picks the format from the suffix
        fig.savefig(tmp, dpi=dpi or fig.dpi, bbox_inches="tight")
    return path
