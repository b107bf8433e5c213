"""Training (sec. IV-A): one config dataclass, ``fit(config)``, checkpoints, resume, DDP.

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
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import json
import math
import os
import random
import signal
import sys
import time
import tomllib
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset, Sampler, Subset
from torch.utils.data.distributed import DistributedSampler

from .losses import LossConfig, photometric_error, stereo_appearance, total
from .nets import DepthNet, DepthOutput, PoseMaskNet, PoseMaskOutput, disparity_to_depth_m
from .geometry import pose_vec2mat
from .warp import inverse_warp
from .atomic import atomic_path, atomic_write_text

__all__ = [
    "DataConfig", "ModelConfig", "OptimConfig", "RuntimeConfig", "Config", "ConfigError",
    "NonFiniteLossError", "load_config", "config_from_dict", "config_to_toml", "apply_overrides",
    "build_datasets", "build_models", "fit", "validate", "load_depth_net", "load_checkpoint", "inference_state",
    "add_cli_arguments", "run_cli", "main",
]


# ============================================================================================
# Config
# ============================================================================================

def _check(section: str, **values_and_minimums) -> None:
    """Raise ``ValueError`` naming ``section.field`` for an integer below its minimum (None passes)."""
    for name, (value, minimum) in values_and_minimums.items():
        if value is not None and value < minimum:
            raise ValueError(f"{section}.{name}: expected an integer >= {minimum}, got {value}")


def _check_choice(where: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{where}: expected one of {list(choices)}, got {value!r}")


@dataclass
class DataConfig:
    """Where the snippets come from (``vdepth.data.snippets.SnippetDataset``) and at which size."""

    root: str = "synthetic"          # KITTI-layout root ("$VDEPTH_KITTI_ROOT" is expanded) or "synthetic" (a world made by vdepth.synthetic.make_world)
    train_split: str = ""            # split file ("$VDEPTH_SPLITS_DIR/eigen_zhou_train_files.txt"): train on the snippets whose target it lists; "" = none
    val_split: str = ""              # split file of the validation targets; "" = use val_drives / val_fraction
    train_drives: list[str] = field(default_factory=list)  # drive names to train on; [] = the split's drives, else every drive with a right camera not in val_drives
    val_drives: list[str] = field(default_factory=list)    # held-out drives validated every val_every_epochs (may lack a right camera); [] = val_fraction
    val_fraction: float = 0.1        # with no val_drives/val_split: the last fraction of the training snippets is held out (0 = no validation)
    val_max_snippets: int = 0        # validate on at most this many snippets, evenly spaced (0 = all)
    val_gt_only: bool = False        # validate only on snippets whose target has depth ground truth (LiDAR or exact)
    holdout_frames: int = 0          # the last N frames of each training drive are not trained on and are validated as a second, stereo set ("holdout_" keys); 0 = none
    height: int = 128                # training height in pixels (multiples of 64 avoid DepthNet's padding)
    width: int = 416                 # training width in pixels
    snippet_length: int = 3          # frames per snippet, target in the middle (sec. IV-A: 3)
    static_frames: str = ""          # static-frames list ("DATE DRIVE FRAME" lines) whose targets are dropped; "" = keep all
    min_motion: float | None = None  # drop snippets whose median optical flow is below this (px at training size); None = keep all
    train_fraction: float = 1.0      # seeded fraction of training snippets kept (the paper's "3/5 of the data")
    augment: bool = True             # sec. IV-A: flip swapping the cameras (p 0.5) and colour jitter (p 0.5)
    zoom_prob: float = 0.0           # with augment: probability of a random zoom-in crop, K rescaled (not in the paper; vdepth.data.augment)
    zoom_max: float = 1.3            # largest zoom factor (window 1/zoom_max of the image)
    occluder_prob: float = 0.0       # with augment: probability of a plate on the road pasted into both views (not in the paper; vdepth.data.occluder); 0 without loss.use_stereo
    occluders_max: int = 1           # plates drawn per item, each with occluder_prob (nearer ones pasted over farther ones)
    occluder_plain_prob: float = 0.0  # fraction of the occluders that are plain (untextured, like a van's side; vdepth.data.occluder)
    camera_height_m: float = 1.65    # camera height above the road the occluders stand on (KITTI's, and the synthetic world's)
    cache: bool = True               # keep decoded, resized frames in memory
    on_error: str = "raise"          # "raise" on a bad snippet, or "skip" it (and report how many)
    synthetic_dir: str = ""          # where root="synthetic" writes its world; "" = <out_dir>/synthetic_world
    synthetic_drives: int = 3        # drives of the synthetic world (the last one is validated when val_drives is empty)
    synthetic_frames: int = 40       # frames per synthetic drive
    synthetic_height: int = 128      # size the synthetic world is rendered at
    synthetic_width: int = 416       # (snippets are resized to height x width)
    synthetic_seed: int = 0          # seed of the synthetic world (independent of runtime.seed: other seeds, same world)

    def __post_init__(self):
        _check("data", height=(self.height, 1), width=(self.width, 1), snippet_length=(self.snippet_length, 3),
               val_max_snippets=(self.val_max_snippets, 0), holdout_frames=(self.holdout_frames, 0),
               synthetic_drives=(self.synthetic_drives, 1),
               synthetic_frames=(self.synthetic_frames, 3))
        _check_choice("data.on_error", self.on_error, ("raise", "skip"))
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"data.val_fraction: expected a fraction in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.zoom_prob <= 1.0 or self.zoom_max < 1.0:
            raise ValueError(f"data.zoom_prob, data.zoom_max: expected a probability and a factor >= 1, got "
                             f"{self.zoom_prob}, {self.zoom_max}")
        if self.occluders_max < 1:
            raise ValueError(f"data.occluders_max: expected at least 1 plate per item, got {self.occluders_max}")
        if not 0.0 <= self.occluder_plain_prob <= 1.0:
            raise ValueError(f"data.occluder_plain_prob: expected a probability in [0, 1], got "
                             f"{self.occluder_plain_prob}")
        if not 0.0 <= self.occluder_prob <= 1.0 or not self.camera_height_m > 0:
            raise ValueError(f"data.occluder_prob, data.camera_height_m: expected a probability and metres > 0, got "
                             f"{self.occluder_prob}, {self.camera_height_m}")
        if not 0.0 < self.train_fraction <= 1.0:
            raise ValueError(f"data.train_fraction: expected a fraction in (0, 1], got {self.train_fraction}")


@dataclass
class ModelConfig:
    """Networks of sec. III-C (``vdepth.nets``)."""

    base_channels: int = 32          # DepthNet first-stage width (DispNetS: 32); stage i has base * 2^i, capped at 512
    max_disp: float = 0.3            # upper bound of the disparity, a fraction of image width (monodepth: 0.3)
    init_disp: float = 0.01          # disparity (fraction of width) the untrained network predicts everywhere
    n_levels: int = 6                # stride-2 encoder stages of DepthNet (inputs padded to multiples of 2^n_levels)
    with_mask: bool = True           # explainability decoder of PoseMaskNet (built only when loss.use_temporal and loss.use_mask)
    pose_scale: float = 0.01         # PoseMaskNet output scale (SfMLearner's 0.01: near-identity motion at start)
    translation_scale: float = 0.0   # scale of the translation alone, metres per raw unit (0 = pose_scale; see nets.PoseMaskNet)
    residual: str = "none"           # "none": DispNetS heads (the paper); "detach"/"full": finer scales refine the up-sampled coarser logits (see nets.DepthNet)
    coord_channel: bool = False      # feed the normalised image row as a 4th input channel (not in the paper; see nets.DepthNet)
    init_checkpoint: str = ""        # start from this checkpoint's weights (its moving average when it has one), e.g. a synthetic-world run; "" = random init; a resume ignores it

    def __post_init__(self):
        _check("model", base_channels=(self.base_channels, 1), n_levels=(self.n_levels, 4))
        if not 0.0 < self.init_disp < self.max_disp:
            raise ValueError(f"model: expected 0 < init_disp < max_disp, got init_disp={self.init_disp}, "
                             f"max_disp={self.max_disp}")


@dataclass
class OptimConfig:
    """Adam and the schedule of sec. IV-A; the run's budget."""

    lr: float = 1e-4                 # initial learning rate (sec. IV-A)
    beta1: float = 0.9               # Adam beta1 (PyTorch default)
    beta2: float = 0.999             # Adam beta2 (PyTorch default)
    weight_decay: float = 0.0        # Adam weight decay (none in the paper)
    lr_decay_every_epochs: int = 10  # StepLR period in epochs (sec. IV-A: halve every 10 epochs)
    lr_decay_factor: float = 0.5     # StepLR factor (sec. IV-A: 0.5)
    epochs: int = 80                 # epochs (sec. IV-A: 80)
    max_steps: int | None = None     # stop after this many steps in total (None = no cap)
    time_budget_s: float | None = None  # stop cleanly, validate and checkpoint after this many seconds of this invocation (None = no budget)
    batch_size: int = 4              # GLOBAL batch per step (sec. IV-A: 4), split evenly over DDP processes
    micro_batches: int = 1           # sequential chunks per process with gradient accumulation (see the module docstring)
    grad_clip: float | None = None   # clip the global gradient norm to this (None = no clipping)
    max_nonfinite: int = 5           # this many non-finite steps in a row stop the run (each one is skipped and counted)
    ema_decay: float = 0.0           # > 0: validate, sample and evaluate an exponential moving average of the weights (not in the paper); 0 = off

    def __post_init__(self):
        _check("optim", batch_size=(self.batch_size, 1), micro_batches=(self.micro_batches, 1), epochs=(self.epochs, 0),
               lr_decay_every_epochs=(self.lr_decay_every_epochs, 1), max_nonfinite=(self.max_nonfinite, 1),
               max_steps=(self.max_steps, 0))
        if not self.lr > 0:
            raise ValueError(f"optim.lr: expected > 0, got {self.lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"optim.ema_decay: expected a decay in [0, 1), got {self.ema_decay}")


@dataclass
class RuntimeConfig:
    """Device, logging and bookkeeping."""

    device: str = "auto"             # "auto" (CUDA, then CPU), "cpu" or "cuda"
    bf16_autocast: bool = False      # run the networks under bf16 autocast on CUDA (losses stay float32); ignored on CPU
    channels_last: bool = True       # channels_last memory format for networks and images (CPU: 0.84-0.97x the step time, bench/README.md)
    sync_batchnorm: bool = False     # share batch-norm statistics across DDP processes (CUDA only)
    num_workers: int = 0             # DataLoader worker processes (persistent across epochs)
    num_threads: int = 0             # torch intra-op and OpenCV threads (0 = their defaults)
    seed: int = 0                    # seeds model initialisation, data order and augmentation
    out_dir: str = "runs/train"      # where logs, checkpoints and samples go
    log_every: int = 10              # steps between train_log.jsonl records
    val_every_epochs: int = 1        # epochs between validations (0 = only at the end)
    val_at_start: bool = True        # validate the untrained networks first (the baseline a run is compared with)
    sample_every: int = 0            # steps between saved disparity samples (0 = at every validation)
    checkpoint_every: int = 0        # steps between last.pt saves (0 = at epoch ends and at the end)
    progress: bool = True            # tqdm progress bar (rank 0)

    def __post_init__(self):
        _check_choice("runtime.device", self.device, ("auto", "cpu", "cuda"))
        _check("runtime", num_workers=(self.num_workers, 0), num_threads=(self.num_threads, 0),
               log_every=(self.log_every, 1), val_every_epochs=(self.val_every_epochs, 0),
               sample_every=(self.sample_every, 0), checkpoint_every=(self.checkpoint_every, 0))


@dataclass
class Config:
    """A whole training run; the TOML tables ``[data]``, ``[model]``, ``[loss]``, ``[optim]``, ``[runtime]``.

    ``loss`` is :class:`vdepth.losses.LossConfig` itself (every field of eq. 11's weights and switches).
    """

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)


