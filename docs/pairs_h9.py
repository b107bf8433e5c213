"""How far apart the draws of one setting fall: metric Abs Rel against LiDAR of every network of some
``vdepth demo`` runs, alone and two at a time, on frames of a training drive.

A run of the KITTI preset trains two networks whose depths are averaged (``runtime.members``), and each
member's training depends on its seed alone, so any two networks of several runs of one setting are a draw
of it. For the held-out end of drive 0009 (H9 of docs/results.md):

    python docs/pairs_h9.py --runs runs/demo runs/demo_s2 runs/demo_s4 --data $VDEPTH_KITTI_ROOT \\
        --drive 2011_09_26_drive_0009_sync --frames 39-50 --below 0.1638 0.1678

Prints one JSON line per network and per pair (``vdepth evaluate``'s metric Abs Rel and d<1.25, flip
post-processing as its default), then the pairs' mean, standard deviation and range and, with ``--below``,
how many pairs lie below each threshold. With ``--subsets K``, also what a setting judged on K networks of
its own can show: for every choice of K of the networks, the mean over its K (K - 1) / 2 pairs, and those
means' mean, standard deviation, range and 5th percentile (a null setting's K-network mean falls below that
one time in twenty). Choose the frames on a training drive; an evaluation drive chooses nothing.

With ``--versus DRIVE`` every network and pair is also scored on all frames with LiDAR of ``DRIVE`` (each JSON
line gains ``versus_abs_rel`` and ``versus_a1``), and two more lines say how well the ranking of the pairs by
Abs Rel on ``--drive`` predicts their ranking there, by Abs Rel and by d<1.25: Pearson's and Spearman's
correlation over the pairs, and in what share of the comparisons of two pairs the better on ``--drive`` is
also the better on ``DRIVE``. That measures the judge on a setting's own seed spread; recorded, it chooses
nothing.
"""
from __future__ import annotations

import argparse
import itertools
import json
import statistics
from pathlib import Path

import numpy as np
import torch

from vdepth.data.kitti import find_drives, get_drive
from vdepth.data.splits import parse_frame_range
from vdepth.evaluate import evaluate_drives
from vdepth.inference import load_for_inference


def run_networks(run: Path) -> list[Path]:
    """``train/last.pt`` and each ``train_member*/last.pt`` of a ``vdepth demo`` folder, in member order."""
    found = [run / "train" / "last.pt"] + sorted(run.glob("train_member*/last.pt"),
                                                  key=lambda p: int(p.parent.name.removeprefix("train_member")))
    missing = [str(p) for p in found if not p.is_file()]
    if missing:
        raise SystemExit(f"pairs_h9: {run}: no {missing[0]} (a vdepth demo folder holds train/last.pt)")
    return found


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", required=True, help="vdepth demo folders (each with train/, train_member1/, ...)")
    ap.add_argument("--data", required=True, help="KITTI raw root")
    ap.add_argument("--drive", required=True, help="a drive with velodyne_points, e.g. 2011_09_26_drive_0009_sync")
    ap.add_argument("--frames", required=True, help="FIRST-LAST frame numbers (a training drive's held-out end)")
    ap.add_argument("--below", nargs="*", type=float, default=[], metavar="T", help="count the pairs below each T")
    ap.add_argument("--subsets", type=int, default=None, metavar="K",
                    help="also the mean over the pairs of every K of the networks (K >= 2)")
    ap.add_argument("--versus", metavar="DRIVE", default=None,
                    help="also score every network and pair on all LiDAR frames of DRIVE and print how well "
                         "--drive's ranking of the pairs predicts DRIVE's")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.subsets is not None and args.subsets < 2:
        raise SystemExit(f"pairs_h9: --subsets: expected K >= 2 networks, got {args.subsets}")
    torch.set_num_threads(args.threads)
    drives = find_drives(args.data)
    drive = get_drive(drives, args.drive)
    versus = get_drive(drives, args.versus) if args.versus else None
    span = parse_frame_range(args.frames)
    nets = [(f"{Path(run).name}:{i}", p) for run in args.runs for i, p in enumerate(run_networks(Path(run)))]
    if args.subsets is not None and args.subsets > len(nets):
        raise SystemExit(f"pairs_h9: --subsets {args.subsets}: only {len(nets)} networks in --runs")
    records, raw, raw_versus = [], [], []
    for group in [(n,) for n in nets] + list(itertools.combinations(nets, 2)):
        net, _, height, width = load_for_inference([p for _, p in group])
        res = evaluate_drives(net, args.data, drives=[drive.name], frame_span=span, height=height, width=width,
                              median_scaling=False)
        m = res["mean"]["metric"]
        rec = {"networks": [label for label, _ in group], "abs_rel": round(m["abs_rel"], 4),
               "a1": round(m["a1"], 3), "n_frames": res["settings"]["n_frames"]}
        if versus is not None:
            mv = evaluate_drives(net, args.data, drives=[versus.name], height=height, width=width,
                                 median_scaling=False)["mean"]["metric"]
            rec.update(versus_abs_rel=round(mv["abs_rel"], 4), versus_a1=round(mv["a1"], 3))
            raw_versus.append(lower_is_better(mv))
        records.append(rec)
        raw.append(m["abs_rel"])
        print(json.dumps(rec), flush=True)
    pairs = [v for r, v in zip(records, raw) if len(r["networks"]) == 2]  # unrounded
    if len(pairs) > 1:
        line = (f"{len(pairs)} pairs: mean {statistics.mean(pairs):.4f}, sd {statistics.stdev(pairs):.4f}, "
                f"range {min(pairs):.4f}-{max(pairs):.4f}")
        line += "".join(f"; {sum(p < t for p in pairs)} below {t:g}" for t in args.below)
        print(line)
    if args.subsets is not None:
        print(subsets_line([label for label, _ in nets], records, raw, args.subsets))
    if versus is not None and len(pairs) > 2:
        pairs_versus = [v for r, v in zip(records, raw_versus) if len(r["networks"]) == 2]
        for k, what in enumerate(("Abs Rel", "d<1.25 (higher is better)")):
            print(f"{len(pairs)} pairs, Abs Rel on {drive.name} {args.frames} against {what} on {versus.name}: "
                  + agreement_line(pairs, [v[k] for v in pairs_versus]))
    return records


