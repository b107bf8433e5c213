"""The datasets and loaders of a training run (``[data]``; sec. IV-A), and the epoch order of its items.

:func:`build_datasets` turns ``cfg.data`` into ``(train, val)``: :class:`~vdepth.data.snippets.SnippetDataset`
on the training drives (augmented), validation on held-out drives, a split file or the last
``data.val_fraction`` of the training snippets; :func:`build_holdout_dataset` the held-out ends of the
training drives (``data.holdout_frames``). :func:`make_loaders` wraps them for one process of a run:
:class:`EpochSampler` gives ``DistributedSampler``'s order of each epoch (minus the batches a resumed
run has done) and :class:`EpochIndexed` addresses items by ``(epoch, index)`` so that persistent
workers augment for the right epoch. Taught in ``05_training``.
"""
from __future__ import annotations

import dataclasses
import json
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler, Subset
from torch.utils.data.distributed import DistributedSampler

from ..atomic import atomic_write_text
from ..errors import DataError
from ..config import Config, ConfigError, expand_path
from .distributed import barrier, rank

__all__ = ["LeftOnlySnippets", "build_datasets", "build_holdout_dataset", "training_root", "mixed_drive_names",
           "holdout_frames_by_drive", "snippet_info", "set_epoch", "EpochIndexed", "EpochSampler", "Loaders", "make_loaders", "ignore_sigint"]


class LeftOnlySnippets(Dataset):
    """Snippets of left frames alone: validation on drives without a right camera (e.g. the LiDAR clip
    ``sfnd``) and the test-time adaptation of :mod:`vdepth.adapt` on any drive.

    Items have the SnippetDataset keys except ``right``: ``tgt``, ``srcs``, ``K``, ``baseline``,
    ``focal`` and, with ``with_gt``, ``gt_depth`` (1 x H0 x W0, zeros where the frame has no ground truth).
    ``frame_strides``: the frame steps of the snippets (SnippetDataset's); ``frames``: ``(first, last)``
    frame numbers, inclusive, that every frame of a snippet lies within (None: the whole drive).
    """

    def __init__(self, root: str, height: int, width: int, drives: list[str], snippet_length: int = 3,
                 frame_strides=(1,), frames: tuple[int, int] | None = None, with_gt: bool = True):
        from ..data.kitti import find_drives, get_drive, read_calib
        from ..data.snippets import snippets_of_drive

        all_drives = find_drives(root)
        self.root, self.height, self.width = root, int(height), int(width)
        self.with_gt = bool(with_gt)
        self.drives = [get_drive(all_drives, n) for n in drives]
        self.calibs = {d.date: read_calib(Path(root) / d.date) for d in self.drives}
        inside = (lambda ids: True) if frames is None else \
            (lambda ids: all(frames[0] <= int(i) <= frames[1] for i in ids))
        self.snippets = [(d, ids) for k in frame_strides for d in self.drives
                         for ids in snippets_of_drive(d, snippet_length, k) if inside(ids)]
        self._frames: dict[str, torch.Tensor] = {}  # resized frames (uint8), read once
        self._gt: dict[str, torch.Tensor] = {}
        if not self.snippets:
            span = "" if frames is None else f" within frames {frames[0]}-{frames[1]}"
            raise DataError(f"{root}: drives {drives} hold no snippet of {snippet_length} frames{span} "
                            f"(frame steps {list(frame_strides)})")

    def __len__(self) -> int:
        return len(self.snippets)

    def snippet_info(self, index: int):
        d, ids = self.snippets[index]
        return d.rel, list(ids)

    def __getitem__(self, index: int) -> dict:
        from ..data.kitti import camera_path, load_gt_depth, read_image_uint8
        from ..geometry import scale_intrinsics
        from ..image import resize_image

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
        item = {"tgt": imgs[mid], "srcs": torch.stack(imgs[:mid] + imgs[mid + 1:]), "K": K,
                "baseline": torch.tensor(calib.baseline_m, dtype=torch.float32), "focal": K[0, 0].clone()}
        if self.with_gt:
            key = f"{d.rel}/{ids[mid]}"
            if key not in self._gt:
                gt = load_gt_depth(d, ids[mid], calib, cam=2)
                gt = np.zeros((H0, W0), np.float32) if gt is None else gt
                self._gt[key] = torch.from_numpy(np.ascontiguousarray(gt, dtype=np.float32)).unsqueeze(0)
            item["gt_depth"] = self._gt[key].clone()
        return item


