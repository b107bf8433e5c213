"""Split files (``DATE/DATE_drive_ID_sync FRAME SIDE`` per line, the monodepth2 / Eigen format),
KITTI's 10-digit frame ids and spans of frame numbers (a ``--frames FIRST-LAST`` option). A leaf of the
data layer: :mod:`.kitti` re-exports every name."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from ..atomic import atomic_write_text
from ..errors import DataError, InputError

__all__ = ["IMAGE_EXTENSIONS", "SplitEntry", "frame_id", "parse_frame_range", "frame_span_error", "read_split",
           "write_split", "check_split"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")

# A split entry: ("DATE/DATE_drive_ID_sync", 10-digit frame id, "l" or "r").
SplitEntry = tuple[str, str, str]


def frame_id(frame: str | int) -> str:
    """A frame number as KITTI's 10-digit id: ``473`` or ``'0000000473'`` -> ``'0000000473'``."""
    s = str(frame).strip()
    if not s.isdigit():
        raise DataError(f"frame id: expected a non-negative integer, got {frame!r}")
    return f"{int(s):010d}"


def parse_frame_range(text: str | None) -> tuple[int, int] | None:
    """``"92-107"`` -> ``(92, 107)`` (a ``--frames`` argument, inclusive); None -> None."""
    if text is None:
        return None
    parts = text.split("-")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts) or int(parts[0]) > int(parts[1]):
        raise InputError(f"--frames: expected FIRST-LAST frame numbers, FIRST <= LAST (e.g. 92-107), got {text!r}")
    return int(parts[0]), int(parts[1])


def frame_span_error(span: tuple[int, int], frames_by_drive: Mapping[str, Sequence[str | int]],
                     what: str = "frame") -> InputError:
    """The error for a ``--frames FIRST-LAST`` span that selects nothing: it names the span, what was looked
    for and, per drive, the frame numbers there are (``'2011_09_26_drive_0001_sync 0..107'``)."""
    first, last = span
    have = ", ".join(f"{name} {min(map(int, ids))}..{max(map(int, ids))}" if ids else f"{name} (none)"
                     for name, ids in frames_by_drive.items())
    return InputError(f"--frames {first}-{last}: no {what} numbered {first}-{last}; the selection has {have}")


def read_split(path: str | os.PathLike) -> list[SplitEntry]:
    """Entries ``(drive_rel, frame_id, side)`` of a split file; frame ids come back as 10 digits.

    ``side`` is ``'l'`` (camera 02) or ``'r'`` (camera 03). A malformed line raises ``ValueError``
    naming the file and the line.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found")
    entries = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 3 or parts[2] not in ("l", "r") or not parts[1].isdigit() or "/" not in parts[0]:
                raise DataError(f"{path}, line {lineno}: malformed entry {line.strip()!r}, "
                                 f"expected 'DATE/DATE_drive_ID_sync FRAME l|r'")
            entries.append((parts[0].strip("/"), frame_id(parts[1]), parts[2]))
    return entries


def write_split(path: str | os.PathLike, entries: Iterable[SplitEntry]) -> None:
    """Write entries in the split format (atomically), frame ids as 10 digits."""
    lines = []
    for drive_rel, frame, side in entries:
        if side not in ("l", "r"):
            raise DataError(f"split entry {drive_rel} {frame}: side must be 'l' or 'r', got {side!r}")
        lines.append(f"{drive_rel} {frame_id(frame)} {side}\n")
    atomic_write_text(path, "".join(lines))


def _existing_image(base_without_ext: str) -> str | None:
    for ext in IMAGE_EXTENSIONS:
        if os.path.isfile(base_without_ext + ext):
            return base_without_ext + ext
    return None


def check_split(root: str | os.PathLike, entries: Iterable[SplitEntry], require_gt: bool = False) -> list[str]:
    """Image path of every entry under ``root``; one ``FileNotFoundError`` listing every missing one.

    With ``require_gt`` each entry also needs a Velodyne scan or an exact depth file.
    """
    root = Path(root)
    found, missing = [], []
    for drive_rel, frame, side in entries:
        cam = 2 if side == "l" else 3
        fid = frame_id(frame)
        drive_dir = root / drive_rel
        base = str(drive_dir / f"image_0{cam}" / "data" / fid)
        img = _existing_image(base)
        if img is None:
            missing.append(base + ".png|.jpg")
        else:
            found.append(img)
        if require_gt:
            depth = drive_dir / f"depth_0{cam}" / "data" / f"{fid}.npy"
            scan = drive_dir / "velodyne_points" / "data" / f"{fid}.bin"
            if not depth.is_file() and not scan.is_file():
                missing.append(f"{scan} (or {depth})")
    if missing:
        raise FileNotFoundError(f"{len(missing)} split entries name missing files under {root}:\n  "
                                + "\n  ".join(missing))
    return found
