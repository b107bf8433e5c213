"""Training snippets (sec. IV-A): left frames ``t-1, t, t+1``, the right frame ``t``, scaled intrinsics.

The target is the middle left frame; its sources are the other left frames of the snippet (in
time order) and, for the stereo terms of eq. 2-3, the right frame at ``t``. Intrinsics are those of
``P_rect_02`` scaled to the training resolution with :func:`vdepth.geometry.scale_intrinsics`
(images are resized with ``cv2.INTER_AREA``, for which that scaling is exact).

Static frames are removed either by a list file (the ``static_frames.txt`` format,
``DATE DATE_drive_ID_sync FRAME`` per line; a snippet goes when its target is listed) or by a measured
motion threshold (:func:`snippet_motion`: the median optical-flow magnitude between target and
sources, in pixels of the training resolution). ``train_fraction`` keeps a fixed, seeded fraction
of the snippets (the paper's "3/5 of the data" experiment). Taught in ``00_data_tour``.
"""
from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..geometry import scale_intrinsics
from ..image import resize_image  # re-exported: vdepth.data.snippets.resize_image
from ..errors import DataError
from .augment import Augment
from .hints import HINT_RESOLUTIONS, add_stereo_hint, hints_at_original_resolution
from .kitti import (Drive, KittiCalib, camera_path, drive_camera, find_drives, frame_id, get_drive, load_gt_depth,
                    read_calib, read_image_uint8)

__all__ = ["SnippetDataset", "SnippetError", "read_static_frames", "snippet_motion", "flow_magnitude",
           "resize_image", "snippets_of_drive", "collate_snippets", "GT_KEYS"]

GT_KEYS = ("gt_depth", "gt_depth_right")  #: items' ground truth, each at its drive's own image size


class SnippetError(DataError):
    """A snippet cannot be built: missing right frame, unreadable image, cameras of different sizes."""


