"""Image helpers shared by the data pipeline, evaluation and prediction: one resizing rule.

Training snippets, evaluation frames and ``vdepth predict`` inputs all go through
:func:`resize_image`, so the network sees a frame resized the same way wherever it comes from
(``cv2.INTER_AREA`` when shrinking, for which :func:`vdepth.geometry.scale_intrinsics` is exact).
:func:`truncation_problem` is the check every image reader runs before decoding: OpenCV decodes a
truncated JPEG or PNG without an error, filling the missing part with grey.
"""
from __future__ import annotations

import os

import cv2
import numpy as np

__all__ = ["resize_image", "shift_down", "truncation_problem"]

_TAIL_BYTES = 1 << 16  # how much of a file's end truncation_problem reads
_PNG_IEND = b"IEND\xaeB`\x82"  # the IEND chunk's type and CRC: the last 8 bytes of every complete PNG


def truncation_problem(path: str | os.PathLike) -> str:
    """Why the JPEG or PNG at ``path`` is incomplete (or the file empty), or "" (other formats, and
    complete files, pass).

    The format is told by the first bytes, not the name. A JPEG must end with its end-of-image
    marker ``FF D9``; zero bytes after it are allowed (padding some writers add), anything else after
    it (a trailer such as an MPF second image) is not, so such files are reported too. A PNG must end
    with its ``IEND`` chunk (zero padding allowed likewise). Reads the first 8 bytes and at most the
    last 64 KiB of the file.
    """
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size == 0:
            return "empty file (0 bytes)"
        f.seek(max(0, size - _TAIL_BYTES))
        tail = f.read().rstrip(b"\x00")
    if head[:3] == b"\xff\xd8\xff" and not tail.endswith(b"\xff\xd9"):
        return "truncated JPEG (no end-of-image marker FF D9 at its end)"
    if head == b"\x89PNG\r\n\x1a\n" and not tail.endswith(_PNG_IEND):
        return "truncated PNG (no IEND chunk at its end)"
    return ""


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``H x W x C`` image (uint8 or float) resized to ``height x width``: area interpolation when
    shrinking, bilinear otherwise; the input itself when the size is already right."""
    if image.shape[:2] == (height, width):
        return image
    shrink = height <= image.shape[0] and width <= image.shape[1]
    return cv2.resize(image, (int(width), int(height)), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def shift_down(a: np.ndarray, rows: int, repeat_edge: bool) -> np.ndarray:
    """``a`` (``H x W [x C]``) moved ``rows`` rows down (up when negative); the uncovered rows repeat
    the edge row (``repeat_edge``: an image) or are 0 (ground truth: no point there)."""
    out = np.empty_like(a)
    if rows == 0:
        out[:] = a
    elif rows > 0:
        out[rows:] = a[:-rows]
        out[:rows] = a[:1] if repeat_edge else 0
    else:
        out[:rows] = a[-rows:]
        out[rows:] = a[-1:] if repeat_edge else 0
    return out
