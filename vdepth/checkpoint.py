"""Checkpoints: what a training run saves, how it resumes, and how a trained network is loaded back.

A checkpoint (``last.pt``, ``best.pt``; written atomically by ``torch.save``, read with
``weights_only=True``) is a dict of plain values and tensors: ``config`` (the :class:`~vdepth.config.Config`
as nested dicts), ``depth_net``, ``pose_net`` (None without the temporal term), with ``optim.ema_decay``
also ``depth_net_ema``, ``pose_net_ema`` and ``ema_n_averaged``; ``optimizer``, ``scheduler``,
``epoch``, ``step``, ``rng`` (the Python, numpy and torch states and the sampler position ``sampler``:
``seed``, ``epoch``, ``batches_done``, ``world``, ``local_batch``), ``best_metric``, ``best_metric_name``,
``nonfinite_steps``, ``elapsed_s`` (training seconds over every invocation), ``camera`` (the training
camera of eq. 1: ``focal_over_width`` -- ``fx / W`` -- and ``baseline_m``, or None when the data has no
calibration; older checkpoints lack the key) and ``vdepth_checkpoint`` (the format version, 1). :func:`training_checkpoint` builds it, :func:`restore_training` resumes from it,
:func:`init_from_checkpoint` starts a new run from its weights, and :func:`load_depth_net`,
:func:`load_pose_net` / :func:`inference_state` hand its (averaged) weights to evaluation (several
checkpoints: an ensemble, :mod:`vdepth.ensemble`). Taught in ``05_training``.
"""
from __future__ import annotations

import os
import random
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_path
from .config import Config, ModelConfig, OptimConfig, config_from_dict
from .errors import CheckpointError, CheckpointNotFound
from .models import ARCHITECTURE_FIELDS, build_depth_net, build_models
from .nets import DepthNet, PoseMaskNet

__all__ = [
    "CHECKPOINT_VERSION", "RunCounters", "TrainingState", "atomic_save", "rng_state", "set_rng_state",
    "load_checkpoint", "inference_state", "load_depth_net", "load_pose_net", "checkpoint_paths", "checkpoint_label",
    "init_from_checkpoint", "resolve_resume",
    "training_checkpoint", "restore_training", "load_weights", "snapshot_checkpoint", "snapshot_path",
]

CHECKPOINT_VERSION = 1


@dataclass
class RunCounters:
    """Where a run is: saved in every checkpoint, restored by :func:`restore_training`."""

    step: int = 0                    # optimiser steps taken (non-finite, skipped ones included)
    epoch: int = 0                   # the current epoch
    batches_done: int = 0            # batches of the current epoch already trained (the sampler position)
    best_metric: float | None = None  # the best validation value so far (best.pt's)
    best_name: str | None = None     # which metric that is ("abs_rel", "loss", "photometric", ...)
    nonfinite_steps: int = 0         # steps skipped for a non-finite loss or gradient
    elapsed_before_s: float = 0.0    # training seconds of the invocations before this one


@dataclass
class TrainingState:
    """The networks, optimiser, schedule and moving averages (``torch.optim.swa_utils.AveragedModel``,
    None when ``optim.ema_decay`` is 0) that a checkpoint saves and restores."""

    depth_net: DepthNet
    pose_net: PoseMaskNet | None
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    depth_ema: torch.nn.Module | None = None
    pose_ema: torch.nn.Module | None = None

    @property
    def eval_depth_net(self) -> torch.nn.Module:
        """What validation, samples and evaluation run: the moving average when there is one."""
        return self.depth_ema.module if self.depth_ema is not None else self.depth_net

    @property
    def eval_pose_net(self) -> torch.nn.Module | None:
        return self.pose_ema.module if self.pose_ema is not None else self.pose_net