def read_static_frames(path: str | os.PathLike) -> set[tuple[str, str]]:
    """``{(drive name, 10-digit frame id)}`` from a ``DATE DATE_drive_ID_sync FRAME`` list file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: static-frames file not found")
    out = set()
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 3 or not parts[2].isdigit():
                raise DataError(f"{path}, line {lineno}: malformed entry {line.strip()!r}, "
                                 f"expected 'DATE DATE_drive_ID_sync FRAME'")
            out.add((parts[1].strip("/").split("/")[-1], frame_id(parts[2])))
    return out


def flow_magnitude(img_a: np.ndarray, img_b: np.ndarray) -> float:
    """Median optical-flow magnitude (pixels) from ``img_a`` to ``img_b`` (H x W x 3 uint8 RGB), Farneback."""
    ga = cv2.cvtColor(img_a, cv2.COLOR_RGB2GRAY)
    gb = cv2.cvtColor(img_b, cv2.COLOR_RGB2GRAY)
    flow = cv2.calcOpticalFlowFarneback(ga, gb, None, 0.5, 3, 15, 3, 5, 1.2, 0)
    return float(np.median(np.linalg.norm(flow, axis=-1)))


def snippet_motion(tgt: np.ndarray, srcs: Sequence[np.ndarray]) -> float:
    """Measured motion of a snippet: mean over sources of the median flow magnitude from the target, px."""
    return float(np.mean([flow_magnitude(tgt, s) for s in srcs]))


def snippets_of_drive(drive: Drive, snippet_length: int, frame_step: int = 1) -> list[list[str]]:
    """Every run of ``snippet_length`` frame ids of ``drive``, ``frame_step`` frames apart (1: consecutive;
    2: ``t-2, t, t+2``, twice the motion between target and sources), target in the middle."""
    if int(frame_step) < 1:
        raise DataError(f"frame_step: expected a positive number of frames, got {frame_step}")
    half = snippet_length // 2
    have = set(drive.frames)
    out = []
    for f in drive.frames:
        t = int(f)
        ids = ([frame_id(t + o * frame_step) for o in range(-half, half + 1)]
               if t - half * frame_step >= 0 else None)
        if ids and all(i in have for i in ids):
            out.append(ids)
    return out


def _to_chw(img: np.ndarray) -> np.ndarray:
    """H x W x 3 uint8 -> 3 x H x W float32 in [0, 1] (numpy: torch ops on small tensors are slower here)."""
    out = np.empty((3, *img.shape[:2]), dtype=np.float32)
    np.multiply(img.transpose(2, 0, 1), np.float32(1.0 / 255.0), out=out, casting="unsafe")
    return out


def _to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(_to_chw(img))


def _stack_tensor(imgs: Sequence[np.ndarray]) -> torch.Tensor:
    return torch.from_numpy(np.stack([_to_chw(i) for i in imgs]))


class SnippetDataset(Dataset):
    """Snippets of KITTI-layout drives under ``root`` at ``height x width`` (see the module docstring).

    ``drives``: names (``DATE_drive_ID_sync``) or None for every drive with a right camera.
    ``augment``: an :class:`~vdepth.data.augment.Augment` applied with a generator seeded by
    ``(seed, epoch, index)`` (see :meth:`set_epoch`), so items are reproducible whatever the number
    of DataLoader workers. ``cache``: keep decoded, resized frames (uint8) in memory.
    ``on_error="raise"`` raises :class:`SnippetError` naming the file (missing right frames at
    construction, all at once; unreadable or mis-sized images when first read); ``"skip"`` checks
    every frame at construction, drops the bad snippets, and counts them in :attr:`skipped`.
    ``stereo_hints``: add SGBM's disparity of the (augmented) pair as ``hint_disp``, and ``hint_exact``
    (``vdepth.data.hints``); ``hint_resolution="original"``: matched on the pair as stored, once per frame
    (kept with ``cache``), and carried through the augmentation. ``with_gt=False``: items carry no ground
    truth even where a drive has it (training never reads it; projecting the scans took 11 of an item's 14 ms on drive 0009, ``bench/augment.py``).
    ``frame_strides``: the frame steps of the snippets (``(1, 2)``: every snippet of consecutive frames and
    every one of frames two apart, so the pose network sees more than one speed per drive).

    Items: ``tgt`` 3xHxW, ``srcs`` (N-1)x3xHxW (time order), ``right`` 3xHxW, ``K`` 3x3 at HxW,
    ``baseline`` (m) and ``focal`` (px) scalars, and ``gt_depth`` 1xH0xW0 at the original
    resolution (0 = none) when a drive of the dataset has ground truth and ``with_gt``.
    """

    def __init__(self, root, height: int, width: int, drives: Iterable[str] | None = None, snippet_length: int = 3,
                 static_frames=None, min_motion: float | None = None, train_fraction: float = 1.0, seed: int = 0,
                 augment: Augment | None = None, cache: bool = True, on_error: str = "raise",
                 stereo_hints: bool = False, with_gt: bool = True, frame_strides: Sequence[int] = (1,),
                 hint_upsample: int = 1, hint_resolution: str = "training"):
        if on_error not in ("raise", "skip"):
            raise DataError(f"on_error: expected 'raise' or 'skip', got {on_error!r}")
        if snippet_length < 3 or snippet_length % 2 == 0:
            raise DataError(f"snippet_length: expected an odd number >= 3 (target in the middle), got {snippet_length}")
        if not 0.0 < float(train_fraction) <= 1.0:
            raise DataError(f"train_fraction: expected a fraction in (0, 1], got {train_fraction}")
        if int(height) <= 0 or int(width) <= 0:
            raise DataError(f"height, width: expected positive sizes, got {height} x {width}")
        frame_strides = tuple(int(k) for k in frame_strides)
        if not frame_strides or min(frame_strides) < 1 or len(set(frame_strides)) != len(frame_strides):
            raise DataError(f"frame_strides: expected distinct positive frame steps, got {list(frame_strides)}")
        self.frame_strides = frame_strides
        self.root = str(root)
        self.height, self.width = int(height), int(width)
        self.snippet_length = snippet_length
        self.augment = augment
        self.stereo_hints = bool(stereo_hints)
        self.hint_upsample = hint_upsample  # checked by vdepth.data.hints.stereo_hint (and data.hint_upsample by the config)
        if hint_resolution not in HINT_RESOLUTIONS:
            raise DataError(f"hint_resolution: expected one of {HINT_RESOLUTIONS}, got {hint_resolution!r}")
        if hint_resolution == "original" and hint_upsample != 1:
            raise DataError(f"hint_upsample: {hint_upsample} upsamples the training pair; hint_resolution='original' "
                            f"matches the pair as stored (expected hint_upsample 1)")
        self.hint_resolution = hint_resolution
        self._hints: dict[tuple[str, str], tuple] = {}
        self.cache = cache
        self.on_error = on_error
        self.seed = int(seed)
        self.epoch = 0
        self._frames: dict[str, np.ndarray] = {}
        self.skipped: list[tuple[str, str]] = []
        self.stats: dict[str, int] = {}
        self._need_right_srcs = bool(augment is not None and augment.needs_right_sources)

        self.drives = self._select_drives(drives)
        self.calibs: dict[str, KittiCalib] = self._read_calibs()
        self.has_gt = bool(with_gt) and any(d.has_gt for d in self.drives)

        snippets = [(di, ids) for k in frame_strides for di, d in enumerate(self.drives)
                    for ids in snippets_of_drive(d, snippet_length, k)]
        self.stats["candidates"] = len(snippets)
        if static_frames is not None:
            static = read_static_frames(static_frames)
            keep = [(di, ids) for di, ids in snippets if (self.drives[di].name, ids[len(ids) // 2]) not in static]
            self.stats["static_removed"] = len(snippets) - len(keep)
            snippets = keep
        snippets = self._check_files(snippets)
        if on_error == "skip":
            snippets = self._check_images(snippets)
        if min_motion is not None:
            keep = []
            for di, ids in snippets:
                if self._motion_of(di, ids) >= float(min_motion):
                    keep.append((di, ids))
            self.stats["low_motion_removed"] = len(snippets) - len(keep)
            snippets = keep
        if train_fraction < 1.0 and snippets:
            n_keep = max(1, int(round(train_fraction * len(snippets))))
            rng = np.random.default_rng(self.seed)
            chosen = np.sort(rng.permutation(len(snippets))[:n_keep])
            self.stats["fraction_removed"] = len(snippets) - n_keep
            snippets = [snippets[i] for i in chosen]
        self.snippets = snippets
        self.stats["snippets"] = len(snippets)
        self.stats["skipped"] = len(self.skipped)
        if self.skipped:
            warnings.warn(self.report(), stacklevel=2)
        if not snippets:
            raise DataError(f"{self.root}: no snippets left ({self.report()})")

    # ---------------------------------------------------------------------------------- setup
    # A reader of another layout (vdepth.data.cityscapes) overrides _select_drives, _read_calibs, _calib,
    # _image_path and _read_raw; items, filters, caching and augmentation are shared.
    def _read_calibs(self) -> dict:
        """The calibration of every drive's date folder, by date."""
        return {d.date: read_calib(Path(self.root) / d.date) for d in self.drives}

    def _calib(self, drive: Drive) -> KittiCalib:
        return self.calibs[drive.date]

    def _image_path(self, drive: Drive, fid: str, cam: int) -> str:
        return camera_path(drive, fid, cam)

    def _select_drives(self, names) -> list[Drive]:
        all_drives = find_drives(self.root)
        if names is None:
            chosen = [d for d in all_drives if d.has_right]
            if not chosen:
                raise SnippetError(f"{self.root}: no drive has a right camera (image_03/data); "
                                   f"drives found: {[d.name for d in all_drives]}")
            return chosen
        if isinstance(names, str):
            names = [names]
        chosen, unknown = [], []
        for n in names:
            try:
                chosen.append(get_drive(all_drives, n))
            except KeyError:
                unknown.append(n)
        if unknown:
            raise KeyError(f"{self.root}: drives not found: {unknown}; known: {[d.name for d in all_drives]}")
        no_right = [d.path for d in chosen if not d.has_right]
        if no_right and self.on_error == "raise":
            raise SnippetError("drives without a right camera (image_03/data missing or empty; pass "
                               "on_error='skip' to drop their snippets):\n  " + "\n  ".join(no_right))
        return chosen

    def _describe(self, di: int, ids: Sequence[str]) -> str:
        return f"{self.drives[di].rel} frames {ids[0]}..{ids[-1]}"

    def _needed_right(self, ids: Sequence[str]) -> list[str]:
        return list(ids) if self._need_right_srcs else [ids[len(ids) // 2]]

    def _check_files(self, snippets):
        """Right frames must exist: all missing ones raised at once, or the snippets skipped."""
        keep, missing = [], []
        for di, ids in snippets:
            d = self.drives[di]
            have = set(d.right_frames)
            lacking = [self._image_path(d, i, 3) for i in self._needed_right(ids) if i not in have]
            if lacking:
                missing.extend(p for p in lacking if p not in missing)
                self.skipped.append((self._describe(di, ids), f"missing right frame {lacking[0]}"))
            else:
                keep.append((di, ids))
        if missing and self.on_error == "raise":
            self.skipped.clear()
            raise SnippetError(f"{len(missing)} right-camera frames are missing (pass on_error='skip' to drop "
                               f"those snippets):\n  " + "\n  ".join(sorted(missing)))
        return keep

    def _check_images(self, snippets):
        keep = []
        for di, ids in snippets:
            try:
                self._load_snippet_frames(di, ids)
            except (SnippetError, OSError) as e:
                self.skipped.append((self._describe(di, ids), str(e)))
            else:
                keep.append((di, ids))
        return keep

    def report(self) -> str:
        """One line: how many snippets were kept, removed by each filter, and skipped (with the first reasons)."""
        parts = [f"{k}={v}" for k, v in self.stats.items()]
        text = f"SnippetDataset({self.root}): " + ", ".join(parts)
        if self.skipped:
            text += f"; skipped {len(self.skipped)} snippets, e.g. " + "; ".join(
                f"{s}: {r}" for s, r in self.skipped[:3])
        return text

    # ---------------------------------------------------------------------------------- frames
    def _expected_size(self, drive: Drive, cam: int) -> tuple[int, int]:
        calib = self._calib(drive)
        if cam == 3 and calib.image_size_hw_03:
            return calib.image_size_hw_03
        return calib.image_size_hw

    def _frame(self, drive: Drive, fid: str, cam: int) -> np.ndarray:
        path = self._image_path(drive, fid, cam)
        img = self._frames.get(path)
        if img is not None:
            return img
        img = resize_image(self._read_raw(path, drive, cam), self.height, self.width)
        if self.cache:
            self._frames[path] = img
        return img

    def _read_raw(self, path: str, drive: Drive, cam: int) -> np.ndarray:
        """The frame at ``path`` as stored (H0 x W0 x 3 uint8), checked against the calibration's size."""
        try:
            raw = read_image_uint8(path)
        except FileNotFoundError as e:
            raise SnippetError(str(e)) from None
        except ValueError as e:
            raise SnippetError(str(e)) from None
        want = self._expected_size(drive, cam)
        if raw.shape[:2] != want:
            key = "S_rect_03" if cam == 3 and self._calib(drive).image_size_hw_03 else "S_rect_02"
            raise SnippetError(f"{path}: image is {raw.shape[1]}x{raw.shape[0]} but {key} of "
                               f"{Path(self.root) / drive.date / 'calib_cam_to_cam.txt'} says "
                               f"{want[1]}x{want[0]} (cameras of different sizes?)")
        return raw

    def _load_snippet_frames(self, di: int, ids: Sequence[str]):
        d = self.drives[di]
        left = [self._frame(d, i, 2) for i in ids]
        mid = len(ids) // 2
        right_ids = self._needed_right(ids)
        right = {i: self._frame(d, i, 3) for i in right_ids}
        tgt_path, right_path = self._image_path(d, ids[mid], 2), self._image_path(d, ids[mid], 3)
        if self._expected_size(d, 2) != self._expected_size(d, 3):
            raise SnippetError(f"{right_path} and {tgt_path}: left and right cameras disagree in size "
                               f"({self._expected_size(d, 3)} vs {self._expected_size(d, 2)})")
        return left, right

    def _original_hints(self, drive: Drive, fid: str) -> tuple:
        """The left and (when a flip can happen) right camera's hints of frame ``fid``, matched on the pair as
        stored (:func:`vdepth.data.hints.hints_at_original_resolution`), kept when ``cache``."""
        key = (drive.rel, fid)
        hints = self._hints.get(key)
        if hints is None:
            left = self._read_raw(self._image_path(drive, fid, 2), drive, 2)
            right = self._read_raw(self._image_path(drive, fid, 3), drive, 3)
            hints = hints_at_original_resolution(left, right, self.height, self.width, with_right=self._need_right_srcs)
            if self.cache:
                self._hints[key] = hints
        return hints

    def _motion_of(self, di: int, ids: Sequence[str]) -> float:
        d = self.drives[di]
        frames = [self._frame(d, i, 2) for i in ids]
        mid = len(ids) // 2
        return snippet_motion(frames[mid], frames[:mid] + frames[mid + 1:])

    # ---------------------------------------------------------------------------------- items
    def __len__(self) -> int:
        return len(self.snippets)

    def unaugmented(self) -> "SnippetDataset":
        """The same snippets as the networks see them at test time: a shallow copy without augmentation
        or hints (ground truth as this dataset has it), sharing this one's frame cache."""
        view = copy.copy(self)
        view.augment, view.stereo_hints, view._need_right_srcs = None, False, False
        return view

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch`` (items stay reproducible for a fixed seed and epoch)."""
        self.epoch = int(epoch)

    def snippet_info(self, index: int) -> tuple[str, list[str]]:
        """``(drive_rel, frame ids)`` of snippet ``index``."""
        di, ids = self.snippets[index]
        return self.drives[di].rel, list(ids)

    def intrinsics(self, drive: Drive) -> torch.Tensor:
        """``K`` (3x3 float32) of camera 02 of ``drive`` scaled to the dataset's ``height x width``."""
        calib = self._calib(drive)
        H0, W0 = calib.image_size_hw
        K = torch.from_numpy(calib.K_02)
        return scale_intrinsics(K, self.width / W0, self.height / H0).float()

    def _gt(self, drive: Drive, fid: str, cam: int) -> torch.Tensor:
        calib = self._calib(drive)
        depth = load_gt_depth(drive, fid, calib, cam=cam)
        if depth is None:
            depth = np.zeros(self._expected_size(drive, cam), dtype=np.float32)
        return torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)).unsqueeze(0)

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"snippet index {index} out of range for {len(self)} snippets")
        di, ids = self.snippets[index]
        d = self.drives[di]
        left, right = self._load_snippet_frames(di, ids)
        mid = len(ids) // 2
        K = self.intrinsics(d)
        item = {
            "tgt": _to_tensor(left[mid]),
            "srcs": _stack_tensor([f for j, f in enumerate(left) if j != mid]),
            "right": _to_tensor(right[ids[mid]]),
            "K": K,
            "baseline": torch.tensor(self._calib(d).baseline_m, dtype=torch.float32),
            "focal": K[0, 0].clone(),
        }
        if self.has_gt:
            item["gt_depth"] = self._gt(d, ids[mid], 2)
        if self.stereo_hints and self.hint_resolution == "original":
            item["hint_disp"], hint_right = self._original_hints(d, ids[mid])
            if self.augment is not None and self._need_right_srcs:
                item["hint_disp_right"] = hint_right
        if self.augment is not None:
            if self._need_right_srcs:
                item["srcs_right"] = _stack_tensor([right[i] for j, i in enumerate(ids) if j != mid])
                if self.has_gt:
                    item["gt_depth_right"] = self._gt(d, ids[mid], 3)
            state = np.random.SeedSequence([self.seed, self.epoch, index % len(self)]).generate_state(2)
            g = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
            item = self.augment(item, g)
        if self.stereo_hints:
            item = add_stereo_hint(item, self.hint_upsample)
        return item


