"""Tests of vdepth.adapt (test-time adaptation on a drive's own left video) and of what it relies on:
the temporal-only loss without a right image, and left-frame snippets restricted to a frame range."""
from __future__ import annotations

import dataclasses
import json
import shutil

import pytest
import torch

from vdepth import adapt, cli, train
from vdepth.checkpoint import load_checkpoint, load_depth_net
from vdepth.errors import CheckpointError, DataError, InputError
from vdepth.losses import LossConfig, total
from vdepth.nets import DepthNet, PoseMaskNet
from vdepth.training.datasets import LeftOnlySnippets

DRIVE = "2000_01_01_drive_0001_sync"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 6-frame, 2-drive synthetic world at 64 x 128 and a checkpoint trained 2 steps on it."""
    from vdepth.synthetic import make_world

    world = tmp_path_factory.mktemp("world")
    make_world(world, n_drives=2, n_frames=6, height=64, width=128, seed=0)
    sets = [f"runtime.out_dir={tmp_path_factory.mktemp('run')}", "data.root=synthetic", f"data.synthetic_dir={world}",
            "data.synthetic_drives=2", "data.synthetic_frames=6", "data.synthetic_height=64", "data.synthetic_width=128",
            "data.height=64", "data.width=128", "model.base_channels=4", "runtime.num_threads=1",
            "runtime.progress=false", "runtime.val_every_epochs=0", "runtime.val_at_start=false", "optim.batch_size=2",
            "optim.max_steps=2", "optim.ema_decay=0.9", "data.frame_strides=[1,2]"]
    result = train.fit(train.load_config(None, sets))
    return world, result["checkpoints"]["last"]


def _left_only_copy(world, tmp_path):
    """The world with the adapted drive's right camera and depth removed: adaptation must need neither."""
    copy = tmp_path / "left_only"
    shutil.copytree(world, copy)
    drive = copy / "2000_01_01" / DRIVE
    for sub in ("image_03", "depth_02", "depth_03"):
        shutil.rmtree(drive / sub)
    return copy


def test_temporal_loss_needs_no_right_image_and_stereo_does():
    torch.manual_seed(0)
    depth_net, pose_net = DepthNet(base_channels=4).eval(), PoseMaskNet(n_frames=3).eval()
    B, H, W = 2, 64, 128
    K = torch.tensor([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]]).expand(B, 3, 3)
    batch = {"tgt": torch.rand(B, 3, H, W), "srcs": torch.rand(B, 2, 3, H, W), "K": K, "baseline": torch.full((B,), 0.5)}
    with torch.no_grad():
        depth, pose = depth_net(batch["tgt"]), pose_net(batch["tgt"], batch["srcs"])
    cfg = LossConfig(use_stereo=False, ssim_weight=0.85)
    without = total(batch, depth, pose, cfg)
    with_right = total({**batch, "right": torch.rand(B, 3, H, W)}, depth, pose, cfg)
    assert without["vs"] > 0 and without["ap"] == 0 and without["lr"] == 0
    for k in without:  # the right image plays no part once the stereo terms are off
        assert torch.equal(without[k], with_right[k]), k
    with pytest.raises(ValueError, match="right image"):
        total(batch, depth, pose, dataclasses.replace(cfg, use_stereo=True))


def test_left_only_snippets_frame_range_strides_and_no_ground_truth(trained):
    world, _ = trained
    whole = LeftOnlySnippets(str(world), 32, 64, [DRIVE], frame_strides=(1, 2), with_gt=False)
    assert len(whole) == 4 + 2  # 6 frames: 4 consecutive snippets, 2 of frames two apart
    part = LeftOnlySnippets(str(world), 32, 64, [DRIVE], frame_strides=(1, 2), frames=(1, 4), with_gt=False)
    ids = [part.snippet_info(i)[1] for i in range(len(part))]
    assert ids == [["0000000001", "0000000002", "0000000003"], ["0000000002", "0000000003", "0000000004"]]
    item = part[0]
    assert "gt_depth" not in item and "right" not in item and item["srcs"].shape == (2, 3, 32, 64)
    assert "gt_depth" in LeftOnlySnippets(str(world), 32, 64, [DRIVE])[0]
    with pytest.raises(DataError, match="within frames 4-5"):
        LeftOnlySnippets(str(world), 32, 64, [DRIVE], frames=(4, 5))


