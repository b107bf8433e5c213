"""Training (sec. IV-A): ``fit(config)``, the loop, and the ``vdepth train`` command (also ``python -m vdepth.train``).

``fit`` trains :class:`~vdepth.nets.DepthNet` and :class:`~vdepth.nets.PoseMaskNet` on the loss of
eq. 11 (:func:`vdepth.losses.total`) with Adam and a step decay of the learning rate (the paper:
1e-4, halved every 10 epochs, 80 epochs, batch 4, 512x256). It is a plain function a notebook can
call (``05_training``); ``vdepth train`` and ``python -m vdepth.train`` (what ``torchrun`` runs) wrap it.

What a run writes under ``runtime.out_dir``: ``train_log.jsonl``, one JSON object per line:
``"kind": "train"`` records hold ``step``, ``epoch``, every term of :func:`vdepth.losses.total` by its
name (``vs``, ``ap``, ``lr`` -- the L_lr term --, ``smooth``, ``reg``, ``syth``, ``total``; unweighted
sums over scales except ``total``), ``learning_rate``, ``seconds``, ``samples_per_s``, ``nonfinite_steps``;
``"val"`` records hold what :func:`validate` returns (for ``data.holdout_frames``, also its numbers on
the held-out end of the training drives, prefixed ``holdout_``); ``"nonfinite"`` records name the bad terms;
an ``"init"`` record names the checkpoint a run started from (``model.init_checkpoint``).
Also ``last.pt`` and ``best.pt`` (written atomically; best by ``abs_rel`` when ground truth exists,
else the validation loss, else the photometric error), ``samples/disp_stepNNNNNNN.png`` (a fixed
validation frame above its colourised disparity), ``config.toml`` (the resolved config) and, when
TensorBoard is installed, ``tb/``.

Reproducibility: the data order of epoch ``e`` is ``DistributedSampler(seed, epoch=e)``'s, the
augmentation of an item is seeded by ``(seed, epoch, index)`` (``SnippetDataset``), and a checkpoint
holds the model, optimiser, scheduler, RNG and sampler position, so a CPU run that is interrupted and
resumed ends with the same weights as one that is not (``tests/test_train.py``).

Batch size: ``optim.batch_size`` is the *global* batch; with N processes each takes
``batch_size / N`` items per step. ``optim.micro_batches`` splits each process's share into
sequential chunks whose gradients are averaged (accumulation); chunk ``c`` holds items
``c, c + m, c + 2m, ...``, which are exactly the items DDP rank ``c`` of ``m`` would see, so a
single-process run with ``micro_batches = N`` reproduces an N-process run *including* its per-process
batch-norm statistics (``tests/test_ddp.py``). ``runtime.sync_batchnorm`` instead shares the
statistics across processes (CUDA only: PyTorch's SyncBatchNorm does not run on CPU).

This module holds the loop and the command line; the parts live one job per module below it:
:mod:`vdepth.config` (the dataclasses, TOML, overrides), :mod:`vdepth.models`, :mod:`vdepth.checkpoint`
(save, load, resume, init-from), and :mod:`vdepth.training` (datasets and loaders, the device and
process group, the step, the weight average, validation and samples, the log and the progress bar).
Their public names stay importable from here (``from vdepth.train import load_config, build_models``).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.utils.data import Dataset

from .atomic import atomic_write_text
from .checkpoint import (RunCounters, TrainingState, atomic_save, inference_state, init_from_checkpoint,
                         load_checkpoint, load_depth_net, resolve_resume, restore_training, snapshot_checkpoint,
                         snapshot_path, training_checkpoint)
from .config import (Config, ConfigError, DataConfig, ModelConfig, OptimConfig, RuntimeConfig, apply_overrides,
                     config_from_dict, config_to_toml, expand_path, load_config)
from .errors import OutputError, run_command, writable_folder
from .models import build_models
from .resnet import load_resnet_weights
from .training.bn_stats import recompute_bn_statistics
from .training.datasets import (Loaders, build_datasets, build_holdout_dataset, holdout_frames_by_drive, make_loaders,
                                unaugmented)
from .training.distributed import barrier, init_distributed, rank, select_device, world_size
from .training.ema import build_ema
from .training.logs import Logger, ProgressBar, StopFlag
from .training.step import StepOutcome, TrainModule, to_device, train_step
from .training.validation import better, save_sample, val_metric, validate

__all__ = [
    "DataConfig", "ModelConfig", "OptimConfig", "RuntimeConfig", "Config", "ConfigError",
    "NonFiniteLossError", "load_config", "config_from_dict", "config_to_toml", "apply_overrides",
    "build_datasets", "build_holdout_dataset", "holdout_frames_by_drive", "build_models", "fit", "validate",
    "init_from_checkpoint", "load_depth_net", "load_checkpoint", "inference_state",
    "add_cli_arguments", "run_cli", "main", "check_run_folder", "training_camera",
]


class NonFiniteLossError(RuntimeError):
    """``optim.max_nonfinite`` steps in a row had a non-finite loss or gradient."""


# ============================================================================================
# fit
# ============================================================================================

def fit(config: Config, *, resume: str | bool | None = None, train_dataset: Dataset | None = None,
        val_dataset: Dataset | None = None, overwrite: bool = True) -> dict:
    """Train with ``config`` and return ``{"status", "step", "epoch", "final_metrics", "best_metric",
    "checkpoints": {"last", "best"}, "log_path", "out_dir", "nonfinite_steps", "seconds"}``.

    ``resume``: a checkpoint path, or ``"last"``/True for ``<out_dir>/last.pt`` (``"auto"``: that file if
    it exists); it restores networks, optimiser, scheduler, step, epoch, sampler position and RNG states.
    ``train_dataset``/``val_dataset`` replace the datasets ``config.data`` describes (tests, notebooks).
    ``overwrite=False`` (what ``vdepth train`` passes unless ``--overwrite``): without ``resume``, an ``out_dir``
    that holds ``last.pt`` or ``best.pt`` is an :class:`~vdepth.errors.OutputError` naming it and its step;
    with ``overwrite`` (the API's default: notebooks rerun their cells) the old run's files are removed first.
    ``status``: ``"completed"``, ``"max_steps"``, ``"time_budget"`` or ``"signal:SIGINT"`` (``SIGTERM``).
    Raises :class:`NonFiniteLossError` after ``optim.max_nonfinite`` non-finite steps in a row (having
    saved ``last.pt`` with the last finite weights). Under ``torchrun`` it trains with
    DistributedDataParallel; rank 0 logs and saves. Taught in ``05_training``.
    """
    cfg, t_start = config, time.time()
    check_run_folder(cfg.runtime.out_dir, resume, overwrite)
    device = select_device(cfg.runtime.device)
    created_group = init_distributed(device)
    try:
        run = _start(cfg, device, resume, train_dataset, val_dataset, t_start)
        c, opt, rt = run.counters, cfg.optim, cfg.runtime
        if run.is_main and rt.progress:
            run.bar = ProgressBar(_total_steps(cfg, run.loaders), c.step, opt.time_budget_s, time.time() - t_start)
        status = "completed"
        run.window_t = time.time()
        with StopFlag() as stop:
            if rt.val_at_start and c.step == 0:
                run.validate()
            while c.epoch < opt.epochs and status == "completed":
                status = _train_epoch(run, stop)
                if status == "completed" and opt.max_steps is not None and c.step >= opt.max_steps:
                    status = "max_steps"
                if status != "completed":
                    break
                c.epoch, c.batches_done = c.epoch + 1, 0
                run.state.scheduler.step()
                if rt.val_every_epochs and c.epoch % rt.val_every_epochs == 0:
                    run.validate()
                run.save_last()
            if not status.startswith("signal"):
                if opt.recompute_bn:
                    run.recompute_bn()
                if run.last_val_step != c.step:
                    run.validate()
            run.save_last()
        if run.bar is not None:
            run.bar.close()
        run.logger.close()
        return run.result(status, time.time() - t_start)
    finally:
        if created_group:
            dist.destroy_process_group()


@dataclass
class _Run:
    """One invocation of :func:`fit`: what its steps, validations and checkpoints share."""

    cfg: Config
    device: torch.device
    world: int
    is_main: bool                    # rank 0: logs, validates and saves
    t_start: float                   # time.time() when this invocation started (optim.time_budget_s counts from it)
    loaders: Loaders
    state: TrainingState             # networks, optimiser, schedule, moving averages
    module: nn.Module                # TrainModule: both networks and eq. 11
    ddp: nn.Module                   # module, or its DistributedDataParallel wrapper
    params: list
    counters: RunCounters            # step, epoch, sampler position, best metric (saved in checkpoints)
    logger: Logger
    out_dir: Path
    sample_img: torch.Tensor | None  # rank 0: the frame of the disparity samples
    saved_best: Path | None          # best.pt once written (or kept from the run being resumed)
    camera: dict | None = None       # the training camera saved in checkpoints (training_camera)
    bar: ProgressBar | None = None
    final_metrics: dict = field(default_factory=dict)
    last_val_step: int = -1
    streak: int = 0                  # non-finite steps in a row
    window_t: float = 0.0            # start of the current logging window
    window_steps: int = 0

    def elapsed_s(self) -> float:
        """Training seconds over every invocation of the run."""
        return self.counters.elapsed_before_s + time.time() - self.t_start

    def checkpoint(self) -> dict:
        return training_checkpoint(self.cfg, self.state, self.counters, world=self.world,
                                   local_batch=self.loaders.local_batch, elapsed_s=self.elapsed_s(), camera=self.camera)

    def save_last(self) -> None:
        if self.is_main:
            atomic_save(self.checkpoint(), self.out_dir / "last.pt")
        barrier()

    def save_snapshot(self) -> None:
        """``snapshots/step_NNNNNNN.pt``: the weights of this step, kept (:func:`snapshot_checkpoint`)."""
        if self.is_main:
            atomic_save(snapshot_checkpoint(self.checkpoint()), snapshot_path(self.out_dir, self.counters.step))

    def save_sample(self) -> None:
        save_sample(self.state.eval_depth_net, self.sample_img.to(self.device),
                    self.out_dir / "samples" / f"disp_step{self.counters.step:07d}.png")

    def recompute_bn(self) -> None:
        """``optim.recompute_bn`` (rank 0): the evaluated networks' batch-norm statistics measured again on one
        pass of the training snippets, not augmented (:mod:`vdepth.training.bn_stats`); validation follows."""
        if self.is_main:
            t = time.time()
            seen = recompute_bn_statistics(self.state.eval_depth_net, self.state.eval_pose_net,
                                           unaugmented(self.loaders.train_dataset), batch_size=self.cfg.optim.batch_size,
                                           device=self.device, channels_last=self.cfg.runtime.channels_last)
            self.logger.write({"kind": "recompute_bn", "step": self.counters.step, "snippets": seen,
                               "seconds": round(time.time() - t, 3)})
        self.last_val_step = -1
        barrier()

    def validate(self) -> None:
        """Validate (rank 0) on the validation and holdout sets, log, keep ``best.pt``, write a sample."""
        c, loaders = self.counters, self.loaders
        if self.is_main and (loaders.val is not None or loaders.holdout is not None):
            nets = self.state.eval_depth_net, self.state.eval_pose_net
            metrics = validate(*nets, loaders.val, self.cfg.loss, self.device) if loaders.val is not None else {}
            if loaders.holdout is not None:
                held = validate(*nets, loaders.holdout, self.cfg.loss, self.device)
                metrics.update({f"holdout_{k}": v for k, v in held.items()})
            self.final_metrics = metrics
            self.logger.write({"kind": "val", "step": c.step, "epoch": c.epoch, **metrics,
                               "seconds": round(self.elapsed_s(), 3)})
            name, value = val_metric(metrics)
            if value is not None and (c.best_name in (None, name)) and better(name, value, c.best_metric):
                c.best_metric, c.best_name = value, name
                atomic_save(self.checkpoint(), self.out_dir / "best.pt")
                self.saved_best = self.out_dir / "best.pt"
            if self.sample_img is not None:
                self.save_sample()
        self.last_val_step = c.step
        barrier()

    def result(self, status: str, seconds: float) -> dict:
        c = self.counters
        return {"status": status, "step": c.step, "epoch": c.epoch, "final_metrics": self.final_metrics,
                "best_metric": c.best_metric, "best_metric_name": c.best_name,
                "checkpoints": {"last": str(self.out_dir / "last.pt"),
                                "best": str(self.saved_best) if self.saved_best else None},
                "log_path": str(self.logger.path), "out_dir": str(self.out_dir), "nonfinite_steps": c.nonfinite_steps,
                "seconds": seconds, "world_size": self.world}


def _start(cfg: Config, device: torch.device, resume, train_dataset, val_dataset, t_start: float) -> _Run:
    """Everything before the first step, in the order the random streams depend on: seeds, data,
    networks (and ``model.init_checkpoint``), optimiser, averages, then a resumed run's states."""
    world, is_main = world_size(), rank() == 0
    local_batch = _prepare_process(cfg, device, world)
    loaders = make_loaders(cfg, device, world, rank(), local_batch, train_dataset, val_dataset)
    out_dir = Path(cfg.runtime.out_dir)
    resume_path = resolve_resume(resume, out_dir)
    state, module, params, init_record = _build_training(cfg, device, world, init=resume_path is None)
    counters = RunCounters() if resume_path is None else restore_training(resume_path, state, cfg.optim, world)
    ddp = module
    if world > 1:
        ddp = nn.parallel.DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)
    logger = Logger(out_dir, append=resume_path is not None, enabled=is_main)
    if is_main:
        atomic_write_text(out_dir / "config.toml", config_to_toml(cfg))
    if init_record is not None:
        logger.write({"kind": "init", "step": 0, **init_record})
    best = out_dir / "best.pt"
    return _Run(cfg, device, world, is_main, t_start, loaders, state, module, ddp, params, counters, logger, out_dir,
                sample_img=loaders.sample_image() if is_main else None,
                saved_best=best if best.is_file() and resume_path is not None else None,
                camera=training_camera(loaders.train_dataset))


