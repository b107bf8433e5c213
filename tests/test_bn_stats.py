"""vdepth.training.bn_stats and optim.recompute_bn: batch-norm statistics measured again for the evaluated
weights, on one pass of the training snippets without augmentation."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn as nn
from torch.utils.data import ConcatDataset, Subset

from vdepth import train
from vdepth.data.augment import Augment
from vdepth.data.snippets import SnippetDataset
from vdepth.training.bn_stats import batch_norm_layers, recompute_bn_statistics, recompute_checkpoint
from vdepth.training.datasets import build_datasets, unaugmented


class DepthProbe(nn.Module):
    def __init__(self):
        super().__init__()
        self.bn = nn.BatchNorm2d(3)

    def forward(self, tgt):
        return self.bn(tgt)


class PoseProbe(nn.Module):
    def __init__(self):
        super().__init__()
        self.bn = nn.BatchNorm2d(3)

    def forward(self, tgt, srcs):
        return self.bn(srcs.flatten(0, 1) * 2.0 + 1.0)


def _items(n: int, with_srcs: bool = True) -> list[dict]:
    g = torch.Generator().manual_seed(0)
    items = []
    for i in range(n):
        item = {"tgt": torch.rand(3, 4, 5, generator=g) * (i + 1) + i}
        if with_srcs:
            item["srcs"] = torch.rand(2, 3, 4, 5, generator=g) - i
        items.append(item)
    return items


def _by_hand(batches: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """The plain average over batches of each batch's channel mean and unbiased variance."""
    means = [b.mean(dim=(0, 2, 3)) for b in batches]
    variances = [b.transpose(0, 1).flatten(1).var(dim=1, unbiased=True) for b in batches]
    return torch.stack(means).mean(0), torch.stack(variances).mean(0)