class ConfigError(ValueError):
    """A config file or override names an unknown field or gives a value of the wrong type."""


class NonFiniteLossError(RuntimeError):
    """``optim.max_nonfinite`` steps in a row had a non-finite loss or gradient."""


_SECTIONS = {f.name: f.type for f in dataclasses.fields(Config)}


def _section_types() -> dict[str, type]:
    hints = typing.get_type_hints(Config)
    return {name: hints[name] for name in _SECTIONS}


def _type_name(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("none" if a is type(None) else _type_name(a) for a in args)
    if origin is list:
        return f"list of {_type_name(args[0])}"
    return getattr(hint, "__name__", str(hint))


def _coerce(value: Any, hint, where: str, raw: str | None = None):
    """``value`` checked against the type ``hint`` (int -> float allowed); ``raw``: the override's text."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where, raw)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: expected {_type_name(hint)}, got {value!r} ({type(value).__name__})")
    if hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif hint is str:
        if isinstance(value, str):
            return value
        if raw is not None:  # --set runtime.out_dir=123 means the string "123"
            return raw
    elif origin is list:
        if isinstance(value, list):
            return [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    raise ConfigError(f"{where}: expected {_type_name(hint)}, got {value!r} ({type(value).__name__})")


def _unknown(kind: str, name: str, known, where: str) -> ConfigError:
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"{where}: unknown {kind} {name!r}{hint}; expected one of {sorted(known)}")


def config_from_dict(d: dict, source: str = "config") -> Config:
    """A :class:`Config` from nested dicts (TOML tables, or a checkpoint's ``"config"``), type-checked."""
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: expected a table of sections, got {type(d).__name__}")
    types_ = _section_types()
    sections = {}
    for name, values in d.items():
        if name not in types_:
            raise _unknown("section", name, types_, source)
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{name}] must be a table, got {values!r}")
        cls = types_[name]
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for key, value in values.items():
            if key not in hints:
                raise _unknown(f"field of [{name}]", key, hints, source)
            kwargs[key] = _coerce(value, hints[key], f"{source}: {name}.{key}")
        try:
            sections[name] = cls(**kwargs)
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{source}: [{name}]: {e}") from None
    return Config(**sections)


def _parse_value(text: str):
    """An override's value: a TOML value (``1e-4``, ``true``, ``["a", "b"]``), ``none``, or a bare string."""
    if text.strip().lower() in ("none", "null"):
        return None
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(config: Config, overrides: list[str] | None) -> Config:
    """A copy of ``config`` with ``section.key=value`` or ``key=value`` (key unique across sections) applied."""
    d = asdict(config)
    types_ = _section_types()
    for item in overrides or []:
        where = f"override {item!r}"
        if "=" not in item:
            raise ConfigError(f"{where}: expected section.key=value or key=value")
        path, text = item.split("=", 1)
        path = path.strip()
        if "." in path:
            section, key = path.split(".", 1)
            if section not in types_:
                raise _unknown("section", section, types_, where)
        else:
            key = path
            owners = [s for s, cls in types_.items() if key in typing.get_type_hints(cls)]
            if not owners:
                every = {k for cls in types_.values() for k in typing.get_type_hints(cls)}
                raise _unknown("field", key, every, where)
            if len(owners) > 1:
                raise ConfigError(f"{where}: {key!r} is ambiguous, it is in {owners}; write section.{key}")
            section = owners[0]
        hints = typing.get_type_hints(types_[section])
        if key not in hints:
            raise _unknown(f"field of [{section}]", key, hints, where)
        d[section][key] = _coerce(_parse_value(text), hints[key], f"{where}: {section}.{key}", raw=text.strip())
    return config_from_dict(d, source="overrides")


def load_config(path: str | os.PathLike | None, overrides: list[str] | None = None) -> Config:
    """Parse a TOML preset (``configs/*.toml``; None = the defaults) and apply ``--set`` overrides.

    A wrong section, key or type raises :class:`ConfigError` naming the file or override, the field
    and the expected type.
    """
    config = Config()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            with open(path, "rb") as f:
                d = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
        config = config_from_dict(d, source=str(path))
    return apply_overrides(config, overrides)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def config_to_toml(config: Config) -> str:
    """The config as TOML (fields that are None are left out: TOML has no null)."""
    lines = []
    for section, values in asdict(config).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items() if v is not None]
        lines.append("")
    return "\n".join(lines)


