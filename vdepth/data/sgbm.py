"""OpenCV's semi-global matching (SGBM) on a rectified stereo pair: disparity and depth (eq. 1).

A classical matcher searches the whole disparity range, where the photometric losses of eq. 2 only
see a pixel's neighbourhood. Two users: the stereo depth hints of training (:mod:`vdepth.data.hints`)
and the classical reference a trained network is scored against on frames without LiDAR
(:mod:`vdepth.stereo_reference`). Notebook ``01_stereo_geometry`` shows its output on KITTI.
"""
from __future__ import annotations

import numpy as np

__all__ = ["sgbm_disparity", "sgbm_depth"]


def _gray_uint8(image: np.ndarray, name: str) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"sgbm_disparity: {name} must be an H x W x 3 RGB image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def sgbm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int = 128, block_size: int = 5) -> np.ndarray:
    """Left-view disparity in pixels of a rectified pair (``H x W x 3`` RGB, uint8 or float in [0, 1]);
    0 where SGBM found no match. The left ``num_disparities`` columns, which the right camera cannot
    match over the whole search range, are set to 0 too."""
    import cv2

    if num_disparities <= 0 or num_disparities % 16:
        raise ValueError(f"sgbm_disparity: num_disparities must be a positive multiple of 16, got {num_disparities}")
    gl, gr = _gray_uint8(left, "left"), _gray_uint8(right, "right")
    if gl.shape != gr.shape:
        raise ValueError(f"sgbm_disparity: left {gl.shape} and right {gr.shape} differ in size")
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
                                    P1=8 * block_size ** 2, P2=32 * block_size ** 2, uniquenessRatio=10,
                                    speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = matcher.compute(gl, gr).astype(np.float32) / 16.0  # 4 fractional bits
    disp[disp < 1.0] = 0.0  # no match (negative) or beyond ~300 m at KITTI's rig
    disp[:, :num_disparities] = 0.0
    return disp


def sgbm_depth(left: np.ndarray, right: np.ndarray, focal_px: float, baseline_m: float,
               num_disparities: int = 128) -> np.ndarray:
    """Depth in metres (eq. 1, ``z = f b / d``) of :func:`sgbm_disparity`; 0 where it has no match."""
    disp = sgbm_disparity(left, right, num_disparities)
    return np.where(disp > 0, focal_px * baseline_m / np.maximum(disp, 1e-6), 0.0).astype(np.float32)
