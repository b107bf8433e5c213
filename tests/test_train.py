"""vdepth.train: config loading and its errors, presets, fit() on tiny data, checkpoints, exact resume,
non-finite losses, signals and time budgets, the CLI.

Networks are tiny (base_channels 4, 64 x 128 images) so every test runs in seconds on 2 cores.
"""
from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from vdepth import train
from vdepth.losses import LossConfig
from vdepth.nets import DepthNet
from vdepth.training.datasets import snippet_info
from vdepth.training.ema import average_decay_after, build_ema, ema_avg_fn

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 128


class FakeSnippets(Dataset):
    """SnippetDataset-shaped items of a textured plane seen by a rig moving forward.

    The right view is the left shifted by a constant disparity, the sources by a small zoom-like shift;
    not a physically exact scene, but the losses and their gradients are those of real items.
    ``nan_from``: items with index >= it hold a NaN pixel (to test the non-finite handling);
    ``on_item``: called with the index before an item is returned (to send signals mid-run).
    """

    def __init__(self, n: int = 8, seed: int = 0, nan_from: int | None = None, on_item=None, with_gt: bool = False):
        self.n, self.seed, self.nan_from, self.on_item, self.with_gt = n, seed, nan_from, on_item, with_gt

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        if self.on_item is not None:
            self.on_item(i)
        g = torch.Generator().manual_seed(self.seed * 1000 + i)
        base = torch.nn.functional.interpolate(torch.rand(1, 3, H // 8, W // 8 + 4, generator=g), size=(H, W + 32),
                                               mode="bilinear", align_corners=False)[0]
        tgt = base[:, :, 8:8 + W]
        right = base[:, :, 11:11 + W]  # disparity 3 px
        srcs = torch.stack([base[:, :, 7:7 + W], base[:, :, 9:9 + W]])
        K = torch.tensor([[100.0, 0.0, W / 2 - 0.5], [0.0, 100.0, H / 2 - 0.5], [0.0, 0.0, 1.0]])
        item = {"tgt": tgt.clone(), "srcs": srcs.clone(), "right": right.clone(), "K": K,
                "baseline": torch.tensor(0.5), "focal": torch.tensor(100.0)}
        if self.with_gt:
            item["gt_depth"] = torch.full((1, 2 * H, 2 * W), 100.0 * 0.5 / 3.0)
        if self.nan_from is not None and i >= self.nan_from:
            item["tgt"][0, 0, 0] = float("nan")
        return item


def tiny_config(out_dir, **overrides) -> train.Config:
    sets = [
        f"runtime.out_dir={out_dir}", "data.height=64", "data.width=128", "model.base_channels=4",
        "runtime.num_threads=1", "runtime.progress=false", "runtime.log_every=1", "optim.batch_size=2",
        "optim.lr=1e-3", "optim.epochs=2", "runtime.val_at_start=false",
    ]
    sets += [f"{k}={v}" for k, v in overrides.items()]
    return train.load_config(None, sets)


def read_log(path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


# ------------------------------------------------------------------------------------ config

def test_defaults_are_the_papers():
    cfg = train.Config()
    assert (cfg.optim.lr, cfg.optim.lr_decay_every_epochs, cfg.optim.lr_decay_factor) == (1e-4, 10, 0.5)
    assert (cfg.optim.epochs, cfg.optim.batch_size, cfg.data.snippet_length) == (80, 4, 3)
    assert isinstance(cfg.loss, LossConfig)
    assert (cfg.loss.lambda_s, cfg.loss.lambda_e, cfg.loss.lambda_a, cfg.loss.lambda_c) == (0.2, 0.2, 0.5, 0.5)


def test_every_default_has_a_comment():
    """The house style: one comment per default in the config dataclasses."""
    src = (REPO / "vdepth" / "config.py").read_text().splitlines()
    for cls in (train.DataConfig, train.ModelConfig, train.OptimConfig, train.RuntimeConfig):
        for f in dataclasses.fields(cls):
            lines = [ln for ln in src if ln.strip().startswith(f"{f.name}:")]
            assert lines and "#" in lines[0], f"{cls.__name__}.{f.name} has no comment"


def test_paper_preset(monkeypatch):
    monkeypatch.setenv("VDEPTH_SPLITS_DIR", "/splits")
    cfg = train.load_config(REPO / "configs" / "paper_kitti.toml")
    assert (cfg.data.width, cfg.data.height, cfg.optim.batch_size, cfg.optim.epochs) == (512, 256, 4, 80)
    assert cfg.loss.mask_reg_sources == "sum"  # eq. 9/11 sum L_reg over the sources: lambda_e is the paper's
    assert (cfg.optim.lr, cfg.optim.lr_decay_every_epochs, cfg.optim.lr_decay_factor) == (1e-4, 10, 0.5)
    assert (cfg.loss.lambda_s, cfg.loss.lambda_e, cfg.loss.lambda_a, cfg.loss.lambda_c) == (0.2, 0.2, 0.5, 0.5)
    assert cfg.loss.use_temporal and cfg.loss.use_stereo and cfg.loss.use_mask and cfg.loss.ssim_weight == 0
    assert "eigen_zhou_train_files.txt" in cfg.data.train_split and "VDEPTH_SPLITS_DIR" in cfg.data.train_split


@pytest.mark.parametrize("name", ["paper_kitti", "kitti_subset_cpu", "synthetic_cpu"])
def test_presets_load_and_round_trip(name, tmp_path):
    cfg = train.load_config(REPO / "configs" / f"{name}.toml")
    path = tmp_path / "again.toml"
    path.write_text(train.config_to_toml(cfg))
    assert train.load_config(path) == cfg


def test_overrides_parse_values_and_find_sections():
    cfg = train.load_config(None, ["batch_size=8", "optim.lr=2e-4", "data.train_drives=['a', 'b']",
                                   "optim.max_steps=none", "runtime.out_dir=123", "use_mask=false",
                                   "optim.grad_clip=1"])
    assert cfg.optim.batch_size == 8 and cfg.optim.lr == 2e-4 and cfg.data.train_drives == ["a", "b"]
    assert cfg.optim.max_steps is None and cfg.runtime.out_dir == "123" and cfg.loss.use_mask is False
    assert cfg.optim.grad_clip == 1.0 and isinstance(cfg.optim.grad_clip, float)
    assert cfg.optim.time_budget_s is None


@pytest.mark.parametrize("field,good,bad", [("model.input_norm", "image", "batch"), ("model.norm", "group", "layer")])
def test_normalisation_choices_reach_the_networks_and_others_are_refused(field, good, bad):
    from vdepth.models import build_models

    depth_net, pose_net = build_models(train.load_config(None, [f"{field}={good}", "model.base_channels=4"]))
    if field == "model.input_norm":
        assert depth_net.input_norm == good
    else:
        assert all(any(isinstance(m, torch.nn.GroupNorm) for m in n.modules()) for n in (depth_net, pose_net))
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        train.load_config(None, [f"{field}={bad}"])


def test_config_errors_name_file_field_and_type(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[optim]\nlr = 'fast'\n")
    with pytest.raises(train.ConfigError, match=r"bad\.toml.*optim\.lr.*expected float"):
        train.load_config(bad)
    bad.write_text("[optim]\nbatchsize = 3\n")
    with pytest.raises(train.ConfigError, match=r"bad\.toml.*unknown field.*'batchsize'.*batch_size"):
        train.load_config(bad)
    bad.write_text("[optimizer]\nlr = 1.0\n")
    with pytest.raises(train.ConfigError, match=r"unknown section 'optimizer'"):
        train.load_config(bad)
    bad.write_text("[loss]\nscale_mode = 'sideways'\n")
    with pytest.raises(train.ConfigError, match=r"bad\.toml.*\[loss\].*scale_mode"):
        train.load_config(bad)
    bad.write_text("[data\n")
    with pytest.raises(train.ConfigError, match="not valid TOML"):
        train.load_config(bad)
    with pytest.raises(train.ConfigError, match=r"override 'optim.batch_size=2.5'.*expected int"):
        train.load_config(None, ["optim.batch_size=2.5"])
    with pytest.raises(train.ConfigError, match=r"expected bool"):
        train.load_config(None, ["runtime.progress=1"])
    with pytest.raises(train.ConfigError, match=r"unknown field 'btch_size'.*batch_size"):
        train.load_config(None, ["btch_size=2"])
    with pytest.raises(train.ConfigError, match="expected section.key=value"):
        train.load_config(None, ["batch_size"])
    with pytest.raises(train.ConfigError, match=r"overrides.*optim\.batch_size: expected an integer >= 1, got 0"):
        train.load_config(None, ["optim.batch_size=0"])
    with pytest.raises(train.ConfigError, match=r"runtime\.device: expected one of \['auto', 'cpu', 'cuda'\]"):
        train.load_config(None, ["runtime.device=gpu"])
    for override, field in (("data.occluders_max=0", "occluders_max"),
                            ("data.occluder_plain_prob=2", "occluder_plain_prob"), ("loss.hint_weight=-1", "hint_weight")):
        with pytest.raises(train.ConfigError, match=field):
            train.load_config(None, [override])
    bad.write_text("[model]\ninit_disp = 0.5\n")
    with pytest.raises(train.ConfigError, match=r"bad\.toml.*init_disp < max_disp"):
        train.load_config(bad)
    with pytest.raises(train.ConfigError, match="config file not found"):
        train.load_config(tmp_path / "missing.toml")


def test_unset_environment_variable_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv("VDEPTH_NOT_SET", raising=False)
    cfg = tiny_config(tmp_path, **{"data.root": "$VDEPTH_NOT_SET/x"})
    with pytest.raises(train.ConfigError, match=r"data\.root.*not set"):
        train.build_datasets(cfg)


# ------------------------------------------------------------------------------------ fit

def test_fit_logs_checkpoints_and_samples(tmp_path):
    cfg = tiny_config(tmp_path, **{"runtime.val_at_start": "true"})
    result = train.fit(cfg, train_dataset=FakeSnippets(8), val_dataset=FakeSnippets(2, seed=1, with_gt=True))
    assert result["status"] == "completed" and result["step"] == 8 and result["epoch"] == 2
    records = read_log(result["log_path"])
    tr = [r for r in records if r["kind"] == "train"]
    val = [r for r in records if r["kind"] == "val"]
    assert [r["step"] for r in tr] == list(range(1, 9))
    for key in ("vs", "ap", "lr", "smooth", "reg", "syth", "total", "learning_rate", "samples_per_s", "seconds", "epoch"):
        assert key in tr[0], key
    assert len(val) == 3  # before training and after each of 2 epochs
    assert all(np.isfinite(v["photometric"]) and v["photometric"] > 0 for v in val)
    assert {"photo_temporal", "photo_stereo", "loss"} <= set(val[-1])
    ckpt = torch.load(result["checkpoints"]["last"], weights_only=True)
    for key in ("config", "depth_net", "pose_net", "optimizer", "scheduler", "epoch", "step", "rng", "best_metric"):
        assert key in ckpt, key
    assert ckpt["step"] == 8 and ckpt["epoch"] == 2 and set(ckpt["rng"]) >= {"python", "numpy", "torch", "sampler"}
    assert Path(result["checkpoints"]["best"]).is_file() and result["best_metric"] is not None
    assert sorted(p.name for p in (tmp_path / "samples").glob("*.png"))
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries
    net, cfg2 = train.load_depth_net(result["checkpoints"]["last"])
    assert isinstance(net, DepthNet) and not net.training and cfg2 == cfg
    sd = {k: v for k, v in ckpt["depth_net"].items()}
    assert all(torch.equal(v, sd[k]) for k, v in net.state_dict().items())


def test_learning_rate_halves_every_epoch_setting(tmp_path):
    cfg = tiny_config(tmp_path, **{"optim.epochs": 3, "optim.lr_decay_every_epochs": 1})
    result = train.fit(cfg, train_dataset=FakeSnippets(4))
    lrs = {r["epoch"]: r["learning_rate"] for r in read_log(result["log_path"]) if r["kind"] == "train"}
    assert lrs == pytest.approx({0: 1e-3, 1: 5e-4, 2: 2.5e-4})


def test_training_lowers_the_loss(tmp_path):
    """A real signal: 30 steps on one repeated snippet lower its loss."""
    cfg = tiny_config(tmp_path, **{"optim.epochs": 15, "optim.lr": 2e-3})
    result = train.fit(cfg, train_dataset=FakeSnippets(2))
    tr = [r["total"] for r in read_log(result["log_path"]) if r["kind"] == "train"]
    assert np.mean(tr[-5:]) < 0.9 * np.mean(tr[:3])


def _weights(path):
    ckpt = torch.load(path, weights_only=True)
    return {**{f"d.{k}": v for k, v in ckpt["depth_net"].items()}, **{f"p.{k}": v for k, v in ckpt["pose_net"].items()}}


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    """A 2-drive, 6-frame synthetic world at 64 x 128 (written once): real SnippetDataset + Augment items."""
    from vdepth.synthetic import make_world

    world = tmp_path_factory.mktemp("world")
    make_world(world, n_drives=2, n_frames=6, height=64, width=128, seed=0)
    return world


def world_config(out_dir, world, **overrides) -> train.Config:
    sets = {"data.root": "synthetic", "data.synthetic_dir": str(world), "data.synthetic_drives": 2,
            "data.synthetic_frames": 6, "data.synthetic_height": 64, "data.synthetic_width": 128,
            "data.augment": "true", "runtime.val_every_epochs": 0, **overrides}
    return tiny_config(out_dir, **sets)


def test_resume_gives_the_same_weights(tmp_path, tiny_world):
    """6 steps straight == 3 steps, stop, resume for 3 more: mid-epoch, across epoch and lr boundaries,
    with the real dataset's seeded flip/colour augmentation. Compared with torch.equal (bit for bit)."""
    common = {"optim.epochs": 3, "optim.lr_decay_every_epochs": 1}
    straight = train.fit(world_config(tmp_path / "a", tiny_world, **common))
    assert straight["step"] == 6  # 4 training snippets, batch 2
    first = train.fit(world_config(tmp_path / "b", tiny_world, **common, **{"optim.max_steps": 3}))
    assert first["status"] == "max_steps" and first["step"] == 3
    torch.manual_seed(1234)  # the resumed run must not depend on the caller's RNG
    second = train.fit(world_config(tmp_path / "b", tiny_world, **common), resume="last")
    assert second["status"] == "completed" and second["step"] == 6
    a, b = _weights(straight["checkpoints"]["last"]), _weights(second["checkpoints"]["last"])
    assert a.keys() == b.keys()
    diffs = {k: (a[k].double() - b[k].double()).abs().max().item() for k in a}
    assert max(diffs.values()) == 0.0, max(diffs.items(), key=lambda kv: kv[1])
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [r["step"] for r in read_log(second["log_path"]) if r["kind"] == "train"]
    assert steps == list(range(1, 7))  # the resumed log continues the first one
    # and the augmentation really is random: another seed gives other weights
    other = train.fit(world_config(tmp_path / "c", tiny_world, **common, **{"runtime.seed": 1}))
    assert not all(torch.equal(a[k], v) for k, v in _weights(other["checkpoints"]["last"]).items())


def test_weight_average_resumes_and_is_what_inference_loads(tmp_path, tiny_world):
    """optim.ema_decay: the moving average survives a resume bit for bit, differs from the trained
    weights, and is what load_depth_net and inference_state hand to evaluation. Zoom and occluders on
    (their temporal_weight goes through the collation and the loss)."""
    common = {"optim.epochs": 3, "optim.ema_decay": 0.9, "data.zoom_prob": 0.5, "data.occluder_prob": 0.5}
    straight = train.fit(world_config(tmp_path / "a", tiny_world, **common))
    train.fit(world_config(tmp_path / "b", tiny_world, **common, **{"optim.max_steps": 3}))
    resumed = train.fit(world_config(tmp_path / "b", tiny_world, **common), resume="last")
    a = torch.load(straight["checkpoints"]["last"], weights_only=True)
    b = torch.load(resumed["checkpoints"]["last"], weights_only=True)
    assert a["ema_n_averaged"] == b["ema_n_averaged"] == 6
    for key in ("depth_net_ema", "pose_net_ema", "depth_net"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    moved = [k for k, v in a["depth_net"].items() if v.is_floating_point() and not torch.equal(v, a["depth_net_ema"][k])]
    assert moved  # the average lags the trained weights
    net, _ = train.load_depth_net(straight["checkpoints"]["last"])
    assert all(torch.equal(v, a["depth_net_ema"][k]) for k, v in net.state_dict().items())
    assert train.inference_state(a, "pose_net") is a["pose_net_ema"]
    assert train.inference_state({"pose_net": a["pose_net"]}, "pose_net") is a["pose_net"]
    with pytest.raises(ValueError, match="ema"):  # resuming an average-free run with an average asked for
        plain = train.fit(world_config(tmp_path / "c", tiny_world, **{"optim.max_steps": 2}))
        train.fit(world_config(tmp_path / "c", tiny_world, **common), resume=plain["checkpoints"]["last"])


def test_init_checkpoint_starts_from_the_pretrained_average(tmp_path, tiny_world):
    """model.init_checkpoint: the networks start from the checkpoint's moving average (not its trained
    weights), with a fresh step count; a resume ignores it; another architecture is a clear error."""
    pre = train.fit(world_config(tmp_path / "pre", tiny_world, **{"optim.epochs": 2, "optim.ema_decay": 0.9}))
    pre_ckpt = torch.load(pre["checkpoints"]["last"], weights_only=True)
    path = pre["checkpoints"]["last"]
    start = train.fit(world_config(tmp_path / "ft", tiny_world, **{"model.init_checkpoint": path, "optim.max_steps": 0}))
    assert start["step"] == 0
    got = torch.load(start["checkpoints"]["last"], weights_only=True)
    assert all(torch.equal(v, pre_ckpt["depth_net_ema"][k]) for k, v in got["depth_net"].items())
    assert all(torch.equal(v, pre_ckpt["pose_net_ema"][k]) for k, v in got["pose_net"].items())
    assert any(not torch.equal(v, pre_ckpt["depth_net_ema"][k]) for k, v in pre_ckpt["depth_net"].items()
               if v.is_floating_point())  # so the test tells the average from the trained weights
    init = [r for r in read_log(start["log_path"]) if r["kind"] == "init"]
    assert init == [{"kind": "init", "step": 0, "path": path, "checkpoint_step": pre["step"], "pose_net": True}]
    # trained on from there, then resumed: the resume's weights win over the init's
    ft = train.fit(world_config(tmp_path / "ft", tiny_world, **{"model.init_checkpoint": path}), resume="last")
    assert ft["step"] == 4
    scratch = train.fit(world_config(tmp_path / "scratch", tiny_world))
    a, b = _weights(ft["checkpoints"]["last"]), _weights(scratch["checkpoints"]["last"])
    assert not all(torch.equal(a[k], b[k]) for k in a)  # the same 4 steps from another start
    # a stereo-only run has no pose net to load into: the depth net alone
    stereo = train.fit(world_config(tmp_path / "st", tiny_world, **{"model.init_checkpoint": path, "optim.max_steps": 0,
                                                                     "loss.use_temporal": "false"}))
    assert [r["pose_net"] for r in read_log(stereo["log_path"]) if r["kind"] == "init"] == [False]
    with pytest.raises(ValueError, match=r"last\.pt: model\.init_checkpoint has another architecture \(model\.base_channels: 4 there, 8 here"):
        train.fit(world_config(tmp_path / "wide", tiny_world, **{"model.init_checkpoint": path, "model.base_channels": 8}))
    with pytest.raises(ValueError, match=r"model\.max_disp: 0\.3 there, 0\.2 here"):  # the output's scale is part of it
        train.fit(world_config(tmp_path / "disp", tiny_world, **{"model.init_checkpoint": path, "model.max_disp": 0.2}))
    with pytest.raises(ValueError, match=r"model\.decoder_activation: 'relu' there, 'elu' here"):  # same shapes, another function
        train.fit(world_config(tmp_path / "elu", tiny_world, **{"model.init_checkpoint": path, "model.decoder_activation": "elu"}))
    with pytest.raises(ValueError, match=r"model\.padding: 'zeros' there, 'reflect' here"):  # same shapes, another border
        train.fit(world_config(tmp_path / "refl", tiny_world, **{"model.init_checkpoint": path, "model.padding": "reflect"}))
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        train.fit(world_config(tmp_path / "none", tiny_world, **{"model.init_checkpoint": str(tmp_path / "nothing.pt")}))


def test_weight_average_warm_up():
    avg = ema_avg_fn(0.99)
    ema, cur = torch.tensor([1.0]), torch.tensor([0.0])
    assert float(avg(ema, cur, torch.tensor(0))) == pytest.approx(0.1)        # decay 1/10 after the first update
    assert float(avg(ema, cur, torch.tensor(10_000))) == pytest.approx(0.99)  # then the configured decay
    assert torch.equal(avg(torch.tensor([3]), torch.tensor([7]), torch.tensor(5)), torch.tensor([7]))  # counters copied
    with pytest.raises(ValueError, match="ema_decay"):
        train.load_config(None, ["optim.ema_decay=1.0"])



def test_uniform_average_is_the_mean_of_the_steps_from_its_start():
    """optim.uniform_average_from = S: the average copies the trained weights up to update S, then is the
    equal-weight mean of updates S..N, in the batched update (build_ema) and the per-tensor reference alike."""
    net = torch.nn.Linear(3, 2)
    ema = build_ema(net, 0.99, uniform_from=3)
    avg, reference = ema_avg_fn(0.99, uniform_from=3), torch.tensor([0.0])
    for n in range(7):  # update n + 1 sets every weight to n + 1
        with torch.no_grad():
            for p in net.parameters():
                p.fill_(n + 1.0)
        ema.update_parameters(net)
        reference = torch.tensor([n + 1.0]) if n == 0 else avg(reference, torch.tensor([n + 1.0]), torch.tensor(n))
        if n + 1 <= 3:  # following the trained weights
            assert all(torch.all(p == n + 1.0) for p in ema.module.parameters())
    assert all(torch.allclose(p, torch.full_like(p, 5.0)) for p in ema.module.parameters())  # mean of 3..7
    assert float(reference) == pytest.approx(5.0)
    assert average_decay_after(0.99, 10_000) == pytest.approx(0.99)  # 0: the moving average, unchanged
    assert average_decay_after(0.99, 10_000, uniform_from=1) == pytest.approx(10_000 / 10_001)  # no cap at 0.99
    with pytest.raises(ValueError, match=r"optim\.uniform_average_from: expected an integer >= 0, got -1"):
        train.load_config(None, ["optim.ema_decay=0.9", "optim.uniform_average_from=-1"])
    with pytest.raises(ValueError, match=r"optim\.uniform_average_from: 5 needs the average of the weights on "
                                         r"\(optim\.ema_decay > 0\), got optim\.ema_decay=0\.0"):
        train.load_config(None, ["optim.uniform_average_from=5"])


def test_uniform_average_resumes_bit_for_bit(tmp_path, tiny_world):
    """A run stopped before and resumed after the uniform average's start ends with the straight run's
    average (its count restored from the checkpoint), and that average is not the moving one's."""
    common = {"optim.epochs": 3, "optim.ema_decay": 0.9, "optim.uniform_average_from": 3}
    straight = train.fit(world_config(tmp_path / "a", tiny_world, **common))
    train.fit(world_config(tmp_path / "b", tiny_world, **common, **{"optim.max_steps": 2}))
    resumed = train.fit(world_config(tmp_path / "b", tiny_world, **common), resume="last")
    moving = train.fit(world_config(tmp_path / "m", tiny_world, **{"optim.epochs": 3, "optim.ema_decay": 0.9}))
    a, b, m = (torch.load(r["checkpoints"]["last"], weights_only=True) for r in (straight, resumed, moving))
    assert a["ema_n_averaged"] == b["ema_n_averaged"] == 6
    for key in ("depth_net_ema", "pose_net_ema", "depth_net"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert all(torch.equal(a["depth_net"][k], m["depth_net"][k]) for k in a["depth_net"])  # the same training ...
    assert not all(torch.equal(a["depth_net_ema"][k], m["depth_net_ema"][k]) for k in a["depth_net_ema"])  # ... averaged otherwise


def test_the_batched_weight_average_is_the_per_tensor_one():
    """``build_ema``'s one-call update (``torch._foreach_lerp_``) gives the per-tensor reference's
    weights and buffers, the warm-up included, and copies BatchNorm's integer counter."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.Conv2d(4, 2, 1))
    ema = build_ema(net, 0.99)
    reference = {k: v.clone() for k, v in net.state_dict().items()}
    avg = ema_avg_fn(0.99)
    for n in range(30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        net.train()(torch.randn(2, 3, 8, 8))  # moves the BatchNorm statistics and counter
        ema.update_parameters(net)
        now = net.state_dict()
        reference = {k: (now[k].clone() if n == 0 else avg(reference[k], now[k], torch.tensor(n))) for k in reference}
    averaged = ema.module.state_dict()
    assert int(averaged["1.num_batches_tracked"]) == 30
    for k, v in reference.items():
        assert torch.allclose(averaged[k], v, rtol=1e-5, atol=1e-6), k
    assert not torch.allclose(averaged["0.weight"], net.state_dict()["0.weight"])  # an average, not a copy

def test_dataloader_workers_do_not_change_the_result(tmp_path, tiny_world):
    """Persistent workers get (epoch, index) keys, so their augmentation draws match the in-process run."""
    a = train.fit(world_config(tmp_path / "a", tiny_world, **{"optim.epochs": 2}))
    b = train.fit(world_config(tmp_path / "b", tiny_world, **{"optim.epochs": 2, "runtime.num_workers": 2}))
    wa, wb = _weights(a["checkpoints"]["last"]), _weights(b["checkpoints"]["last"])
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_nonfinite_steps_are_skipped_then_stop_the_run(tmp_path):
    cfg = tiny_config(tmp_path, **{"optim.max_nonfinite": 3, "optim.epochs": 3})
    ds = FakeSnippets(8, nan_from=4)  # the order is shuffled: some steps are finite, then 3 in a row are not
    with pytest.raises(train.NonFiniteLossError, match=r"3 steps in a row.*non-finite terms: .*total"):
        train.fit(cfg, train_dataset=ds)
    records = read_log(tmp_path / "train_log.jsonl")
    bad = [r for r in records if r["kind"] == "nonfinite"]
    assert len(bad) >= 3 and all("total" in r["terms"] for r in bad)
    ckpt = torch.load(tmp_path / "last.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for v in ckpt["depth_net"].values() if v.is_floating_point())


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_saves_a_checkpoint_and_stops(tmp_path, signum):
    calls = []

    def on_item(i):
        calls.append(i)
        if len(calls) == 2:  # call 1 reads the sample image; call 2 is the first training item
            os.kill(os.getpid(), signum)

    before = signal.getsignal(signum)
    cfg = tiny_config(tmp_path, **{"optim.epochs": 5})
    result = train.fit(cfg, train_dataset=FakeSnippets(8, on_item=on_item))
    assert result["status"] == f"signal:{signal.Signals(signum).name}" and result["step"] == 1
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 1
    assert signal.getsignal(signum) is before  # handler restored


def test_time_budget_stops_cleanly(tmp_path):
    cfg = tiny_config(tmp_path, **{"optim.time_budget_s": 0.0, "optim.epochs": 5})
    result = train.fit(cfg, train_dataset=FakeSnippets(8), val_dataset=FakeSnippets(2))
    assert result["status"] == "time_budget" and result["step"] == 1
    assert result["final_metrics"] and Path(result["checkpoints"]["last"]).is_file()


def test_progress_bar_counts_the_time_budget_or_the_steps(tmp_path, capsys):
    """A run with optim.time_budget_s shows seconds out of its budget, the step and steps/s beside them
    (not steps out of epochs x steps per epoch, which a time-bounded run never reaches); a run bounded
    by steps keeps the bar of steps out of its total."""
    common = {"runtime.progress": "true", "optim.epochs": 2}  # 4 items, batch 2: 4 steps
    train.fit(tiny_config(tmp_path / "t", **common, **{"optim.time_budget_s": 3600.0}), train_dataset=FakeSnippets(4))
    timed = capsys.readouterr().err
    assert "/3600 s [" in timed and "step=4/4, " in timed and " steps/s, loss=" in timed
    assert "4/4 [" not in timed and "it/s" not in timed
    train.fit(tiny_config(tmp_path / "s", **common), train_dataset=FakeSnippets(4))
    stepped = capsys.readouterr().err
    assert "4/4 [" in stepped and "it/s" in stepped and "sps=" in stepped and " s [" not in stepped

    from vdepth.training.logs import ProgressBar

    out = io.StringIO()
    bar = ProgressBar(total_steps=66000, step=0, time_budget_s=840.0, elapsed_s=2.0, file=out)
    assert (bar.tqdm.total, bar.tqdm.unit, bar.tqdm.n) == (840.0, "s", 2.0)
    bar.update(elapsed_s=420.0)
    bar.show(step=10, loss=0.5, samples_per_s=8.0, steps_per_s=2.0)
    bar.update(elapsed_s=900.0)  # past the budget: the bar is full, not beyond
    bar.close()
    text = out.getvalue()
    assert bar.tqdm.n == 840.0 and "420/840 s" in text and "100%" in text and "840/840 s" in text
    assert "step=10/66000, 2.00 steps/s, loss=0.5000" in text and "66000 [" not in text


def _reference_step(cfg, ds, micro_batches):
    """One training step written out by hand: the oracle for fit()'s loop (order, chunks, loss, Adam)."""
    from torch.utils.data import default_collate
    from torch.utils.data.distributed import DistributedSampler
    from vdepth.losses import total

    torch.manual_seed(cfg.runtime.seed)
    depth_net, pose_net = train.build_models(cfg)
    params = list(depth_net.parameters()) + list(pose_net.parameters())
    cl = cfg.runtime.channels_last  # as fit: the memory format, and fused Adam on CPU (train.make_optimizer)
    if cl:
        depth_net.to(memory_format=torch.channels_last)
        pose_net.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(params, lr=cfg.optim.lr, fused=True)
    sampler = DistributedSampler(range(len(ds)), num_replicas=1, rank=0, shuffle=True, seed=cfg.runtime.seed,
                                 drop_last=True)
    sampler.set_epoch(0)
    batch = default_collate([ds[i] for i in list(sampler)[: cfg.optim.batch_size]])
    for c in range(micro_batches):
        chunk = {k: v[c::micro_batches] for k, v in batch.items()}
        tgt = chunk["tgt"].contiguous(memory_format=torch.channels_last) if cl else chunk["tgt"]
        loss = total(chunk, depth_net(tgt), pose_net(tgt, chunk["srcs"]), cfg.loss)["total"]
        (loss / micro_batches).backward()
    opt.step()
    return {**{f"d.{k}": v for k, v in depth_net.state_dict().items()},
            **{f"p.{k}": v for k, v in pose_net.state_dict().items()}}


@pytest.mark.parametrize("micro_batches", [1, 2])
def test_one_step_matches_a_hand_written_step(tmp_path, micro_batches):
    """fit() == Adam on eq. 11 over DistributedSampler's first batch; micro-batches are strided chunks
    (items c, c+m, ...) whose gradients are averaged, each with its own batch-norm statistics."""
    cfg = tiny_config(tmp_path, **{"optim.batch_size": 4, "optim.micro_batches": micro_batches,
                                   "optim.max_steps": 1, "optim.epochs": 1})
    ds = FakeSnippets(8)
    result = train.fit(cfg, train_dataset=ds)
    got, want = _weights(result["checkpoints"]["last"]), _reference_step(cfg, ds, micro_batches)
    params = [k for k in want if want[k].is_floating_point() and "running" not in k]
    assert max((got[k] - want[k]).abs().max().item() for k in params) < 1e-6
    other = _reference_step(cfg, ds, 3 - micro_batches)  # the other chunking gives other weights (batch norm)
    assert max((got[k] - other[k]).abs().max().item() for k in params) > 1e-5
    with pytest.raises(train.ConfigError, match="divisible"):
        train.fit(tiny_config(tmp_path, **{"optim.micro_batches": 3}), train_dataset=FakeSnippets(4))


def test_channels_last_trains_like_contiguous(tmp_path):
    """A memory-format setting: the same maths, so the first step's loss terms agree to round-off.

    (Weights are not compared: Adam turns round-off in near-zero gradients into whole lr-sized steps.)"""
    a = train.fit(tiny_config(tmp_path / "a", **{"optim.max_steps": 1, "runtime.channels_last": "false"}),
                  train_dataset=FakeSnippets(4))
    b = train.fit(tiny_config(tmp_path / "b", **{"optim.max_steps": 1, "runtime.channels_last": "true"}),
                  train_dataset=FakeSnippets(4))
    la, lb = (next(r for r in read_log(x["log_path"]) if r["kind"] == "train") for x in (a, b))
    for term in ("vs", "ap", "lr", "smooth", "reg", "total"):
        assert lb[term] == pytest.approx(la[term], rel=1e-4, abs=1e-6), term


def test_zoom_consistency_adds_its_weighted_term_to_the_first_steps_loss(tmp_path):
    """loss.zoom_consistency_weight: the same first batch and weights give the same terms of eq. 11, and the
    total gains the weight times the logged zoom term; 0 (the default) logs no such term."""
    runs = {}
    for weight in (0.0, 2.0):
        cfg = tiny_config(tmp_path / str(weight), **{"optim.max_steps": 1, "loss.zoom_consistency_weight": weight})
        result = train.fit(cfg, train_dataset=FakeSnippets(4))
        runs[weight] = next(r for r in read_log(result["log_path"]) if r["kind"] == "train")
    off, on = runs[0.0], runs[2.0]
    assert "zoom" not in off and math.isfinite(on["zoom"]) and on["zoom"] > 0
    for term in ("vs", "ap", "lr", "smooth", "reg"):
        assert on[term] == pytest.approx(off[term], rel=1e-6, abs=1e-9), term
    assert on["total"] == pytest.approx(off["total"] + 2.0 * on["zoom"], rel=1e-5)
    with pytest.raises(train.ConfigError, match="zoom_consistency_weight"):
        tiny_config(tmp_path, **{"loss.zoom_consistency_weight": -1})
    with pytest.raises(train.ConfigError, match="zoom_consistency_mode"):
        tiny_config(tmp_path, **{"loss.zoom_consistency_mode": "both"})


def test_dataset_smaller_than_batch_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="fewer than the global batch"):
        train.fit(tiny_config(tmp_path, **{"optim.batch_size": 4}), train_dataset=FakeSnippets(3))


def test_stereo_only_and_temporal_only(tmp_path):
    r1 = train.fit(tiny_config(tmp_path / "s", **{"loss.use_temporal": "false", "optim.epochs": 1}),
                   train_dataset=FakeSnippets(4), val_dataset=FakeSnippets(2))
    assert torch.load(r1["checkpoints"]["last"], weights_only=True)["pose_net"] is None
    assert "photo_temporal" not in r1["final_metrics"] and "photo_stereo" in r1["final_metrics"]
    r2 = train.fit(tiny_config(tmp_path / "t", **{"loss.use_stereo": "false", "loss.use_mask": "false",
                                                   "optim.epochs": 1}),
                   train_dataset=FakeSnippets(4), val_dataset=FakeSnippets(2))
    ckpt = torch.load(r2["checkpoints"]["last"], weights_only=True)
    assert not any(k.startswith("mask") for k in ckpt["pose_net"])


# ------------------------------------------------------------------------------------ CLI

def test_cli_print_config(capsys):
    import argparse

    parser = argparse.ArgumentParser()
    train.add_cli_arguments(parser)
    args = parser.parse_args(["--config", str(REPO / "configs" / "synthetic_cpu.toml"), "--set", "optim.lr=3e-4",
                              "batch_size=2", "--out", "/tmp/x", "--print-config"])
    assert train.run_cli(args) == 0
    out = capsys.readouterr().out
    assert "lr = 0.0003" in out and "batch_size = 2" in out and 'out_dir = "/tmp/x"' in out


def test_cli_bad_override_exits_2(capsys):
    assert train.main(["--config", str(REPO / "configs" / "synthetic_cpu.toml"), "--set", "optim.lr=fast"]) == 2
    assert "optim.lr" in capsys.readouterr().err


def test_vdepth_train_command_dispatches_here(capsys):
    from vdepth import cli

    assert cli.main(["train", "--config", str(REPO / "configs" / "kitti_subset_cpu.toml"), "--print-config"]) == 0
    assert 'train_drives = ["2011_09_26_drive_0001_sync", "2011_09_26_drive_0009_sync"]' in capsys.readouterr().out


# ------------------------------------------------------------------------------------ real datasets

TINY_WORLD = ["data.synthetic_drives=2", "data.val_drives=[]", "data.synthetic_frames=6", "data.synthetic_height=64",
              "data.synthetic_width=128", "data.height=64", "data.width=128", "model.base_channels=4"]


def test_synthetic_world_datasets(tmp_path):
    cfg = train.load_config(REPO / "configs" / "synthetic_cpu.toml", [f"runtime.out_dir={tmp_path}", *TINY_WORLD])
    tr, val = train.build_datasets(cfg)
    assert len(tr) == 4 and len(val) == 4  # 6 frames -> 4 snippets; drive 0 trains, drive 1 is held out
    assert {tr.snippet_info(i)[0] for i in range(len(tr))} != {val.snippet_info(i)[0] for i in range(len(val))}
    item = val[0]
    assert item["tgt"].shape == (3, 64, 128) and item["srcs"].shape == (2, 3, 64, 128) and "right" in item
    assert item["gt_depth"].shape[0] == 1 and (item["gt_depth"] > 0).all()  # exact depth everywhere
    (tmp_path / "synthetic_world" / ".vdepth_world.json").unlink()
    assert len(train.build_datasets(cfg)[0]) == 4  # an existing world with the same settings is reused


def test_torchrun_two_processes_through_the_cli(tmp_path):
    """`torchrun --nproc_per_node=2 -m vdepth.train` (gloo, a free port): rank 0 logs and saves."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "vdepth.train",
           "--config", str(REPO / "configs" / "synthetic_cpu.toml"), "--out", str(tmp_path), "--set", *TINY_WORLD,
           "optim.max_steps=2", "optim.batch_size=4", "runtime.num_threads=1", "runtime.progress=false",
           "runtime.log_every=1", "runtime.val_at_start=false"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count('"status": "max_steps"') == 1  # only rank 0 prints its result
    ckpt = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["rng"]["sampler"]["world"] == 2
    assert [r["step"] for r in read_log(tmp_path / "train_log.jsonl") if r["kind"] == "train"] == [1, 2]


@pytest.mark.kitti
@pytest.mark.skipif(not os.environ.get("VDEPTH_KITTI_ROOT"), reason="needs the real KITTI subset (VDEPTH_KITTI_ROOT)")
def test_kitti_subset_preset_datasets(tmp_path):
    """The preset's protocol: drives 0001 and 0009 trained on but their last 12 frames, no validation drive,
    the held-out frames validated (with 0009's LiDAR), the evaluation drives never in a dataset of fit."""
    cfg = train.load_config(REPO / "configs" / "kitti_subset_cpu.toml", [f"runtime.out_dir={tmp_path}"])
    tr, val = train.build_datasets(cfg)
    assert val is None and cfg.data.eval_drives == ["2011_09_30_drive_0016_sync", "2011_09_26_drive_sfnd_sync"]
    by_drive = {}
    for i in range(len(tr)):
        rel, ids = snippet_info(tr, i)
        by_drive.setdefault(rel.split("/")[-1], set()).update(int(f) for f in ids)
    assert len(tr) == (94 + 37) + (92 + 35) + (90 + 33)  # 96 frames of 0001 and 39 of 0009: 3-frame snippets, 1-3 frames apart
    assert {n: max(f) for n, f in by_drive.items()} == {"2011_09_26_drive_0001_sync": 95, "2011_09_26_drive_0009_sync": 38}
    held = train.build_holdout_dataset(cfg)  # frames 96-107 of 0001 and 39-50 of 0009: 10 snippets each
    targets = [(snippet_info(held, i)[0].split("/")[-1], snippet_info(held, i)[1][1]) for i in range(len(held))]
    assert len(held) == 20 and targets[0] == ("2011_09_26_drive_0001_sync", "0000000097")
    assert targets[-1] == ("2011_09_26_drive_0009_sync", "0000000049")
    item = held[len(held) - 1]  # drive 0009: a right image and a Velodyne scan
    assert "right" in item and item["gt_depth"].shape == (1, 375, 1242) and (item["gt_depth"] > 0).sum() > 1000
    assert torch.allclose(item["K"][0, 0], item["focal"]) and 0.5 < float(item["baseline"]) < 0.6
    # training never reads the LiDAR: its items (drive 0009's too) skip the projection; train_gt keeps it
    last = tr[len(tr) - 1]
    assert snippet_info(tr, len(tr) - 1)[0].endswith("0009_sync") and not set(last) & {"gt_depth", "gt_depth_right"}
    with_gt, _ = train.build_datasets(cfg, train_gt=True)
    assert (with_gt[len(tr) - 1]["gt_depth"] > 0).sum() > 1000
    with pytest.raises(train.ConfigError, match="also in data.train_drives"):
        train.build_datasets(train.load_config(REPO / "configs" / "kitti_subset_cpu.toml", [
            f"runtime.out_dir={tmp_path}", 'data.eval_drives=["2011_09_26_drive_0009_sync"]']))


@pytest.mark.kitti
@pytest.mark.skipif(not os.environ.get("VDEPTH_KITTI_ROOT"), reason="needs the real KITTI subset (VDEPTH_KITTI_ROOT)")
def test_frame_strides_train_at_two_speeds_and_validate_at_one(tmp_path):
    """data.frame_strides = [1, 2, 3] (the KITTI preset): the training drives also give snippets of frames two and
    three apart (2x and 3x the motion per frame pair), none touching a held-out frame; the held-out set stays at
    consecutive frames."""
    plain = train.load_config(REPO / "configs" / "kitti_subset_cpu.toml", [f"runtime.out_dir={tmp_path}",
                                                                            "data.frame_strides=[1]"])
    cfg = train.load_config(REPO / "configs" / "kitti_subset_cpu.toml", [f"runtime.out_dir={tmp_path}"])
    assert cfg.data.frame_strides == [1, 2, 3] and train.Config().data.frame_strides == [1]  # the preset; the paper
    tr, _ = train.build_datasets(cfg)
    steps = {}
    for i in range(len(tr)):
        rel, ids = snippet_info(tr, i)
        frames = [int(f) for f in ids]
        steps[frames[1] - frames[0]] = steps.get(frames[1] - frames[0], 0) + 1
        assert frames[2] - frames[1] == frames[1] - frames[0]
        assert frames[-1] <= (95 if rel.endswith("0001_sync") else 38)  # the held-out frames stay unseen
    assert steps == {1: 94 + 37, 2: 92 + 35, 3: 90 + 33}
    held, held_plain = train.build_holdout_dataset(cfg), train.build_holdout_dataset(plain)
    assert [snippet_info(held, i) for i in range(len(held))] == [snippet_info(held_plain, i) for i in range(len(held_plain))]
    for bad in ("[]", "[0, 1]", "[2, 2]", '["1"]'):
        with pytest.raises(train.ConfigError, match="frame_strides"):
            train.load_config(REPO / "configs" / "kitti_subset_cpu.toml", [f"data.frame_strides={bad}"])


def test_split_files_select_the_listed_targets(tmp_path, tiny_world):
    """train_split / val_split (the paper preset's Eigen-Zhou path): exactly the listed targets, env vars expanded."""
    from vdepth.data.kitti import write_split

    drives = sorted(p.name for p in (Path(tiny_world) / "2000_01_01").iterdir() if p.is_dir())
    write_split(tmp_path / "train.txt", [(f"2000_01_01/{drives[0]}", "0000000002", "l"),
                                          (f"2000_01_01/{drives[0]}", "4", "r")])
    write_split(tmp_path / "val.txt", [(f"2000_01_01/{drives[1]}", "0000000003", "l")])
    os.environ["VDEPTH_TEST_SPLITS"] = str(tmp_path)
    try:
        cfg = world_config(tmp_path / "run", tiny_world, **{"data.train_split": "$VDEPTH_TEST_SPLITS/train.txt",
                                                            "data.val_split": "$VDEPTH_TEST_SPLITS/val.txt"})
        tr, val = train.build_datasets(cfg)
    finally:
        del os.environ["VDEPTH_TEST_SPLITS"]
    assert sorted(snippet_info(tr, i)[1][1] for i in range(len(tr))) == ["0000000002", "0000000004"]
    assert [snippet_info(val, i) for i in range(len(val))] == [
        (f"2000_01_01/{drives[1]}", ["0000000002", "0000000003", "0000000004"])]


def test_holdout_frames_are_disjoint_from_training_and_validated(tmp_path, tiny_world):
    """data.holdout_frames: the drive's last frames form a stereo held-out set; no training snippet
    shares a frame with them (snippets straddling the cut are dropped), and fit logs them as holdout_*."""
    cfg = world_config(tmp_path / "run", tiny_world, **{"data.holdout_frames": 3, "optim.max_steps": 2,
                                                        "runtime.val_every_epochs": 1})
    tr, _ = train.build_datasets(cfg)
    held = train.build_holdout_dataset(cfg)
    train_frames = {f for i in range(len(tr)) for f in snippet_info(tr, i)[1]}
    held_frames = {f for i in range(len(held)) for f in snippet_info(held, i)[1]}
    assert sorted(train_frames) == ["0000000000", "0000000001", "0000000002"]
    assert sorted(held_frames) == ["0000000003", "0000000004", "0000000005"]
    assert "right" in held[0] and held[0]["tgt"].shape == tr[0]["tgt"].shape
    assert train.build_holdout_dataset(world_config(tmp_path / "b", tiny_world)) is None
    fraction = world_config(tmp_path / "d", tiny_world, **{"data.holdout_frames": 3, "data.train_fraction": 0.5})
    assert len(train.build_holdout_dataset(fraction)) == len(held)  # the held-out set ignores train_fraction
    with pytest.raises(train.ConfigError, match="holdout_frames"):
        train.build_holdout_dataset(world_config(tmp_path / "c", tiny_world, **{"data.holdout_frames": 2}))
    train.fit(cfg, train_dataset=FakeSnippets(4))  # one training snippet is less than a batch of 2
    val = [r for r in read_log(tmp_path / "run" / "train_log.jsonl") if r["kind"] == "val"]
    assert val and all(r["holdout_photo_stereo"] > 0 and r["holdout_photo_temporal"] > 0 for r in val)