def atomic_save(obj, path: Path) -> None:
    """``torch.save(obj)`` to ``path`` atomically (a reader never sees half a checkpoint)."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def rng_state() -> dict:
    """The Python, numpy, torch (and CUDA) random states, in a form ``torch.load(weights_only=True)`` reads."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(), "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """A checkpoint written by :func:`vdepth.train.fit` (a dict, see the module docstring), with a clear error if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFound(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same thing here
        first = str(e).strip().splitlines()[0].split(". ")[0] if str(e).strip() else ""  # not torch's essay
        raise CheckpointError(f"{path}: not a readable vdepth checkpoint ({type(e).__name__}: {first})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a vdepth checkpoint (holds a {type(ckpt).__name__}, not a dict)")
    for key in ("config", "depth_net"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r} (keys: {sorted(ckpt)})")
    return ckpt


def load_weights(net: torch.nn.Module, state: dict, path, what: str = "depth_net", hint: str = "") -> None:
    """``net.load_state_dict(state)``; a :class:`CheckpointError` naming ``path``, ``what`` and the first
    mismatches (not PyTorch's dump of every one) when they do not fit, or when a weight is not finite."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: {what} holds no weights")
    for name, value in state.items():
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{path}: {what} weight {name!r} is not finite (NaN or inf); the run diverged")
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} there, {tuple(own[k].shape)} here" for k in own
              if k in state and torch.is_tensor(state[k]) and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("other shape", shapes)):
            if items:
                more = f" and {len(items) - 2} more" if len(items) > 2 else ""
                parts.append(f"{len(items)} {label} ({', '.join(items[:2])}{more})")
        raise CheckpointError(f"{path}: {what} weights do not fit this architecture{hint}: {'; '.join(parts)}")
    net.load_state_dict(state)


def inference_state(ckpt: dict, net: str = "depth_net") -> dict | None:
    """The weights of ``net`` (``"depth_net"`` or ``"pose_net"``) to evaluate: the moving average
    (``optim.ema_decay``) when the checkpoint has one, else the trained weights."""
    ema = ckpt.get(f"{net}_ema")
    return ema if ema is not None else ckpt.get(net)


def checkpoint_paths(path) -> list[Path]:
    """One checkpoint (a path) or an ensemble's members (a list or tuple of paths) as a list of paths;
    an empty list is a :class:`CheckpointError`."""
    paths = [Path(p) for p in path] if isinstance(path, (list, tuple)) else [Path(path)]
    if not paths:
        raise CheckpointError("no checkpoint named")
    return paths


def checkpoint_label(checkpoint):
    """A checkpoint as JSON: its path as a string (also from a list of one, as a command line gives it),
    an ensemble's as a list of strings, None as None."""
    if not checkpoint:
        return None
    paths = checkpoint_paths(checkpoint)
    return str(paths[0]) if len(paths) == 1 else [str(p) for p in paths]


def _check_same_input(paths: list[Path], configs: list[Config]) -> None:
    sizes = {(c.data.height, c.data.width) for c in configs}
    if len(sizes) > 1:
        listing = ", ".join(f"{p} {c.data.height}x{c.data.width}" for p, c in zip(paths, configs))
        raise CheckpointError(f"ensemble members must share one input size (data.height x data.width): {listing}")


def load_depth_net(path, map_location="cpu") -> tuple[DepthNet, Config]:
    """``(DepthNet in eval mode with the checkpoint's weights, its Config)`` from ``last.pt``/``best.pt``:
    the moving average of the weights when the run kept one (``optim.ema_decay``). Several paths (a list
    or tuple): their :class:`vdepth.ensemble.DepthEnsemble` (depths averaged) and the first one's Config;
    the members must share one input size."""
    paths = checkpoint_paths(path)
    if len(paths) > 1:
        from .ensemble import DepthEnsemble

        loaded = [load_depth_net(p, map_location) for p in paths]
        _check_same_input(paths, [c for _, c in loaded])
        return DepthEnsemble([n for n, _ in loaded]).eval(), loaded[0][1]
    path = paths[0]
    ckpt = load_checkpoint(path, map_location)
    try:
        cfg = config_from_dict(ckpt["config"], source=f"{path} (config)")
    except ValueError as e:
        raise CheckpointError(f"{path}: its config is not one this vdepth reads ({e})") from None
    depth_net = build_depth_net(cfg)
    load_weights(depth_net, inference_state(ckpt, "depth_net"), path)
    if isinstance(map_location, (str, torch.device)):
        depth_net.to(map_location)
    return depth_net.eval(), cfg


