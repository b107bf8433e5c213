"""One optimiser step of eq. 11 (sec. IV-A): both networks and the loss in one module, micro-batches,
DistributedDataParallel, and the skipping of non-finite steps.

``optim.micro_batches`` splits each process's share of the batch into sequential chunks whose
gradients are averaged; chunk ``c`` holds items ``c, c + m, c + 2m, ...``, exactly the items DDP rank
``c`` of ``m`` would see, so one process with ``micro_batches = N`` reproduces N processes including
their per-process batch-norm statistics (``tests/test_ddp.py``).
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn

from ..losses import LossConfig, total, zoom_consistency
from ..nets import DepthNet, DepthOutput, PoseMaskNet, PoseMaskOutput
from ..zoomed_views import zoom_in
from .distributed import world_size

__all__ = ["TrainModule", "forward_nets", "to_device", "chunk", "StepOutcome", "train_step"]


class TrainModule(nn.Module):
    """Both networks and eq. 11 in one forward, so DDP wraps a single module returning a dict of tensors."""

    def __init__(self, depth_net: DepthNet, pose_net: PoseMaskNet | None, loss_cfg: LossConfig,
                 bf16: bool, channels_last: bool):
        super().__init__()
        self.depth_net, self.pose_net = depth_net, pose_net
        self.loss_cfg, self.bf16, self.channels_last = loss_cfg, bf16, channels_last

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        depth, pose = forward_nets(self.depth_net, self.pose_net, batch, self.bf16, self.channels_last)
        terms = total(batch, depth, pose, self.loss_cfg)
        if self.loss_cfg.zoom_consistency_weight > 0:
            terms["zoom"] = self.zoom_term(batch["tgt"], depth)
            terms["total"] = terms["total"] + self.loss_cfg.zoom_consistency_weight * terms["zoom"]
        return terms

    def zoom_term(self, tgt: torch.Tensor, depth: DepthOutput) -> torch.Tensor:
        """:func:`vdepth.losses.zoom_consistency` on one window of the batch's target images: a zoom
        ``U[1.1, 1.3]`` at a uniform place (three draws of the global generator, which ``runtime.seed`` seeds),
        resized back to ``H x W`` as the training's zoom-ins are and run through the depth network."""
        H, W = tgt.shape[-2:]
        u = torch.rand(3).tolist()
        zoom = 1.1 + 0.2 * u[0]
        h, w = max(1, round(H / zoom)), max(1, round(W / zoom))
        y0, x0 = round(u[1] * (H - h)), round(u[2] * (W - w))
        crop = zoom_in(tgt, (y0, x0, h, w))
        if self.channels_last:
            crop = crop.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device_type=tgt.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            zoomed = self.depth_net(crop).disp_left[0]
        return zoom_consistency(depth.disp_left[0], zoomed.float(), (y0, x0, h, w), self.loss_cfg.zoom_consistency_mode)


def forward_nets(depth_net, pose_net, batch, bf16=False, channels_last=False):
    """``(DepthOutput, PoseMaskOutput or None)`` of a batch; under ``bf16`` the networks run in bfloat16
    autocast and their outputs are cast back to float32 for the warps and losses."""
    tgt = batch["tgt"]
    srcs = batch.get("srcs")
    if channels_last:
        tgt = tgt.contiguous(memory_format=torch.channels_last)
    with torch.autocast(device_type=tgt.device.type, dtype=torch.bfloat16, enabled=bf16):
        depth = depth_net(tgt)
        pose = pose_net(tgt, srcs) if pose_net is not None else None
    if bf16:  # the warps and losses run in float32
        depth = DepthOutput([d.float() for d in depth.disp_left], [d.float() for d in depth.disp_right])
        if pose is not None:
            pose = PoseMaskOutput(pose.pose.float(), None if pose.masks is None else [m.float() for m in pose.masks])
    return depth, pose


def to_device(batch: dict, device: torch.device) -> dict:
    """The tensors of ``batch`` moved to ``device`` (other values as they are)."""
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def chunk(batch: dict, c: int, n: int) -> dict:
    """Micro-batch ``c`` of ``n``: items ``c, c + n, c + 2n, ...`` (what DDP rank ``c`` of ``n`` would see)."""
    return batch if n == 1 else {k: v[c::n] if torch.is_tensor(v) and v.dim() > 0 else v for k, v in batch.items()}


@dataclass
class StepOutcome:
    """What :func:`train_step` did."""

    terms: dict[str, float]  # every term of eq. 11, averaged over the micro-batches of this process
    bad: list[str]           # the non-finite terms ("gradient", "(another process)"); [] when the step was taken
    stop: bool               # some process was sent SIGINT/SIGTERM
    out_of_time: bool        # some process has spent optim.time_budget_s


def train_step(ddp, module, params, optimizer, batch, n_chunks, grad_clip, stop, out_of_time, device) -> StepOutcome:
    """One optimiser step on ``batch``: ``n_chunks`` strided micro-batches, gradients averaged (and, under
    DDP, all-reduced on the last one). A non-finite loss or gradient anywhere skips the step on every
    process and leaves the batch-norm statistics as they were. The processes agree on the flags
    (non-finite, stop, out of time) with one all-reduce before the last backward."""
    world = world_size()
    buffers_before = [b.detach().clone() for b in module.buffers()]
    optimizer.zero_grad(set_to_none=True)
    local_bad: list[str] = []
    terms_mean: dict[str, float] = {}
    flags = torch.tensor([0.0, float(stop), float(out_of_time)])
    for c in range(n_chunks):
        part = chunk(batch, c, n_chunks)
        last = c == n_chunks - 1
        with ddp.no_sync() if (world > 1 and not last) else contextlib.nullcontext():
            terms = ddp(part)
            values = torch.stack([v.detach().float() for v in terms.values()]).cpu().tolist()
            local_bad += [k for k, v in zip(terms, values) if not math.isfinite(v) and k not in local_bad]
            for k, v in zip(terms, values):
                terms_mean[k] = terms_mean.get(k, 0.0) + v / n_chunks
            if last:
                flags[0] = float(bool(local_bad))
                if world > 1:
                    flags = flags.to(device)
                    dist.all_reduce(flags, op=dist.ReduceOp.MAX)
                    flags = flags.cpu()
            if not local_bad and not (last and flags[0] > 0):
                (terms["total"] / n_chunks).backward()
    bad = (local_bad or ["(another process)"]) if flags[0] > 0 else []
    if not bad:
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad.float())
                                                     for p in params if p.grad is not None]))
        if torch.isfinite(norm):  # identical on every process: the gradients are all-reduced
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optimizer.step()
        else:
            bad = ["gradient"]
    optimizer.zero_grad(set_to_none=True)
    if bad:
        with torch.no_grad():
            for b, saved in zip(module.buffers(), buffers_before):
                b.copy_(saved)
    return StepOutcome(terms_mean, bad, bool(flags[1] > 0), bool(flags[2] > 0))
