"""vdepth demo (and the bookkeeping of vdepth.runs): the report's sections, figures and numbers on a
tiny synthetic world (2 drives of 8 frames, 64 x 128, base_channels 4, 2 steps), stages that are not
redone, training resumed after SIGINT with the budget that is left, and clear errors."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vdepth import cli, demo, runs, synthetic, train
from vdepth import evaluate as E
from vdepth.data import kitti

REPO = Path(__file__).resolve().parents[1]
KITTI_ROOT = os.environ.get("VDEPTH_KITTI_ROOT")  # read before the autouse fixture hides it
TINY = ["data.synthetic_drives=2", "data.val_drives=[]", "data.synthetic_frames=8", "data.synthetic_height=64", "data.synthetic_width=128",
        "data.height=64", "data.width=128", "model.base_channels=4", "optim.max_steps=2", "optim.batch_size=2",
        "runtime.progress=false", "runtime.num_threads=1", "runtime.val_at_start=false", "runtime.log_every=1"]


@pytest.fixture(autouse=True)
def no_kitti(monkeypatch):
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One complete tiny demo (shared by the tests that only read it)."""
    mp = pytest.MonkeyPatch()
    mp.delenv("VDEPTH_KITTI_ROOT", raising=False)
    out = tmp_path_factory.mktemp("demo") / "out"
    try:
        results = demo.run_demo(out, data="auto", overrides=TINY, command="vdepth demo (test)")
    finally:
        mp.undo()
    return out, results


def _table_row(report: str, label: str) -> list[float]:
    line = next(ln for ln in report.splitlines() if ln.startswith(f"| {label} |"))
    return [float(c) for c in line.strip("|").split("|")[1:]]


# ------------------------------------------------------------------------------------ the report

def test_report_has_every_section_and_figure(finished):
    out, results = finished
    report = (out / "report.md").read_text()
    for section in ("# vdepth demo report", "## Metrics", "### Flip post-processing", "### Pose", "## Training",
                    "## Figures", "## Run"):
        assert section in report, section
    assert "vdepth demo (test)" in report  # the command
    assert "for 2 steps per network (within a" in report  # TINY's optim.max_steps and the preset's time limit
    cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
               if ln.startswith("model name"))
    assert cpu in report and f"torch {torch.__version__}" in report and "device cpu" in report
    assert re.search(r"Wall time: [\d.]+ minutes", report) and re.search(r"Peak resident memory: \d+ MiB", report)
    linked = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert {"depth_panels.png", "disparity.png", "loss_curves.png", "val_curves.png"} <= set(linked)
    for name in linked:
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 20 and img.shape[1] > 20, name
    # the disparity figure: 3 rows of the input beside its disparity (with a colour bar), readable width
    h, w = cv2.imread(str(out / "disparity.png")).shape[:2]
    assert w >= 800 and h > 3 * (w / 2) * 64 / 128 * 0.8
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporary file
    assert json.loads((out / "results.json").read_text())["train"]["step"] == 2 == results["train"]["step"]


def test_metrics_table_matches_the_results_and_an_independent_oracle(finished):
    out, results = finished
    report = (out / "report.md").read_text()
    mean = results["evaluation"]["model"]["mean"]
    for label, key in (("**model, metric (no scaling)**", "metric"), ("model, median-scaled", "median_scaled"),
                       ("constant depth = GT median", "constant_gt_median")):
        assert _table_row(report, label) == pytest.approx([mean[key][m] for m in E.METRIC_NAMES], abs=6e-4)
    untrained = results["evaluation"]["untrained"]["mean"]["metric"]
    assert _table_row(report, "untrained network, metric") == pytest.approx([untrained[m] for m in E.METRIC_NAMES], abs=6e-4)
    # The constant predictor, recomputed from the exact depth files of the held-out drive (drive 1).
    root = out / "synthetic_world"
    drive = kitti.get_drive(kitti.find_drives(root), synthetic.drive_name(1))
    calib = kitti.read_calib(root / synthetic.DATE)
    gts = [kitti.load_gt_depth(drive, f, calib) for f in drive.frames]
    assert len(gts) == 8 == results["evaluation"]["model"]["n_frames"]
    const = E.constant_depth_baseline(gts)
    assert mean["constant_gt_median"]["abs_rel"] == pytest.approx(const["abs_rel"], rel=1e-9)
    # The headline number is last.pt's metric depth on that drive (no scaling), as evaluate_drives measures it.
    net, _ = train.load_depth_net(out / "train" / "last.pt")
    again = E.evaluate_drives(net, root, drives=[drive.name], height=64, width=128, median_scaling=False)
    assert mean["metric"]["abs_rel"] == pytest.approx(again["mean"]["metric"]["abs_rel"], rel=1e-9)
    variants = results["evaluation"]["post_process_variants"]
    assert set(variants) == set(E.POST_PROCESS_MODES)
    assert variants["none"]["mean"]["metric"]["abs_rel"] == pytest.approx(
        E.evaluate_drives(net, root, drives=[drive.name], height=64, width=128, post_process="none",
                          median_scaling=False)["mean"]["metric"]["abs_rel"], rel=1e-9)


