"""The cross-drive KITTI protocol on tiny KITTI trees: one table per drive (each equal to evaluating that
drive alone, with its constant and row oracle), the Eigen present subset ("N of M"), the demo's report on
that protocol, and leave-one-drive-out (``vdepth crossval``)."""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tiny_kitti import DATE, add_odometry_poses, add_velodyne, make_drive, make_tiny_kitti, write_calib
from vdepth import cli, metrics, train
from vdepth import evaluate as E
from vdepth.data import kitti
from vdepth.per_drive import tables_by_drive

D01, D09, D16, DSF = (f"{DATE}_drive_0001_sync", f"{DATE}_drive_0009_sync", "2011_09_30_drive_0016_sync",
                      f"{DATE}_drive_sfnd_sync")
N = 10


def make_tree(root: Path) -> Path:
    """0001 (stereo, no LiDAR) and 0009 (stereo, LiDAR) of one date; 0016 (stereo, LiDAR, odometry poses) of
    another date with another image size; sfnd (left only, LiDAR on every second frame)."""
    make_tiny_kitti(root, drives=("0001", "0009"), n_frames=N, height=64, width=160)
    add_velodyne(root / DATE / D09, range(N), seed=1)
    write_calib(root / "2011_09_30", 60, 150)
    d16 = make_drive(root, "0016", N, 60, 150, seed=3, date="2011_09_30")
    add_velodyne(d16, range(N), seed=2)
    add_odometry_poses(d16, N)
    sf = make_drive(root, "sfnd", N, 64, 160, right=False, seed=4)
    add_velodyne(sf, range(0, N, 2), seed=3)
    return root


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return make_tree(tmp_path_factory.mktemp("kitti") / "raw")


def _cfg(root, out, extra=()):
    return train.load_config(None, [f"data.root={root}", "data.height=64", "data.width=128", "model.base_channels=4",
                                    f"runtime.out_dir={out}", *extra])


@pytest.fixture(scope="module")
def model(tree, tmp_path_factory):
    """An untrained depth and pose network (seeded) saved as a checkpoint."""
    tmp = tmp_path_factory.mktemp("model")
    cfg = _cfg(tree, tmp / "run")
    torch.manual_seed(0)
    net, pose = train.build_models(cfg)
    ckpt = tmp / "model.pt"
    torch.save({"config": dataclasses.asdict(cfg), "depth_net": net.state_dict(), "pose_net": pose.state_dict()}, ckpt)
    return net.eval(), ckpt


def test_each_drive_table_equals_evaluating_that_drive_alone(tree, model):
    net, _ = model
    both = E.evaluate_drives(net, tree, drives=[D09, D16], height=64, width=128)  # two dates, two image sizes
    tables = tables_by_drive(both)
    assert list(tables) == [D09, D16] and tables[D16]["n_frames"] == N
    for name in (D09, D16):
        alone = E.evaluate_drives(net, tree, drives=[name], height=64, width=128)
        for mode in ("metric", "median_scaled", "constant_gt_median"):
            for k in E.METRIC_NAMES:
                assert tables[name]["mean"][mode][k] == pytest.approx(alone["mean"][mode][k], rel=1e-5, abs=1e-7)
        assert tables[name]["mean"]["row_oracle"] == tables_by_drive(alone)[name]["mean"]["row_oracle"]
    # the pooled mean weighs frames, not drives: it equals neither table
    assert both["mean"]["metric"]["abs_rel"] == pytest.approx(
        np.mean([f["metric"]["abs_rel"] for f in both["frames"]]))


def test_the_row_oracle_of_a_table_is_the_drives_row_medians(tree, model):
    net, _ = model
    tables = tables_by_drive(E.evaluate_drives(net, tree, drives=[D09, D16], height=64, width=128))
    for name in (D09, D16):
        drive = kitti.get_drive(kitti.find_drives(tree), name)
        calib = kitti.read_calib(Path(drive.path).parent)
        gts = [kitti.load_gt_depth(drive, f, calib) for f in drive.frames]
        expected = metrics.row_oracle_baseline(gts)
        assert {k: tables[name]["mean"]["row_oracle"][k] for k in E.METRIC_NAMES} == pytest.approx(
            {k: expected[k] for k in E.METRIC_NAMES}, rel=1e-9)
    assert tables[D09]["mean"]["row_oracle"]["abs_rel"] != tables[D16]["mean"]["row_oracle"]["abs_rel"]