def lower_is_better(metric: dict) -> tuple[float, float]:
    """``(Abs Rel, -d<1.25)`` of a metrics dict: both lower for the better depth, as the rankings compare them."""
    return metric["abs_rel"], -metric["a1"]


def agreement_line(x: list[float], y: list[float]) -> str:
    """How well the values ``x`` rank as ``y`` do: Pearson's r, Spearman's rho (Pearson's r of the ranks; ties
    take the mean rank) and the share of the pairs (i, j) whose order in ``x`` is their order in ``y`` (ties
    in either count as half)."""
    x, y = np.asarray(x, float), np.asarray(y, float)

    def ranks(v):
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=float)
        for value in np.unique(v):  # ties: the mean of their ranks
            r[v == value] = r[v == value].mean()
        return r

    pearson = float(np.corrcoef(x, y)[0, 1])
    spearman = float(np.corrcoef(ranks(x), ranks(y))[0, 1])
    i, j = np.triu_indices(len(x), k=1)
    product = np.sign(x[i] - x[j]) * np.sign(y[i] - y[j])
    same = float(np.mean(np.where(product == 0, 0.5, product > 0)))
    return (f"Pearson r {pearson:.2f}, Spearman rho {spearman:.2f}; the lower of two pairs on the first is the "
            f"lower on the second in {100 * same:.0f}% of the {len(i)} comparisons")


def subsets_line(labels: list[str], records: list[dict], raw: list[float], k: int) -> str:
    """One line: over every choice of ``k`` of the networks ``labels``, the mean of its pairs' Abs Rel
    (unrounded ``raw``, one per record), then those means' mean, sd, range and 5th percentile."""
    pair_value = {tuple(r["networks"]): v for r, v in zip(records, raw) if len(r["networks"]) == 2}
    means = [statistics.mean(pair_value[pair] for pair in itertools.combinations(chosen, 2))
             for chosen in itertools.combinations(labels, k)]
    sd = statistics.stdev(means) if len(means) > 1 else 0.0
    return (f"{len(means)} choices of {k} networks, mean of their pairs: mean {statistics.mean(means):.4f}, "
            f"sd {sd:.4f}, range {min(means):.4f}-{max(means):.4f}, 5th percentile {np.percentile(means, 5):.4f}")


if __name__ == "__main__":
    main()