def test_adapt_writes_a_checkpoint_that_lowers_the_drives_loss(trained, tmp_path):
    world, ckpt_path = trained
    root = _left_only_copy(world, tmp_path)
    settings = adapt.AdaptSettings(steps=30, lr=1e-3, batch_size=2, seed=0)
    [out] = adapt.adapt_checkpoints([ckpt_path], root, DRIVE, tmp_path / "adapted", settings=settings)
    assert out.name == "adapted_0.pt"
    rec = load_checkpoint(out)["adapted"]
    assert rec["drive"] == DRIVE and rec["steps"] == 30 and rec["snippets"] == 6 and rec["frames"] is None
    assert rec["loss_last_10_steps"] < rec["loss_first_10_steps"]
    net, cfg = load_depth_net(out)
    source, _ = load_depth_net(ckpt_path)
    changed = [k for k, v in net.state_dict().items() if v.is_floating_point() and not torch.equal(v, source.state_dict()[k])]
    assert changed and cfg.data.height == 64


def test_adapt_starts_from_the_evaluated_weights(trained, tmp_path):
    """Zero steps are not allowed; one step at a tiny rate stays next to the weight average (what evaluation
    uses), not to the raw weights."""
    world, ckpt_path = trained
    with pytest.raises(InputError, match="positive number of steps"):
        adapt.AdaptSettings(steps=0)
    ckpt = load_checkpoint(ckpt_path)
    assert ckpt.get("depth_net_ema") is not None
    out = adapt.adapt_checkpoint(ckpt_path, world, DRIVE, settings=adapt.AdaptSettings(steps=1, lr=1e-12))
    name = next(k for k, v in out["depth_net"].items() if v.is_floating_point() and v.dim() == 4)
    ema, raw = ckpt["depth_net_ema"][name], ckpt["depth_net"][name]
    assert not torch.allclose(ema, raw)
    assert torch.allclose(out["depth_net"][name], ema, atol=1e-9)


def test_rerun_keeps_a_finished_member_and_redoes_one_of_other_settings(trained, tmp_path):
    world, ckpt_path = trained
    settings = adapt.AdaptSettings(steps=2, lr=1e-4, batch_size=2)
    [out] = adapt.adapt_checkpoints([ckpt_path], world, DRIVE, tmp_path / "a", frames=(0, 3), settings=settings)
    stamp = out.stat().st_mtime_ns
    logs = []
    adapt.adapt_checkpoints([ckpt_path], world, DRIVE, tmp_path / "a", frames=(0, 3), settings=settings, log=logs.append)
    assert out.stat().st_mtime_ns == stamp and any("already adapted" in m for m in logs)
    adapt.adapt_checkpoints([ckpt_path], world, DRIVE, tmp_path / "a", frames=(0, 4), settings=settings)
    assert out.stat().st_mtime_ns != stamp and load_checkpoint(out)["adapted"]["frames"] == [0, 4]
    assert not list((tmp_path / "a").glob("*.tmp*"))


def test_adapt_refuses_a_checkpoint_without_a_pose_network(trained, tmp_path):
    world, ckpt_path = trained
    ckpt = load_checkpoint(ckpt_path)
    for key in ("pose_net", "pose_net_ema"):
        ckpt.pop(key, None)
    bare = tmp_path / "bare.pt"
    torch.save(ckpt, bare)
    with pytest.raises(CheckpointError, match="no pose network"):
        adapt.adapt_checkpoint(bare, world, DRIVE)


def test_cli_adapts_and_prints_the_paths(trained, tmp_path, capsys):
    world, ckpt_path = trained
    rc = cli.main(["adapt", "--checkpoint", str(ckpt_path), "--data", str(world), "--drive", DRIVE,
                   "--frames", "0-4", "--steps", "2", "--batch-size", "2", "--threads", "1", "--out", str(tmp_path / "c")])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == {"adapted": [str(tmp_path / "c" / "adapted_0.pt")]}
    rc = cli.main(["adapt", "--checkpoint", str(ckpt_path), "--data", str(world), "--drive", DRIVE,
                   "--frames", "4-1", "--out", str(tmp_path / "d")])
    assert rc == 2 and "FIRST <= LAST" in capsys.readouterr().err