def load_pose_net(path, map_location="cpu") -> PoseMaskNet | None:
    """The pose + mask network of a checkpoint in eval mode (its moving average when kept), built from the
    checkpoint's own config; None when the run had no temporal term. Several paths: their
    :class:`vdepth.ensemble.PoseEnsemble` (None unless every member has a pose network)."""
    paths = checkpoint_paths(path)
    if len(paths) > 1:
        from .ensemble import PoseEnsemble

        members = [load_pose_net(p, map_location) for p in paths]
        return None if any(m is None for m in members) else PoseEnsemble(members).eval()
    path = paths[0]
    ckpt = load_checkpoint(path, map_location)
    state = inference_state(ckpt, "pose_net")
    if state is None:
        return None
    try:
        cfg = config_from_dict(ckpt["config"], source=f"{path} (config)")
    except ValueError as e:
        raise CheckpointError(f"{path}: its config is not one this vdepth reads ({e})") from None
    pose_net = build_models(cfg)[1]
    if pose_net is None:
        return None
    load_weights(pose_net, state, path, "pose_net")
    if isinstance(map_location, (str, torch.device)):
        pose_net.to(map_location)
    return pose_net.eval()


def init_from_checkpoint(depth_net: DepthNet, pose_net: PoseMaskNet | None, path: str | os.PathLike,
                         model: ModelConfig) -> dict:
    """Load the weights a run starts from (``model.init_checkpoint``): pretraining, e.g. on the synthetic
    world, then training on real frames with a fresh optimiser, schedule and step count.

    The checkpoint's moving average is taken when it has one (:func:`inference_state`). The pose net is
    loaded when both sides have one and left at its random init otherwise. Returns ``{"path",
    "checkpoint_step", "pose_net": loaded?}``. Raises ``ValueError`` naming the file and the architecture fields of ``model``
    that differ from the checkpoint's.
    """
    ckpt = load_checkpoint(path, map_location="cpu")
    theirs = ckpt["config"].get("model", {})
    differ = [f"model.{k}: {theirs[k]!r} there, {getattr(model, k)!r} here" for k in ARCHITECTURE_FIELDS
              if k in theirs and theirs[k] != getattr(model, k)]
    if differ:
        raise CheckpointError(f"{path}: model.init_checkpoint has another architecture ({'; '.join(differ)})")
    load_weights(depth_net, inference_state(ckpt, "depth_net"), path, hint=" (this model.* config)")
    pose_loaded = False
    pose_state = inference_state(ckpt, "pose_net")
    if pose_net is not None and pose_state is not None:
        load_weights(pose_net, pose_state, path, "pose_net",
                     " (data.snippet_length, model.with_mask, loss.use_mask)")
        pose_loaded = True
    return {"path": str(path), "checkpoint_step": int(ckpt.get("step", 0)), "pose_net": pose_loaded}


def resolve_resume(resume, out_dir: Path) -> Path | None:
    """The checkpoint ``fit(resume=...)`` starts from: a path, ``"last"``/True for ``<out_dir>/last.pt``,
    ``"auto"`` for that file if it exists, None/False/"" for none."""
    if resume in (None, False, ""):
        return None
    if resume is True or resume in ("last", "auto"):
        path = out_dir / "last.pt"
        if resume == "auto" and not path.is_file():
            return None
        return path
    return Path(resume)