# ============================================================================================
# Data
# ============================================================================================

def _expand_path(text: str, where: str) -> str:
    out = os.path.expanduser(os.path.expandvars(text))
    if "$" in out:
        raise ConfigError(f"{where}: {text!r} names an environment variable that is not set")
    return out


class _LeftOnlySnippets(Dataset):
    """Validation snippets of drives without a right camera (e.g. the LiDAR clip ``sfnd``).

    Items have the SnippetDataset keys except ``right``: ``tgt``, ``srcs``, ``K``, ``baseline``,
    ``focal`` and ``gt_depth`` (1 x H0 x W0, zeros where the frame has no ground truth).
    """

    def __init__(self, root: str, height: int, width: int, drives: list[str], snippet_length: int = 3):
        from .data.kitti import find_drives, get_drive, read_calib
        from .data.snippets import snippets_of_drive

        all_drives = find_drives(root)
        self.root, self.height, self.width = root, int(height), int(width)
        self.drives = [get_drive(all_drives, n) for n in drives]
        self.calibs = {d.date: read_calib(Path(root) / d.date) for d in self.drives}
        self.snippets = [(d, ids) for d in self.drives for ids in snippets_of_drive(d, snippet_length)]
        self._frames: dict[str, torch.Tensor] = {}  # resized frames (uint8), read once
        self._gt: dict[str, torch.Tensor] = {}
        if not self.snippets:
            raise ValueError(f"{root}: drives {drives} hold no snippet of {snippet_length} frames")

    def __len__(self) -> int:
        return len(self.snippets)

    def snippet_info(self, index: int):
        d, ids = self.snippets[index]
        return d.rel, list(ids)

    def __getitem__(self, index: int) -> dict:
        from .data.kitti import camera_path, load_gt_depth, read_image_uint8
        from .data.snippets import resize_image
        from .geometry import scale_intrinsics

        d, ids = self.snippets[index]
        calib = self.calibs[d.date]
        H0, W0 = calib.image_size_hw
        imgs = []
        for i in ids:
            path = camera_path(d, i, 2)
            if path not in self._frames:
                img = resize_image(read_image_uint8(path), self.height, self.width)
                self._frames[path] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
            imgs.append(self._frames[path].float() / 255)
        mid = len(ids) // 2
        K = scale_intrinsics(torch.from_numpy(calib.K_02), self.width / W0, self.height / H0).float()
        key = f"{d.rel}/{ids[mid]}"
        if key not in self._gt:
            gt = load_gt_depth(d, ids[mid], calib, cam=2)
            gt = np.zeros((H0, W0), np.float32) if gt is None else gt
            self._gt[key] = torch.from_numpy(np.ascontiguousarray(gt, dtype=np.float32)).unsqueeze(0)
        return {"tgt": imgs[mid], "srcs": torch.stack(imgs[:mid] + imgs[mid + 1:]), "K": K,
                "baseline": torch.tensor(calib.baseline_m, dtype=torch.float32), "focal": K[0, 0].clone(),
                "gt_depth": self._gt[key].clone()}


def _split_targets(path: str, where: str) -> tuple[list[str], set[tuple[str, str]]]:
    from .data.kitti import read_split

    entries = read_split(_expand_path(path, where))
    drives = list(dict.fromkeys(rel.split("/")[-1] for rel, _, _ in entries))
    return drives, {(rel.split("/")[-1], fid) for rel, fid, _ in entries}


def _snippet_info(ds, index: int) -> tuple[str, list[str]]:
    """``(drive_rel, frame ids)`` of item ``index`` of a snippet dataset or of a Subset of one."""
    while isinstance(ds, Subset):
        ds, index = ds.dataset, ds.indices[index]
    return ds.snippet_info(index)