def _split(tmp_path, entries):
    path = tmp_path / "eigen_test_files.txt"
    path.write_text("".join(f"{rel} {frame} {side}\n" for rel, frame, side in entries))
    return path


def test_split_present_scores_the_frames_that_are_there_and_says_how_many(tree, model, tmp_path, capsys):
    net, ckpt = model
    split = _split(tmp_path, [(f"2011_09_30/{D16}", 0, "l"), (f"2011_09_30/{D16}", 4, "l"), (f"{DATE}/{D09}", 2, "l"),
                              (f"2011_09_30/{D16}", 99, "l"), ("2011_10_03/2011_10_03_drive_0047_sync", 5, "l")])
    with pytest.raises(FileNotFoundError, match=r"2 of 5 frames are not under .*--split-present"):
        E.evaluate_drives(net, tree, split=str(split), height=64, width=128)
    res = E.evaluate_drives(net, tree, split=str(split), height=64, width=128, split_present=True)
    s = res["settings"]
    assert (s["n_frames"], s["split_total"], s["split_missing"]) == (3, 5, 2)
    assert [(f["drive"], f["frame"]) for f in res["frames"]] == [(D16, "0000000000"), (D16, "0000000004"),
                                                               (D09, "0000000002")]
    assert cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tree), "--split", str(split),
                     "--split-present", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "3 of 5 frames scored (2 not under" in out and "scoring 2 drive(s)" in out
    assert f"{D16}: 2 frames with ground truth" in out and f"{D09}: 1 frames with ground truth" in out
    assert cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(tree), "--split", str(split)]) == 2
    assert "--split-present" in capsys.readouterr().err


def _table_block(out: str, name: str) -> list[str]:
    lines = out.splitlines()
    i = lines.index(next(ln for ln in lines if ln.startswith(f"{name}:")))
    return lines[i:i + 6]


def test_evaluate_prints_one_table_per_drive_and_a_drive_added_changes_no_other(tree, model, capsys):
    _, ckpt = model
    base = ["evaluate", "--checkpoint", str(ckpt), "--data", str(tree), "--device", "cpu"]
    assert cli.main(base + ["--drives", D09, "--pose"]) == 2  # no drive of these has poses
    capsys.readouterr()
    assert cli.main(base + ["--drives", D09]) == 0
    alone = capsys.readouterr().out
    assert cli.main(base + ["--pose"]) == 0
    out = capsys.readouterr().out
    assert f"scoring 3 drive(s), one table each: {D09}, {DSF}, {D16}" in out
    assert _table_block(out, D09) == _table_block(alone, D09)
    assert _table_block(out, D16)[5].startswith("row oracle (drive's row medians)")
    assert re.search(r"pooled mean over all 25 frames of the 3 drives", out)
    assert re.search(rf"pose {D16} \(odometry_poses.txt\): ATE over 2 5-frame snippets scale-aligned [\d.]+ \+- "
                     rf"[\d.]+ m, unscaled [\d.]+ \+- [\d.]+ m, scale ratio -?[\d.]+", out)


# ------------------------------------------------------------------------------------ the demo on KITTI

TINY_RUN = ["data.height=64", "data.width=128", "model.base_channels=4", "optim.max_steps=2", "optim.batch_size=2",
            "data.holdout_frames=4", "runtime.progress=false", "runtime.num_threads=1", "runtime.val_at_start=false",
            "runtime.log_every=1", "data.augment=false", "loss.hint_weight=0"]


@pytest.fixture(scope="module")
def kitti_demo(tree, tmp_path_factory):
    from vdepth import demo

    mp = pytest.MonkeyPatch()
    splits = tmp_path_factory.mktemp("splits")
    _split(splits, [(f"2011_09_30/{D16}", 0, "l"), (f"2011_09_30/{D16}", 5, "l"), (f"{DATE}/{D09}", 3, "l"),
                    ("2011_10_03/2011_10_03_drive_0047_sync", 5, "l")])
    mp.setenv("VDEPTH_KITTI_ROOT", str(tree))
    mp.setenv("VDEPTH_SPLITS_DIR", str(splits))
    out = tmp_path_factory.mktemp("demo") / "out"
    try:
        results = demo.run_demo(out, data="kitti", overrides=TINY_RUN, command="vdepth demo (kitti test)")
    finally:
        mp.undo()
    return out, results