def test_statistics_are_the_plain_average_over_one_pass():
    depth, pose = DepthProbe().eval(), PoseProbe().eval()
    for m in batch_norm_layers(depth, pose):  # earlier statistics must not leak into the new ones
        m.running_mean.fill_(100.0), m.running_var.fill_(50.0)
    def weights():
        return {f"{name}.{k}": v.clone() for name, net in (("depth", depth), ("pose", pose))
                for k, v in net.state_dict().items() if k.endswith(("weight", "bias"))}
    before = weights()
    items = _items(6)
    seen = recompute_bn_statistics(depth, pose, items, batch_size=2)
    assert seen == 6
    tgt = [torch.stack([it["tgt"] for it in items[i:i + 2]]) for i in (0, 2, 4)]
    srcs = [torch.stack([it["srcs"] for it in items[i:i + 2]]).flatten(0, 1) * 2.0 + 1.0 for i in (0, 2, 4)]
    for net, batches in ((depth, tgt), (pose, srcs)):
        mean, var = _by_hand(batches)
        torch.testing.assert_close(net.bn.running_mean, mean, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(net.bn.running_var, var, rtol=1e-5, atol=1e-5)
        assert net.bn.momentum == 0.1 and not net.training  # momentum and mode restored
        assert int(net.bn.num_batches_tracked) == 3
    after = weights()
    assert len(after) == 4 and all(torch.equal(v, after[k]) for k, v in before.items())  # the weights are untouched


def test_the_last_smaller_batch_counts_as_one_batch_and_training_mode_is_kept():
    depth = DepthProbe().train()
    items = _items(5, with_srcs=False)
    recompute_bn_statistics(depth, None, items, batch_size=2)
    mean, var = _by_hand([torch.stack([it["tgt"] for it in items[i:i + 2]]) for i in (0, 2, 4)])
    torch.testing.assert_close(depth.bn.running_mean, mean, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(depth.bn.running_var, var, rtol=1e-5, atol=1e-5)
    assert depth.training


def test_items_without_sources_leave_the_pose_network_alone_and_empty_data_is_refused():
    depth, pose = DepthProbe(), PoseProbe()
    pose.bn.running_mean.fill_(7.0)
    recompute_bn_statistics(depth, pose, _items(4, with_srcs=False), batch_size=2)
    assert torch.equal(pose.bn.running_mean, torch.full((3,), 7.0)) and int(pose.bn.num_batches_tracked) == 0
    with pytest.raises(ValueError, match="no snippet"):
        recompute_bn_statistics(depth, pose, [], batch_size=2)
    assert recompute_bn_statistics(nn.Conv2d(3, 3, 1), None, _items(2), batch_size=2) == 0  # no batch norm: nothing


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from vdepth.synthetic import make_world

    world = tmp_path_factory.mktemp("world")
    make_world(world, n_drives=2, n_frames=6, height=64, width=128, seed=0)
    return world


def _world_config(out_dir, world, **overrides):
    sets = {"runtime.out_dir": out_dir, "data.height": 64, "data.width": 128, "model.base_channels": 4,
            "runtime.num_threads": 1, "runtime.progress": "false", "optim.batch_size": 2, "optim.lr": 1e-3,
            "optim.epochs": 2, "runtime.val_at_start": "false", "data.root": "synthetic",
            "data.synthetic_dir": str(world), "data.synthetic_drives": 2, "data.synthetic_frames": 6,
            "data.synthetic_height": 64, "data.synthetic_width": 128, "data.augment": "true",
            "data.zoom_prob": 0.5, "runtime.val_every_epochs": 0, "optim.ema_decay": 0.9, **overrides}
    return train.load_config(None, [f"{k}={v}" for k, v in sets.items()])


def test_unaugmented_serves_the_same_snippets_without_augmentation_or_hints(tiny_world):
    recolour = Augment(flip_prob=1.0, color_prob=1.0)
    common = dict(root=tiny_world, height=32, width=64, with_gt=False)
    augmented = SnippetDataset(**common, augment=recolour, stereo_hints=True)
    plain = SnippetDataset(**common)
    assert not torch.equal(augmented[1]["tgt"], plain[1]["tgt"]) and "hint_disp" in augmented[1]
    view = unaugmented(ConcatDataset([Subset(augmented, [1, 0]), augmented]))
    assert len(view) == 2 + len(augmented)
    for got, want in ((view[0], plain[1]), (view[1], plain[0]), (view[2], plain[0])):
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert augmented.augment is recolour and augmented.stereo_hints  # the dataset itself is unchanged


def test_fit_recomputes_after_the_last_step_as_recompute_checkpoint_does(tmp_path, tiny_world):
    """optim.recompute_bn: the same trained weights as without it; the averaged networks' statistics are those
    recompute_checkpoint measures on the run's training snippets; the run validates after measuring them."""
    off = train.fit(_world_config(tmp_path / "off", tiny_world))
    on = train.fit(_world_config(tmp_path / "on", tiny_world, **{"optim.recompute_bn": "true"}))
    a = torch.load(off["checkpoints"]["last"], weights_only=True)
    b = torch.load(on["checkpoints"]["last"], weights_only=True)
    assert all(torch.equal(a["depth_net"][k], v) for k, v in b["depth_net"].items())  # training is the same
    stats = [k for k in b["depth_net_ema"] if "running_" in k]
    assert any(not torch.allclose(a["depth_net_ema"][k], b["depth_net_ema"][k]) for k in stats)
    cfg = _world_config(tmp_path / "off", tiny_world)
    n_train = len(build_datasets(cfg)[0])
    assert recompute_checkpoint(off["checkpoints"]["last"], tmp_path / "re.pt") == n_train
    c = torch.load(tmp_path / "re.pt", weights_only=True)
    for key in ("depth_net_ema", "pose_net_ema"):
        for k, v in b[key].items():
            torch.testing.assert_close(c[key][k], v, rtol=1e-5, atol=1e-6, msg=f"{key}.{k}")
    assert all(torch.equal(c["depth_net"][k], v) for k, v in a["depth_net"].items())  # trained weights kept
    log = [json.loads(line) for line in Path(on["log_path"]).read_text().splitlines()]
    at = [i for i, r in enumerate(log) if r["kind"] == "recompute_bn"]
    assert len(at) == 1 and log[at[0]]["snippets"] == n_train and log[at[0]]["step"] == on["step"]
    assert any(r["kind"] == "val" and r["step"] == on["step"] for r in log[at[0] + 1:])
    assert not any(r["kind"] == "recompute_bn" for r in
                   (json.loads(line) for line in Path(off["log_path"]).read_text().splitlines()))