def _filter_targets(ds, targets: set[tuple[str, str]], where: str):
    keep = []
    for i in range(len(ds)):
        rel, ids = _snippet_info(ds, i)
        if (rel.split("/")[-1], ids[len(ids) // 2]) in targets:
            keep.append(i)
    if not keep:
        raise ValueError(f"{where}: no snippet of the dataset has its target in the split")
    return Subset(ds, keep)


def _gt_subset(ds, drives_by_name: dict):
    """The snippets of ``ds`` whose target frame has ground truth (a Velodyne scan or exact depth)."""
    keep = []
    for i in range(len(ds)):
        rel, ids = _snippet_info(ds, i)
        d = drives_by_name[rel.split("/")[-1]]
        if ids[len(ids) // 2] in set(d.velodyne_frames) | set(d.gt_depth_frames):
            keep.append(i)
    if not keep:
        raise ValueError("data.val_gt_only: no validation snippet has ground truth at its target frame")
    return Subset(ds, keep)


def _split_holdout(ds, drives_by_name: dict, n_frames: int):
    """``(train part, holdout part)`` of ``ds``: snippets lying wholly before / wholly inside the last
    ``n_frames`` frames of their drive. A snippet that straddles the cut is in neither, so the two
    parts share no frame."""
    before, inside = [], []
    for i in range(len(ds)):
        rel, ids = _snippet_info(ds, i)
        frames = drives_by_name[rel.split("/")[-1]].frames
        cut = len(frames) - n_frames
        first, last = frames.index(ids[0]), frames.index(ids[-1])
        if last < cut:
            before.append(i)
        elif first >= cut:
            inside.append(i)
    return Subset(ds, before), Subset(ds, inside)


def _even_subset(ds, n: int):
    if n <= 0 or len(ds) <= n:
        return ds
    return Subset(ds, np.linspace(0, len(ds) - 1, n).round().astype(int).tolist())


def _synthetic_root(cfg: Config) -> str:
    """Write (once) and return the synthetic world of ``data.synthetic_*``."""
    from . import synthetic

    d = cfg.data
    root = Path(_expand_path(d.synthetic_dir, "data.synthetic_dir") if d.synthetic_dir
                else Path(cfg.runtime.out_dir) / "synthetic_world")
    marker = root / ".vdepth_world.json"
    params = {"n_drives": d.synthetic_drives, "n_frames": d.synthetic_frames, "height": d.synthetic_height,
              "width": d.synthetic_width, "seed": d.synthetic_seed}
    if _rank() == 0:
        if not (marker.is_file() and json.loads(marker.read_text()) == params):
            synthetic.make_world(str(root), **params)
            _atomic_write_text(marker, json.dumps(params))
    _barrier()
    return str(root)


def build_datasets(cfg: Config) -> tuple[Dataset, Dataset | None]:
    """``(train, val)`` datasets of ``cfg.data`` (val None when nothing is held out).

    Training uses ``SnippetDataset`` with ``Augment`` when ``data.augment``; validation never augments.
    Validation drives without a right camera (the LiDAR clip) give items without ``"right"``.
    """
    from .data.augment import Augment
    from .data.kitti import find_drives
    from .data.snippets import SnippetDataset

    d = cfg.data
    root = _synthetic_root(cfg) if d.root == "synthetic" else _expand_path(d.root, "data.root")
    drives = find_drives(root)
    by_name = {dr.name: dr for dr in drives}
    common = dict(height=d.height, width=d.width, snippet_length=d.snippet_length, cache=d.cache, on_error=d.on_error)

    train_targets = None
    train_drives = list(d.train_drives)
    if d.train_split:
        split_drives, train_targets = _split_targets(d.train_split, "data.train_split")
        train_drives = train_drives or split_drives
    val_drives = list(d.val_drives)
    val_targets = None
    if d.val_split:
        split_drives, val_targets = _split_targets(d.val_split, "data.val_split")
        val_drives = val_drives or split_drives
    if d.root == "synthetic" and not val_drives and not train_drives and d.val_fraction > 0 and len(drives) > 1:
        val_drives = [drives[-1].name]
    if not train_drives:
        val_keys = {v.strip("/").split("/")[-1] for v in val_drives}
        train_drives = [dr.name for dr in drives if dr.has_right and dr.name not in val_keys]
    static = _expand_path(d.static_frames, "data.static_frames") if d.static_frames else None
    augment = None
    if d.augment:  # occluders only where eq. 2-3 can supervise them
        augment = Augment(zoom_prob=d.zoom_prob, zoom=(1.0, d.zoom_max), camera_height_m=d.camera_height_m,
                          occluder_prob=d.occluder_prob if cfg.loss.use_stereo else 0.0,
                          occluder_plain_prob=d.occluder_plain_prob, occluders_max=d.occluders_max)
    stereo_hints = cfg.loss.use_stereo and cfg.loss.hint_weight > 0  # vdepth.data.hints, on the training pairs only
    train = SnippetDataset(root, drives=train_drives, static_frames=static, min_motion=d.min_motion,
                           train_fraction=d.train_fraction, seed=cfg.runtime.seed, augment=augment,
                           stereo_hints=stereo_hints, **common)
    if train_targets is not None:
        train = _filter_targets(train, train_targets, f"data.train_split {d.train_split}")
    if d.holdout_frames:
        train, _ = _split_holdout(train, by_name, d.holdout_frames)
        if not len(train):
            raise ConfigError(f"data.holdout_frames: {d.holdout_frames} leaves no training snippet in {train_drives}")

    val = None
    if val_drives:
        stereo = [v for v in val_drives if getattr(by_name.get(v.strip("/").split("/")[-1]), "has_right", True)]
        mono = [v for v in val_drives if v not in stereo]
        parts = []
        if stereo:
            parts.append(SnippetDataset(root, drives=stereo, seed=cfg.runtime.seed, augment=None, **common))
        if mono:
            parts.append(_LeftOnlySnippets(root, d.height, d.width, mono, d.snippet_length))
        if len(parts) > 1:
            raise ConfigError(f"data.val_drives: mixes drives with a right camera ({stereo}) and without ({mono}); "
                              f"validate on one kind at a time")
        val = parts[0]
        if val_targets is not None:
            val = _filter_targets(val, val_targets, f"data.val_split {d.val_split}")
    elif d.val_fraction > 0:
        n_val = int(round(d.val_fraction * len(train)))
        if 0 < n_val < len(train):
            base = train.dataset if isinstance(train, Subset) else train
            idx = train.indices if isinstance(train, Subset) else list(range(len(train)))
            val_base = SnippetDataset(root, drives=train_drives, static_frames=static, min_motion=d.min_motion,
                                      train_fraction=d.train_fraction, seed=cfg.runtime.seed, augment=None, **common)
            val = Subset(val_base, list(idx[-n_val:]))
            train = Subset(base, list(idx[:-n_val]))
    if val is not None and d.val_gt_only:
        val = _gt_subset(val, by_name)
    if val is not None:
        val = _even_subset(val, d.val_max_snippets)
    return train, val


def build_holdout_dataset(cfg: Config) -> Dataset | None:
    """The snippets of the last ``data.holdout_frames`` frames of each training drive, not augmented
    (None when ``holdout_frames`` is 0). :func:`build_datasets` leaves them, and every snippet that
    shares a frame with them, out of training. Validated with the stereo photometric error of eq. 2,
    since these frames have a right image, under the ``holdout_`` keys (``05_training``)."""
    from .data.kitti import find_drives

    d = cfg.data
    if not d.holdout_frames:
        return None
    # every snippet of the training drives, whatever fraction of them trains (the 3/5 ablation validates
    # alike) and whatever val_fraction takes from their end
    whole = dataclasses.replace(d, holdout_frames=0, augment=False, train_fraction=1.0, val_fraction=0.0)
    train, _ = build_datasets(dataclasses.replace(cfg, data=whole))
    root = _synthetic_root(cfg) if d.root == "synthetic" else _expand_path(d.root, "data.root")
    by_name = {dr.name: dr for dr in find_drives(root)}
    _, holdout = _split_holdout(train, by_name, d.holdout_frames)
    if not len(holdout):
        raise ConfigError(f"data.holdout_frames: {d.holdout_frames} frames hold no complete "
                          f"{d.snippet_length}-frame snippet; hold out at least {d.snippet_length}")
    return _even_subset(holdout, d.val_max_snippets)


def holdout_frames_by_drive(cfg: Config) -> dict[str, list[str]]:
    """``{drive name: sorted frame ids}`` that the snippets of :func:`build_holdout_dataset` cover
    (empty when ``data.holdout_frames`` is 0): the frames ``vdepth demo`` scores against SGBM."""
    held = build_holdout_dataset(cfg)
    frames: dict[str, set[str]] = {}
    for i in range(len(held) if held is not None else 0):
        rel, ids = _snippet_info(held, i)
        frames.setdefault(rel.split("/")[-1], set()).update(ids)
    return {name: sorted(ids) for name, ids in frames.items()}


def _set_epoch(ds, epoch: int) -> None:
    while isinstance(ds, Subset):
        ds = ds.dataset
    if hasattr(ds, "set_epoch"):
        ds.set_epoch(epoch)


class _EpochIndexed(Dataset):
    """Items addressed by ``(epoch, index)``, so persistent DataLoader workers augment for the right epoch."""

    def __init__(self, base):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key):
        epoch, index = key
        _set_epoch(self.base, epoch)
        return self.base[index]


class _EpochSampler(Sampler):
    """This process's ``DistributedSampler`` order for the current epoch, minus the batches already done."""

    def __init__(self, n: int, world: int, rank: int, seed: int):
        self._dist = DistributedSampler(range(n), num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=True)
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int, skip_items: int = 0) -> None:
        self.epoch, self.skip = int(epoch), int(skip_items)
        self._dist.set_epoch(self.epoch)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter([(self.epoch, i) for i in list(self._dist)[self.skip:]])

    def __len__(self) -> int:
        return max(len(self._dist) - self.skip, 0)


# ============================================================================================
# Models, devices, distributed helpers
# ============================================================================================

def _build_depth_net(cfg: Config) -> DepthNet:
    m = cfg.model
    residual = {"none": False, "full": True, "detach": "detach"}.get(m.residual)
    if residual is None:
        raise ConfigError(f"model.residual: expected 'none', 'full' or 'detach', got {m.residual!r}")
    return DepthNet(max_disp=m.max_disp, init_disp=m.init_disp, base_channels=m.base_channels, n_levels=m.n_levels,
                    residual=residual, coord_channel=m.coord_channel)


def build_models(cfg: Config) -> tuple[DepthNet, PoseMaskNet | None]:
    """The depth network and (when the temporal term is on) the pose + mask network of ``cfg.model``."""
    m = cfg.model
    depth_net = _build_depth_net(cfg)
    pose_net = None
    if cfg.loss.use_temporal:
        pose_net = PoseMaskNet(n_frames=cfg.data.snippet_length, with_mask=m.with_mask and cfg.loss.use_mask,
                               pose_scale=m.pose_scale, translation_scale=m.translation_scale or None)
    return depth_net, pose_net


# what the weights mean: the layers (base_channels, n_levels, residual, coord_channel) and the output's scale (max_disp)
_ARCHITECTURE_FIELDS = ("base_channels", "n_levels", "residual", "coord_channel", "max_disp")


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
    differ = [f"model.{k}: {theirs[k]!r} there, {getattr(model, k)!r} here" for k in _ARCHITECTURE_FIELDS
              if k in theirs and theirs[k] != getattr(model, k)]
    if differ:
        raise ValueError(f"{path}: model.init_checkpoint has another architecture ({'; '.join(differ)})")
    try:
        depth_net.load_state_dict(inference_state(ckpt, "depth_net"))
    except RuntimeError as e:
        raise ValueError(f"{path}: depth_net weights do not fit this model.* config ({e})") from None
    pose_loaded = False
    pose_state = inference_state(ckpt, "pose_net")
    if pose_net is not None and pose_state is not None:
        try:
            pose_net.load_state_dict(pose_state)
        except RuntimeError as e:
            raise ValueError(f"{path}: pose_net weights do not fit this config (data.snippet_length, "
                             f"model.with_mask, loss.use_mask) ({e})") from None
        pose_loaded = True
    return {"path": str(path), "checkpoint_step": int(ckpt.get("step", 0)), "pose_net": pose_loaded}


def _rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _barrier() -> None:
    if _world() > 1:
        dist.barrier()


def make_optimizer(params, opt_cfg: OptimConfig, device: torch.device) -> torch.optim.Adam:
    """Adam of sec. IV-A; the fused kernel on CPU and CUDA (one pass over each tensor: a third of the
    for-loop's time on CPU; the same update up to round-off)."""
    return torch.optim.Adam(params, lr=opt_cfg.lr, betas=(opt_cfg.beta1, opt_cfg.beta2),
                            weight_decay=opt_cfg.weight_decay, fused=device.type in ("cpu", "cuda"))


def _select_device(name: str) -> torch.device:
    if name not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"runtime.device: expected 'auto', 'cpu' or 'cuda', got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("runtime.device: 'cuda' requested but torch.cuda.is_available() is False")
    use_cuda = name == "cuda" or (name == "auto" and torch.cuda.is_available())
    if use_cuda:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count())
    return torch.device("cpu")