def test_demo_follows_the_protocol_on_a_tiny_kitti_tree(kitti_demo, tree):
    out, results = kitti_demo
    prep, ev = results["data"], results["evaluation"]
    assert prep["train_drives"] == [D01, D09] and prep["eval_drives"] == [D16, DSF]
    assert results["config"]["data"]["val_drives"] == [] and results["config"]["data"]["eval_drives"] == [D16, DSF]
    # the validation log never saw an evaluation drive: only held-out keys
    log = [json.loads(ln) for ln in Path(results["train"]["log_path"]).read_text().splitlines()]
    val_keys = {k for r in log if r["kind"] == "val" for k in r} - {"kind", "step", "epoch", "seconds"}
    assert val_keys and all(k.startswith("holdout_") for k in val_keys) and "holdout_abs_rel" in val_keys
    assert list(ev["model"]["by_drive"]) == [D16, DSF]
    assert ev["model"]["by_drive"][DSF]["n_frames"] == 5 and "row_oracle" in ev["model"]["by_drive"][DSF]["mean"]
    held = ev["in_domain"]
    assert held[D09]["reference"] == "lidar" and held[D01]["reference"] == "sgbm"
    assert held[D09]["frames"] == ["0000000006", "0000000009"] and "row_oracle" in held[D09]["mean"]
    eig = ev["eigen"]
    assert (eig["n_frames"], eig["split_total"], eig["present_on_training_drives"]) == (2, 4, 1)
    assert eig["drives"] == [D16]
    assert set(ev["pose_by_drive"]) == {D16} and ev["pose_by_drive"][D16]["n"] == 2
    report = (out / "report.md").read_text()
    for text in ("### Cross-drive", "### In-domain", "2 of 4 Eigen test frames", "paper, Table 2", "### Pose",
                 "row oracle (drive's row medians)", "against SGBM (not ground truth)", "Pooled over all 15 frames"):
        assert text in report, text
    # the preset's two members trained side by side (seeds 0 and 1), and every number is of their ensemble
    members = results["train"]["members"]
    assert [m["step"] for m in members] == [2, 2] and len(results["evaluation"]["model"]["checkpoint"]) == 2
    assert results["evaluation"]["model"]["checkpoint"] == [str(out / "train" / "last.pt"),
                                                            str(out / "train_member1" / "last.pt")]
    assert results["peak_rss_mb"]["with_members"] > results["peak_rss_mb"]["self"]
    assert "the ensemble of 2 members' `last.pt` (steps 2, 2)" in report and "Member 1 (seed 1): stopped" in report
    # the report's metric row of drive 0016 is its table, and that table is drive 0016 evaluated alone
    from vdepth.checkpoint import load_depth_net

    net, _ = load_depth_net([out / "train" / "last.pt", out / "train_member1" / "last.pt"])
    alone = E.evaluate_drives(net, tree, drives=[D16], height=64, width=128)
    block = report[report.index(f"**{D16}**"):]
    row = next(ln for ln in block.splitlines() if ln.startswith("| **model, metric (no scaling)** |"))
    assert [float(c) for c in row.strip("|").split("|")[1:]] == pytest.approx(
        [alone["mean"]["metric"][k] for k in E.METRIC_NAMES], abs=6e-4)
    paper = next(ln for ln in report.splitlines() if ln.startswith('| paper, Table 2 "Ours"'))
    assert "0.195 | 1.754 | 6.505 | 0.271 | 0.717 | 0.898 | 0.961" in paper


def test_a_rerun_of_the_two_member_demo_finds_every_stage_done(kitti_demo, tree, monkeypatch):
    from vdepth import demo

    out, first = kitti_demo
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tree))
    monkeypatch.setattr(E, "evaluate_drives", lambda *a, **k: pytest.fail("a finished demo was evaluated again"))
    again = demo.run_demo(out, data="kitti", overrides=TINY_RUN, command="vdepth demo (kitti test)")
    assert again["invocations"][-1]["stages_run"] == [] and again["evaluation"] == first["evaluation"]
    assert [m["skipped"] for m in again["train"]["members"]] == [True, True]


# ------------------------------------------------------------------------------------ crossval

