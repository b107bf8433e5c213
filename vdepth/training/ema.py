"""The average of the weights (``optim.ema_decay``; not in the paper): validation, samples and evaluation use
it when it is on, and every checkpoint holds it beside the trained weights. It is a moving average, or with
``optim.uniform_average_from`` the equal-weight average of every step's weights from that step on
(stochastic weight averaging, Izmailov et al. 2018)."""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["ema_decay_after", "average_decay_after", "ema_avg_fn", "ema_multi_avg_fn", "build_ema"]


def ema_decay_after(decay: float, n_averaged) -> float:
    """The decay of the update after ``n`` earlier ones: ``min(decay, (1 + n) / (10 + n))``, a warm-up
    so that early averages do not drag the random initialisation along."""
    n = float(n_averaged)
    return min(decay, (1.0 + n) / (10.0 + n))


def average_decay_after(decay: float, n_averaged, uniform_from: int = 0) -> float:
    """The decay of the update after ``n`` earlier ones: :func:`ema_decay_after`, or with ``uniform_from``
    = S > 0 an equal-weight average from the S-th update on: 0 (the average copies the trained weights)
    up to the S-th, ``(n + 1 - S) / (n + 2 - S)`` after it, so that after N updates it is the mean of the
    weights of updates S..N (one update per taken training step)."""
    if uniform_from <= 0:
        return ema_decay_after(decay, n_averaged)
    k = float(n_averaged) + 1.0 - uniform_from  # this update is number n + 1: k weights of the average are already in
    return 0.0 if k <= 0 else k / (k + 1.0)


def ema_avg_fn(decay: float, uniform_from: int = 0):
    """The averaging step on one tensor (``ema * d + current * (1 - d)``, :func:`average_decay_after`);
    integer buffers (BatchNorm's batch counter) are copied: the reference for :func:`ema_multi_avg_fn`."""
    def avg(ema: torch.Tensor, current: torch.Tensor, n_averaged: torch.Tensor) -> torch.Tensor:
        if not ema.is_floating_point():
            return current
        d = average_decay_after(decay, n_averaged, uniform_from)
        return d * ema + (1.0 - d) * current
    return avg


def ema_multi_avg_fn(decay: float, uniform_from: int = 0):
    """The same step on all of a network's tensors at once (``AveragedModel``'s ``multi_avg_fn``): one
    ``torch._foreach_lerp_`` over the floating-point ones, a copy of the integer ones. Per tensor in
    Python, the update cost about 7% of a CPU training step at 192x64."""
    def update(ema: list[torch.Tensor], current: list[torch.Tensor], n_averaged: torch.Tensor) -> None:
        floats = [(e, c) for e, c in zip(ema, current) if e.is_floating_point()]
        for e, c in zip(ema, current):
            if not e.is_floating_point():
                e.copy_(c)
        if floats:
            torch._foreach_lerp_([e for e, _ in floats], [c for _, c in floats],
                                 1.0 - average_decay_after(decay, n_averaged, uniform_from))
    return update


def build_ema(net: nn.Module | None, decay: float, uniform_from: int = 0):
    """PyTorch's ``AveragedModel`` of ``net`` (parameters and buffers; :func:`average_decay_after`), or
    None when off."""
    if net is None or decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel
    ema = AveragedModel(net, multi_avg_fn=ema_multi_avg_fn(decay, uniform_from), use_buffers=True)
    ema.module.eval()
    return ema