def _init_distributed(device: torch.device) -> bool:
    """Join the process group torchrun describes (env WORLD_SIZE > 1); True if this call created it."""
    if dist.is_initialized() or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return True


class _TrainModule(nn.Module):
    """Both networks and eq. 11 in one forward, so DDP wraps a single module returning a dict of tensors."""

    def __init__(self, depth_net: DepthNet, pose_net: PoseMaskNet | None, loss_cfg: LossConfig,
                 bf16: bool, channels_last: bool):
        super().__init__()
        self.depth_net, self.pose_net = depth_net, pose_net
        self.loss_cfg, self.bf16, self.channels_last = loss_cfg, bf16, channels_last

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        depth, pose = _forward_nets(self.depth_net, self.pose_net, batch, self.bf16, self.channels_last)
        return total(batch, depth, pose, self.loss_cfg)


def _forward_nets(depth_net, pose_net, batch, bf16=False, channels_last=False):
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


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def _chunk(batch: dict, c: int, n: int) -> dict:
    return batch if n == 1 else {k: v[c::n] if torch.is_tensor(v) and v.dim() > 0 else v for k, v in batch.items()}


@dataclass
class _StepOutcome:
    terms: dict[str, float]  # every term of eq. 11, averaged over the micro-batches of this process
    bad: list[str]           # the non-finite terms ("gradient", "(another process)"); [] when the step was taken
    stop: bool               # some process was sent SIGINT/SIGTERM
    out_of_time: bool        # some process has spent optim.time_budget_s


def _train_step(ddp, module, params, optimizer, batch, n_chunks, grad_clip, stop, out_of_time, device) -> _StepOutcome:
    """One optimiser step on ``batch``: ``n_chunks`` strided micro-batches, gradients averaged (and, under
    DDP, all-reduced on the last one). A non-finite loss or gradient anywhere skips the step on every
    process and leaves the batch-norm statistics as they were. The processes agree on the flags
    (non-finite, stop, out of time) with one all-reduce before the last backward."""
    world = _world()
    buffers_before = [b.detach().clone() for b in module.buffers()]
    optimizer.zero_grad(set_to_none=True)
    local_bad: list[str] = []
    terms_mean: dict[str, float] = {}
    flags = torch.tensor([0.0, float(stop), float(out_of_time)])
    for c in range(n_chunks):
        chunk = _chunk(batch, c, n_chunks)
        last = c == n_chunks - 1
        with ddp.no_sync() if (world > 1 and not last) else contextlib.nullcontext():
            terms = ddp(chunk)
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
    return _StepOutcome(terms_mean, bad, bool(flags[1] > 0), bool(flags[2] > 0))


# ============================================================================================
# Checkpoints
# ============================================================================================

_atomic_write_text = atomic_write_text


def _ema_avg_fn(decay: float):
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


def _build_ema(net: nn.Module | None, decay: float):
    """PyTorch's ``AveragedModel`` of ``net`` (parameters and buffers), or None when off."""
    if net is None or decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel
    ema = AveragedModel(net, avg_fn=_ema_avg_fn(decay), use_buffers=True)
    ema.module.eval()
    return ema


def _atomic_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _rng_state() -> dict:
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(), "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """A checkpoint written by :func:`fit` (a dict, see the module docstring), with a clear error if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same thing here
        raise ValueError(f"{path}: not a readable vdepth checkpoint ({type(e).__name__}: {e})") from None
    for key in ("config", "depth_net"):
        if key not in ckpt:
            raise ValueError(f"{path}: checkpoint lacks {key!r} (keys: {sorted(ckpt)})")
    return ckpt


def inference_state(ckpt: dict, net: str = "depth_net") -> dict | None:
    """The weights of ``net`` (``"depth_net"`` or ``"pose_net"``) to evaluate: the moving average
    (``optim.ema_decay``) when the checkpoint has one, else the trained weights."""
    ema = ckpt.get(f"{net}_ema")
    return ema if ema is not None else ckpt.get(net)


