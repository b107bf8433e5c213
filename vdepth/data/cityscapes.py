"""Cityscapes reader: training snippets of the stereo video sequences, for the paper's pretraining on
Cityscapes before KITTI (sec. IV-A; ``configs/cityscapes_pretrain.toml``, then ``model.init_checkpoint``).

Cityscapes (Cordts et al., CVPR 2016) cannot be redistributed; a user who has downloaded
``leftImg8bit_sequence_trainvaltest.zip``, ``rightImg8bit_sequence_trainvaltest.zip`` and
``camera_trainvaltest.zip`` unpacks them under one root::

    ROOT/leftImg8bit_sequence/<split>/<city>/<city>_<seq>_<frame>_leftImg8bit.png    left camera, 2048 x 1024
    ROOT/rightImg8bit_sequence/<split>/<city>/<city>_<seq>_<frame>_rightImg8bit.png  right camera (rectified)
    ROOT/camera/<split>/<city>/<city>_<seq>_<frame>_camera.json                      one per sequence

``<seq>`` and ``<frame>`` are 6 digits; a sequence is 30 consecutive frames around an annotated one,
whose ``camera.json`` gives the rectified intrinsics (``intrinsic``: ``fx``, ``fy``, ``u0``, ``v0`` in
pixels of the full image) and the stereo baseline in metres (``extrinsic.baseline``, about 0.21 m).
The sequence takes the camera file named for one of its frames (the first such in name order).

:class:`CityscapesSnippets` is a :class:`~vdepth.data.snippets.SnippetDataset` over these sequences,
so its items are KITTI's: ``tgt``, ``srcs``, ``right``, ``K``, ``baseline``, ``focal`` (and
``srcs_right`` when the augmentation needs them), the same filters, cache and seeded augmentation.
What differs:

- *The bonnet.* The bottom of every Cityscapes frame shows the car's bonnet and the Mercedes star,
  which move with the camera and would teach "no motion" there. As SfMLearner does, only the top
  ``keep_fraction`` = 3/4 of the rows are kept: rows ``0 .. round(0.75 H0) - 1``, i.e. rows 0..767 of a
  1024-row frame (rows 768..1023 are cut), before the resize to the training size. A crop at the
  bottom leaves ``fx``, ``fy``, ``u0``, ``v0`` as they are; ``K`` is then scaled from the kept
  ``768 x 2048`` to ``height x width`` by :func:`vdepth.geometry.scale_intrinsics`.
- *Frame rate.* Cityscapes runs at 17 Hz against KITTI's 10 Hz; ``frame_step`` = 2 (SfMLearner's
  sampling gap) takes every other frame, so a snippet ``t-1, t, t+1`` is frames ``f-2, f, f+2``. Each
  sequence then counts as ``frame_step`` interleaved "drives" (``<city>_<seq>`` for even frames and
  ``<city>_<seq>+1`` for odd ones), each with consecutive ids ``frame // frame_step``.
- *No ground truth* (Cityscapes' disparity maps are for the annotated frames only): validation on the
  ``val`` split uses the photometric losses.
"""
from __future__ import annotations

import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import DataError
from .kitti import Drive, frame_id, read_image_uint8
from .snippets import SnippetDataset, SnippetError

__all__ = ["CityscapesCamera", "CityscapesSnippets", "read_camera_json", "cityscapes_datasets",
           "CITYSCAPES_KEEP_FRACTION", "CITYSCAPES_FRAME_STEP"]

CITYSCAPES_KEEP_FRACTION = 0.75  # SfMLearner: the top 3/4 of the rows; the bonnet below goes
CITYSCAPES_FRAME_STEP = 2        # SfMLearner's sample gap: 17 Hz -> about KITTI's 10 Hz
_LEFT, _RIGHT, _CAMERA = "leftImg8bit_sequence", "rightImg8bit_sequence", "camera"
_NAME_RE = re.compile(r"^(?P<city>.+)_(?P<seq>\d{6})_(?P<frame>\d{6})_leftImg8bit\.png$")


@dataclass
class CityscapesCamera:
    """A sequence's calibration in the form :class:`~vdepth.data.snippets.SnippetDataset` reads:
    ``K_02`` (3x3, pixels of the full frame), ``baseline_m``, ``image_size_hw`` (the kept rows x width,
    what is resized to the training size) and ``raw_size_hw`` (the frame as stored)."""

    K_02: np.ndarray
    baseline_m: float
    image_size_hw: tuple[int, int]
    raw_size_hw: tuple[int, int]
    camera_json: str = ""
    image_size_hw_03: tuple[int, int] | None = None  # both cameras share one size