def test_memory_and_time_are_measured(finished):
    _, results = finished
    peak = results["peak_rss_mb"]
    assert 50 < peak["self"] < runs.MEMORY_LIMIT_MB and results["memory_under_limit"]
    assert results["wall_time_s"] > 0 and set(results["stage_seconds"]) >= {"prepare", "train", "evaluate", "figures"}
    hw = results["hardware"]
    assert hw["cpu_cores"] == os.cpu_count() and hw["torch"] == torch.__version__


def test_rerun_redoes_no_finished_stage(finished, monkeypatch, capsys):
    out, first = finished

    def boom(*a, **k):
        raise AssertionError("a finished stage was redone")

    monkeypatch.setattr(train, "fit", boom)
    monkeypatch.setattr(E, "evaluate_drives", boom)
    monkeypatch.setattr(synthetic, "make_world", boom)
    n_before = len(json.loads((out / "state.json").read_text())["invocations"])
    again = demo.run_demo(out, data="synthetic", overrides=TINY, command="vdepth demo (again)")
    assert again["evaluation"] == first["evaluation"] and again["train"]["step"] == 2
    assert len(again["invocations"]) == n_before + 1 and again["invocations"][-1]["stages_run"] == []
    assert "already done, skipped" in capsys.readouterr().out
    assert "vdepth demo (again)" in (out / "report.md").read_text()


# ------------------------------------------------------------------------------------ resuming

def test_interrupted_training_resumes_from_last_pt_with_the_budget_left(tmp_path, monkeypatch):
    out = tmp_path / "out"
    real_to_device, real_fit = train.to_device, train.fit
    calls = []

    def interrupt_on_first_batch(batch, device):
        calls.append(1)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # fit's handler: finish this step, save last.pt, stop
        return real_to_device(batch, device)

    monkeypatch.setattr(train, "to_device", interrupt_on_first_batch)
    with pytest.raises(runs.Interrupted, match="step 1.*run the same command again"):
        demo.run_demo(out, data="synthetic", overrides=TINY)
    assert torch.load(out / "train" / "last.pt", weights_only=True)["step"] == 1
    state = json.loads((out / "state.json").read_text())
    assert set(state["stages"]) == {"prepare"} and not (out / "report.md").exists()

    budgets = []

    def spy_fit(cfg, **kw):
        budgets.append((cfg.optim.time_budget_s, kw.get("resume")))
        return real_fit(cfg, **kw)

    monkeypatch.setattr(train, "to_device", real_to_device)
    monkeypatch.setattr(train, "fit", spy_fit)
    monkeypatch.setattr(synthetic, "make_world", lambda *a, **k: pytest.fail("prepare was redone"))
    results = demo.run_demo(out, data="synthetic", overrides=TINY)
    (budget, resume), = budgets
    spent = torch.load(out / "train" / "last.pt", weights_only=True)["elapsed_s"]
    preset_budget = train.load_config(REPO / "configs" / "synthetic_cpu.toml").optim.time_budget_s
    assert resume == "last" and 0 < budget < preset_budget  # the preset's budget minus the seconds of the first run
    assert results["train"]["step"] == 2 and results["train"]["resumed_from_step"] == 1
    assert results["train"]["train_seconds"] == pytest.approx(spent)
    steps = [r["step"] for r in map(json.loads, (out / "train" / "train_log.jsonl").read_text().splitlines())
             if r["kind"] == "train"]
    assert steps == [1, 2]  # step 1 is not trained twice
    assert len(results["invocations"]) == 2 and (out / "report.md").is_file()


