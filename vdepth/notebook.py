"""One setup call for the notebooks: seeds, the short CI budget, where the data is, figure defaults.

Every notebook starts with ``nb = setup()`` instead of a block of switches::

    from vdepth.notebook import setup
    nb = setup()                 # seeds 0, finds VDEPTH_KITTI_ROOT, figures readable at 9 pt
    nb.fast, nb.kitti_root, nb.scratch

``fast`` is true when ``CI`` or ``VDEPTH_FAST`` is set: notebooks then run their short budget (nbval
runs them so in CI). The data folders come from ``VDEPTH_KITTI_ROOT``, ``VDEPTH_SPLITS_DIR`` and
``VDEPTH_MAKE3D_DIR`` (environment.md says where they go); ``scratch`` is a temporary folder removed
when the kernel exits.
"""
from __future__ import annotations

import atexit
import os
import random
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["NotebookSetup", "setup", "repo_root"]

MIN_FONT_PT = 9  # the smallest text a figure may have, in points


@dataclass(frozen=True)
class NotebookSetup:
    """What a notebook needs to know about where it runs (see :func:`setup`)."""

    fast: bool                 # CI / VDEPTH_FAST: the short budget
    seed: int                  # numpy, torch, random and OpenCV were seeded with it
    kitti_root: Path | None    # VDEPTH_KITTI_ROOT (a KITTI raw tree), None when unset and not needed
    splits_dir: Path | None    # VDEPTH_SPLITS_DIR (split lists), None when unset
    make3d_dir: Path | None    # VDEPTH_MAKE3D_DIR (Make3D pairs), None when unset
    repo: Path                 # the checkout: configs/ and runs/ live here
    scratch: Path              # a temporary folder, removed when the kernel exits

    def describe(self) -> str:
        """One line: the budget and which data folders are in use (by variable: a notebook's output shows no path)."""
        data = ", ".join(f"{k} from ${var}" for k, var, v in (("KITTI", "VDEPTH_KITTI_ROOT", self.kitti_root),
                                                               ("splits", "VDEPTH_SPLITS_DIR", self.splits_dir),
                                                               ("Make3D", "VDEPTH_MAKE3D_DIR", self.make3d_dir))
                         if v is not None)
        return f"{'short (CI) budget' if self.fast else 'full budget'}, seed {self.seed}; data: {data or 'none'}"

    def without_paths(self, text: str) -> str:
        """``text`` with this machine's data folders written as their variables (``$VDEPTH_KITTI_ROOT``, ...)
        and the checkout's path dropped, so that a notebook's stored output shows no local path."""
        for var, folder in (("VDEPTH_KITTI_ROOT", self.kitti_root), ("VDEPTH_SPLITS_DIR", self.splits_dir),
                            ("VDEPTH_MAKE3D_DIR", self.make3d_dir)):
            if folder is not None:
                text = text.replace(str(folder), f"${var}")
        return text.replace(f"{self.repo}/", "")


def repo_root() -> Path:
    """The checkout holding the ``vdepth`` package (``configs/``, ``runs/``)."""
    return Path(__file__).resolve().parent.parent


def _folder_from_env(name: str, needed: bool) -> Path | None:
    value = os.environ.get(name, "").strip()
    if not value:
        if needed:
            raise RuntimeError(f"{name} is not set: point it at the folder (environment.md says where the data goes)")
        return None
    path = Path(value).expanduser().resolve()
    if not path.is_dir():
        raise RuntimeError(f"{name}={value!r}: not a folder (environment.md says where the data goes)")
    return path


def setup(seed: int = 0, *, need_kitti: bool = True, dpi: int = 80, figure_format: str = "jpeg",
          threads: int | None = None, grad: bool = True) -> NotebookSetup:
    """Seed everything with ``seed``, set readable figure defaults, find the data; print one line.

    ``need_kitti``: raise (naming the variable) when ``VDEPTH_KITTI_ROOT`` is unset or not a folder.
    ``figure_format``: ``"jpeg"`` keeps photographs small in the committed notebook, ``"png"`` for line
    art. ``threads``: ``torch.set_num_threads`` (small tensors run faster on one thread of a shared
    CPU). ``grad=False`` switches autograd off for notebooks that only look at data.
    """
    import cv2
    import matplotlib.pyplot as plt

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    cv2.setRNGSeed(seed)
    if threads is not None:
        torch.set_num_threads(int(threads))
    torch.set_grad_enabled(grad)
    plt.rcParams.update({"figure.dpi": dpi, "figure.figsize": (12, 3.0), "font.size": MIN_FONT_PT,
                         "axes.titlesize": MIN_FONT_PT + 1, "axes.labelsize": MIN_FONT_PT,
                         "xtick.labelsize": MIN_FONT_PT, "ytick.labelsize": MIN_FONT_PT,
                         "legend.fontsize": MIN_FONT_PT})
    try:  # inside IPython: the inline backend's format
        from matplotlib_inline.backend_inline import set_matplotlib_formats

        set_matplotlib_formats(figure_format)
    except ImportError:
        pass
    scratch = Path(tempfile.mkdtemp(prefix="vdepth-nb-"))
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    nb = NotebookSetup(fast=bool(os.environ.get("CI") or os.environ.get("VDEPTH_FAST")), seed=int(seed),
                       kitti_root=_folder_from_env("VDEPTH_KITTI_ROOT", need_kitti),
                       splits_dir=_folder_from_env("VDEPTH_SPLITS_DIR", False),
                       make3d_dir=_folder_from_env("VDEPTH_MAKE3D_DIR", False),
                       repo=repo_root(), scratch=scratch)
    print(nb.describe())
    return nb