def read_camera_json(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """``(K 3x3 float64, baseline in metres)`` of a Cityscapes ``camera.json``; ``ValueError`` naming the
    file and the field when one is missing or not a positive number (``u0``, ``v0``: not negative)."""
    path = Path(path)
    try:
        cam = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: Cityscapes camera file not found") from None
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: not a readable JSON camera file ({e})") from None
    values = {}
    for section, key in (("intrinsic", "fx"), ("intrinsic", "fy"), ("intrinsic", "u0"), ("intrinsic", "v0"),
                         ("extrinsic", "baseline")):
        v = cam.get(section, {}).get(key) if isinstance(cam, dict) and isinstance(cam.get(section), dict) else None
        positive = key not in ("u0", "v0")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 if positive else v >= 0):
            raise DataError(f"{path}: {section}.{key} is {v!r}, expected a {'positive' if positive else 'non-negative'} "
                             f"number ({'metres' if key == 'baseline' else 'pixels'})")
        values[key] = float(v)
    K = np.array([[values["fx"], 0.0, values["u0"]], [0.0, values["fy"], values["v0"]], [0.0, 0.0, 1.0]])
    return K, values["baseline"]


def _png_size_hw(path: str) -> tuple[int, int]:
    """Height and width from a PNG's IHDR chunk (the first 24 bytes), without decoding the image."""
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise SnippetError(f"{path}: not a PNG file (Cityscapes frames are PNGs)")
    width, height = struct.unpack(">II", head[16:24])
    return int(height), int(width)


