"""bench/ scripts print the JSON lines they promise: augment.py on a tiny KITTI tree, compare_sfmlearner.py
against a miniature of the anchor's API (the real anchor is not part of this repository), profile_step.py."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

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


FAKE_ANCHOR = {  # the API bench/compare_sfmlearner.py imports from an SfmLearner-Pytorch checkout, in miniature
    "models/__init__.py": '''
import torch, torch.nn as nn
class DispNetS(nn.Module):
    def __init__(self):
        super().__init__(); self.c = nn.Conv2d(3, 1, 3, padding=1)
    def init_weights(self): pass
    def forward(self, x):
        d = torch.sigmoid(self.c(x)) + 0.01
        return (d, d[..., ::2, ::2]) if self.training else d
class PoseExpNet(nn.Module):
    def __init__(self, nb_ref_imgs=2, output_exp=False):
        super().__init__(); self.n = nb_ref_imgs; self.c = nn.Conv2d(3 * (1 + nb_ref_imgs), 6 * nb_ref_imgs, 3, padding=1)
    def init_weights(self): pass
    def forward(self, tgt, refs):
        y = self.c(torch.cat([tgt, *refs], 1))
        pose = 0.01 * y.mean((2, 3)).view(-1, self.n, 6)
        m = torch.sigmoid(y[:, :self.n])
        return [m, m[..., ::2, ::2]], pose
''',
    "inverse_warp.py": "def inverse_warp(img, depth, pose, intrinsics, rotation_mode='euler', padding_mode='zeros'):\n"
                       "    return img, None\n",
    "loss_functions.py": '''
from inverse_warp import inverse_warp
def photometric_reconstruction_loss(tgt, refs, K, depth, mask, pose, rotation_mode='euler', padding_mode='zeros'):
    return sum((d.mean() - tgt.mean()).abs() + pose.abs().mean() for d in depth), None, None
def explainability_loss(mask):
    return sum((1 - m).mean() for m in mask)
def smooth_loss(depth):
    return sum(d.abs().mean() for d in depth)
''',
}


def test_compare_sfmlearner_alternates_and_reports_ratios(tmp_path):
    anchor = tmp_path / "SfmLearner-Pytorch"
    for rel, text in FAKE_ANCHOR.items():
        (anchor / rel).parent.mkdir(parents=True, exist_ok=True)
        (anchor / rel).write_text(text)
    out = subprocess.run([sys.executable, str(BENCH / "compare_sfmlearner.py"), "--anchor", str(anchor), "--rounds", "1",
                          "--height", "64", "--width", "128", "--batch", "2", "--warmup", "0", "--steps", "1", "--runs", "1",
                          "--set", "model.base_channels=4", "--set", "model.n_levels=4"],
                         capture_output=True, text=True, timeout=300, check=True)
    records = [json.loads(line) for line in out.stdout.splitlines()]
    runs = [r for r in records if r["bench"] == "compare_sfmlearner_run"]
    assert [(r["task"], r["side"]) for r in runs] == [("train", "anchor"), ("train", "vdepth"),
                                                       ("inference", "anchor"), ("inference", "vdepth")]
    assert all(r["peak_rss_mb"] > 0 and r["threads"] == 1 for r in runs)
    summaries = {r["task"]: r for r in records if r["bench"] == "compare_sfmlearner"}
    train = summaries["train"]
    assert train["ratio_median"] == pytest.approx(runs[1]["ms_per_step"] / runs[0]["ms_per_step"], rel=1e-2)
    assert "load_avg_1m_start" in train and summaries["inference"]["vdepth_ms_per_image_median"] > 0
    # a folder that is not the anchor is refused before anything runs, naming what is missing
    (anchor / "loss_functions.py").unlink()
    bad = subprocess.run([sys.executable, str(BENCH / "compare_sfmlearner.py"), "--anchor", str(anchor)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "loss_functions.py not found" in bad.stderr


def test_profile_step_attributes_the_step_to_parts():
    out = subprocess.run([sys.executable, str(BENCH / "profile_step.py"), "--height", "64", "--width", "128", "--batch", "2",
                          "--steps", "1", "--set", "model.base_channels=4", "--set", "model.n_levels=4"],
                         capture_output=True, text=True, timeout=300, check=True)
    records = {r["part"]: r for r in map(json.loads, (line for line in out.stdout.splitlines() if line.startswith("{")))}
    for part in ("DepthNet: encoder", "DepthNet: decoder, heads, padding", "PoseMaskNet: mask decoder",
                 "loss: temporal (eq. 4-7, 9: warps, L_vs)", "loss: stereo (eq. 2-3: warps, L_ap, L_lr)", "optimizer (Adam)"):
        assert records[part]["total_ms"] > 0, part
    assert records["DepthNet: encoder"]["backward_ms"] > 0  # backward ops are charged to their forward's part
    assert sum(r["share"] for r in records.values()) == pytest.approx(1.0, abs=0.01)