def load_depth_net(path: str | os.PathLike, map_location="cpu") -> tuple[DepthNet, Config]:
    """``(DepthNet in eval mode with the checkpoint's weights, its Config)`` from ``last.pt``/``best.pt``:
    the moving average of the weights when the run kept one (``optim.ema_decay``)."""
    ckpt = load_checkpoint(path, map_location)
    cfg = config_from_dict(ckpt["config"], source=f"{path} (config)")
    depth_net = _build_depth_net(cfg)
    depth_net.load_state_dict(inference_state(ckpt, "depth_net"))
    if isinstance(map_location, (str, torch.device)):
        depth_net.to(map_location)
    return depth_net.eval(), cfg


# ============================================================================================
# Validation and samples
# ============================================================================================

_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _depth_metrics_fn():
    """``vdepth.evaluate.depth_metrics`` when that module exists (validation skips depth metrics otherwise)."""
    try:
        from .evaluate import depth_metrics
    except ImportError:
        return None
    return depth_metrics


@torch.no_grad()
def validate(depth_net: DepthNet, pose_net: PoseMaskNet | None, loader, loss_cfg: LossConfig,
             device: torch.device, max_batches: int = 0) -> dict[str, float]:
    """Held-out photometric errors and, where ground truth exists, depth metrics (networks in eval mode).

    ``photo_temporal``: eq. 7 at full resolution, L1, no mask, mean over sources (needs the pose net);
    ``photo_stereo``: eq. 2 at full resolution, L1 (needs the right image); ``photometric``: their sum;
    ``loss``: eq. 11 with the training weights (when both are available); depth metrics of
    ``vdepth.evaluate.depth_metrics`` in metres (no scaling: the paper's claim) and median-scaled
    (suffix ``_med``), averaged over frames with ground truth. Taught in ``05_training``.
    """
    was = depth_net.training, pose_net.training if pose_net is not None else None
    depth_net.eval()
    if pose_net is not None:
        pose_net.eval()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    depth_metrics = _depth_metrics_fn()

    def add(key, value, n=1):
        sums[key] = sums.get(key, 0.0) + float(value) * n
        counts[key] = counts.get(key, 0) + n

    try:
        for b, batch in enumerate(loader):
            if max_batches and b >= max_batches:
                break
            batch = _to_device(batch, device)
            n = batch["tgt"].shape[0]
            depth, pose = _forward_nets(depth_net, pose_net if "srcs" in batch else None, batch)
            dl = depth.disp_left[0]
            W = dl.shape[-1]
            photo = 0.0
            if pose is not None:
                depth_m = disparity_to_depth_m(dl, batch["K"][:, 0, 0], batch["baseline"].reshape(-1))
                errs = [photometric_error(batch["tgt"], inverse_warp(batch["srcs"][:, s], depth_m,
                                                                      pose_vec2mat(pose.pose[:, s]), batch["K"],
                                                                      loss_cfg.padding_mode)[0]).mean()
                        for s in range(batch["srcs"].shape[1])]
                v = float(sum(errs) / len(errs))
                add("photo_temporal", v, n)
                photo += v
            if "right" in batch:
                v = float(stereo_appearance(batch["tgt"], batch["right"], dl * W, depth.disp_right[0] * W,
                                            0.0, loss_cfg.padding_mode))
                add("photo_stereo", v, n)
                photo += v
            add("photometric", photo, n)
            if "right" in batch and (pose is not None or not loss_cfg.use_temporal):
                add("loss", float(total(batch, depth, pose, loss_cfg)["total"]), n)
            if "gt_depth" in batch and depth_metrics is not None:
                gt = batch["gt_depth"]
                disp_up = F.interpolate(dl, size=gt.shape[-2:], mode="bilinear", align_corners=False)
                focal0 = batch["focal"].reshape(-1) * gt.shape[-1] / W
                pred = disparity_to_depth_m(disp_up, focal0, batch["baseline"].reshape(-1))
                for i in range(n):
                    g = gt[i, 0].cpu().numpy()
                    if not (g > 0).any():
                        continue
                    p = pred[i, 0].float().cpu().numpy()
                    try:
                        for suffix, med in (("", False), ("_med", True)):
                            m = depth_metrics(g, p, median_scaling=med)
                            for k in _METRICS:
                                add(k + suffix, m[k])
                    except ValueError:  # no valid pixel after the crop and depth caps
                        continue
    finally:
        depth_net.train(was[0])
        if pose_net is not None:
            pose_net.train(was[1])
    return {k: sums[k] / counts[k] for k in sums}


def _colorize(disp: np.ndarray) -> np.ndarray:
    """BGR uint8 image of a disparity map (vdepth.viz when it exists, else OpenCV's magma)."""
    import cv2

    try:
        from .viz import colorize_disparity
        return cv2.cvtColor(np.asarray(colorize_disparity(disp)), cv2.COLOR_RGB2BGR)
    except (ImportError, AttributeError):
        pass
    hi = float(np.percentile(disp, 95)) or 1.0
    return cv2.applyColorMap(np.clip(disp / hi * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


@torch.no_grad()
def _save_sample(depth_net: DepthNet, img: torch.Tensor, path: Path) -> None:
    """The image above its colourised left disparity, one PNG, written atomically."""
    import cv2

    was = depth_net.training
    depth_net.eval()
    try:
        disp = depth_net(img[None]).disp_left[0][0, 0].float().cpu().numpy()
    finally:
        depth_net.train(was)
    rgb = (img.permute(1, 2, 0).float().cpu().numpy().clip(0, 1) * 255).astype(np.uint8)
    both = np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), _colorize(disp)], axis=0)
    ok, buf = cv2.imencode(".png", both)
    if ok:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_bytes(buf.tobytes())
        os.replace(tmp, path)


# ============================================================================================
# fit
# ============================================================================================