def test_train_only_stops_before_any_evaluation_and_a_rerun_evaluates(tmp_path, monkeypatch, capsys):
    """--train-only trains and evaluates nothing (no report, no evaluate stage); the same command without it
    then evaluates the trained networks without training again, and the report is that of one full run."""
    out = tmp_path / "out"
    real_evaluate = E.evaluate_drives
    monkeypatch.setattr(E, "evaluate_drives", lambda *a, **k: pytest.fail("--train-only evaluated"))
    assert cli.main(["demo", "--out", str(out), "--data", "synthetic", "--train-only", "--set", *TINY]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == {"train_only": True, "checkpoints": [str(out / "train" / "last.pt")], "steps": [2]}
    assert torch.load(out / "train" / "last.pt", weights_only=True)["step"] == 2
    assert not (out / "report.md").exists() and not (out / "results.json").exists()
    assert set(json.loads((out / "state.json").read_text())["stages"]) == {"prepare"}

    monkeypatch.setattr(E, "evaluate_drives", real_evaluate)
    monkeypatch.setattr(train, "fit", lambda *a, **k: pytest.fail("the rerun trained again"))
    results = demo.run_demo(out, data="synthetic", overrides=TINY)
    assert results["train"]["step"] == 2 and (out / "report.md").is_file()
    assert results["invocations"][-1]["stages_run"] == ["evaluate", "figures"]
    assert results["evaluation"]["model"]["mean"]["metric"]["abs_rel"] > 0


def test_stage_state_redoes_a_stage_whose_inputs_changed(tmp_path):
    state = runs.StageState(tmp_path)
    state.put("evaluate", {"step": 2}, {"abs_rel": 0.5})
    again = runs.StageState(tmp_path)
    assert again.get("evaluate", {"step": 2}) == {"abs_rel": 0.5}
    assert again.get("evaluate", {"step": 3}) is None and again.get("figures", {"step": 2}) is None
    (tmp_path / "state.json").write_text("{not json")
    with pytest.raises(runs.JobError, match="state.json: not valid JSON"):
        runs.StageState(tmp_path)


def test_a_checkpoint_of_another_config_is_not_resumed(tmp_path):
    cfg = runs.load_job_config(REPO / "configs" / "synthetic_cpu.toml", "synthetic", TINY, tmp_path / "t",
                               synthetic_dir=tmp_path / "w")
    out = Path(cfg.runtime.out_dir)
    out.mkdir(parents=True)
    other = train.apply_overrides(cfg, ["model.base_channels=8"])
    torch.save({"config": dataclasses.asdict(other), "depth_net": {}, "step": 1, "elapsed_s": 1.0}, out / "last.pt")
    with pytest.raises(runs.JobError, match=r"another config \(model\.base_channels \(8 there, 4 now\)"):
        runs.train_within_budget(cfg)


def test_a_spent_budget_is_not_trained_again(tmp_path, monkeypatch):
    cfg = runs.load_job_config(REPO / "configs" / "synthetic_cpu.toml", "synthetic", TINY, tmp_path / "t",
                               synthetic_dir=tmp_path / "w", budget_minutes=0.01)
    out = Path(cfg.runtime.out_dir)
    out.mkdir(parents=True)
    torch.save({"config": dataclasses.asdict(cfg), "depth_net": {}, "step": 7, "epoch": 1, "elapsed_s": 5.0}, out / "last.pt")
    monkeypatch.setattr(train, "fit", lambda *a, **k: pytest.fail("fit called with no budget left"))
    rec = runs.train_within_budget(cfg)
    assert rec["step"] == 7 and rec["status"] == "time_budget" and rec["skipped"]
    assert json.loads((out / runs.FIT_RECORD).read_text())["budget_s"] == pytest.approx(0.6)


def test_budget_minutes_lifts_the_presets_step_cap_unless_a_set_names_one(tmp_path, monkeypatch):
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tmp_path))
    preset = REPO / "configs" / "kitti_subset_cpu.toml"
    cap = train.load_config(preset).optim.max_steps
    assert cap is not None and cap > 0  # the KITTI preset trains a fixed number of steps
    assert runs.load_job_config(preset, "kitti", [], tmp_path / "a").optim.max_steps == cap
    longer = runs.load_job_config(preset, "kitti", [], tmp_path / "b", budget_minutes=30)
    assert longer.optim.max_steps is None and longer.optim.time_budget_s == pytest.approx(1800.0)
    named = runs.load_job_config(preset, "kitti", ["optim.max_steps=123"], tmp_path / "c", budget_minutes=30)
    assert named.optim.max_steps == 123
    bare = runs.load_job_config(preset, "kitti", ["max_steps=77"], tmp_path / "d", budget_minutes=30)
    assert bare.optim.max_steps == 77  # a --set without its section name wins too


