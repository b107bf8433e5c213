"""Rendering in memory: one camera at one frame (:func:`render_view`), or a whole drive
(:func:`render_sequence`).

A view is the ray cast (``raycast``) and shaded (``shading``) image, the exact depth (z along the
optical axis of the camera that sees it) and the mask of pixels showing an independently moving
car, all at the pixel centres. With these, eq. 1-7 can be checked against truth
(tests/test_synthetic.py: the stereo warp of eq. 2 and the temporal warp of eq. 4-7 reproduce the
images at non-occluded pixels).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from .raycast import cast_rays
from .scene import DriveScene, build_drive, intrinsics_for_size
from .shading import shade


@dataclass
class RenderedView:
    """One camera at one frame: ``image`` H x W x 3 float32 RGB in [0, 1], ``depth`` H x W float32
    metres (z along the optical axis), ``moving_mask`` H x W bool (pixel shows a moving car)."""

    image: np.ndarray
    depth: np.ndarray
    moving_mask: np.ndarray


def render_view(scene: DriveScene, frame: int, cam: int, height: int, width: int, blur_px: float = 1.5) -> RenderedView:
    """Ray-cast camera ``cam`` (2 left, 3 right) of ``scene`` at ``frame``, at ``height x width``.

    ``blur_px`` is the width, in pixels, of the box filter each pixel integrates the textures over
    (1 = an ideal pixel; the default 1.5 also stands for optics and demosaicing, and keeps bilinear
    warps accurate). Depth and masks are those of the ray through each pixel centre.
    """
    K = intrinsics_for_size(height, width)
    T = scene.T_world_cam(frame, cam)
    R_wc, o = T[:3, :3], T[:3, 3]
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    dirs_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = dirs_cam @ R_wc.T  # world directions whose camera z component is 1: ray parameter = depth
    boxes = scene.boxes_at(frame)
    hits = cast_rays(scene, boxes, o, d, R_wc, K)
    image = shade(scene, boxes, hits, o, d, R_wc, K, blur_px)
    n_boxes = len(boxes)
    in_box = (hits.prim >= 0) & (hits.prim < n_boxes)
    moving = np.zeros((height, width), bool)
    moving[in_box] = boxes.moving[hits.prim[in_box]]
    return RenderedView(image.astype(np.float32), hits.t.astype(np.float32), moving)


@dataclass
class SyntheticSequence:
    """A drive rendered in memory. Arrays are stacked over frames (index 0 = frame 0).

    ``image_02``/``image_03``: N x H x W x 3 float32 in [0, 1]; ``depth_02``/``depth_03``:
    N x H x W float32 metres; ``mask_02``/``mask_03``: N x H x W bool (moving cars);
    ``T_world_cam02``: N x 4 x 4 float64; ``K``: 3 x 3 float64 at H x W; ``baseline_m``.
    """

    image_02: np.ndarray
    image_03: np.ndarray
    depth_02: np.ndarray
    depth_03: np.ndarray
    mask_02: np.ndarray
    mask_03: np.ndarray
    T_world_cam02: np.ndarray
    K: np.ndarray
    baseline_m: float
    scene: DriveScene = field(repr=False)

    @property
    def T_world_cam03(self) -> np.ndarray:
        return self.T_world_cam02 @ self.scene.T_cam02_cam03

    def T_src_tgt(self, src: int, tgt: int, cam: int = 2) -> np.ndarray:
        """``4 x 4`` motion mapping target-camera points into the source camera (eq. 5)."""
        T = self.T_world_cam02 if cam == 2 else self.T_world_cam03
        return np.linalg.inv(T[src]) @ T[tgt]


def render_sequence(n_frames: int = 10, height: int = 128, width: int = 416, seed: int = 0, drive_index: int = 0,
                    n_moving: int = 3, frames: Iterable[int] | None = None, blur_px: float = 1.5) -> SyntheticSequence:
    """Render a drive into memory (nothing is written): both cameras, depth, masks, poses.

    ``frames`` picks a subset of ``range(n_frames)`` (default all); the world is that of
    ``build_drive(seed, drive_index, n_frames, n_moving)``, the same as :func:`make_world` writes.
    """
    scene = build_drive(seed, drive_index, n_frames, n_moving)
    frames = list(range(n_frames)) if frames is None else [int(f) for f in frames]
    n = len(frames)
    arrays = {}
    for cam in (2, 3):  # preallocated: the peak stays the output plus one frame
        arrays[f"image_0{cam}"] = np.zeros((n, height, width, 3), np.float32)
        arrays[f"depth_0{cam}"] = np.zeros((n, height, width), np.float32)
        arrays[f"mask_0{cam}"] = np.zeros((n, height, width), bool)
    for k, f in enumerate(frames):
        for cam in (2, 3):
            view = render_view(scene, f, cam, height, width, blur_px)
            arrays[f"image_0{cam}"][k] = view.image
            arrays[f"depth_0{cam}"][k] = view.depth
            arrays[f"mask_0{cam}"][k] = view.moving_mask
    return SyntheticSequence(**arrays, T_world_cam02=scene.T_world_cam02[frames], K=intrinsics_for_size(height, width),
                             baseline_m=scene.baseline_m, scene=scene)