RUN_FILES = ("last.pt", "best.pt")  # what makes a folder hold a run (train_log.jsonl alone holds no weights)


def check_run_folder(out_dir: str | os.PathLike, resume, overwrite: bool) -> None:
    """Refuse an ``out_dir`` that is empty, not a writable folder, or holds a run that this call would
    replace (``last.pt``/``best.pt``, without ``resume``); with ``overwrite`` the old run's files go."""
    if not str(out_dir).strip():
        raise OutputError("runtime.out_dir: empty; name an output folder (--out), an empty one would write "
                          "the run into the current folder")
    out_dir = Path(out_dir)
    problem = writable_folder(out_dir, "runtime.out_dir")
    if problem:
        raise OutputError(problem)
    held = [out_dir / n for n in RUN_FILES if (out_dir / n).is_file()]
    if not held or resume not in (None, False, ""):
        return
    if overwrite:
        for path in held + [out_dir / "train_log.jsonl"]:
            path.unlink(missing_ok=True)
        return
    try:
        step = f"step {int(load_checkpoint(held[0]).get('step', 0))}"
    except (OSError, ValueError):
        step = "an unreadable checkpoint"
    raise OutputError(f"{out_dir}: holds a run ({held[0].name} at {step}); pass --resume to continue it, "
                      f"--overwrite to replace it, or choose another --out")


