"""``vdepth adapt``: test-time adaptation of trained networks on a drive's own video (beyond the paper).

Before a drive is predicted, each network of a checkpoint (depth and pose/mask) is trained further on that
drive's left frames alone: the temporal half of eq. 11 (eq. 4-9 with the explainability mask and its
regulariser, eq. 10 smoothness; ``loss.use_stereo = false``, so no right image, no hints, no L_lr) with
the checkpoint's own weights and frame steps, Adam, no augmentation, no weight average. It reads the
drive's images, never its depth: the adapted networks' scores are a protocol of their own (the network
has seen the test video), reported beside the networks' own, never instead of them. Struct2depth (Casser
et al., AAAI 2019) calls this online refinement. Measured on the KITTI protocol (docs/results.md, four
variants): it lowers a training drive left out of training, and raises the held-out frames of a road the
network knows and a standing traffic jam (a camera that barely moves gives the temporal loss no depth);
no preset uses it.

The scale: the temporal loss alone fixes none (depth and translation may grow together), so the adapted
depth keeps the metres the stereo training gave only as far as the steps leave it. ``keep_scale`` puts
them back: the adapted depth times the factor that makes its median over the drive's frames the unadapted
network's (:func:`depth_scale_kept`; images only), written into the checkpoint as ``model.max_disp``
(disparity is ``max_disp * sigmoid(x)``), so every reader of the checkpoint sees the rescaled depth.
``keep_bn_stats`` normalises with the trained batch-norm statistics instead of those of the drive's
small batches, and leaves them. ``max_passes`` caps the steps at that many passes over the drive's snippets.

Writes one checkpoint per input (``<out>/adapted_<i>.pt``, atomically), each with its config, both
networks and an ``"adapted"`` record (source checkpoint, drive, frames, steps, learning rate, batch,
seed, the loss of the first and last steps, the depth scale): a rerun skips the members already written, so an
interrupted job resumes. ``vdepth evaluate --checkpoint <out>/adapted_*.pt`` scores them.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from .checkpoint import atomic_save, checkpoint_paths, inference_state, load_checkpoint, load_weights
from .config import config_from_dict
from .errors import CheckpointError, DataError, InputError, OutputError, writable_folder
from .models import build_models

__all__ = ["AdaptSettings", "depth_scale_kept", "adapt_checkpoint", "adapt_checkpoints", "add_cli_arguments", "run_cli"]


@dataclasses.dataclass(frozen=True)
class AdaptSettings:
    """How a network adapts to a drive (the defaults: the first variant judged in docs/results.md).

    ``max_passes``: at most this many passes over the drive's snippets (1: each seen once; None: ``steps``
    alone). ``keep_bn_stats``: batch norm normalises with the trained running statistics and leaves them
    (its affine weights still train). ``keep_scale``: the adapted depth rescaled so that its median over
    the drive's frames is the unadapted network's (:func:`depth_scale_kept`).
    """

    steps: int = 100           # optimiser steps
    lr: float = 1e-4           # Adam's learning rate (a tenth of the KITTI preset's training)
    batch_size: int = 4        # snippets per step
    seed: int = 0              # the order of the snippets
    max_passes: float | None = None
    keep_bn_stats: bool = False
    keep_scale: bool = False

    def steps_for(self, n_snippets: int) -> int:
        """The steps taken on a drive of ``n_snippets``: ``steps``, or fewer when ``max_passes`` caps them."""
        if self.max_passes is None:
            return int(self.steps)
        return max(1, min(int(self.steps), math.ceil(float(self.max_passes) * n_snippets / int(self.batch_size))))

    def __post_init__(self):
        if int(self.steps) < 1:
            raise InputError(f"adapt steps: expected a positive number of steps, got {self.steps}")
        if not float(self.lr) > 0:
            raise InputError(f"adapt lr: expected a learning rate > 0, got {self.lr}")
        if int(self.batch_size) < 1:
            raise InputError(f"adapt batch size: expected at least one snippet per step, got {self.batch_size}")
        if self.max_passes is not None and not float(self.max_passes) > 0:
            raise InputError(f"adapt max passes: expected a number of passes > 0, got {self.max_passes}")


def _snippets(root, drive: str, frames, cfg):
    from .training.datasets import LeftOnlySnippets

    return LeftOnlySnippets(str(root), cfg.data.height, cfg.data.width, [drive], cfg.data.snippet_length,
                            frame_strides=cfg.data.frame_strides, frames=frames, with_gt=False)


def _keep_batchnorm_statistics(net: torch.nn.Module) -> None:
    """Batch-norm layers in eval mode inside a training network: the running statistics normalise and stay."""
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


@torch.no_grad()
def depth_scale_kept(unadapted: torch.nn.Module, adapted: torch.nn.Module, data) -> float:
    """The factor on the adapted network's depth that puts its median back onto the unadapted one's: the
    median over the targets of ``data``'s snippets of median(unadapted depth) / median(adapted depth).
    Depth is ``f b / (d W)`` for both, so the ratio of depths is the inverse ratio of disparities."""
    targets = {}
    for i in range(len(data)):
        rel, ids = data.snippet_info(i)
        targets.setdefault((rel, ids[len(ids) // 2]), i)
    ratios = []
    for i in targets.values():
        img = data[i]["tgt"].unsqueeze(0)
        d0 = 1.0 / unadapted(img).disp_left[0].clamp(min=1e-12)
        d1 = 1.0 / adapted(img).disp_left[0].clamp(min=1e-12)
        ratios.append(float(d0.median() / d1.median()))
    return float(np.median(ratios))


def adapt_checkpoint(path, root, drive: str, frames: tuple[int, int] | None = None,
                     settings: AdaptSettings = AdaptSettings(), log=None) -> dict:
    """The checkpoint at ``path`` adapted to ``drive``'s left frames (``frames``: first and last frame
    numbers, inclusive; None: all), as a checkpoint dict :func:`vdepth.checkpoint.load_depth_net` reads.
    Starts from the weights evaluation uses (the weight average when the run kept one)."""
    from .data.snippets import collate_snippets
    from .losses import total
    from .training.step import forward_nets

    ckpt = load_checkpoint(path)
    cfg = config_from_dict(ckpt["config"], source=f"{path} (config)")
    if inference_state(ckpt, "pose_net") is None:
        raise CheckpointError(f"{path}: holds no pose network; adapting on a drive's video needs one "
                              f"(a run with loss.use_temporal = true)")
    loss_cfg = dataclasses.replace(cfg.loss, use_stereo=False, use_temporal=True, hint_weight=0.0)
    depth_net, pose_net = build_models(cfg)
    load_weights(depth_net, inference_state(ckpt, "depth_net"), path)
    load_weights(pose_net, inference_state(ckpt, "pose_net"), path, "pose_net")
    data = _snippets(root, drive, frames, cfg)

    torch.manual_seed(settings.seed)
    order_rng = np.random.default_rng(settings.seed)
    params = list(depth_net.parameters()) + list(pose_net.parameters())
    optimizer = torch.optim.Adam(params, lr=float(settings.lr))
    unadapted = copy.deepcopy(depth_net).eval() if settings.keep_scale else None
    depth_net.train()
    pose_net.train()
    if settings.keep_bn_stats:
        _keep_batchnorm_statistics(depth_net)
        _keep_batchnorm_statistics(pose_net)
    order: list[int] = []
    losses: list[float] = []
    n_steps = settings.steps_for(len(data))
    # the snippets one pass after another, each pass in a new order; under max_passes the last step takes
    # only what the cap leaves (a pass of 141 snippets: 35 steps of 4, then one of 1)
    items_left = n_steps * settings.batch_size if settings.max_passes is None else \
        min(n_steps * settings.batch_size, math.ceil(float(settings.max_passes) * len(data)))
    seen = 0
    for step in range(n_steps):
        if len(order) < settings.batch_size:
            order += order_rng.permutation(len(data)).tolist()
        take = min(settings.batch_size, items_left)
        batch = collate_snippets([data[i] for i in order[:take]])
        del order[:take]
        items_left -= take
        seen += take
        depth, pose = forward_nets(depth_net, pose_net, batch)
        loss = total(batch, depth, pose, loss_cfg)["total"]
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{path}: the adaptation loss on {drive} became {loss.item()} at step {step}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        if log is not None and (step + 1) % 25 == 0:
            log(f"{Path(path).name}: step {step + 1}/{n_steps}, loss {np.mean(losses[-25:]):.4f}")
    depth_net.eval()
    pose_net.eval()
    config = ckpt["config"]
    scale = 1.0
    if settings.keep_scale:  # disparity = max_disp * sigmoid(x): depth times s is max_disp / s
        scale = depth_scale_kept(unadapted, depth_net, data)
        config = copy.deepcopy(config)
        config["model"]["max_disp"] = float(cfg.model.max_disp) / scale
        try:  # the config's own checks: the checkpoint must be one vdepth reads back
            config_from_dict(config, source="the adapted config")
        except ValueError as e:
            raise DataError(f"{path}: adapted on {drive}, the depth moved {1 / scale:.3g}x from the unadapted "
                            f"network's, and keeping the scale fails the config's checks ({e}). The adaptation "
                            f"failed on this drive (a camera that barely moves gives the temporal loss no depth); "
                            f"nothing written") from None
    first = float(np.mean(losses[: min(10, len(losses))]))
    last = float(np.mean(losses[-min(10, len(losses)):]))
    return {"config": config, "depth_net": depth_net.state_dict(), "pose_net": pose_net.state_dict(),
            "adapted": {"from": str(path), "drive": drive, "frames": None if frames is None else list(frames),
                        "snippets": len(data), "steps_taken": n_steps, "snippets_seen": seen, **dataclasses.asdict(settings),
                        "loss_first_10_steps": first, "loss_last_10_steps": last, "depth_scale": scale}}


def adapt_checkpoints(paths, root, drive: str, out, frames: tuple[int, int] | None = None,
                      settings: AdaptSettings = AdaptSettings(), log=None) -> list[Path]:
    """Each checkpoint of ``paths`` adapted to ``drive`` (:func:`adapt_checkpoint`) and written to
    ``out/adapted_<i>.pt``; one already there for the same source, drive, frames and settings is kept
    (a rerun resumes). Returns the written paths, in the order of ``paths``."""
    reason = writable_folder(out, "--out")
    if reason:
        raise OutputError(reason)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i, path in enumerate(checkpoint_paths(paths)):
        target = out / f"adapted_{i}.pt"
        want = {"from": str(path), "drive": drive, "frames": None if frames is None else list(frames),
                **dataclasses.asdict(settings)}
        if target.is_file():
            have = load_checkpoint(target).get("adapted", {})
            if all(have.get(k) == v for k, v in want.items()):
                if log is not None:
                    log(f"{target}: already adapted, kept")
                written.append(target)
                continue
        t0 = time.time()
        ckpt = adapt_checkpoint(path, root, drive, frames, settings, log)
        ckpt["adapted"]["seconds"] = round(time.time() - t0, 1)
        atomic_save(ckpt, target)
        if log is not None:
            rec = ckpt["adapted"]
            log(f"{target}: {rec['snippets']} snippets, {rec['steps_taken']} steps, loss {rec['loss_first_10_steps']:.4f} -> "
                f"{rec['loss_last_10_steps']:.4f}, {rec['seconds']} s")
        written.append(target)
    return written


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", nargs="+", required=True, metavar="PT",
                        help="checkpoint(s) to adapt (an ensemble's members: each adapts alone)")
    parser.add_argument("--data", required=True, help="KITTI-layout root holding the drive")
    parser.add_argument("--drive", required=True, help="the drive whose left frames the networks adapt on")
    parser.add_argument("--frames", default=None, metavar="FIRST-LAST",
                        help="only snippets within these frame numbers, inclusive (default: the whole drive)")
    parser.add_argument("--steps", type=int, default=AdaptSettings.steps, help="optimiser steps (default %(default)s)")
    parser.add_argument("--lr", type=float, default=AdaptSettings.lr, help="Adam's learning rate (default %(default)s)")
    parser.add_argument("--batch-size", type=int, default=AdaptSettings.batch_size,
                        help="snippets per step (default %(default)s)")
    parser.add_argument("--max-passes", type=float, default=None, metavar="P",
                        help="at most P passes over the drive's snippets (1: each seen once; default: --steps alone)")
    parser.add_argument("--keep-bn-stats", action="store_true",
                        help="batch norm keeps the trained running statistics (its affine weights still adapt)")
    parser.add_argument("--keep-scale", action="store_true",
                        help="rescale the adapted depth so its median over the drive's frames is the unadapted network's")
    parser.add_argument("--seed", type=int, default=AdaptSettings.seed, help="seed of the snippet order (default %(default)s)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--out", required=True, help="folder for adapted_<i>.pt (a rerun resumes)")


def run_cli(args: argparse.Namespace) -> int:
    from .data.splits import parse_frame_range

    if args.threads is not None:
        torch.set_num_threads(max(1, int(args.threads)))
    settings = AdaptSettings(args.steps, args.lr, args.batch_size, args.seed, args.max_passes, args.keep_bn_stats,
                             args.keep_scale)
    written = adapt_checkpoints(args.checkpoint, args.data, args.drive, args.out, parse_frame_range(args.frames),
                                settings, log=lambda m: print(f"[vdepth adapt] {m}", flush=True))
    print(json.dumps({"adapted": [str(p) for p in written]}))
    return 0