@pytest.fixture(scope="module")
def crossval_run(tree, tmp_path_factory):
    from vdepth import crossval

    mp = pytest.MonkeyPatch()
    mp.setenv("VDEPTH_KITTI_ROOT", str(tree))
    out = tmp_path_factory.mktemp("cv") / "out"
    try:
        results = crossval.run_crossval(out, data="kitti", overrides=TINY_RUN, command="vdepth crossval (test)")
    finally:
        mp.undo()
    return out, results


def test_crossval_folds_leave_each_stereo_drive_out(crossval_run):
    out, results = crossval_run
    assert list(results) == [D01, D09, D16]
    for test, r in results.items():
        assert test not in r["train_drives"] and sorted(r["train_drives"] + [test]) == sorted([D01, D09, D16])
        assert DSF not in r["train_drives"] and list(r["scores"]) == [test, DSF]
        cfg = json.loads((out / f"test_{test}" / "fit_record.json").read_text())["config"]
        assert test not in cfg["data"]["train_drives"] and sorted(cfg["data"]["train_drives"]) == sorted(r["train_drives"])
        assert r["steps"] == 2
    assert results[D01]["scores"][D01]["reference"] == "sgbm"  # no LiDAR: SGBM, and the table says so
    assert results[D16]["scores"][D16]["reference"] == "lidar" and "row_oracle" in results[D16]["scores"][D16]["mean"]


def test_crossval_writes_the_table_and_the_chart(crossval_run):
    out, results = crossval_run
    md = (out / "crossval.md").read_text()
    assert "vdepth crossval (test)" in md and "SGBM (no LiDAR; not ground truth)" in md
    rows = [ln for ln in md.splitlines() if ln.startswith(("| 2011_", "| " + D01))]
    assert len(rows) == 6  # 3 folds x (test drive + sfnd)
    r16 = results[D16]["scores"][D16]["mean"]
    row = next(ln for ln in rows if f"| {D16} (left out) |" in ln)
    assert f"| {r16['metric']['abs_rel']:.3f} |" in row and f"{r16['row_oracle']['abs_rel']:.3f} (" in row
    img = cv2.imread(str(out / "crossval.png"))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 200
    assert json.loads((out / "crossval.json").read_text())["folds"][D09]["test_drive"] == D09


def test_crossval_rerun_skips_finished_folds(crossval_run, tree, monkeypatch):
    from vdepth import crossval

    out, first = crossval_run

    def boom(*a, **k):
        raise AssertionError("a finished fold was redone")

    monkeypatch.setattr(train, "fit", boom)
    monkeypatch.setattr(E, "evaluate_drives", boom)
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tree))
    again = crossval.run_crossval(out, data="kitti", overrides=TINY_RUN, command="vdepth crossval (again)")
    assert again == first
    # a fold whose record is gone is redone (and only that one)
    (out / f"test_{D09}" / crossval.RESULT_FILE).unlink()
    monkeypatch.undo()
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tree))
    redone = crossval.run_crossval(out, data="kitti", overrides=TINY_RUN)
    assert redone[D09]["scores"].keys() == first[D09]["scores"].keys()


def test_crossval_validate_rotates_the_training_drives_and_scores_no_evaluation_drive(tree, tmp_path, monkeypatch):
    from vdepth import crossval
    from vdepth.runs import JobError

    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tree))
    out = tmp_path / "val"
    with pytest.raises(JobError, match="drop --drives and --extra"):
        crossval.run_crossval(out, data="kitti", overrides=TINY_RUN, drives=[D01, D16], validate=True)
    results = crossval.run_crossval(out, data="kitti", overrides=TINY_RUN, validate=True)
    assert list(results) == [D01, D09]  # the preset's training drives, each left out in turn
    for test, r in results.items():
        assert r["train_drives"] == [d for d in (D01, D09) if d != test] and list(r["scores"]) == [test]
        cfg = json.loads((out / f"test_{test}" / "fit_record.json").read_text())["config"]
        assert cfg["data"]["eval_drives"] == [test] and cfg["data"]["train_drives"] == r["train_drives"]
    assert results[D09]["scores"][D09]["reference"] == "lidar" and results[D01]["scores"][D01]["reference"] == "sgbm"
    md = (out / "crossval.md").read_text()
    assert md.startswith("# Leave-one-training-drive-out validation") and D16 not in md and DSF not in md
    assert json.loads((out / "crossval.json").read_text())["settings"]["validate"] is True