def training_camera(dataset) -> dict | None:
    """``{"focal_over_width", "baseline_m"}`` of eq. 1 for the first training drive (its calibration:
    ``fx / W`` and the stereo baseline), looked up through ``Subset`` wrappers; None when the dataset
    has no calibration (a dataset given to :func:`fit` directly, without ``drives`` and ``_calib``)."""
    for _ in range(8):
        if hasattr(dataset, "drives") and hasattr(dataset, "_calib") and len(dataset.drives):
            try:
                calib = dataset._calib(dataset.drives[0])
                f, b = float(calib.K_02[0, 0]) / float(calib.image_size_hw[1]), float(calib.baseline_m)
            except (AttributeError, KeyError, IndexError, TypeError, ValueError):
                return None
            return {"focal_over_width": f, "baseline_m": b} if np.isfinite([f, b]).all() and f > 0 and b > 0 else None
        dataset = getattr(dataset, "dataset", None)
        if dataset is None:
            return None
    return None


def _prepare_process(cfg: Config, device: torch.device, world: int) -> int:
    """Thread counts, the checks of the batch layout, the seeds; returns this process's items per step."""
    rt, opt = cfg.runtime, cfg.optim
    if rt.num_threads > 0:
        import cv2

        torch.set_num_threads(rt.num_threads)
        cv2.setNumThreads(rt.num_threads)  # the data pipeline's decoding and SGBM hints: the same budget
    if opt.batch_size % (world * opt.micro_batches):
        raise ConfigError(f"optim.batch_size: {opt.batch_size} must be divisible by the number of processes "
                          f"({world}) times optim.micro_batches ({opt.micro_batches})")
    if rt.sync_batchnorm and world > 1 and device.type != "cuda":
        raise ConfigError("runtime.sync_batchnorm: PyTorch's SyncBatchNorm needs CUDA; on CPU use "
                          "optim.micro_batches to reproduce per-process statistics instead")
    random.seed(rt.seed)
    np.random.seed(rt.seed)
    torch.manual_seed(rt.seed)
    return opt.batch_size // world


