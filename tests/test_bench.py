"""bench/augment.py runs on a tiny KITTI tree and prints one JSON line per augmentation variant."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tiny_kitti import make_tiny_kitti

BENCH = Path(__file__).resolve().parent.parent / "bench"


def test_augment_bench_prints_one_line_per_variant(tmp_path):
    root = make_tiny_kitti(tmp_path / "kitti", n_frames=6, height=24, width=40)
    out = subprocess.run([sys.executable, str(BENCH / "augment.py"), "--root", str(root), "--height", "24",
                          "--width", "40", "--passes", "1"], capture_output=True, text=True, timeout=120, check=True)
    records = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["variant"] for r in records] == ["flip_colour", "+zoom", "+occluder", "+zoom+occluder",
                                               "+zoom+occluder+hints"]
    assert all(r["bench"] == "augment" and r["items"] == 4 and r["ms_per_item"] > 0 for r in records)
    assert records[3]["zoom_prob"] == 0.5 and records[3]["occluder_prob"] == 0.5
    assert records[4]["stereo_hints"] is True and "stereo_hints" not in records[3]
    missing = subprocess.run([sys.executable, str(BENCH / "augment.py"), "--root", str(tmp_path / "none")],
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "not found" in missing.stderr