def test_max_passes_caps_the_steps_and_sees_each_snippet_once(trained, monkeypatch):
    settings = adapt.AdaptSettings(steps=100, batch_size=4, max_passes=1)
    assert [settings.steps_for(n) for n in (24, 141, 222, 312, 1000)] == [6, 36, 56, 78, 100]
    assert adapt.AdaptSettings(steps=100, batch_size=4).steps_for(24) == 100
    with pytest.raises(InputError, match="max passes"):
        adapt.AdaptSettings(max_passes=0)
    world, ckpt_path = trained
    from vdepth.data import snippets as snippets_module

    seen = []  # the snippets each step draws
    real_collate = snippets_module.collate_snippets
    monkeypatch.setattr(snippets_module, "collate_snippets", lambda items: seen.append(len(items)) or real_collate(items))
    # 6 snippets, batch 4, one pass: a step of 4, then one of the 2 left
    out = adapt.adapt_checkpoint(ckpt_path, world, DRIVE, settings=adapt.AdaptSettings(steps=100, lr=1e-5, batch_size=4,
                                                                                          max_passes=1))
    assert seen == [4, 2]
    assert out["adapted"]["steps_taken"] == 2 and out["adapted"]["snippets_seen"] == 6


def _batchnorm_buffers(state: dict) -> dict:
    return {k: v for k, v in state.items() if k.endswith(("running_mean", "running_var", "num_batches_tracked"))}


def test_keep_bn_stats_leaves_the_running_statistics(trained):
    world, ckpt_path = trained
    source = _batchnorm_buffers(load_checkpoint(ckpt_path)["depth_net_ema"])
    assert source
    kept = adapt.adapt_checkpoint(ckpt_path, world, DRIVE, settings=adapt.AdaptSettings(steps=3, batch_size=2,
                                                                                           keep_bn_stats=True))
    moved = adapt.adapt_checkpoint(ckpt_path, world, DRIVE, settings=adapt.AdaptSettings(steps=3, batch_size=2))
    assert all(torch.equal(v, _batchnorm_buffers(kept["depth_net"])[k]) for k, v in source.items())
    assert not all(torch.equal(v, _batchnorm_buffers(moved["depth_net"])[k]) for k, v in source.items())
    weights = [k for k in kept["depth_net"] if k.endswith(".weight")]
    assert any(not torch.equal(kept["depth_net"][k], load_checkpoint(ckpt_path)["depth_net_ema"][k]) for k in weights)


def test_keep_scale_puts_the_median_depth_back_onto_the_unadapted_networks(trained, tmp_path):
    world, ckpt_path = trained
    settings = adapt.AdaptSettings(steps=20, lr=1e-3, batch_size=2, keep_scale=True)
    [out] = adapt.adapt_checkpoints([ckpt_path], world, DRIVE, tmp_path / "s", settings=settings)
    rec = load_checkpoint(out)["adapted"]
    assert rec["depth_scale"] != pytest.approx(1.0, abs=1e-4)  # the 20 steps moved the scale; the factor undoes it
    source_net, source_cfg = load_depth_net(ckpt_path)
    adapted_net, adapted_cfg = load_depth_net(out)
    assert adapted_cfg.model.max_disp == pytest.approx(source_cfg.model.max_disp / rec["depth_scale"])
    data = LeftOnlySnippets(str(world), 64, 128, [DRIVE], frame_strides=source_cfg.data.frame_strides, with_gt=False)
    assert adapt.depth_scale_kept(source_net, adapted_net, data) == pytest.approx(1.0, abs=1e-5)
    unscaled = adapt.adapt_checkpoint(ckpt_path, world, DRIVE, settings=dataclasses.replace(settings, keep_scale=False))
    assert unscaled["adapted"]["depth_scale"] == 1.0
    assert unscaled["config"]["model"]["max_disp"] == source_cfg.model.max_disp


def test_keep_scale_refuses_a_factor_the_checkpoint_cannot_hold(trained, tmp_path, monkeypatch):
    """A depth that moved 4x (sfnd, a standing traffic jam) would need max_disp > 1: an error, nothing written."""
    world, ckpt_path = trained
    monkeypatch.setattr(adapt, "depth_scale_kept", lambda *a: 0.25)  # 0.3 / 0.25 = 1.2 > 1
    with pytest.raises(DataError, match=r"model.max_disp: expected a value > 0 and <= 1, got 1\.2.*nothing written"):
        adapt.adapt_checkpoints([ckpt_path], world, DRIVE, tmp_path / "x",
                                settings=adapt.AdaptSettings(steps=1, batch_size=2, keep_scale=True))
    assert not list((tmp_path / "x").glob("*.pt*"))