def test_budget_label_names_the_step_cap_and_the_time_limit():
    optim = train.load_config(None).optim
    assert runs.budget_label(dataclasses.replace(optim, max_steps=750, time_budget_s=840.0)) == "750 steps (at most 14.0 min)"
    assert runs.budget_label(dataclasses.replace(optim, max_steps=None, time_budget_s=90.0)) == "1.5 min"
    assert runs.budget_label(dataclasses.replace(optim, max_steps=5, time_budget_s=None)) == "5 steps"
    assert runs.budget_label(dataclasses.replace(optim, max_steps=None, time_budget_s=None)) == "no time limit"


def test_a_finished_run_continues_when_its_step_cap_is_raised(tmp_path):
    def config(steps):
        return runs.load_job_config(REPO / "configs" / "synthetic_cpu.toml", "synthetic", TINY + [f"optim.max_steps={steps}"],
                                    tmp_path / "t", synthetic_dir=tmp_path / "w")

    synthetic.make_world(tmp_path / "w", n_drives=2, n_frames=8, height=64, width=128)
    first = runs.train_within_budget(config(2))
    assert first["step"] == 2 and first["status"] == "max_steps" and first["max_steps"] == 2
    assert runs.train_within_budget(config(2))["skipped"]  # the same cap: finished, not trained again
    more = runs.train_within_budget(config(3))
    assert not more["skipped"] and more["resumed_from_step"] == 2 and more["step"] == 3


# ------------------------------------------------------------------------------------ errors and the CLI

def test_kitti_without_its_environment_variable_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path), "--data", "kitti"]) == 2
    err = capsys.readouterr().err
    assert "vdepth demo:" in err and "VDEPTH_KITTI_ROOT" in err and "--data synthetic" in err