class CityscapesSnippets(SnippetDataset):
    """Snippets of Cityscapes' stereo sequences of ``split`` (module docstring), items as KITTI's.

    ``cities``: city names to use (None: every city of the split). ``keep_fraction``: the top fraction
    of the rows kept (the bonnet below is cut). ``frame_step``: frames between a snippet's neighbours.
    The other arguments are :class:`~vdepth.data.snippets.SnippetDataset`'s. Missing right frames
    raise (or, with ``on_error="skip"``, drop their snippets) as for KITTI; a sequence without a
    camera file raises ``FileNotFoundError`` naming the file looked for.
    """

    def __init__(self, root, height: int, width: int, split: str = "train", cities: Iterable[str] | None = None,
                 keep_fraction: float = CITYSCAPES_KEEP_FRACTION, frame_step: int = CITYSCAPES_FRAME_STEP, **kwargs):
        if not 0.0 < float(keep_fraction) <= 1.0:
            raise DataError(f"keep_fraction: expected a fraction of the rows in (0, 1], got {keep_fraction}")
        if int(frame_step) < 1:
            raise DataError(f"frame_step: expected >= 1, got {frame_step}")
        if "drives" in kwargs:
            raise TypeError("CityscapesSnippets: select sequences with cities=, not drives=")
        self.split, self.keep_fraction, self.frame_step = str(split), float(keep_fraction), int(frame_step)
        self.cities = None if cities is None else [str(c) for c in cities]
        super().__init__(root, height, width, drives=None, **kwargs)

    # ------------------------------------------------------------------ the SnippetDataset hooks
    def _select_drives(self, names) -> list[Drive]:
        left_root = Path(self.root) / _LEFT / self.split
        if not left_root.is_dir():
            raise FileNotFoundError(f"{left_root}: Cityscapes {_LEFT}/{self.split} folder not found "
                                    f"(expected ROOT/{_LEFT}/<split>/<city>/<city>_<seq>_<frame>_leftImg8bit.png)")
        cities = sorted(p.name for p in left_root.iterdir() if p.is_dir())
        if self.cities is not None:
            unknown = [c for c in self.cities if c not in cities]
            if unknown:
                raise KeyError(f"{left_root}: cities not found: {unknown}; known: {cities}")
            cities = [c for c in cities if c in self.cities]
        drives = []
        for city in cities:
            frames: dict[str, list[int]] = {}
            for entry in os.scandir(left_root / city):
                m = _NAME_RE.match(entry.name)
                if m and m.group("city") == city:
                    frames.setdefault(m.group("seq"), []).append(int(m.group("frame")))
            right_dir = Path(self.root) / _RIGHT / self.split / city
            for seq in sorted(frames):
                for phase in range(self.frame_step):
                    numbers = sorted(f for f in frames[seq] if f % self.frame_step == phase)
                    if not numbers:
                        continue
                    name = f"{city}_{seq}" + (f"+{phase}" if phase else "")
                    ids = [frame_id(f // self.frame_step) for f in numbers]
                    right = [i for i, f in zip(ids, numbers)
                             if (right_dir / f"{city}_{seq}_{f:06d}_rightImg8bit.png").is_file()]
                    drives.append(Drive(date=f"{self.split}/{city}", name=name, path=str(left_root / city),
                                        frames=ids, ext_left=".png", has_right=bool(right), ext_right=".png",
                                        right_frames=right, drive_id=seq))
        if not drives:
            raise DataError(f"{left_root}: no Cityscapes frames (<city>_<seq>_<frame>_leftImg8bit.png) in "
                             f"{cities or 'any city folder'}")
        return drives

    def _frame_file(self, drive: Drive, fid: str, cam: int) -> str:
        city, seq = drive.date.split("/", 1)[1], drive.drive_id
        phase = int(drive.name.rsplit("+", 1)[1]) if "+" in drive.name else 0
        number = int(fid) * self.frame_step + phase
        side = {2: ("left", _LEFT), 3: ("right", _RIGHT)}[cam]
        return str(Path(self.root) / side[1] / self.split / city / f"{city}_{seq}_{number:06d}_{side[0]}Img8bit.png")

    def _image_path(self, drive: Drive, fid: str, cam: int) -> str:
        return self._frame_file(drive, fid, cam)

    def _read_calibs(self) -> dict[str, CityscapesCamera]:
        out, missing = {}, []
        for d in self.drives:
            city = d.date.split("/", 1)[1]
            cam_dir = Path(self.root) / _CAMERA / self.split / city
            files = sorted(cam_dir.glob(f"{city}_{d.drive_id}_*_camera.json")) if cam_dir.is_dir() else []
            if not files:
                missing.append(str(cam_dir / f"{city}_{d.drive_id}_<frame>_camera.json"))
                continue
            K, baseline = read_camera_json(files[0])
            raw_hw = _png_size_hw(self._frame_file(d, d.frames[0], 2))
            kept = (int(round(self.keep_fraction * raw_hw[0])), raw_hw[1])
            out[d.rel] = CityscapesCamera(K_02=K, baseline_m=baseline, image_size_hw=kept, raw_size_hw=raw_hw,
                                          camera_json=str(files[0]))
        if missing:
            raise FileNotFoundError(f"{len(missing)} Cityscapes sequences have no camera file (camera_trainvaltest.zip):"
                                    "\n  " + "\n  ".join(sorted(set(missing))))
        return out

    def _calib(self, drive: Drive) -> CityscapesCamera:
        return self.calibs[drive.rel]

    def _read_raw(self, path: str, drive: Drive, cam: int) -> np.ndarray:
        """The frame as stored, checked against the sequence's size, with the bonnet rows cut."""
        try:
            raw = read_image_uint8(path)
        except (FileNotFoundError, ValueError) as e:
            raise SnippetError(str(e)) from None
        cal = self._calib(drive)
        if raw.shape[:2] != cal.raw_size_hw:
            raise SnippetError(f"{path}: image is {raw.shape[1]}x{raw.shape[0]} but the sequence's first left frame "
                               f"is {cal.raw_size_hw[1]}x{cal.raw_size_hw[0]}")
        return raw[: cal.image_size_hw[0]]


_KITTI_ONLY = ("train_split", "val_split", "static_frames", "holdout_frames", "val_gt_only")


def cityscapes_datasets(root, data, *, augment=None, stereo_hints: bool = False, hint_upsample: int = 1,
                        hint_resolution: str = "training", seed: int = 0):
    """``(train, val)`` Cityscapes snippets for a ``vdepth.train.DataConfig`` ``data`` (``data.dataset =
    "cityscapes"``): the ``train`` split (``data.train_drives``: its cities, [] = all) with ``augment``,
    and the ``val`` split (``data.val_drives``: its cities) when ``ROOT/leftImg8bit_sequence/val`` exists,
    else None (``data.val_fraction`` is not used). KITTI's split files, static-frame lists, hold-out and
    ground-truth options raise ``ValueError`` naming the field."""
    set_fields = [f"data.{k}" for k in _KITTI_ONLY if getattr(data, k)]
    if set_fields:
        raise DataError(f"data.dataset = 'cityscapes': {', '.join(set_fields)} apply to KITTI only")
    common = dict(height=data.height, width=data.width, snippet_length=data.snippet_length, cache=data.cache,
                  on_error=data.on_error)
    train = CityscapesSnippets(root, split="train", cities=data.train_drives or None, min_motion=data.min_motion,
                               train_fraction=data.train_fraction, seed=seed, augment=augment,
                               stereo_hints=stereo_hints, hint_upsample=hint_upsample, hint_resolution=hint_resolution,
                               frame_strides=data.frame_strides,
                               **common)
    val = None
    if (Path(root) / _LEFT / "val").is_dir():
        val = CityscapesSnippets(root, split="val", cities=data.val_drives or None, seed=seed, augment=None, **common)
    return train, val