def test_crossval_members_train_side_by_side_and_are_scored_as_one(tree, tmp_path, monkeypatch):
    from vdepth import crossval
    from vdepth.checkpoint import load_depth_net
    from vdepth.runs import JobError

    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tree))
    out = tmp_path / "val2"
    with pytest.raises(JobError, match="--members: expected at least 1"):
        crossval.run_crossval(out, data="kitti", overrides=TINY_RUN, validate=True, members=0)
    results = crossval.run_crossval(out, data="kitti", overrides=TINY_RUN, validate=True, members=2)
    r = results[D09]
    fold = out / f"test_{D09}"
    assert r["checkpoint"] == [str(fold / "last.pt"), str(out / f"test_{D09}_member1" / "last.pt")]
    assert r["member_steps"] == [2, 2]
    seeds = [json.loads((Path(c).parent / "fit_record.json").read_text())["config"]["runtime"]["seed"] for c in r["checkpoint"]]
    assert seeds == [0, 1]
    # the fold's score is the two networks' ensemble, not member 0 alone
    net, _ = load_depth_net(r["checkpoint"])
    both = E.evaluate_drives(net, tree, drives=[D09], height=64, width=128, post_process=crossval.DEFAULT_POST_PROCESS)
    alone = E.evaluate_drives(load_depth_net(r["checkpoint"][0])[0], tree, drives=[D09], height=64, width=128,
                              post_process=crossval.DEFAULT_POST_PROCESS)
    got = r["scores"][D09]["mean"]["metric"]["abs_rel"]
    assert got == pytest.approx(both["mean"]["metric"]["abs_rel"], abs=1e-6)
    assert got != pytest.approx(alone["mean"]["metric"]["abs_rel"], abs=1e-6)
    assert "2 networks side by side, seeds 0-1" in (out / "crossval.md").read_text()


def test_crossval_folds_are_checked():
    from vdepth import crossval
    from vdepth.runs import JobError

    assert crossval.folds(["a", "b", "c"]) == [("a", ["b", "c"]), ("b", ["a", "c"]), ("c", ["a", "b"])]
    with pytest.raises(JobError, match="at least 2 stereo drives"):
        crossval.folds(["a"])


def test_validation_scores_each_item_of_a_mixed_size_batch_at_its_own_size(tree):
    """Drives of two dates in one batch (collate_snippets pads the ground truth): validation's depth metrics
    equal those of each item validated alone."""
    from torch.utils.data import DataLoader, Subset

    from vdepth.data.snippets import SnippetDataset, collate_snippets
    from vdepth.training.validation import validate

    cfg = _cfg(tree, tree.parent / "unused")
    ds = SnippetDataset(str(tree), drives=[D09, D16], height=64, width=128, augment=None)
    first16 = next(i for i in range(len(ds)) if ds.snippet_info(i)[0].endswith(D16))
    pair = Subset(ds, [0, first16])
    assert pair[0]["gt_depth"].shape != pair[1]["gt_depth"].shape
    torch.manual_seed(0)
    net, pose = train.build_models(cfg)
    dev = torch.device("cpu")
    both = validate(net, pose, DataLoader(pair, batch_size=2, collate_fn=collate_snippets), cfg.loss, dev)
    alone = [validate(net, pose, DataLoader(Subset(ds, [i]), batch_size=1), cfg.loss, dev) for i in (0, first16)]
    for k in ("abs_rel", "rmse", "a1", "abs_rel_med"):
        assert both[k] == pytest.approx(np.mean([a[k] for a in alone]), rel=1e-5), k


@pytest.mark.parametrize("message, status", [("SIGTERM", 143), ("SIGINT", 130)])
def test_crossval_exit_status_on_a_signal(monkeypatch, message, status):
    import argparse

    from vdepth import crossval
    from vdepth.runs import Interrupted

    def interrupted(*args, **kwargs):
        raise Interrupted(message)

    monkeypatch.setattr(crossval, "run_crossval", interrupted)
    args = argparse.Namespace(out="x", data="auto", config=None, overrides=[], budget_minutes=None, drives=None,
                              extra=None, post_process="none", overwrite=False, validate=False, members=None)
    assert crossval.run_cli(args) == status  # 128 + the signal's number, as vdepth demo and ablate