@pytest.mark.parametrize("argv, message", [
    (["--config", "no/such.toml"], "no/such.toml: file not found"),
    (["--set", "optim.learning_rat=1"], "unknown field of [optim] 'learning_rat'"),
    (["--budget-minutes", "-1"], "--budget-minutes: expected a positive number"),
    (["--data", "synthetic", "--config", str(REPO / "configs" / "kitti_subset_cpu.toml")], "contradicts"),
])
def test_bad_input_exits_2_with_a_message(tmp_path, capsys, argv, message):
    assert cli.main(["demo", "--out", str(tmp_path / "o"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_missing_evaluation_drive_is_named(tmp_path):
    with pytest.raises(runs.JobError, match=r"evaluation drive\(s\) \['nope'\] not found"):
        demo.run_demo(tmp_path / "o", data="synthetic", overrides=TINY + ["data.val_drives=['nope']"])


def test_make_demo_runs_this_command():
    make = (REPO / "Makefile").read_text()
    assert ".venv/bin/vdepth demo --out runs/demo $(DEMO_ARGS)" in make.replace("$(VENV)", ".venv")
    import sys
    saved = sys.argv
    try:
        sys.argv = ["vdepth", "demo", "--out", "runs/demo"]
        args = cli.build_parser().parse_args()
    finally:
        sys.argv = saved
    assert args.out == "runs/demo" and args.data == "auto" and args.budget_minutes is None
    assert args.post_process == E.DEFAULT_POST_PROCESS and args.checkpoint == "last"


@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_ROOT, reason="needs the real KITTI subset (VDEPTH_KITTI_ROOT)")
def test_prepare_names_the_synthetic_drives_mixed_in(tmp_path, monkeypatch):
    """data.synthetic_mix: the demo writes the world beside the run and its report lists the world's drives
    among the training drives; the evaluation drives stay the KITTI ones."""
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", KITTI_ROOT)
    sets = ["data.synthetic_mix=1", "data.synthetic_frames=6", "data.synthetic_height=32", "data.synthetic_width=96"]
    cfg = demo.load_config_for(tmp_path / "demo", REPO / "configs" / "kitti_subset_cpu.toml", "kitti", sets, None)
    assert cfg.data.synthetic_dir == str(tmp_path / "demo" / "synthetic_world")
    prep = demo.prepare_data(cfg, "kitti")
    assert prep["train_drives"] == ["2011_09_26_drive_0001_sync", "2011_09_26_drive_0009_sync", "2000_01_01_drive_0000_sync"]
    assert prep["train_frames"]["2000_01_01_drive_0000_sync"] == 6
    assert prep["eval_gt_frames"] == {"2011_09_30_drive_0016_sync": 51, "2011_09_26_drive_sfnd_sync": 20}
    assert prep["root"] == str(tmp_path / "demo" / "synthetic_world_with_kitti")
    # the in-domain scoring takes the KITTI drives only; both ask the same function
    assert runs.training_drive_names(cfg, with_mixed=False) == prep["train_drives"][:2]


@pytest.mark.kitti
@pytest.mark.skipif(not KITTI_ROOT, reason="needs the real KITTI subset (VDEPTH_KITTI_ROOT)")
def test_prepare_checks_the_kitti_subset(tmp_path, monkeypatch):
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", KITTI_ROOT)
    kind, path = runs.choose_data("auto")
    assert kind == "kitti" and path.name == "kitti_subset_cpu.toml"
    cfg = runs.load_job_config(path, kind, [], tmp_path / "t")
    prep = demo.prepare_data(cfg, kind)
    assert prep["train_drives"] == ["2011_09_26_drive_0001_sync", "2011_09_26_drive_0009_sync"]
    assert prep["train_frames"] == {"2011_09_26_drive_0001_sync": 108, "2011_09_26_drive_0009_sync": 51}
    assert prep["eval_gt_frames"] == {"2011_09_30_drive_0016_sync": 51, "2011_09_26_drive_sfnd_sync": 20}
    assert prep["gt_source"] == "Velodyne scans"
    # validation and best.pt see the training drives' held-out frames only, never an evaluation drive
    assert cfg.data.val_drives == [] and cfg.data.val_fraction == 0.0
    from vdepth.training.datasets import build_datasets, holdout_frames_by_drive, snippet_info

    held = holdout_frames_by_drive(cfg)
    assert {n: (f[0], f[-1]) for n, f in held.items()} == {"2011_09_26_drive_0001_sync": ("0000000096", "0000000107"),
                                                          "2011_09_26_drive_0009_sync": ("0000000039", "0000000050")}
    train_set, val_set = build_datasets(cfg)
    assert val_set is None
    seen = {(rel.split("/")[-1], f) for i in range(len(train_set)) for rel, ids in [snippet_info(train_set, i)] for f in ids}
    assert not seen & {(n, f) for n, fs in held.items() for f in fs}
    assert {n for n, _ in seen} == {"2011_09_26_drive_0001_sync", "2011_09_26_drive_0009_sync"}


def test_held_out_in_domain_on_a_tiny_kitti_tree(tmp_path):
    """The demo's in-domain check of the held-out frames: a drive without LiDAR against SGBM, every held-out
    frame scored, the model and the untrained network separately; holdout_frames = 0 skips it."""
    import dataclasses

    import torch

    from tiny_kitti import make_tiny_kitti
    from vdepth import demo_eval, train

    root = tmp_path / "kitti"
    make_tiny_kitti(root, drives=("0001",), n_frames=8, height=64, width=320)
    name = kitti.find_drives(root)[0].name
    cfg = train.load_config(None, [f"data.root={root}", f"data.train_drives=['{name}']", "data.holdout_frames=3",
                                   "data.height=64", "data.width=128", "model.base_channels=4",
                                   f"runtime.out_dir={tmp_path / 'run'}"])
    net, _ = train.build_models(cfg)
    ckpt = tmp_path / "model.pt"
    torch.save({"config": dataclasses.asdict(cfg), "depth_net": net.state_dict()}, ckpt)
    res = demo_eval.held_out_in_domain(cfg, str(ckpt), net.eval(), "none")
    h = res[name]
    assert h["reference"] == "sgbm" and h["frames"] == ["0000000005", "0000000007"] and h["n_frames"] == 3
    assert h["mean"]["metric"]["abs_rel"] == pytest.approx(h["untrained"]["metric"]["abs_rel"])  # same weights
    assert demo_eval.held_out_in_domain(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, holdout_frames=0)),
                                        str(ckpt), net, "none") is None


def test_report_names_the_choices_beyond_the_paper():
    from vdepth.demo_report import _beyond_paper_line

    plain = {"data": {"zoom_prob": 0.0, "occluder_prob": 0.0}, "optim": {"ema_decay": 0.0}}
    assert _beyond_paper_line(plain) == "- Beyond the paper: none."
    line = _beyond_paper_line({"data": {"zoom_prob": 0.5, "zoom_max": 1.3, "occluder_prob": 0.5},
                               "optim": {"ema_decay": 0.99}})
    assert "zoom-in p 0.5 (up to 1.3x)" in line and "occluders p 0.5" in line and "decay 0.99" in line
    assert "hints" not in line
    assert "SGBM depth hints (weight 1.0)" in _beyond_paper_line({**plain, "loss": {"hint_weight": 1.0}})
