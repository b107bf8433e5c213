"""One KITTI-layout root made of several (``data.synthetic_mix``: the KITTI drives and the synthetic
world side by side, not in the paper): a folder holding a symbolic link to every date folder of each
root, so that :func:`vdepth.data.kitti.find_drives` and everything that reads drives see one root,
each drive with its own date's calibration. Nothing is copied; the roots are only read."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..errors import DataError
from .kitti import is_date_folder

__all__ = ["link_roots"]


def link_roots(out: str | os.PathLike, roots: list[str | os.PathLike]) -> str:
    """Make (or keep, when it already links the same folders) ``out`` holding one link per date folder
    of each of ``roots``; return its path. A date found in two roots is a :class:`DataError` (their
    drives and calibrations would be ambiguous). Written in a temporary folder, then renamed."""
    out = Path(out)
    wanted: dict[str, Path] = {}
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            raise DataError(f"{root}: not a folder; expected a KITTI-layout root (DATE/DATE_drive_XXXX_sync)")
        for entry in sorted(root.iterdir()):
            if not is_date_folder(entry):
                continue
            if entry.name in wanted:
                raise DataError(f"{out}: date folder {entry.name} is in {wanted[entry.name]} and in {entry}; "
                                f"expected each date in one root only")
            wanted[entry.name] = entry.resolve()
    if not wanted:
        raise DataError(f"{[str(r) for r in roots]}: no date folder (YYYY_MM_DD) to link into {out}")
    if out.is_dir() and {p.name: p.resolve() for p in out.iterdir()} == wanted:
        return str(out)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, target in wanted.items():
        os.symlink(target, tmp / name, target_is_directory=True)
    if out.exists():
        shutil.rmtree(out)  # a folder of links: rmtree removes the links, never what they point to
    os.replace(tmp, out)
    return str(out)
