"""Batch-norm statistics measured again for the weights that are evaluated (``optim.recompute_bn``; not in
the paper, whose networks have batch normalisation in every layer but the outputs, sec. IV-A).

During training each layer's running mean and variance are an exponential average (momentum 0.1) over the
last batches of augmented snippets, measured on the live weights of each step; the moving average of the
weights (``optim.ema_decay``) averages those statistics beside the weights. :func:`recompute_bn_statistics`
measures them again with the weights as they are: reset, then the plain average over one pass of the
training snippets without augmentation (stochastic weight averaging's remedy, ``torch.optim.swa_utils.update_bn``).
The weights are untouched.
"""
from __future__ import annotations

import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset

from .step import forward_nets, to_device

__all__ = ["batch_norm_layers", "recompute_bn_statistics", "recompute_checkpoint"]


def batch_norm_layers(*nets: nn.Module | None) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every batch-norm layer of ``nets`` (None skipped), in module order."""
    return [m for net in nets if net is not None for m in net.modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def recompute_bn_statistics(depth_net: nn.Module, pose_net: nn.Module | None, dataset: Dataset, *,
                            batch_size: int, device: torch.device | str = "cpu", channels_last: bool = False) -> int:
    """Reset the running statistics of every batch-norm layer of both networks and measure them as the plain
    average (``momentum=None``) over one pass of ``dataset`` in batches of ``batch_size`` (the last one
    smaller), each batch through the networks as a training step feeds them (:func:`forward_nets`: the
    depth network on ``tgt``, the pose/mask network on ``tgt`` and ``srcs``), in training mode. Modes and
    momenta are restored; the weights are not changed. Returns the number of snippets seen; a
    ``ValueError`` when ``dataset`` is empty. Items without ``srcs`` leave the pose/mask network as it is;
    without a batch-norm layer nothing runs (returns 0)."""
    if len(dataset) == 0:
        raise ValueError("recompute_bn_statistics: the dataset holds no snippet to measure the statistics on")
    if pose_net is not None and "srcs" not in dataset[0]:
        pose_net = None  # no temporal sources: the pose/mask network's statistics are left as they are
    layers = batch_norm_layers(depth_net, pose_net)
    if not layers:
        return 0
    from ..data.snippets import collate_snippets

    modes = [(net, net.training) for net in (depth_net, pose_net) if net is not None]
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # cumulative: every batch weighs the same
    for net, _ in modes:
        net.train()
    seen = 0
    try:
        for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_snippets):
            batch = to_device(batch, torch.device(device))
            forward_nets(depth_net, pose_net, batch, channels_last=channels_last)
            seen += int(batch["tgt"].shape[0])
    finally:
        for m, momentum in zip(layers, momenta):
            m.momentum = momentum
        for net, was_training in modes:
            net.train(was_training)
    return seen


def recompute_checkpoint(path, out_path, device: torch.device | str = "cpu") -> int:
    """``path``'s checkpoint with its evaluated networks' batch-norm statistics measured again
    (:func:`recompute_bn_statistics`) on its own run's training snippets, as its config builds them, not
    augmented; written (atomically) to ``out_path``. The evaluated networks are the moving average of the
    weights when the run kept one (``depth_net_ema``, ``pose_net_ema``), else the trained ones. Returns the
    number of snippets seen."""
    from ..checkpoint import atomic_save, load_checkpoint, load_depth_net, load_pose_net
    from .datasets import build_datasets, unaugmented

    depth_net, cfg = load_depth_net(path)  # the evaluated weights, as every consumer of a checkpoint loads them
    pose_net = load_pose_net(path)
    channels_last = cfg.runtime.channels_last
    for net in (depth_net, pose_net):
        if net is not None:
            net.to(device, memory_format=torch.channels_last if channels_last else torch.preserve_format)
    seen = recompute_bn_statistics(depth_net, pose_net, unaugmented(build_datasets(cfg)[0]),
                                   batch_size=cfg.optim.batch_size, device=device, channels_last=channels_last)
    ckpt = load_checkpoint(path)
    for key, net in (("depth_net", depth_net), ("pose_net", pose_net)):
        if net is not None:
            state = {k: v.cpu().contiguous() for k, v in net.state_dict().items()}
            ckpt[f"{key}_ema" if ckpt.get(f"{key}_ema") is not None else key] = state
    atomic_save(ckpt, out_path)
    return seen
