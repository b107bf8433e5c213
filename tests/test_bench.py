"""bench/ scripts print the JSON lines they promise: augment.py on a tiny KITTI tree, compare_sfmlearner.py
against a miniature of the anchor's API (the real anchor is not part of this repository), profile_step.py."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tiny_kitti import DATE, add_velodyne, make_tiny_kitti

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


def test_augment_bench_times_the_ground_truth_training_items_skip_on_a_lidar_drive(tmp_path):
    root = make_tiny_kitti(tmp_path / "kitti", n_frames=6, height=24, width=40)
    add_velodyne(root / DATE / f"{DATE}_drive_0001_sync", range(6))
    out = subprocess.run([sys.executable, str(BENCH / "augment.py"), "--root", str(root), "--height", "24",
                          "--width", "40", "--passes", "1"], capture_output=True, text=True, timeout=120, check=True)
    records = [json.loads(line) for line in out.stdout.splitlines()]
    assert records[-1]["variant"] == "+zoom+occluder+hints+gt" and records[-1]["with_gt"] is True
    assert len(records) == 6 and "with_gt" not in records[-2]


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


def test_inference_bench_jit_runs_the_same_network():
    """--jit times a traced, frozen, optimize_for_inference copy; its disparity is the eager network's."""
    out = subprocess.run([sys.executable, str(BENCH / "inference.py"), "--height", "64", "--width", "96", "--base-channels", "8",
                          "--threads", "1", "--runs", "1", "--warmup", "0", "--optimize", "--jit"],
                         capture_output=True, text=True, timeout=180, check=True)
    (rec,) = [json.loads(line) for line in out.stdout.splitlines()]
    assert rec["jit"] is True and rec["optimize"] is True and rec["ms_per_image"] > 0
    assert rec["max_abs_diff"] < 1e-5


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


# --- bench/compare_sfmlearner_depth.py: the anchor's data layout, its run stopped on time, its scoring ---

FAKE_DEPTH_ANCHOR = {  # what compare_sfmlearner_depth.py uses of an SfmLearner-Pytorch checkout, in miniature
    "models/__init__.py": '''
import torch, torch.nn as nn
class DispNetS(nn.Module):
    """A constant disparity (its weight), refusing any input but the anchor's normalised 416 x 128 image."""
    def __init__(self):
        super().__init__(); self.w = nn.Parameter(torch.tensor(0.25))
    def forward(self, x):
        assert x.shape[1:] == (3, 128, 416) and x.min() >= -1 and x.max() <= 1 and x.min() < -0.1, x.shape
        return self.w * torch.ones(x.shape[0], 1, 128, 416)
''',
    "datasets/sequence_folders.py": "",
    # its train.py's outputs, in the same places: checkpoints/<run>/ progress_log_full.csv (a row per step)
    # and dispnet_checkpoint.pth.tar ({'epoch': epoch + 1, 'state_dict': ...}) after every --epoch-size steps
    "train.py": '''
import os, sys, time, torch, models
from pathlib import Path
data = Path(sys.argv[1]); epoch_size = int(sys.argv[sys.argv.index("--epoch-size") + 1])
assert sys.argv[2:8] == ["-b4", "-m0.2", "-s0.1", "--sequence-length", "3", "--log-output"], sys.argv
assert os.environ["OMP_NUM_THREADS"] == "1" and (data / "train.txt").is_file()
out = Path("checkpoints") / "run"; out.mkdir(parents=True)
(out / "progress_log_full.csv").write_text("train_loss\\tphoto_loss\\n")
net, epoch = models.DispNetS(), 0
try:
    while True:
        for _ in range(epoch_size):
            time.sleep(0.05)
            with open(out / "progress_log_full.csv", "a") as f: f.write("1.0\\t1.0\\n")
        epoch += 1
        torch.save({"epoch": epoch, "state_dict": net.state_dict()}, out / "dispnet_checkpoint.pth.tar")
except KeyboardInterrupt:  # a checkpoint written after the budget: the bench must not score it
    torch.save({"epoch": 999, "state_dict": net.state_dict()}, out / "dispnet_checkpoint.pth.tar")
''',
}


def _fake_depth_anchor(tmp_path) -> Path:
    anchor = tmp_path / "SfmLearner-Pytorch"
    for rel, text in FAKE_DEPTH_ANCHOR.items():
        (anchor / rel).parent.mkdir(parents=True, exist_ok=True)
        (anchor / rel).write_text(text)
    return anchor