def _ignore_sigint(worker_id: int) -> None:
    """DataLoader workers leave Ctrl-C to the main process, which saves a checkpoint and stops cleanly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _StopFlag:
    """SIGINT/SIGTERM set a flag the loop checks every step (a second SIGINT interrupts at once)."""

    def __init__(self):
        self.signal_name: str | None = None
        self._old = {}

    def _handler(self, signum, frame):
        if self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handler)
            except ValueError:  # not the main thread: no handler, the run cannot be stopped by signal
                pass
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


class _Logger:
    """train_log.jsonl (and TensorBoard when importable), rank 0 only."""

    def __init__(self, out_dir: Path, append: bool, enabled: bool):
        self.enabled = enabled
        self.path = out_dir / "train_log.jsonl"
        self.tb = None
        if not enabled:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.file = open(self.path, "a" if append else "w", encoding="utf-8")
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(out_dir / "tb"))
        except ImportError:  # TensorBoard is optional
            self.tb = None

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{record.get('kind', 'train')}/{k}", v, record.get("step", 0))

    def close(self) -> None:
        if self.enabled:
            self.file.close()
            if self.tb is not None:
                self.tb.close()


def _better(metric_name: str, new: float, old: float | None) -> bool:
    if old is None:
        return True
    higher_is_better = metric_name.startswith(("a1", "a2", "a3", "delta"))
    return new > old if higher_is_better else new < old


def _val_metric(metrics: dict) -> tuple[str | None, float | None]:
    for key in ("abs_rel", "loss", "photometric", "holdout_abs_rel", "holdout_loss", "holdout_photometric"):
        if key in metrics:
            return key, metrics[key]
    return None, None


def _resolve_resume(resume, out_dir: Path) -> Path | None:
    if resume in (None, False, ""):
        return None
    if resume is True or resume in ("last", "auto"):
        path = out_dir / "last.pt"
        if resume == "auto" and not path.is_file():
            return None
        return path
    return Path(resume)


def fit(config: Config, *, resume: str | bool | None = None, train_dataset: Dataset | None = None,
        val_dataset: Dataset | None = None) -> dict:
    """Train with ``config`` and return ``{"status", "step", "epoch", "final_metrics", "best_metric",
    "checkpoints": {"last", "best"}, "log_path", "out_dir", "nonfinite_steps", "seconds"}``.

    ``resume``: a checkpoint path, or ``"last"``/True for ``<out_dir>/last.pt`` (``"auto"``: that file if
    it exists); it restores networks, optimiser, scheduler, step, epoch, sampler position and RNG states.
    ``train_dataset``/``val_dataset`` replace the datasets ``config.data`` describes (tests, notebooks).
    ``status``: ``"completed"``, ``"max_steps"``, ``"time_budget"`` or ``"signal:SIGINT"`` (``SIGTERM``).
    Raises :class:`NonFiniteLossError` after ``optim.max_nonfinite`` non-finite steps in a row (having
    saved ``last.pt`` with the last finite weights). Under ``torchrun`` it trains with
    DistributedDataParallel; rank 0 logs and saves. Taught in ``05_training``.
    """
    cfg = config
    t_start = time.time()
    rt, opt_cfg = cfg.runtime, cfg.optim
    device = _select_device(rt.device)
    created_group = _init_distributed(device)
    rank, world = _rank(), _world()
    is_main = rank == 0
    try:
        if rt.num_threads > 0:
            import cv2

            torch.set_num_threads(rt.num_threads)
            cv2.setNumThreads(rt.num_threads)  # the data pipeline's decoding and SGBM hints: the same budget
        out_dir = Path(rt.out_dir)
        if opt_cfg.batch_size % (world * opt_cfg.micro_batches):
            raise ConfigError(f"optim.batch_size: {opt_cfg.batch_size} must be divisible by the number of processes "
                              f"({world}) times optim.micro_batches ({opt_cfg.micro_batches})")
        if rt.sync_batchnorm and world > 1 and device.type != "cuda":
            raise ConfigError("runtime.sync_batchnorm: PyTorch's SyncBatchNorm needs CUDA; on CPU use "
                              "optim.micro_batches to reproduce per-process statistics instead")
        local_batch = opt_cfg.batch_size // world
        random.seed(rt.seed)
        np.random.seed(rt.seed)
        torch.manual_seed(rt.seed)

        if train_dataset is None:
            train_dataset, built_val = build_datasets(cfg)
            val_dataset = built_val if val_dataset is None else val_dataset
        holdout_dataset = build_holdout_dataset(cfg) if is_main and cfg.data.holdout_frames else None
        n_train = len(train_dataset)
        steps_per_epoch = (n_train // world) // local_batch
        if steps_per_epoch == 0:
            raise ValueError(f"training set has {n_train} snippets: fewer than the global batch "
                             f"({opt_cfg.batch_size}); lower optim.batch_size or add data")
        sampler = _EpochSampler(n_train, world, rank, rt.seed)
        loader_kw = dict(num_workers=rt.num_workers, pin_memory=device.type == "cuda",
                         persistent_workers=rt.num_workers > 0, worker_init_fn=_ignore_sigint)
        train_loader = DataLoader(_EpochIndexed(train_dataset), batch_size=local_batch, sampler=sampler,
                                  drop_last=True, **loader_kw)
        val_loader = None
        if val_dataset is not None and is_main:
            n_val_workers = min(rt.num_workers, 2)  # persistent: their frame caches survive between validations
            val_loader = DataLoader(val_dataset, batch_size=max(1, local_batch), shuffle=False,
                                    num_workers=n_val_workers, persistent_workers=n_val_workers > 0,
                                    worker_init_fn=_ignore_sigint)
        holdout_loader = None
        if holdout_dataset is not None:
            holdout_loader = DataLoader(holdout_dataset, batch_size=max(1, local_batch), shuffle=False)

        depth_net, pose_net = build_models(cfg)
        init_record = None
        if cfg.model.init_checkpoint and _resolve_resume(resume, out_dir) is None:
            init_record = init_from_checkpoint(
                depth_net, pose_net, _expand_path(cfg.model.init_checkpoint, "model.init_checkpoint"), cfg.model)
        params = list(depth_net.parameters()) + (list(pose_net.parameters()) if pose_net is not None else [])
        module = _TrainModule(depth_net, pose_net, cfg.loss, rt.bf16_autocast and device.type == "cuda",
                              rt.channels_last)
        if rt.sync_batchnorm and world > 1:
            module = nn.SyncBatchNorm.convert_sync_batchnorm(module)
            depth_net, pose_net = module.depth_net, module.pose_net
            params = list(module.parameters())
        module.to(device)
        if rt.channels_last:
            module.to(memory_format=torch.channels_last)
        optimizer = make_optimizer(params, opt_cfg, device)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=max(1, opt_cfg.lr_decay_every_epochs),
                                                    gamma=opt_cfg.lr_decay_factor)

        # the moving averages that validation, samples and evaluation use (None: the trained weights)
        depth_ema, pose_ema = _build_ema(depth_net, opt_cfg.ema_decay), _build_ema(pose_net, opt_cfg.ema_decay)

        step, epoch, batches_done, best_metric, best_name = 0, 0, 0, None, None
        nonfinite_total, elapsed_before = 0, 0.0
        resume_path = _resolve_resume(resume, out_dir)
        if resume_path is not None:
            ckpt = load_checkpoint(resume_path, map_location="cpu")
            depth_net.load_state_dict(ckpt["depth_net"])
            if pose_net is not None:
                if ckpt.get("pose_net") is None:
                    raise ValueError(f"{resume_path}: checkpoint has no pose_net but this config trains one")
                pose_net.load_state_dict(ckpt["pose_net"])
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            for ema, key in ((depth_ema, "depth_net"), (pose_ema, "pose_net")):
                if ema is not None:
                    if ckpt.get(f"{key}_ema") is None:
                        raise ValueError(f"{resume_path}: checkpoint has no {key}_ema but optim.ema_decay is "
                                         f"{opt_cfg.ema_decay}; resume with the run's own config")
                    ema.module.load_state_dict(ckpt[f"{key}_ema"])
                    ema.n_averaged.fill_(int(ckpt["ema_n_averaged"]))
            step, epoch = int(ckpt["step"]), int(ckpt["epoch"])
            sampler_state = ckpt["rng"]["sampler"]
            batches_done = int(sampler_state["batches_done"])
            if int(sampler_state["world"]) * int(sampler_state["local_batch"]) != opt_cfg.batch_size or \
                    (batches_done and int(sampler_state["world"]) != world):
                raise ValueError(f"{resume_path}: saved mid-epoch with {sampler_state['world']} processes x "
                                 f"{sampler_state['local_batch']} items; resume with the same layout")
            best_metric, best_name = ckpt.get("best_metric"), ckpt.get("best_metric_name")
            nonfinite_total = int(ckpt.get("nonfinite_steps", 0))
            elapsed_before = float(ckpt.get("elapsed_s", 0.0))
            _set_rng_state(ckpt["rng"])

        ddp = module
        if world > 1:
            ddp = nn.parallel.DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)

        logger = _Logger(out_dir, append=resume_path is not None, enabled=is_main)
        if is_main:
            _atomic_write_text(out_dir / "config.toml", config_to_toml(cfg))
        if init_record is not None:
            logger.write({"kind": "init", "step": 0, **init_record})
        sample_img = None
        if is_main:
            src = val_dataset if val_dataset is not None else train_dataset
            sample_img = src[0]["tgt"] if val_dataset is not None else _EpochIndexed(src)[(0, 0)]["tgt"]

        def checkpoint_state() -> dict:
            ema_state = {}
            if depth_ema is not None:
                ema_state = {"depth_net_ema": depth_ema.module.state_dict(),
                             "pose_net_ema": pose_ema.module.state_dict() if pose_ema is not None else None,
                             "ema_n_averaged": int(depth_ema.n_averaged)}
            return {"config": asdict(cfg), "depth_net": depth_net.state_dict(), **ema_state,
                    "pose_net": pose_net.state_dict() if pose_net is not None else None,
                    "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                    "epoch": epoch, "step": step,
                    "rng": {**_rng_state(), "sampler": {"seed": rt.seed, "epoch": epoch, "batches_done": batches_done,
                                                        "world": world, "local_batch": local_batch}},
                    "best_metric": best_metric, "best_metric_name": best_name, "nonfinite_steps": nonfinite_total,
                    "elapsed_s": elapsed_before + time.time() - t_start, "vdepth_checkpoint": 1}

        last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
        saved_best = best_path if best_path.is_file() and resume_path is not None else None
        final_metrics: dict = {}
        last_val_step = -1

        eval_depth = depth_ema.module if depth_ema is not None else depth_net
        eval_pose = pose_ema.module if pose_ema is not None else pose_net

        def run_validation():
            nonlocal best_metric, best_name, saved_best, final_metrics, last_val_step
            if is_main and (val_loader is not None or holdout_loader is not None):
                metrics = validate(eval_depth, eval_pose, val_loader, cfg.loss, device) if val_loader is not None else {}
                if holdout_loader is not None:
                    held = validate(eval_depth, eval_pose, holdout_loader, cfg.loss, device)
                    metrics.update({f"holdout_{k}": v for k, v in held.items()})
                final_metrics = metrics
                logger.write({"kind": "val", "step": step, "epoch": epoch, **metrics,
                              "seconds": round(elapsed_before + time.time() - t_start, 3)})
                name, value = _val_metric(metrics)
                if value is not None and (best_name in (None, name)) and _better(name, value, best_metric):
                    best_metric, best_name = value, name
                    _atomic_save(checkpoint_state(), best_path)
                    saved_best = best_path
                if sample_img is not None:
                    _save_sample(eval_depth, sample_img.to(device), out_dir / "samples" / f"disp_step{step:07d}.png")
            last_val_step = step
            _barrier()

        def save_last():
            if is_main:
                _atomic_save(checkpoint_state(), last_path)
            _barrier()

        total_steps = opt_cfg.epochs * steps_per_epoch
        if opt_cfg.max_steps is not None:
            total_steps = min(total_steps, opt_cfg.max_steps)
        bar = None
        if is_main and rt.progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=total_steps, initial=min(step, total_steps), desc="train", dynamic_ncols=True)

        status, streak, bad_terms = "completed", 0, []
        window_t, window_steps = time.time(), 0
        with _StopFlag() as stop:
            if rt.val_at_start and step == 0:
                run_validation()
            while epoch < opt_cfg.epochs and status == "completed":
                sampler.set_epoch(epoch, batches_done * local_batch)
                module.train()
                for batch in train_loader:
                    if opt_cfg.max_steps is not None and step >= opt_cfg.max_steps:
                        break
                    batch = _to_device(batch, device)
                    out_of_time = opt_cfg.time_budget_s is not None and time.time() - t_start >= opt_cfg.time_budget_s
                    outcome = _train_step(ddp, module, params, optimizer, batch, opt_cfg.micro_batches,
                                          opt_cfg.grad_clip, stop.signal_name is not None, out_of_time, device)
                    any_bad, terms_sum = bool(outcome.bad), outcome.terms
                    step += 1
                    batches_done += 1
                    window_steps += 1
                    if any_bad:
                        nonfinite_total += 1
                        streak += 1
                        bad_terms = outcome.bad
                        if is_main:
                            logger.write({"kind": "nonfinite", "step": step, "epoch": epoch, "terms": bad_terms})
                        if streak >= opt_cfg.max_nonfinite:
                            save_last()
                            raise NonFiniteLossError(
                                f"{streak} steps in a row had a non-finite loss or gradient (last at step {step}, "
                                f"epoch {epoch}); non-finite terms: {', '.join(bad_terms)}. last.pt holds the last "
                                f"finite weights; try a lower optim.lr or optim.grad_clip")
                    else:
                        streak = 0
                        for ema, net in ((depth_ema, depth_net), (pose_ema, pose_net)):
                            if ema is not None:
                                ema.update_parameters(net)
                    now = time.time()
                    if is_main and (step % max(1, rt.log_every) == 0 or step == 1):
                        dt = max(now - window_t, 1e-9)
                        sps = window_steps * opt_cfg.batch_size / dt
                        logger.write({"kind": "train", "step": step, "epoch": epoch, **terms_sum,
                                      "learning_rate": optimizer.param_groups[0]["lr"],
                                      "seconds": round(elapsed_before + now - t_start, 3),
                                      "samples_per_s": round(sps, 3), "nonfinite_steps": nonfinite_total})
                        window_t, window_steps = now, 0
                        if bar is not None:
                            bar.set_postfix(loss=f"{terms_sum.get('total', float('nan')):.4f}", sps=f"{sps:.2f}")
                    if bar is not None:
                        bar.update(1)
                    if is_main and rt.sample_every and step % rt.sample_every == 0:
                        _save_sample(eval_depth, sample_img.to(device), out_dir / "samples" / f"disp_step{step:07d}.png")
                    if rt.checkpoint_every and step % rt.checkpoint_every == 0:
                        save_last()
                    if outcome.stop:
                        status = f"signal:{stop.signal_name or 'SIGTERM'}"
                        break
                    if outcome.out_of_time:
                        status = "time_budget"
                        break
                if status != "completed":
                    break
                if opt_cfg.max_steps is not None and step >= opt_cfg.max_steps:
                    status = "max_steps"
                    break
                epoch += 1
                batches_done = 0
                scheduler.step()
                if rt.val_every_epochs and epoch % rt.val_every_epochs == 0:
                    run_validation()
                save_last()
            if not status.startswith("signal") and last_val_step != step:
                run_validation()
            save_last()
        if bar is not None:
            bar.close()
        logger.close()
        seconds = time.time() - t_start
        return {"status": status, "step": step, "epoch": epoch, "final_metrics": final_metrics,
                "best_metric": best_metric, "best_metric_name": best_name,
                "checkpoints": {"last": str(last_path), "best": str(saved_best) if saved_best else None},
                "log_path": str(logger.path), "out_dir": str(out_dir), "nonfinite_steps": nonfinite_total,
                "seconds": seconds, "world_size": world}
    finally:
        if created_group:
            dist.destroy_process_group()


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
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")


def run_cli(args: argparse.Namespace) -> int:
    overrides = [o for group in args.overrides for o in group]
    if args.out:
        overrides.append(f"runtime.out_dir={args.out}")
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as e:
        print(f"vdepth train: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(config_to_toml(cfg))
        return 0
    try:
        result = fit(cfg, resume=args.resume)
    except NonFiniteLossError as e:
        print(f"vdepth train: {e}", file=sys.stderr)
        return 3
    if _rank() == 0 and int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: v for k, v in result.items()}, default=str))
    return 130 if result["status"].startswith("signal") else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vdepth.train", description="train depth + pose networks from a TOML config")
    add_cli_arguments(parser)
    return run_cli(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