def collate_snippets(items: Sequence[dict]) -> dict:
    """A ``DataLoader`` ``collate_fn`` for snippets of drives whose images differ in size (dates).

    Every key is batched by torch's default collate, except the ground truth (:data:`GT_KEYS`), kept
    at each drive's own resolution: maps of different sizes are zero-padded (0 = no ground truth)
    at the bottom and right to the largest ``H0 x W0`` of the batch, and ``gt_hw`` (``B x 2`` long)
    holds each item's own size, so ``gt[i, :, :h, :w]`` is item i's map (the crop of sec. IV-B
    and the focal length at ``w`` must use that size, not the padded one).
    """
    from torch.utils.data import default_collate

    if not items:
        raise DataError("collate_snippets: no items")
    rest = default_collate([{k: v for k, v in it.items() if k not in GT_KEYS} for it in items])
    for key in GT_KEYS:
        if key not in items[0]:
            continue
        maps = [it[key] for it in items]
        H = max(int(m.shape[-2]) for m in maps)
        W = max(int(m.shape[-1]) for m in maps)
        out = maps[0].new_zeros((len(maps), *maps[0].shape[:-2], H, W))
        for i, m in enumerate(maps):
            out[i, ..., : m.shape[-2], : m.shape[-1]] = m
        rest[key] = out
        if key == "gt_depth":
            rest["gt_hw"] = torch.tensor([tuple(m.shape[-2:]) for m in maps], dtype=torch.long)
    return rest