def make_optimizer(params, opt_cfg: OptimConfig, device: torch.device) -> torch.optim.Adam:
    """Adam of sec. IV-A; the fused kernel on CPU and CUDA (one pass over each tensor: a third of the
    for-loop's time on CPU; the same update up to round-off)."""
    return torch.optim.Adam(params, lr=opt_cfg.lr, betas=(opt_cfg.beta1, opt_cfg.beta2),
                            weight_decay=opt_cfg.weight_decay, fused=device.type in ("cpu", "cuda"))


def _build_training(cfg: Config, device: torch.device, world: int, init: bool):
    """The networks (from ``model.init_checkpoint`` when ``init`` and one is named), the module DDP wraps,
    Adam with the step decay of sec. IV-A, and the moving averages that validation, samples and evaluation
    use. Returns ``(TrainingState, module, parameters, the "init" log record or None)``."""
    rt, opt = cfg.runtime, cfg.optim
    depth_net, pose_net = build_models(cfg)
    init_record = None
    if cfg.model.init_checkpoint and init:
        init_record = init_from_checkpoint(
            depth_net, pose_net, expand_path(cfg.model.init_checkpoint, "model.init_checkpoint"), cfg.model)
    if cfg.model.encoder_weights and init:  # an ImageNet start of a ResNet encoder (vdepth.resnet)
        load_resnet_weights(depth_net.encoder, expand_path(cfg.model.encoder_weights, "model.encoder_weights"))
    params = list(depth_net.parameters()) + (list(pose_net.parameters()) if pose_net is not None else [])
    module = TrainModule(depth_net, pose_net, cfg.loss, rt.bf16_autocast and device.type == "cuda", rt.channels_last)
    if rt.sync_batchnorm and world > 1:
        module = nn.SyncBatchNorm.convert_sync_batchnorm(module)
        depth_net, pose_net = module.depth_net, module.pose_net
        params = list(module.parameters())
    module.to(device)
    if rt.channels_last:
        module.to(memory_format=torch.channels_last)
    optimizer = make_optimizer(params, opt, device)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=max(1, opt.lr_decay_every_epochs),
                                                gamma=opt.lr_decay_factor)
    state = TrainingState(depth_net, pose_net, optimizer, scheduler,
                          build_ema(depth_net, opt.ema_decay, opt.uniform_average_from),
                          build_ema(pose_net, opt.ema_decay, opt.uniform_average_from))
    return state, module, params, init_record