def _split_targets(path: str, where: str) -> tuple[list[str], set[tuple[str, str]]]:
    from ..data.kitti import read_split

    entries = read_split(expand_path(path, where))
    drives = list(dict.fromkeys(rel.split("/")[-1] for rel, _, _ in entries))
    return drives, {(rel.split("/")[-1], fid) for rel, fid, _ in entries}


def snippet_info(ds, index: int) -> tuple[str, list[str]]:
    """``(drive_rel, frame ids)`` of item ``index`` of a snippet dataset or of a Subset of one."""
    while isinstance(ds, Subset):
        ds, index = ds.dataset, ds.indices[index]
    return ds.snippet_info(index)


def _filter_targets(ds, targets: set[tuple[str, str]], where: str):
    keep = []
    for i in range(len(ds)):
        rel, ids = snippet_info(ds, i)
        if (rel.split("/")[-1], ids[len(ids) // 2]) in targets:
            keep.append(i)
    if not keep:
        raise DataError(f"{where}: no snippet of the dataset has its target in the split")
    return Subset(ds, keep)


def _gt_subset(ds, drives_by_name: dict):
    """The snippets of ``ds`` whose target frame has ground truth (a Velodyne scan or exact depth)."""
    keep = []
    for i in range(len(ds)):
        rel, ids = snippet_info(ds, i)
        d = drives_by_name[rel.split("/")[-1]]
        if ids[len(ids) // 2] in set(d.velodyne_frames) | set(d.gt_depth_frames):
            keep.append(i)
    if not keep:
        raise DataError("data.val_gt_only: no validation snippet has ground truth at its target frame")
    return Subset(ds, keep)


def _split_holdout(ds, drives_by_name: dict, n_frames: int):
    """``(train part, holdout part)`` of ``ds``: snippets lying wholly before / wholly inside the last
    ``n_frames`` frames of their drive. A snippet that straddles the cut is in neither, so the two
    parts share no frame."""
    before, inside = [], []
    for i in range(len(ds)):
        rel, ids = snippet_info(ds, i)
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


def _synthetic_root(cfg: Config, n_drives: int | None = None) -> str:
    """Write (once) and return the synthetic world of ``data.synthetic_*`` (``n_drives`` drives, default
    ``data.synthetic_drives``)."""
    from .. import synthetic

    d = cfg.data
    root = Path(expand_path(d.synthetic_dir, "data.synthetic_dir") if d.synthetic_dir
                else Path(cfg.runtime.out_dir) / "synthetic_world")
    marker = root / ".vdepth_world.json"
    params = {"n_drives": n_drives or d.synthetic_drives, "n_frames": d.synthetic_frames, "height": d.synthetic_height,
              "width": d.synthetic_width, "seed": d.synthetic_seed}
    if rank() == 0:
        if not (marker.is_file() and json.loads(marker.read_text()) == params):
            synthetic.make_world(str(root), **params)
            atomic_write_text(marker, json.dumps(params))
    barrier()
    return str(root)


def training_root(cfg: Config) -> str:
    """The KITTI-layout root a run reads: ``data.root``; the synthetic world for ``root = "synthetic"``;
    with ``data.synthetic_mix``, ``<world>_with_kitti``: links to the date folders of both
    (:func:`vdepth.data.linked_root.link_roots`), the world written first."""
    from ..data.linked_root import link_roots

    d = cfg.data
    if d.root == "synthetic":
        return _synthetic_root(cfg)
    root = expand_path(d.root, "data.root")
    if not d.synthetic_mix:
        return root
    world = _synthetic_root(cfg, d.synthetic_mix)
    out = f"{world.rstrip('/')}_with_kitti"
    if rank() == 0:
        link_roots(out, [root, world])
    barrier()
    return out


def mixed_drive_names(cfg: Config) -> list[str]:
    """The synthetic drives ``data.synthetic_mix`` adds to the training drives (none without it)."""
    from ..synthetic import drive_name

    return [drive_name(i) for i in range(cfg.data.synthetic_mix)]


def build_datasets(cfg: Config, train_gt: bool = False) -> tuple[Dataset, Dataset | None]:
    """``(train, val)`` datasets of ``cfg.data`` (val None when nothing is held out).

    Training uses ``SnippetDataset`` with ``Augment`` when ``data.augment``; validation never augments.
    Validation drives without a right camera (the LiDAR clip) give items without ``"right"``.
    Training items carry no ground truth (``train_gt=True`` keeps it, for the held-out frames of
    :func:`build_holdout_dataset`); validation items do.
    """
    from ..data.augment import Augment
    from ..data.kitti import find_drives
    from ..data.snippets import SnippetDataset

    d = cfg.data
    augment = None
    if d.augment:  # occluders only where eq. 2-3 can supervise them
        augment = Augment(zoom_prob=d.zoom_prob, zoom=(1.0, d.zoom_max), camera_height_m=d.camera_height_m,
                          occluder_prob=d.occluder_prob if cfg.loss.use_stereo else 0.0,
                          occluder_plain_prob=d.occluder_plain_prob, occluders_max=d.occluders_max,
                          pitch_prob=d.pitch_prob, pitch_max_deg=d.pitch_max_deg)
    stereo_hints = cfg.loss.use_stereo and cfg.loss.hint_weight > 0  # vdepth.data.hints, on the training pairs only
    if d.dataset == "cityscapes":  # pretraining on Cityscapes' sequences (vdepth.data.cityscapes)
        from ..data.cityscapes import cityscapes_datasets

        train, val = cityscapes_datasets(expand_path(d.root, "data.root"), d, augment=augment,
                                         stereo_hints=stereo_hints, hint_upsample=d.hint_upsample,
                                         hint_resolution=d.hint_resolution, seed=cfg.runtime.seed)
        return train, None if val is None else _even_subset(val, d.val_max_snippets)
    root = training_root(cfg)
    drives = find_drives(root)
    by_name = {dr.name: dr for dr in drives}
    common = dict(height=d.height, width=d.width, snippet_length=d.snippet_length, cache=d.cache, on_error=d.on_error)

    train_targets = None
    train_drives = list(d.train_drives)
    if d.train_split:
        split_drives, train_targets = _split_targets(d.train_split, "data.train_split")
        train_drives = train_drives or split_drives
    if train_drives:  # data.synthetic_mix: the world's drives beside the named ones (unnamed: found below)
        train_drives += [n for n in mixed_drive_names(cfg) if n not in train_drives]
    val_drives = list(d.val_drives)
    val_targets = None
    if d.val_split:
        split_drives, val_targets = _split_targets(d.val_split, "data.val_split")
        val_drives = val_drives or split_drives
    if d.root == "synthetic" and not val_drives and not train_drives and d.val_fraction > 0 and len(drives) > 1:
        val_drives = [drives[-1].name]
    eval_keys = {v.strip("/").split("/")[-1] for v in d.eval_drives}
    if not train_drives:
        val_keys = {v.strip("/").split("/")[-1] for v in val_drives}
        train_drives = [dr.name for dr in drives if dr.has_right and dr.name not in val_keys | eval_keys]
    trained_on_eval = sorted(eval_keys & {t.strip("/").split("/")[-1] for t in train_drives})
    if trained_on_eval:
        raise ConfigError(f"data.eval_drives: {trained_on_eval} also in data.train_drives; an evaluation drive "
                          f"is never trained on")
    static = expand_path(d.static_frames, "data.static_frames") if d.static_frames else None
    train = SnippetDataset(root, drives=train_drives, static_frames=static, min_motion=d.min_motion,
                           train_fraction=d.train_fraction, seed=cfg.runtime.seed, augment=augment,
                           stereo_hints=stereo_hints, hint_upsample=d.hint_upsample,
                           hint_resolution=d.hint_resolution, with_gt=train_gt,
                           frame_strides=d.frame_strides, **common)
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
            parts.append(LeftOnlySnippets(root, d.height, d.width, mono, d.snippet_length))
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
                                      train_fraction=d.train_fraction, seed=cfg.runtime.seed, augment=None,
                                      frame_strides=d.frame_strides, **common)  # the same snippets as train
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
    from ..data.kitti import find_drives

    d = cfg.data
    if not d.holdout_frames:
        return None
    # every snippet of the training drives, whatever fraction of them trains (the 3/5 ablation validates
    # alike) and whatever val_fraction takes from their end
    whole = dataclasses.replace(d, holdout_frames=0, augment=False, train_fraction=1.0, val_fraction=0.0,
                                frame_strides=[1])
    train, _ = build_datasets(dataclasses.replace(cfg, data=whole), train_gt=True)
    root = training_root(cfg)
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
        rel, ids = snippet_info(held, i)
        frames.setdefault(rel.split("/")[-1], set()).update(ids)
    return {name: sorted(ids) for name, ids in frames.items()}


def unaugmented(ds: Dataset) -> Dataset:
    """The snippets of ``ds`` (under any Subsets and ConcatDatasets) as the networks see them at test time:
    each ``SnippetDataset``'s :meth:`~vdepth.data.snippets.SnippetDataset.unaugmented` view, in the same order."""
    if isinstance(ds, Subset):
        return Subset(unaugmented(ds.dataset), ds.indices)
    if isinstance(ds, ConcatDataset):
        return ConcatDataset([unaugmented(d) for d in ds.datasets])
    view = getattr(ds, "unaugmented", None)
    return view() if callable(view) else ds


def set_epoch(ds, epoch: int) -> None:
    """Tell the dataset under any Subsets which epoch it is serving (its augmentation is seeded by it)."""
    while isinstance(ds, Subset):
        ds = ds.dataset
    if hasattr(ds, "set_epoch"):
        ds.set_epoch(epoch)


class EpochIndexed(Dataset):
    """Items addressed by ``(epoch, index)``, so persistent DataLoader workers augment for the right epoch."""

    def __init__(self, base):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key):
        epoch, index = key
        set_epoch(self.base, epoch)
        return self.base[index]


class EpochSampler(Sampler):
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


def ignore_sigint(worker_id: int) -> None:
    """DataLoader workers leave Ctrl-C to the main process, which saves a checkpoint and stops cleanly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class Loaders:
    """What :func:`make_loaders` returns: the loaders of one process and the datasets behind them."""

    train: DataLoader                # this process's share of each global batch, in EpochSampler's order
    sampler: EpochSampler            # set_epoch(epoch, items already done) before each epoch
    val: DataLoader | None           # rank 0 only: the validation set
    holdout: DataLoader | None       # rank 0 only: data.holdout_frames's held-out ends of the training drives
    train_dataset: Dataset
    val_dataset: Dataset | None
    local_batch: int                 # items per step of this process (optim.batch_size / processes)
    steps_per_epoch: int

    def sample_image(self) -> torch.Tensor:
        """The fixed frame of the disparity samples: the first validation item's target (else the first
        training item's, as epoch 0 augments it)."""
        if self.val_dataset is not None:
            return self.val_dataset[0]["tgt"]
        return EpochIndexed(self.train_dataset)[(0, 0)]["tgt"]


def make_loaders(cfg: Config, device: torch.device, world: int, process_rank: int, local_batch: int,
                 train_dataset: Dataset | None = None, val_dataset: Dataset | None = None) -> Loaders:
    """The loaders of ``cfg`` for process ``process_rank`` of ``world``; ``train_dataset``/``val_dataset`` replace
    the datasets ``cfg.data`` describes (tests, notebooks). Raises ``ValueError`` when the training set
    is smaller than one global batch."""
    rt, is_main = cfg.runtime, process_rank == 0
    if train_dataset is None:
        train_dataset, built_val = build_datasets(cfg)
        val_dataset = built_val if val_dataset is None else val_dataset
    holdout_dataset = build_holdout_dataset(cfg) if is_main and cfg.data.holdout_frames else None
    n_train = len(train_dataset)
    steps_per_epoch = (n_train // world) // local_batch
    if steps_per_epoch == 0:
        raise DataError(f"training set has {n_train} snippets: fewer than the global batch "
                         f"({cfg.optim.batch_size}); lower optim.batch_size or add data")
    sampler = EpochSampler(n_train, world, process_rank, rt.seed)
    from ..data.snippets import collate_snippets  # drives of several dates: ground truth of several sizes

    loader_kw = dict(num_workers=rt.num_workers, pin_memory=device.type == "cuda",
                     persistent_workers=rt.num_workers > 0, worker_init_fn=ignore_sigint, collate_fn=collate_snippets)
    train_loader = DataLoader(EpochIndexed(train_dataset), batch_size=local_batch, sampler=sampler,
                              drop_last=True, **loader_kw)
    val_loader = None
    if val_dataset is not None and is_main:
        n_val_workers = min(rt.num_workers, 2)  # persistent: their frame caches survive between validations
        val_loader = DataLoader(val_dataset, batch_size=max(1, local_batch), shuffle=False,
                                num_workers=n_val_workers, persistent_workers=n_val_workers > 0,
                                worker_init_fn=ignore_sigint, collate_fn=collate_snippets)
    holdout_loader = None
    if holdout_dataset is not None:
        holdout_loader = DataLoader(holdout_dataset, batch_size=max(1, local_batch), shuffle=False,
                                    collate_fn=collate_snippets)
    return Loaders(train_loader, sampler, val_loader, holdout_loader, train_dataset, val_dataset, local_batch,
                   steps_per_epoch)
