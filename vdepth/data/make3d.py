"""Make3D reader (Saxena, Sun, Ng, PAMI 2009): photographs and their laser depth, for the paper's
cross-dataset test (its Fig. 7, "Generalizing to Make3D dataset"; evaluated by :mod:`vdepth.make3d_eval`).

Layout read here (the dataset's own file names; the pairs may sit in one folder, or the photographs in
``Test134/`` and the depth in ``Gridlaserdata/`` as the test set is distributed -- any folders under
the root)::

    ROOT/.../img-<name>.jpg               the photograph, 1704 wide x 2272 high (portrait)
    ROOT/.../depth_sph_corr-<name>.mat    MATLAB 5 file, variable Position3DGrid: 55 x 305 x 4

``Position3DGrid[:, :, 3]`` is the laser depth in metres (capped at 80) on a 55-row x 305-column grid
that covers the whole photograph (row 0 at the top): resized straight to 2272 x 1704 it lines up with
the image. The ``.mat`` files are read by :func:`vdepth.data.mat5.read_mat5` (no scipy needed). Make3D
has no calibration and no stereo, so a depth network's output is compared after median scaling.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from .kitti import read_image_uint8
from .mat5 import read_mat5

__all__ = ["Make3DPair", "find_make3d_pairs", "read_make3d_depth", "read_make3d_image", "MAKE3D_DEPTH_CHANNEL"]

MAKE3D_DEPTH_CHANNEL = 3  # Position3DGrid[:, :, 3]: depth in metres (0-2 hold the 3-D point's other coordinates)
_IMG, _DEPTH = "img-", "depth_sph_corr-"


@dataclass(frozen=True)
class Make3DPair:
    """One photograph and its laser depth: ``name`` is the part after ``img-`` / ``depth_sph_corr-``."""

    name: str
    image_path: str
    depth_path: str


def _by_name(root: Path, prefix: str, suffixes: tuple[str, ...]) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for p in sorted(root.rglob(prefix + "*")):
        if p.is_file() and p.suffix.lower() in suffixes:
            name = p.name[len(prefix): -len(p.suffix)]
            if name in found:
                raise DataError(f"{root}: two files for Make3D image {name!r}: {found[name]} and {p}")
            found[name] = p
    return found


def find_make3d_pairs(root: str | os.PathLike) -> list[Make3DPair]:
    """Every ``img-<name>.jpg`` under ``root`` that has a ``depth_sph_corr-<name>.mat``, sorted by name.

    Raises ``FileNotFoundError`` when ``root`` is missing and ``ValueError`` when it holds no pair
    (naming the photographs and depth files that lack their partner).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: Make3D folder not found")
    images = _by_name(root, _IMG, (".jpg", ".jpeg", ".png"))
    depths = _by_name(root, _DEPTH, (".mat",))
    pairs = [Make3DPair(n, str(images[n]), str(depths[n])) for n in sorted(set(images) & set(depths))]
    if not pairs:
        raise DataError(f"{root}: no Make3D pair (img-<name>.jpg with depth_sph_corr-<name>.mat); found "
                         f"{len(images)} photographs without depth and {len(depths)} depth files without a photograph")
    return pairs


def read_make3d_depth(path: str | os.PathLike) -> np.ndarray:
    """The laser depth of a ``depth_sph_corr-*.mat`` file: ``55 x 305`` float32 metres, row 0 at the top."""
    grid = read_mat5(path, names="Position3DGrid")["Position3DGrid"]
    if grid.ndim != 3 or grid.shape[2] <= MAKE3D_DEPTH_CHANNEL:
        raise DataError(f"{path}: Position3DGrid has shape {grid.shape}, expected rows x cols x 4 "
                         f"(channel {MAKE3D_DEPTH_CHANNEL} = depth in metres)")
    return np.ascontiguousarray(grid[:, :, MAKE3D_DEPTH_CHANNEL], dtype=np.float32)


def read_make3d_image(path: str | os.PathLike) -> np.ndarray:
    """The photograph, ``H x W x 3`` uint8 RGB (2272 x 1704 for Make3D's)."""
    return read_image_uint8(path)
