"""A training run's description: one dataclass per TOML table, presets, ``--set`` overrides, TOML out.

:class:`Config` holds ``[data]``, ``[model]``, ``[loss]`` (:class:`vdepth.losses.LossConfig`),
``[optim]`` and ``[runtime]``; every default has a comment saying what it is and where it comes
from (sec. IV-A for the paper's). :func:`load_config` reads a preset (``configs/*.toml``) and
applies overrides (``section.key=value``, or ``key=value`` when the key is unique); a wrong section,
key or type is a :class:`ConfigError` naming the file or override, the field and the expected type.
:func:`config_to_toml` writes a config back (``config.toml`` of every run). Taught in ``05_training``.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import tomllib
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .data.hints import HINT_RESOLUTIONS
from .errors import ConfigError
from .nets import INPUT_NORMS, NORMS, PADDINGS
from .losses import LossConfig

__all__ = [
    "DataConfig", "ModelConfig", "OptimConfig", "RuntimeConfig", "Config", "ConfigError",
    "load_config", "config_from_dict", "config_to_toml", "apply_overrides", "expand_path",
]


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
    dataset: str = "kitti"           # layout of root: "kitti" (KITTI raw, or the synthetic world) or "cityscapes" (vdepth.data.cityscapes: its train / val sequences; train_drives / val_drives name cities)
    train_split: str = ""            # split file ("$VDEPTH_SPLITS_DIR/eigen_zhou_train_files.txt"): train on the snippets whose target it lists; "" = none
    val_split: str = ""              # split file of the validation targets; "" = use val_drives / val_fraction
    train_drives: list[str] = field(default_factory=list)  # drive names to train on; [] = the split's drives, else every drive with a right camera not in val_drives
    val_drives: list[str] = field(default_factory=list)    # held-out drives validated every val_every_epochs (may lack a right camera); [] = val_fraction
    eval_drives: list[str] = field(default_factory=list)   # drives scored after training (vdepth demo / crossval), never seen by fit: no training, no validation, no checkpoint choice; [] = val_drives
    val_fraction: float = 0.1        # with no val_drives/val_split: the last fraction of the training snippets is held out (0 = no validation)
    val_max_snippets: int = 0        # validate on at most this many snippets, evenly spaced (0 = all)
    val_gt_only: bool = False        # validate only on snippets whose target has depth ground truth (LiDAR or exact)
    holdout_frames: int = 0          # the last N frames of each training drive are not trained on and are validated as a second, stereo set ("holdout_" keys); 0 = none
    height: int = 128                # training height in pixels (multiples of 64 avoid DepthNet's padding)
    width: int = 416                 # training width in pixels
    snippet_length: int = 3          # frames per snippet, target in the middle (sec. IV-A: 3)
    frame_strides: list[int] = field(default_factory=lambda: [1])  # frame steps of the training snippets: [1] consecutive (the paper); [1, 2] adds every snippet t-2, t, t+2 (validation stays at 1)
    static_frames: str = ""          # static-frames list ("DATE DRIVE FRAME" lines) whose targets are dropped; "" = keep all
    min_motion: float | None = None  # drop snippets whose median optical flow is below this (px at training size); None = keep all
    train_fraction: float = 1.0      # seeded fraction of training snippets kept (the paper's "3/5 of the data")
    augment: bool = True             # sec. IV-A: flip swapping the cameras (p 0.5) and colour jitter (p 0.5)
    zoom_prob: float = 0.0           # with augment: probability of a random zoom-in crop, K rescaled (not in the paper; vdepth.data.augment)
    zoom_max: float = 1.3            # largest zoom factor (window 1/zoom_max of the image)
    pitch_prob: float = 0.0          # with augment: probability of turning every camera of the snippet about its x-axis, the images
                                     # resampled through K R K^-1 (the horizon moves, nothing zooms; not in the paper; vdepth.data.augment)
    pitch_max_deg: float = 3.0       # the turn's largest angle, degrees (U[-max, max])
    occluder_prob: float = 0.0       # with augment: probability of a plate on the road pasted into both views (not in the paper; vdepth.data.occluder); 0 without loss.use_stereo
    occluders_max: int = 1           # plates drawn per item, each with occluder_prob (nearer ones pasted over farther ones)
    occluder_plain_prob: float = 0.0  # fraction of the occluders that are plain (untextured, like a van's side; vdepth.data.occluder)
    camera_height_m: float = 1.65    # camera height above the road the occluders stand on (KITTI's, and the synthetic world's)
    hint_upsample: int = 1           # with loss.hint_weight: SGBM matches the training pair upsampled this many times (vdepth.data.hints)
    hint_resolution: str = "training"  # with loss.hint_weight: SGBM matches the training pair ("training") or the pair as stored
                                     # ("original", read at the training pixels' centres; vdepth.data.hints)
    cache: bool = True               # keep decoded, resized frames in memory
    on_error: str = "raise"          # "raise" on a bad snippet, or "skip" it (and report how many)
    synthetic_dir: str = ""          # where root="synthetic" writes its world; "" = <out_dir>/synthetic_world
    synthetic_drives: int = 3        # drives of the synthetic world (the last one is validated when val_drives is empty)
    synthetic_frames: int = 40       # frames per synthetic drive
    synthetic_height: int = 128      # size the synthetic world is rendered at
    synthetic_width: int = 416       # (snippets are resized to height x width)
    synthetic_seed: int = 0          # seed of the synthetic world (independent of runtime.seed: other seeds, same world)
    synthetic_mix: int = 0           # with a KITTI root: also train on this many drives of the synthetic world (the synthetic_*
                                     # fields above; written once to synthetic_dir or <out_dir>/synthetic_world), each with its
                                     # own calibration, beside train_drives (not in the paper; vdepth.data.linked_root)

    def __post_init__(self):
        _check("data", height=(self.height, 1), width=(self.width, 1), snippet_length=(self.snippet_length, 3),
               val_max_snippets=(self.val_max_snippets, 0), holdout_frames=(self.holdout_frames, 0),
               synthetic_drives=(self.synthetic_drives, 1), synthetic_mix=(self.synthetic_mix, 0),
               synthetic_frames=(self.synthetic_frames, 3))
        _check_choice("data.on_error", self.on_error, ("raise", "skip"))
        steps = list(self.frame_strides)
        if (not steps or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in steps)
                or len(set(steps)) != len(steps)):
            raise ValueError(f"data.frame_strides: expected distinct positive integers (frame steps), got {steps!r}")
        _check_choice("data.dataset", self.dataset, ("kitti", "cityscapes"))
        if self.dataset == "cityscapes" and self.root == "synthetic":
            raise ValueError("data.dataset: 'cityscapes' needs data.root to be a Cityscapes root, got 'synthetic'")
        if self.synthetic_mix and (self.root == "synthetic" or self.dataset != "kitti" or self.train_split):
            raise ValueError(f"data.synthetic_mix: mixes the synthetic world into a KITTI run named by drives; expected "
                             f"a KITTI data.root without data.train_split, got root={self.root!r}, "
                             f"dataset={self.dataset!r}, train_split={self.train_split!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"data.val_fraction: expected a fraction in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.pitch_prob <= 1.0 or not 0.0 <= self.pitch_max_deg < 30.0:
            raise ValueError(f"data.pitch_prob, data.pitch_max_deg: expected a probability and degrees in [0, 30), got "
                             f"{self.pitch_prob}, {self.pitch_max_deg}")
        if not 0.0 <= self.zoom_prob <= 1.0 or self.zoom_max < 1.0:
            raise ValueError(f"data.zoom_prob, data.zoom_max: expected a probability and a factor >= 1, got "
                             f"{self.zoom_prob}, {self.zoom_max}")
        if self.occluders_max < 1:
            raise ValueError(f"data.occluders_max: expected at least 1 plate per item, got {self.occluders_max}")
        if self.hint_upsample < 1:
            raise ValueError(f"data.hint_upsample: expected a whole factor >= 1, got {self.hint_upsample}")
        _check_choice("data.hint_resolution", self.hint_resolution, HINT_RESOLUTIONS)
        if self.hint_resolution == "original" and self.hint_upsample != 1:
            raise ValueError(f"data.hint_upsample: {self.hint_upsample} upsamples the training pair, but "
                             f"data.hint_resolution = 'original' matches the pair as stored; expected 1")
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
    encoder: str = "dispnet"         # DepthNet encoder: "dispnet" (the paper's DispNetS), "resnet18" or "resnet50" (vdepth.resnet; same decoder and heads; n_levels is then 5)
    decoder_activation: str = "relu" # DepthNet decoder: "relu" (DispNetS's) or "elu" (monodepth's: no depth floor where every ReLU is off; see nets.DepthNet)
    input_norm: str = "fixed"        # DepthNet input: "fixed" (minus 0.45; ImageNet's with encoder_weights) or "image" (each image
                                     # standardised over its channels and pixels: no global exposure gain reaches it; not in the paper)
    norm: str = "batch"              # both networks' normalisation: "batch" (sec. IV-A) or "group" (group norm, the same in training and
                                     # at test time, no running statistics; not in the paper; a ResNet encoder keeps its batch norms)
    padding: str = "zeros"           # DepthNet's convolutions pad with "zeros" (DispNetS's) or "reflect" (monodepth2's: the border does not
                                     # tell each feature its row; not in the paper; see nets.DepthNet)
    encoder_weights: str = ""        # ResNet only: a torchvision ImageNet state dict (.pth) loaded into the encoder at the start of a run, input ImageNet-normalised; "" = from scratch

    def __post_init__(self):
        _check("model", base_channels=(self.base_channels, 1), n_levels=(self.n_levels, 4))
        _check_choice("model.encoder", self.encoder, ("dispnet", "resnet18", "resnet50"))
        _check_choice("model.decoder_activation", self.decoder_activation, ("relu", "elu"))
        _check_choice("model.input_norm", self.input_norm, INPUT_NORMS)
        _check_choice("model.norm", self.norm, NORMS)
        _check_choice("model.padding", self.padding, PADDINGS)
        if self.encoder == "dispnet" and self.encoder_weights:
            raise ValueError("model.encoder_weights: ImageNet weights need a ResNet model.encoder, got 'dispnet'")
        if self.encoder != "dispnet" and self.coord_channel:
            raise ValueError(f"model.coord_channel: needs model.encoder = 'dispnet', got {self.encoder!r}")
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
    micro_batches: int = 1           # sequential chunks per process with gradient accumulation (see vdepth.training.step)
    grad_clip: float | None = None   # clip the global gradient norm to this (None = no clipping)
    max_nonfinite: int = 5           # this many non-finite steps in a row stop the run (each one is skipped and counted)
    ema_decay: float = 0.0           # > 0: validate, sample and evaluate an exponential moving average of the weights (not in the paper); 0 = off
    uniform_average_from: int = 0    # with ema_decay: from this training step on, the average weighs every step's weights equally (stochastic
                                     # weight averaging, Izmailov et al. 2018; before it, it follows the trained weights); 0 = the moving average
    recompute_bn: bool = False       # after the last step, measure the evaluated networks' batch-norm statistics again on one pass of
                                     # the training snippets, not augmented (vdepth.training.bn_stats; not in the paper)

    def __post_init__(self):
        _check("optim", batch_size=(self.batch_size, 1), micro_batches=(self.micro_batches, 1), epochs=(self.epochs, 0),
               lr_decay_every_epochs=(self.lr_decay_every_epochs, 1), max_nonfinite=(self.max_nonfinite, 1),
               max_steps=(self.max_steps, 0), uniform_average_from=(self.uniform_average_from, 0))
        if not self.lr > 0:
            raise ValueError(f"optim.lr: expected > 0, got {self.lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"optim.ema_decay: expected a decay in [0, 1), got {self.ema_decay}")
        if self.uniform_average_from > 0 and self.ema_decay <= 0:
            raise ValueError(f"optim.uniform_average_from: {self.uniform_average_from} needs the average of the weights on "
                             f"(optim.ema_decay > 0), got optim.ema_decay={self.ema_decay}")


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
    snapshot_every: int = 0          # steps between kept weights-only copies, snapshots/step_NNNNNNN.pt (0 = none; vdepth ablate's equal-step comparison)
    progress: bool = True            # tqdm progress bar (rank 0)
    members: int = 1                 # vdepth demo: networks trained side by side (seeds seed, seed+1, ...; num_threads
                                     # shared out), evaluated as one with their depths averaged (vdepth.ensemble);
                                     # vdepth train, crossval and ablate train one

    def __post_init__(self):
        _check_choice("runtime.device", self.device, ("auto", "cpu", "cuda"))
        if not self.out_dir.strip():
            raise ValueError("runtime.out_dir: empty; name an output folder (an empty one would write into the "
                             "current folder)")
        _check("runtime", num_workers=(self.num_workers, 0), num_threads=(self.num_threads, 0),
               log_every=(self.log_every, 1), val_every_epochs=(self.val_every_epochs, 0),
               sample_every=(self.sample_every, 0), checkpoint_every=(self.checkpoint_every, 0),
               snapshot_every=(self.snapshot_every, 0), members=(self.members, 1))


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
            if not math.isfinite(value):  # TOML has nan and inf; no field of a run means either
                raise ConfigError(f"{where}: expected a finite number, got {value!r}")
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
    config = Config(**sections)
    problem = _range_problem(config)
    if problem:
        raise ConfigError(f"{source}: {problem}")
    return config


# (section, field, lowest, highest, lowest allowed?, highest allowed?): the physical ranges of the float
# fields that their dataclasses do not check themselves (None: no bound; a None value passes).
_RANGES = [
    ("data", "min_motion", 0.0, None, True, True), ("model", "max_disp", 0.0, 1.0, False, True),
    ("model", "pose_scale", 0.0, None, False, True), ("model", "translation_scale", 0.0, None, True, True),
    *[("loss", k, 0.0, None, True, True) for k in ("lambda_a", "lambda_c", "lambda_s", "lambda_e", "ssim_weight")],
    ("optim", "beta1", 0.0, 1.0, True, False), ("optim", "beta2", 0.0, 1.0, True, False),
    ("optim", "weight_decay", 0.0, None, True, True), ("optim", "lr_decay_factor", 0.0, 1.0, False, True),
    ("optim", "time_budget_s", 0.0, None, True, True), ("optim", "grad_clip", 0.0, None, False, True),
]


def _range_problem(config: Config) -> str:
    """The first field of ``_RANGES`` out of its range, as ``section.field: expected ..., got ...`` ("" if none)."""
    for section, name, lo, hi, lo_ok, hi_ok in _RANGES:
        value = getattr(getattr(config, section), name)
        if value is None:
            continue
        ok = (lo is None or (value >= lo if lo_ok else value > lo)) and (hi is None or (value <= hi if hi_ok else value < hi))
        if not ok:
            low = "" if lo is None else f"{'>=' if lo_ok else '>'} {lo:g}"
            high = "" if hi is None else f"{'<=' if hi_ok else '<'} {hi:g}"
            return f"{section}.{name}: expected a value {' and '.join(b for b in (low, high) if b)}, got {value!r}"
    return ""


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
        except UnicodeDecodeError as e:
            raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason}); a TOML file is UTF-8") from None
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


def expand_path(text: str, where: str) -> str:
    """``text`` with ``~`` and environment variables expanded; a variable that is not set is a
    :class:`ConfigError` naming the field ``where``."""
    out = os.path.expanduser(os.path.expandvars(text))
    if "$" in out:
        raise ConfigError(f"{where}: {text!r} names an environment variable that is not set")
    return out
