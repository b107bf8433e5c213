"""Image helpers shared by the data pipeline, evaluation and prediction: one resizing rule.

Training snippets, evaluation frames and ``vdepth predict`` inputs all go through
:func:`resize_image`, so the network sees a frame resized the same way wherever it comes from
(``cv2.INTER_AREA`` when shrinking, for which :func:`vdepth.geometry.scale_intrinsics` is exact).
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["resize_image"]


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``H x W x C`` image (uint8 or float) resized to ``height x width``: area interpolation when
    shrinking, bilinear otherwise; the input itself when the size is already right."""
    if image.shape[:2] == (height, width):
        return image
    shrink = height <= image.shape[0] and width <= image.shape[1]
    return cv2.resize(image, (int(width), int(height)), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