def _total_steps(cfg: Config, loaders: Loaders) -> int:
    """The steps the run would take without a time budget: its epochs, capped by ``optim.max_steps``."""
    total = cfg.optim.epochs * loaders.steps_per_epoch
    return total if cfg.optim.max_steps is None else min(total, cfg.optim.max_steps)


def _train_epoch(run: _Run, stop: StopFlag) -> str:
    """The steps of the current epoch (what is left of it after a resume): ``"completed"`` at its end or
    at ``optim.max_steps``, else the reason it stopped (``"time_budget"``, ``"signal:..."``)."""
    cfg, c = run.cfg, run.counters
    opt, rt = cfg.optim, cfg.runtime
    run.loaders.sampler.set_epoch(c.epoch, c.batches_done * run.loaders.local_batch)
    run.module.train()
    for batch in run.loaders.train:
        if opt.max_steps is not None and c.step >= opt.max_steps:
            break
        batch = to_device(batch, run.device)
        out_of_time = opt.time_budget_s is not None and time.time() - run.t_start >= opt.time_budget_s
        outcome = train_step(run.ddp, run.module, run.params, run.state.optimizer, batch, opt.micro_batches,
                             opt.grad_clip, stop.signal_name is not None, out_of_time, run.device)
        c.step += 1
        c.batches_done += 1
        run.window_steps += 1
        _count_step(run, outcome)
        _log_step(run, outcome.terms)
        if run.is_main and rt.sample_every and c.step % rt.sample_every == 0:
            run.save_sample()
        if rt.checkpoint_every and c.step % rt.checkpoint_every == 0:
            run.save_last()
        if rt.snapshot_every and c.step % rt.snapshot_every == 0:
            run.save_snapshot()
        if outcome.stop:
            return f"signal:{stop.signal_name or 'SIGTERM'}"
        if outcome.out_of_time:
            return "time_budget"
    return "completed"


