"""The moving average of the weights (``optim.ema_decay``; not in the paper): validation, samples and
evaluation use it when it is on, and every checkpoint holds it beside the trained weights."""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["ema_avg_fn", "build_ema"]


def ema_avg_fn(decay: float):
    """EMA step for ``torch.optim.swa_utils.AveragedModel`` with a warm-up: the decay is
    ``min(decay, (1 + n) / (10 + n))`` after ``n`` updates, so early averages do not drag the
    random initialisation along. Integer buffers (BatchNorm's batch counter) are copied."""
    def avg(ema: torch.Tensor, current: torch.Tensor, n_averaged: torch.Tensor) -> torch.Tensor:
        if not ema.is_floating_point():
            return current
        n = float(n_averaged)
        d = min(decay, (1.0 + n) / (10.0 + n))
        return d * ema + (1.0 - d) * current
    return avg


def build_ema(net: nn.Module | None, decay: float):
    """PyTorch's ``AveragedModel`` of ``net`` (parameters and buffers), or None when off."""
    if net is None or decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel
    ema = AveragedModel(net, avg_fn=ema_avg_fn(decay), use_buffers=True)
    ema.module.eval()
    return ema