def training_checkpoint(cfg: Config, state: TrainingState, counters: RunCounters, *, world: int, local_batch: int,
                        elapsed_s: float, camera: dict | None = None) -> dict:
    """The checkpoint dict of a run (module docstring); ``elapsed_s``: training seconds over every invocation;
    ``camera``: ``{"focal_over_width", "baseline_m"}`` of the training data (eq. 1), or None."""
    ema_state = {}
    if state.depth_ema is not None:
        ema_state = {"depth_net_ema": state.depth_ema.module.state_dict(),
                     "pose_net_ema": state.pose_ema.module.state_dict() if state.pose_ema is not None else None,
                     "ema_n_averaged": int(state.depth_ema.n_averaged)}
    c, seed = counters, cfg.runtime.seed
    return {"config": asdict(cfg), "depth_net": state.depth_net.state_dict(), **ema_state,
            "pose_net": state.pose_net.state_dict() if state.pose_net is not None else None,
            "optimizer": state.optimizer.state_dict(), "scheduler": state.scheduler.state_dict(),
            "epoch": c.epoch, "step": c.step,
            "rng": {**rng_state(), "sampler": {"seed": seed, "epoch": c.epoch, "batches_done": c.batches_done,
                                                "world": world, "local_batch": local_batch}},
            "best_metric": c.best_metric, "best_metric_name": c.best_name, "nonfinite_steps": c.nonfinite_steps,
            "elapsed_s": elapsed_s, "camera": camera, "vdepth_checkpoint": CHECKPOINT_VERSION}


def snapshot_path(out_dir: str | os.PathLike, step: int) -> Path:
    """Where ``runtime.snapshot_every`` keeps the weights of ``step``: ``<out_dir>/snapshots/step_NNNNNNN.pt``."""
    return Path(out_dir) / "snapshots" / f"step_{int(step):07d}.pt"


def snapshot_checkpoint(ckpt: dict) -> dict:
    """The weights-only copy of a training checkpoint that ``runtime.snapshot_every`` keeps: the config,
    counters and camera, and each network's evaluated weights (:func:`inference_state`) as ``depth_net`` /
    ``pose_net``; no optimiser, schedule or RNG state, so it evaluates like ``last.pt`` but cannot resume."""
    keep = ("config", "epoch", "step", "elapsed_s", "camera", "vdepth_checkpoint", "nonfinite_steps")
    return {**{k: ckpt[k] for k in keep if k in ckpt}, "depth_net": inference_state(ckpt, "depth_net"),
            "pose_net": inference_state(ckpt, "pose_net"), "snapshot": True}


def restore_training(path: str | os.PathLike, state: TrainingState, optim: OptimConfig, world: int) -> RunCounters:
    """Resume: load ``path``'s networks, optimiser, schedule, moving averages and RNG states into
    ``state`` and return its counters. Raises ``ValueError`` naming the file when the checkpoint lacks
    a network or average this config trains, or was saved mid-epoch with another process layout."""
    ckpt = load_checkpoint(path, map_location="cpu")
    load_weights(state.depth_net, ckpt["depth_net"], path, hint=" (resume with the run's own config)")
    if state.pose_net is not None:
        if ckpt.get("pose_net") is None:
            raise CheckpointError(f"{path}: checkpoint has no pose_net but this config trains one")
        load_weights(state.pose_net, ckpt["pose_net"], path, "pose_net", " (resume with the run's own config)")
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.scheduler.load_state_dict(ckpt["scheduler"])
    for ema, key in ((state.depth_ema, "depth_net"), (state.pose_ema, "pose_net")):
        if ema is not None:
            if ckpt.get(f"{key}_ema") is None:
                raise CheckpointError(f"{path}: checkpoint has no {key}_ema but optim.ema_decay is "
                                 f"{optim.ema_decay}; resume with the run's own config")
            ema.module.load_state_dict(ckpt[f"{key}_ema"])
            ema.n_averaged.fill_(int(ckpt["ema_n_averaged"]))
    sampler_state = ckpt["rng"]["sampler"]
    counters = RunCounters(step=int(ckpt["step"]), epoch=int(ckpt["epoch"]),
                           batches_done=int(sampler_state["batches_done"]))
    if int(sampler_state["world"]) * int(sampler_state["local_batch"]) != optim.batch_size or \
            (counters.batches_done and int(sampler_state["world"]) != world):
        raise CheckpointError(f"{path}: saved mid-epoch with {sampler_state['world']} processes x "
                         f"{sampler_state['local_batch']} items; resume with the same layout")
    counters.best_metric, counters.best_name = ckpt.get("best_metric"), ckpt.get("best_metric_name")
    counters.nonfinite_steps = int(ckpt.get("nonfinite_steps", 0))
    counters.elapsed_before_s = float(ckpt.get("elapsed_s", 0.0))
    set_rng_state(ckpt["rng"])
    return counters