def _count_step(run: _Run, outcome: StepOutcome) -> None:
    """A skipped (non-finite) step is counted and logged, and ``optim.max_nonfinite`` of them in a row
    save ``last.pt`` and raise :class:`NonFiniteLossError`; a taken step updates the moving averages."""
    c, state = run.counters, run.state
    if not outcome.bad:
        run.streak = 0
        for ema, net in ((state.depth_ema, state.depth_net), (state.pose_ema, state.pose_net)):
            if ema is not None:
                ema.update_parameters(net)
        return
    c.nonfinite_steps += 1
    run.streak += 1
    if run.is_main:
        run.logger.write({"kind": "nonfinite", "step": c.step, "epoch": c.epoch, "terms": outcome.bad})
    if run.streak >= run.cfg.optim.max_nonfinite:
        run.save_last()
        raise NonFiniteLossError(
            f"{run.streak} steps in a row had a non-finite loss or gradient (last at step {c.step}, "
            f"epoch {c.epoch}); non-finite terms: {', '.join(outcome.bad)}. last.pt holds the last "
            f"finite weights; try a lower optim.lr or optim.grad_clip")


def _log_step(run: _Run, terms: dict[str, float]) -> None:
    """Every ``runtime.log_every`` steps (and the first): a ``train`` record; after every step: the bar."""
    c, now = run.counters, time.time()
    if run.is_main and (c.step % max(1, run.cfg.runtime.log_every) == 0 or c.step == 1):
        dt = max(now - run.window_t, 1e-9)
        sps = run.window_steps * run.cfg.optim.batch_size / dt
        run.logger.write({"kind": "train", "step": c.step, "epoch": c.epoch, **terms,
                          "learning_rate": run.state.optimizer.param_groups[0]["lr"],
                          "seconds": round(c.elapsed_before_s + now - run.t_start, 3),
                          "samples_per_s": round(sps, 3), "nonfinite_steps": c.nonfinite_steps})
        if run.bar is not None:
            run.bar.show(c.step, terms.get("total", float("nan")), sps, run.window_steps / dt)
        run.window_t, run.window_steps = now, 0
    if run.bar is not None:
        run.bar.update(now - run.t_start)


# ============================================================================================
# CLI
# ============================================================================================

def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth train`` (and ``python -m vdepth.train``)."""
    parser.add_argument("--config", required=True, help="TOML preset, e.g. configs/synthetic_cpu.toml")
    parser.add_argument("--set", dest="overrides", action="append", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override a field: section.key=value or key=value (unique key), e.g. optim.lr=2e-4")
    parser.add_argument("--resume", nargs="?", const="last", default=None, metavar="CHECKPOINT",
                        help="resume from CHECKPOINT (default: <out_dir>/last.pt)")
    parser.add_argument("--out", default=None, help="output folder (overrides runtime.out_dir)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the run the output folder holds (default: refuse; --resume continues it)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")


def run_cli(args: argparse.Namespace) -> int:
    overrides = [o for group in args.overrides for o in group]
    if args.resume is not None and args.overwrite:
        raise ConfigError("--resume and --overwrite exclude each other: continue the run, or replace it")
    if args.out is not None:
        overrides.append(f"runtime.out_dir={args.out}")
    cfg = load_config(args.config, overrides)  # a ConfigError is reported by run_command
    if args.print_config:
        print(config_to_toml(cfg))
        return 0
    try:
        result = fit(cfg, resume=args.resume, overwrite=args.overwrite)
    except NonFiniteLossError as e:
        print(f"vdepth train: {e}", file=sys.stderr)
        return 3
    if rank() == 0 and int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: v for k, v in result.items()}, default=str))
    if result["status"].startswith("signal"):
        return 143 if result["status"] == "signal:SIGTERM" else 130  # 128 + the signal's number
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vdepth.train", description="train depth + pose networks from a TOML config")
    add_cli_arguments(parser)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    args = parser.parse_args(argv)
    return run_command("train", lambda: run_cli(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