def _tiny_protocol(tmp_path):
    from tiny_kitti import add_velodyne, make_drive

    root = make_tiny_kitti(tmp_path / "kitti", drives=("0001", "0009"), n_frames=8, height=24, width=40)
    add_velodyne(make_drive(root, "0016", n_frames=3, height=24, width=40, seed=5), range(3))
    sets = [f"data.root={root}", 'data.train_drives=["2011_09_26_drive_0001_sync","2011_09_26_drive_0009_sync"]',
            'data.eval_drives=["2011_09_26_drive_0016_sync"]', "data.holdout_frames=3"]
    return root, sets


def _load_depth_bench():
    import importlib.util
    spec = importlib.util.spec_from_file_location("compare_sfmlearner_depth", BENCH / "compare_sfmlearner_depth.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compare_sfmlearner_depth_shim_gives_the_anchor_matplotlibs_get_cmap(tmp_path):
    shim = _load_depth_bench().write_matplotlib_shim(tmp_path / "shim")
    code = ("import matplotlib.cm as cm; c = cm.get_cmap('magma', 8); "
            "print(c.name, c.N, cm.get_cmap('magma') is not None)")
    env = dict(os.environ, PYTHONPATH=str(shim), MPLBACKEND="Agg")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["magma", "8", "True"]


def test_compare_sfmlearner_depth_exports_the_anchors_layout(tmp_path):
    import cv2
    import numpy as np
    from tiny_kitti import tiny_P
    from vdepth.config import load_config

    bench = _load_depth_bench()
    root, sets = _tiny_protocol(tmp_path)
    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "kitti_subset_cpu.toml", sets)
    out = tmp_path / "anchor_data"
    info = bench.export_training_frames(cfg, out)
    scenes = [f"2011_09_26_drive_{d}_sync_{c}" for d in ("0001", "0009") for c in ("02", "03")]
    assert (out / "train.txt").read_text().split() == scenes
    assert (out / "val.txt").read_text().split() == [f"2011_09_26_drive_{d}_sync_02_holdout" for d in ("0001", "0009")]
    assert info["train_frames"] == 4 * 5 and info["val_frames"] == 2 * 3
    # the last holdout_frames frames of each drive are never in a training folder
    assert sorted(p.name for p in (out / scenes[0]).glob("*.jpg")) == [f"{i:010d}.jpg" for i in range(5)]
    assert sorted(p.name for p in (out / "2011_09_26_drive_0009_sync_02_holdout").glob("*.jpg")) == \
        [f"{i:010d}.jpg" for i in range(5, 8)]
    assert cv2.imread(str(out / scenes[1] / "0000000004.jpg")).shape == (128, 416, 3)
    for scene, cam in ((scenes[0], 2), (scenes[1], 3)):
        K = np.loadtxt(out / scene / "cam.txt")
        expected = tiny_P(24, 40, cam)[:, :3] * np.array([[416 / 40], [128 / 24], [1.0]])
        np.testing.assert_allclose(K, expected, rtol=1e-9)
    # right image of the tiny drives = the left shifted 3 px: the exported folders differ
    assert not np.array_equal(cv2.imread(str(out / scenes[0] / "0000000000.jpg")),
                              cv2.imread(str(out / scenes[1] / "0000000000.jpg")))


