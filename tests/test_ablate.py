"""vdepth ablate: every variant trained with its switch, one budget and seed, the per-drive and pooled
tables, chart and JSON, the equal-step comparison on snapshots, finished variants skipped on a rerun, the
claims' wording, errors; and viz.plot_metric_bars.
Tiny synthetic world (2 drives of 8 frames, 64 x 128), base_channels 4, 2 steps per variant."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vdepth import ablate, cli, runs, train, viz
from vdepth import evaluate as E
from vdepth.per_drive import drive_row_oracle

TINY = ["data.synthetic_drives=2", "data.val_drives=[]", "data.synthetic_frames=8", "data.synthetic_height=64", "data.synthetic_width=128",
        "data.height=64", "data.width=128", "model.base_channels=4", "optim.max_steps=2", "optim.batch_size=2",
        "runtime.progress=false", "runtime.num_threads=1", "runtime.val_at_start=false"]
HEADS = ["variant", "scored as", "Abs Rel metric", "Abs Rel median-scaled", "Sq Rel", "RMSE", "a1", "steps done",
         "wall time (min)"]
CONSTANT, ORACLE = "constant depth = GT median", "row oracle (each row's median GT)"


@pytest.fixture(autouse=True)
def no_kitti(monkeypatch):
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)


@pytest.fixture(scope="module")
def ablation(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.delenv("VDEPTH_KITTI_ROOT", raising=False)
    out = tmp_path_factory.mktemp("ablate") / "out"
    try:
        results = ablate.run_ablation(out, data="synthetic", overrides=TINY, budget_minutes=3.0,
                                      command="vdepth ablate (test)")
    finally:
        mp.undo()
    return out, results


def _rows(md: str) -> dict[str, list[str]]:
    rows = {}
    for line in md.splitlines():
        if line.startswith("| ") and not line.startswith("| variant"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0].split(":")[0]] = cells
    return rows


def _section(md: str, heading: str) -> str:
    """The text under ``heading`` up to the next heading of the same or a higher level."""
    level = heading.split(" ")[0]
    lines = md.splitlines()
    start = lines.index(heading) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("#") and
                len(lines[i].split(" ")[0]) <= len(level)), len(lines))
    return "\n".join(lines[start:end])


def _ckpt(out: Path, variant: str) -> dict:
    return torch.load(out / variant / "last.pt", weights_only=True)


def test_every_variant_in_the_table_chart_and_json(ablation):
    out, results = ablation
    assert list(results) == list(ablate.DEFAULT_VARIANTS)
    md = (out / "ablation.md").read_text()
    pooled = _section(md, "## All evaluation frames pooled")
    header = next(ln for ln in pooled.splitlines() if ln.startswith("| variant"))
    assert [c.strip() for c in header.strip("|").split("|")][:len(HEADS)] == HEADS
    rows = _rows(pooled)
    assert set(rows) == {*ablate.DEFAULT_VARIANTS, CONSTANT}  # pooled: no row oracle (it is a drive's own)
    for name, r in results.items():
        cells = rows[name]
        assert float(cells[2]) == pytest.approx(r["abs_rel_metric"], abs=6e-4)
        assert float(cells[3]) == pytest.approx(r["abs_rel_median_scaled"], abs=6e-4)
        assert float(cells[5]) == pytest.approx(r["scored"]["rmse"], abs=6e-4) and cells[7] == "2"
    assert rows["temporal_only"][1] == "median-scaled" and rows["full"][1] == "metric"
    assert "## The paper's claims, as measured here" in md and "vdepth ablate (test)" in md
    assert "## At equal steps" not in md  # 2 steps, snapshots every 25: nothing to compare at equal steps
    saved = json.loads((out / "ablation.json").read_text())
    assert set(saved["variants"]) == set(ablate.DEFAULT_VARIANTS) and saved["settings"]["budget_s"] == 180.0
    import cv2
    assert cv2.imread(str(out / "ablation.png")) is not None


def test_each_drive_has_its_own_table_with_its_row_oracle(ablation):
    out, results = ablation
    md = (out / "ablation.md").read_text()
    drives = results["full"]["eval_drives"]
    wall = _section(md, "## At equal wall clock: 3.0 min of training each")
    for drive in drives:
        heading = next(ln for ln in wall.splitlines() if ln.startswith(f"### {drive} ("))
        rows = _rows(_section(md, heading))
        assert set(rows) == {*ablate.DEFAULT_VARIANTS, CONSTANT, ORACLE}
        for name, r in results.items():
            d = r["by_drive"][drive]
            assert float(rows[name][2]) == pytest.approx(d["metric"]["abs_rel"], abs=6e-4)
        # the row oracle of the drive's own evaluated frames, recomputed from their ground truth
        frames = results["full"]["by_drive"][drive]["frames"]
        assert len(frames) == results["full"]["by_drive"][drive]["n_frames"] > 0
        want = drive_row_oracle(out / "synthetic_world", drive, frames)
        assert float(rows[ORACLE][3]) == pytest.approx(want["abs_rel"], abs=6e-4)
        claims = _section(md, f"### {drive}")
        assert "Row oracle of the drive" in claims and "Full vs stereo only" in claims


@pytest.fixture(scope="module")
def equal_steps(tmp_path_factory):
    """Two variants, the full one allowed 4 steps and stereo-only 2, snapshots every step: the equal-step
    comparison must score both at step 2, the full method on its step-2 snapshot, not its last.pt."""
    mp = pytest.MonkeyPatch()
    mp.delenv("VDEPTH_KITTI_ROOT", raising=False)
    v = ablate.VARIANTS["full"]
    mp.setitem(ablate.VARIANTS, "full", dataclasses.replace(v, overrides=("optim.max_steps=4",)))
    out = tmp_path_factory.mktemp("ablate_steps") / "out"
    try:
        results = ablate.run_ablation(out, data="synthetic", overrides=TINY, budget_minutes=3.0,
                                      variants=["stereo_only", "full"], snapshot_every=1, command="t")
    finally:
        mp.undo()
    return out, results


def test_equal_steps_scores_the_snapshot_of_the_common_step(equal_steps):
    out, results = equal_steps
    assert results["full"]["steps"] == 4 and results["stereo_only"]["steps"] == 2
    assert sorted(p.name for p in (out / "full" / "snapshots").iterdir()) == [f"step_{i:07d}.pt" for i in (1, 2, 3, 4)]
    snap = torch.load(out / "full" / "snapshots" / "step_0000002.pt", weights_only=True)
    assert snap["step"] == 2 and "optimizer" not in snap and snap["snapshot"] is True
    saved = json.loads((out / "ablation.json").read_text())["at_equal_steps"]["the paper's ablations"]
    assert saved["steps"] == 2 and set(saved["results"]) == {"stereo_only", "full"}
    net, _ = train.load_depth_net(out / "full" / "snapshots" / "step_0000002.pt")
    ev = E.evaluate_drives(net, out / "synthetic_world", drives=results["full"]["eval_drives"], height=64, width=128)
    assert saved["results"]["full"]["abs_rel_metric"] == pytest.approx(ev["mean"]["metric"]["abs_rel"], rel=1e-9)
    assert saved["results"]["full"]["abs_rel_metric"] != pytest.approx(results["full"]["abs_rel_metric"], rel=1e-6)
    # stereo-only's step 2 is its last step: the same weights, the same numbers
    assert saved["results"]["stereo_only"]["abs_rel_metric"] == pytest.approx(results["stereo_only"]["abs_rel_metric"],
                                                                              rel=1e-9)
    md = (out / "ablation.md").read_text()
    section = _section(md, "## At equal steps: the paper's ablations, 2 steps each")
    rows = _rows(section)
    assert rows["full"][7] == "2" and float(rows["full"][2]) == pytest.approx(saved["results"]["full"]["abs_rel_metric"],
                                                                               abs=6e-4)
    assert "At equal steps (the paper's ablations, 2 steps):" in md


def test_equal_steps_chosen_by_hand(tmp_path, monkeypatch):
    """--equal-steps N scores the comparison at step N: a rerun of a finished ablation rescores without training,
    on the step-N snapshots; a step a variant did not reach, or one no snapshot is kept at, is refused."""
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    monkeypatch.setitem(ablate.VARIANTS, "full", dataclasses.replace(ablate.VARIANTS["full"],
                                                                     overrides=("optim.max_steps=3",)))
    out = tmp_path / "out"
    kw = dict(data="synthetic", overrides=TINY, budget_minutes=3.0, variants=["stereo_only", "full"],
              snapshot_every=1, command="t")
    results = ablate.run_ablation(out, **kw)
    saved = json.loads((out / "ablation.json").read_text())
    assert saved["at_equal_steps"]["the paper's ablations"]["steps"] == 2  # the largest step both reached
    monkeypatch.setattr(ablate, "_run_variant", lambda *a, **k: pytest.fail("a rerun must not train again"))
    ablate.run_ablation(out, **kw, equal_steps=1)
    saved = json.loads((out / "ablation.json").read_text())
    group = saved["at_equal_steps"]["the paper's ablations"]
    assert group["steps"] == 1 and saved["settings"]["equal_steps"] == 1
    net, _ = train.load_depth_net(out / "full" / "snapshots" / "step_0000001.pt")
    ev = E.evaluate_drives(net, out / "synthetic_world", drives=results["full"]["eval_drives"], height=64, width=128)
    assert group["results"]["full"]["abs_rel_metric"] == pytest.approx(ev["mean"]["metric"]["abs_rel"], rel=1e-9)
    assert "## At equal steps: the paper's ablations, 1 step each" in (out / "ablation.md").read_text()
    with pytest.raises(runs.JobError, match=r"--equal-steps 3: stereo_only reached only 2 steps"):
        ablate.run_ablation(out, **kw, equal_steps=3)
    for bad in (0, -25):
        with pytest.raises(runs.JobError, match="--equal-steps: expected a positive multiple"):
            ablate.run_ablation(out, **kw, equal_steps=bad)
    with pytest.raises(runs.JobError, match=r"multiple of --snapshot-every \(2\), got 3"):
        ablate.run_ablation(tmp_path / "other", **{**kw, "snapshot_every": 2}, equal_steps=3)


def test_snapshot_every_is_validated(tmp_path):
    with pytest.raises(runs.JobError, match="--snapshot-every"):
        ablate.run_ablation(tmp_path, data="synthetic", overrides=TINY, snapshot_every=-1)


def test_each_variant_trains_with_its_switch_and_one_budget_and_seed(ablation):
    out, results = ablation
    cfgs = {n: train.config_from_dict(_ckpt(out, n)["config"]) for n in ablate.DEFAULT_VARIANTS}
    assert not cfgs["temporal_only"].loss.use_stereo and cfgs["temporal_only"].loss.use_temporal
    assert not cfgs["stereo_only"].loss.use_temporal and _ckpt(out, "stereo_only")["pose_net"] is None
    assert cfgs["full"].loss.use_stereo and cfgs["full"].loss.use_temporal and cfgs["full"].data.train_fraction == 1.0
    assert cfgs["full_3of5"].data.train_fraction == 0.6
    assert len({c.runtime.seed for c in cfgs.values()}) == 1 and {c.optim.time_budget_s for c in cfgs.values()} == {180.0}
    # 3/5 of the snippets: drive 0 has 8 frames -> 6 snippets; the full run trains on 6, this one on 4
    assert len(train.build_datasets(cfgs["full"])[0]) == 6 and len(train.build_datasets(cfgs["full_3of5"])[0]) == 4
    # one synthetic world for all of them
    assert (out / "synthetic_world").is_dir() and not any((out / n / "synthetic_world").exists() for n in ablate.DEFAULT_VARIANTS)


def test_scores_are_those_of_evaluate_drives(ablation):
    """The temporal baseline is scored median-scaled, the others metric: recomputed from their checkpoints."""
    out, results = ablation
    root = out / "synthetic_world"
    for name in ("temporal_only", "stereo_only"):
        net, cfg = train.load_depth_net(out / name / "last.pt")
        ev = E.evaluate_drives(net, root, drives=results[name]["eval_drives"], height=64, width=128)
        mode = ablate.VARIANTS[name].scored_as
        assert results[name]["scored"]["abs_rel"] == pytest.approx(ev["mean"][mode]["abs_rel"], rel=1e-9)
        assert results[name]["abs_rel_metric"] == pytest.approx(ev["mean"]["metric"]["abs_rel"], rel=1e-9)
    assert results["stereo_only"]["pose_ate"] is None and results["full"]["pose_ate"] > 0  # exact poses exist


def test_rerun_skips_finished_variants(ablation, monkeypatch, capsys):
    out, first = ablation
    monkeypatch.setattr(train, "fit", lambda *a, **k: pytest.fail("a finished variant was trained again"))
    evaluated = []
    real = E.evaluate_drives
    monkeypatch.setattr(E, "evaluate_drives", lambda *a, **k: evaluated.append(1) or real(*a, **k))
    again = ablate.run_ablation(out, data="synthetic", overrides=TINY, budget_minutes=3.0)
    assert again == first and not evaluated
    assert capsys.readouterr().out.count("already done") == 4
    # a variant whose evaluation is missing is evaluated again, without training (fit_record.json says it finished)
    (out / "stereo_only" / ablate.RESULT_FILE).unlink()
    again = ablate.run_ablation(out, data="synthetic", overrides=TINY, budget_minutes=3.0)
    assert len(evaluated) == 1 and again["stereo_only"]["abs_rel_metric"] == pytest.approx(first["stereo_only"]["abs_rel_metric"])


def test_claims_say_what_the_numbers_show():
    def res(metric, med):
        return {"abs_rel_metric": metric, "abs_rel_median_scaled": med, "scored": {"abs_rel": metric},
                "constant_gt_median": {"abs_rel": 0.35}}

    lines = ablate._claims({"temporal_only": {**res(0.9, 0.30), "scored": {"abs_rel": 0.30}},
                            "stereo_only": res(0.20, 0.19), "full": res(0.20, 0.25), "full_3of5": res(0.22, 0.27)})
    text = "\n".join(lines)
    assert "Abs Rel 0.250 vs 0.300: the full method beats it" in text  # median-scaled against temporal-only
    assert "Abs Rel 0.200 vs 0.200: the full method is level (within 3%) with it" in text  # a tie is no win
    worse = "\n".join(ablate._claims({"stereo_only": res(0.20, 0.2), "full": res(0.21, 0.2)}))
    assert "Abs Rel 0.210 vs 0.200: the full method does NOT beat it" in worse
    assert "(+10.0% relative)" in text
    assert "beaten by temporal_only, stereo_only, full, full_3of5" in text
    assert "no claim" in ablate._claims({"stereo_only": res(0.2, 0.2)})[0]
    enc = "\n".join(ablate._claims({"full": res(0.20, 0.2), "resnet18": res(0.15, 0.15), "resnet50": res(0.205, 0.2)}))
    assert "ResNet-18 encoder vs DispNetS (metric): Abs Rel 0.150 vs 0.200: the ResNet beats DispNetS" in enc
    assert "ResNet-50 encoder vs DispNetS (metric): Abs Rel 0.205 vs 0.200: the ResNet is level" in enc
    oracle = "\n".join(ablate._claims({"full": {**res(0.20, 0.2), "row_oracle": {"abs_rel": 0.25}},
                                       "stereo_only": res(0.30, 0.3)}))
    assert "Row oracle of the drive (each row's median ground truth): Abs Rel 0.250; beaten by full." in oracle


def test_verdict_calls_differences_within_the_noise_level():
    assert runs.verdict(0.113, 0.114) == "is level (within 3%) with"   # the synthetic world, step for step
    assert runs.verdict(0.101, 0.113) == "beats"
    assert runs.verdict(0.443, 0.352) == "does NOT beat"
    assert runs.verdict(0.350, 0.352) == "is level (within 3%) with"   # not "clearly better"
    assert runs.verdict(0.340, 0.352) == "beats"
    assert runs.verdict(0.340, 0.352, level=0.05) == "is level (within 5%) with"


def test_bad_input(tmp_path, capsys):
    with pytest.raises(runs.JobError, match="--variants: unknown"):
        ablate.run_ablation(tmp_path, data="synthetic", overrides=TINY, variants=["full", "mono"])
    with pytest.raises(SystemExit):
        cli.main(["ablate", "--variants", "mono"])
    assert cli.main(["ablate", "--data", "kitti", "--out", str(tmp_path)]) == 2
    assert "VDEPTH_KITTI_ROOT" in capsys.readouterr().err


def test_plot_metric_bars_draws_the_values():
    fig = viz.plot_metric_bars(["a", "b", "c"], {"metric": [0.5, None, 0.2], "median": [0.3, 0.4, float("nan")]},
                               references={"constant": 0.35})
    ax = fig.axes[0]
    heights = sorted(round(p.get_height(), 6) for p in ax.patches)
    assert heights == [0.2, 0.3, 0.4, 0.5]  # None and NaN draw no bar
    assert [t.get_text() for t in ax.get_xticklabels()] == ["a", "b", "c"]
    assert any(np.allclose(line.get_ydata(), 0.35) for line in ax.get_lines())
    with pytest.raises(ValueError, match="has 2 values for 3 labels"):
        viz.plot_metric_bars(["a", "b", "c"], {"metric": [1, 2]})


def test_hardware_reports_the_runs_threads_not_the_callers():
    """A run's report names the threads it trained with (``runtime.num_threads``), not those of the
    process that writes the report; 0 (torch's default) falls back to torch's count."""
    assert runs.hardware("cpu", 1)["torch_threads"] == 1
    assert runs.hardware("cpu", 0)["torch_threads"] == torch.get_num_threads()
    assert runs.hardware("cpu")["torch_threads"] == torch.get_num_threads()
