"""Before/after on a busy machine: run two bench commands alternately (A B A B ...) and print the median ratio.

    python bench/ab.py --rounds 5 --key cpu_ms_per_step \\
        --a "python /tmp/before/bench/train_step.py --threads 1" --b "python bench/train_step.py --threads 1"

Each command must print JSON lines; the first line holding ``--key`` is read. Prints one line per run
(``{"bench": "ab_run", "side", "round", KEY, "load_avg_1m"}``) and a summary
(``{"bench": "ab", "ratio_median"`` = median over rounds of B / A, ``"a_median"``, ``"b_median"``, ...}``).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys


def _value(stdout: str, key: str) -> float:
    for line in stdout.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and key in rec:
            return float(rec[key])
    raise ValueError(f"no JSON line with {key!r} in the output")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--a", required=True, help="the 'before' command")
    p.add_argument("--b", required=True, help="the 'after' command")
    p.add_argument("--key", default="cpu_ms_per_step", help="the JSON field compared")
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)
    vals = {"a": [], "b": []}
    load_start = os.getloadavg()[0]
    for r in range(args.rounds):
        for side in ("a", "b"):
            cmd = getattr(args, side)
            out = subprocess.run(shlex.split(cmd), capture_output=True, text=True)
            if out.returncode != 0:
                print(f"ab: {side} failed ({cmd}):\n{out.stderr[-2000:]}", file=sys.stderr)
                return 1
            v = _value(out.stdout, args.key)
            vals[side].append(v)
            print(json.dumps({"bench": "ab_run", "side": side, "round": r, args.key: v,
                              "load_avg_1m": round(os.getloadavg()[0], 2)}), flush=True)
    ratios = [b / a for a, b in zip(vals["a"], vals["b"])]
    print(json.dumps({"bench": "ab", "key": args.key, "rounds": args.rounds, "ratio_median": round(statistics.median(ratios), 3),
                      "ratios": [round(x, 3) for x in ratios], "a_median": round(statistics.median(vals["a"]), 1),
                      "b_median": round(statistics.median(vals["b"]), 1), "load_avg_1m_start": round(load_start, 2),
                      "load_avg_1m_end": round(os.getloadavg()[0], 2), "a": args.a, "b": args.b}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