def test_compare_sfmlearner_depth_stops_the_anchor_on_time_and_scores_it(tmp_path):
    import numpy as np
    from vdepth.data import kitti
    from vdepth.metrics import image_depth_metrics

    root, sets = _tiny_protocol(tmp_path)
    anchor = _fake_depth_anchor(tmp_path)
    # 15 s: the fake's start alone (torch, and matplotlib through the shim) took over 5 s on a busy 2-core CI machine
    cmd = [sys.executable, str(BENCH / "compare_sfmlearner_depth.py"), "--anchor", str(anchor), "--minutes", "0.25",
           "--epoch-size", "3", "--out", str(tmp_path / "out")] + [a for s in sets for a in ("--set", s)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr
    records = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    trained = next(r for r in records if r["bench"] == "compare_sfmlearner_depth_train")
    assert trained["stopped_by"] == "SIGINT" and 14.5 < trained["wall_s_to_stopped"] < 60
    assert 1 <= trained["checkpoint_epoch"] < 999 and trained["checkpoint_steps"] == 3 * trained["checkpoint_epoch"]
    assert trained["checkpoint_written_s"] <= 0.25 * 60
    assert trained["steps_logged"] >= trained["checkpoint_steps"]
    (line,) = [r for r in records if r["bench"] == "compare_sfmlearner_depth"]
    assert line["drive"] == "2011_09_26_drive_0016_sync" and line["n_frames"] == 3
    assert line["steps"] == trained["checkpoint_steps"] and line["threads"] == 1
    assert (tmp_path / "out" / "results.jsonl").read_text().splitlines() == [json.dumps(line)]
    # a constant disparity, median-scaled, is the constant = each image's LiDAR median (Garg crop, 1e-3..80 m)
    drive = kitti.get_drive(kitti.find_drives(root), "2011_09_26_drive_0016_sync")
    calib = kitti.read_calib(root / "2011_09_26")
    gts = [kitti.load_gt_depth(drive, f, calib) for f in drive.frames]
    const = np.mean([image_depth_metrics(g, np.ones_like(g), crop="garg", median_scaling=True)["abs_rel"] for g in gts])
    assert line["sfmlearner_median_scaled"]["abs_rel"] == pytest.approx(const, abs=1e-4)
    # a folder that is not the anchor is refused before anything runs
    (anchor / "train.py").unlink()
    bad = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "train.py not found" in bad.stderr


def test_compare_sfmlearner_depth_scores_one_checkpoint_or_an_ensemble_of_ours(tmp_path):
    import dataclasses

    import torch
    from vdepth import train
    from vdepth.checkpoint import load_depth_net
    from vdepth.evaluate import evaluate_drives

    bench = _load_depth_bench()
    root, _ = _tiny_protocol(tmp_path)
    paths = []
    for seed in (1, 2):
        cfg = train.load_config(None, [f"data.root={root}", "data.height=16", "data.width=32", "model.base_channels=4",
                                       "model.n_levels=4", f"runtime.out_dir={tmp_path}/r{seed}"])
        torch.manual_seed(seed)
        net = train.build_models(cfg)[0]
        for p in net.parameters():
            p.data.add_(0.05 * torch.randn_like(p))
        paths.append(str(tmp_path / f"m{seed}.pt"))
        torch.save({"config": dataclasses.asdict(cfg), "depth_net": net.state_dict()}, paths[-1])
    drive = "2011_09_26_drive_0016_sync"
    one, both = bench.score_ours(paths[:1], root, [drive]), bench.score_ours(paths, root, [drive])
    ens = evaluate_drives(load_depth_net(paths)[0], root, [drive], height=16, width=32, median_scaling="both")
    assert both[drive]["metric"]["abs_rel"] == pytest.approx(ens["mean"]["metric"]["abs_rel"], rel=1e-9)
    assert one[drive]["metric"]["abs_rel"] != pytest.approx(both[drive]["metric"]["abs_rel"], rel=1e-3)
    anchor = {drive: {"n_frames": 3, "median_scaled": {"abs_rel": 0.3}}}
    assert bench.result_lines(anchor, both, None, paths)[0]["ours"] == paths
    assert bench.result_lines(anchor, one, None, paths[:1])[0]["ours"] == paths[0]


def test_gpu_step_script_runs_each_variant_in_its_own_process():
    """bench/gpu_step.sh (the paper preset's step with and without bf16 and channels_last), dry-run on the
    CPU at a small size: a line naming the device, then one train_step line per variant, in order."""
    env = {**os.environ, "DEVICE": "cpu", "HEIGHT": "64", "WIDTH": "192", "BATCH": "1", "STEPS": "1", "WARMUP": "0",
           "PYTHON": sys.executable}
    out = subprocess.run(["bash", str(BENCH / "gpu_step.sh")], env=env, capture_output=True, text=True,
                         check=True, timeout=300).stdout
    lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert lines[0]["bench"] == "gpu_step" and lines[0]["device"] == "cpu"
    steps = lines[1:]
    assert [s["channels_last"] for s in steps] == [False, True, False, True]
    assert all(s["bench"] == "train_step" and (s["height"], s["width"], s["batch"]) == (64, 192, 1) for s in steps)
    assert all(s["depth_params"] > 10e6 and s["ms_per_step"] > 0 and s["peak_rss_mb"] > 0 for s in steps)  # the paper preset's networks
