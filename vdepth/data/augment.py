"""Training augmentation of sec. IV-A: stereo-aware horizontal flip and one colour draw per snippet.

Flip (probability 0.5): every image is mirrored and the two cameras swap roles, so the mirrored
right image becomes the new left (target) view and the mirrored left image the new right one; a
mirrored stereo pair is again a rectified pair with the same positive baseline. The temporal
sources follow the target's camera: the dataset supplies the right camera's neighbours as
``"srcs_right"`` for that purpose (and ``"gt_depth_right"`` when it has ground truth, ``"hint_disp_right"``
when it carries stereo hints matched before augmentation, ``vdepth.data.hints``). The
principal point is mirrored, ``cx' = W - 1 - cx`` (pixel centres at integers, ``vdepth.geometry``).

Colour (probability 0.5), as in monodepth [10]: ``I' = clip((I ** gamma) * brightness * c_k, 0, 1)``
with ``gamma ~ U[0.8, 1.2]``, ``brightness ~ U[0.5, 2.0]``, ``c_k ~ U[0.8, 1.2]`` per colour channel,
one draw shared by every frame of the snippet.

Zoom (probability ``zoom_prob``, 0 by default; not in the paper): a window of ``1/s`` of the width
and height, ``s ~ U[zoom]``, at a random place, cut from every frame of the snippet and from both
cameras and resized back to ``H x W``. The same window everywhere keeps the pair rectified and the
snippet a rigid scene; the intrinsics follow exactly (``f' = s f``, ``c' = (c - x0 + 0.5) s - 0.5``
per axis, with the integer window the resize really uses), so a depth ``z`` keeps its meaning while
objects look nearer and larger, and the horizon moves. It fights what one short drive teaches too
well: that depth is a function of the image row.

Occluder (probability ``occluder_prob``, 0 by default; not in the paper): a plate standing on the
road, pasted into both views with the disparity its contact row implies (``vdepth.data.occluder``),
after the flip and the zoom, a plain one (a van's side) with probability ``occluder_plain_prob``; the
item gains ``temporal_weight`` (0 on the plate) and ``occluder_disp`` (its disparity, 0 elsewhere)
whenever ``occluder_prob > 0``, so every item of a batch has them.

Pitch (probability ``pitch_prob``, 0 by default; not in the paper): every camera of the snippet turned about
its own x-axis by one angle ``theta ~ U[-pitch_max_deg, pitch_max_deg]``, after the occluders: each image
resampled through the homography ``K R K^-1`` of that rotation (exact for any depth; the rows it uncovers
repeat the border). The baseline lies on the axis of the turn, so the pair stays rectified with the same
baseline and ``K``; the snippet stays a rigid scene seen by turned cameras. The horizon moves by about
``f_y tan(theta)`` pixels with nothing zoomed, so the image row alone no longer says the depth. Depths
become the turned camera's (``z' = z / (R^T K^-1 p')_z``): ``gt_depth`` is resampled (nearest) and scaled so,
``hint_disp`` and ``occluder_disp`` by the inverse, ``temporal_weight`` resampled.

Every call consumes exactly seven uniform numbers from the generator (four more when
``zoom_prob > 0``, then eleven more per plate of ``occluders_max`` when ``occluder_prob > 0``, then two
more when ``pitch_prob > 0``), so a seed fixes the whole sequence of draws whatever the coins show.
Taught in ``00_data_tour``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import check_shape, pixel_grid, rot_x, scale_intrinsics
from ..warp import sample_pixels
from .occluder import N_OCCLUDER_DRAWS, OccluderParams, paste_occluders

__all__ = ["Augment", "AugmentParams", "zoom_window", "pitch_source_rays"]

_IMAGE_KEYS = ("tgt", "srcs", "right", "srcs_right")


@dataclass(frozen=True)
class AugmentParams:
    """One draw: whether to flip, whether to recolour, and the colour parameters."""

    flip: bool
    color: bool
    gamma: float
    brightness: float
    channel_gains: tuple[float, float, float]
    zoom: bool = False
    zoom_scale: float = 1.0            # s >= 1: the window is 1/s of the image in each direction
    zoom_x: float = 0.0                # window position in [0, 1] (left .. right of the free range)
    zoom_y: float = 0.0                # (top .. bottom)
    occluders: tuple[OccluderParams, ...] = ()  # the plates to paste (none this time: empty)
    pitch: bool = False
    pitch_deg: float = 0.0             # the cameras' turn about their x-axis, degrees


def _uniform(u: torch.Tensor, lo_hi: tuple[float, float]) -> float:
    lo, hi = lo_hi
    return float(lo + (hi - lo) * u)


def _check_range(name: str, r: tuple[float, float]) -> tuple[float, float]:
    lo, hi = (float(x) for x in r)
    if not (0 < lo <= hi):
        raise ValueError(f"Augment {name}: expected a range (lo, hi) with 0 < lo <= hi, got {r!r}")
    return lo, hi


# CPU tensors go through numpy: single-threaded numpy is far faster than torch's thread pool on
# small images when the cores are shared (measured 4 ms vs 140 ms per snippet on this 2-core box).
def _hflip(t: torch.Tensor) -> torch.Tensor:
    """Mirror the last (width) axis."""
    if t.device.type == "cpu":
        return torch.from_numpy(np.ascontiguousarray(t.numpy()[..., ::-1]))
    return t.flip(-1)


def _recolour(img: torch.Tensor, p: AugmentParams) -> torch.Tensor:
    """``clip(img ** gamma * brightness * gain_c, 0, 1)`` for a ``... x 3 x H x W`` image."""
    if img.device.type == "cpu":
        x = np.maximum(img.numpy(), 0.0)
        dt = x.dtype
        np.power(x, dt.type(p.gamma), out=x)
        x *= (np.asarray(p.channel_gains, dtype=dt) * dt.type(p.brightness)).reshape(3, 1, 1)
        np.clip(x, 0.0, 1.0, out=x)
        return torch.from_numpy(x)
    gains = torch.tensor(p.channel_gains, dtype=img.dtype, device=img.device).view(3, 1, 1)
    return (img.clamp(min=0.0) ** p.gamma * (p.brightness * gains)).clamp(0.0, 1.0)


class Augment:
    """Sec. IV-A augmentation; call it on a :class:`~vdepth.data.snippets.SnippetDataset` item.

    ``aug(item, generator)`` returns a new dict (the input is not modified) with the contract's keys
    ``tgt``, ``srcs``, ``right``, ``K``, ``baseline``, ``focal`` (+ ``gt_depth``); ``srcs_right`` and
    ``gt_depth_right`` are consumed. ``aug.draw(generator)`` and ``aug.apply(item, params)`` split
    the two steps, for tests and notebooks.
    """

    def __init__(self, flip_prob: float = 0.5, color_prob: float = 0.5, gamma=(0.8, 1.2),
                 brightness=(0.5, 2.0), color=(0.8, 1.2), zoom_prob: float = 0.0, zoom=(1.0, 1.3),
                 occluder_prob: float = 0.0, camera_height_m: float = 1.65, occluder_plain_prob: float = 0.0,
                 occluders_max: int = 1, pitch_prob: float = 0.0, pitch_max_deg: float = 3.0):
        for name, p in (("flip_prob", flip_prob), ("color_prob", color_prob), ("zoom_prob", zoom_prob),
                        ("occluder_prob", occluder_prob), ("occluder_plain_prob", occluder_plain_prob),
                        ("pitch_prob", pitch_prob)):
            if not 0.0 <= float(p) <= 1.0:
                raise ValueError(f"Augment {name}: expected a probability in [0, 1], got {p!r}")
        self.flip_prob = float(flip_prob)
        self.color_prob = float(color_prob)
        self.gamma = _check_range("gamma", gamma)
        self.brightness = _check_range("brightness", brightness)
        self.color = _check_range("color", color)
        self.zoom_prob = float(zoom_prob)
        self.zoom = _check_range("zoom", zoom)
        if self.zoom[0] < 1.0:
            raise ValueError(f"Augment zoom: expected scales >= 1 (a window inside the image), got {zoom!r}")
        self.occluder_prob = float(occluder_prob)
        self.occluder_plain_prob = float(occluder_plain_prob)
        if int(occluders_max) < 1:
            raise ValueError(f"Augment occluders_max: expected at least 1 plate, got {occluders_max!r}")
        self.occluders_max = int(occluders_max)
        if not float(camera_height_m) > 0:
            raise ValueError(f"Augment camera_height_m: expected metres > 0, got {camera_height_m!r}")
        self.camera_height_m = float(camera_height_m)
        if not 0.0 <= float(pitch_max_deg) < 30.0:
            raise ValueError(f"Augment pitch_max_deg: expected degrees in [0, 30), got {pitch_max_deg!r}")
        self.pitch_prob, self.pitch_max_deg = float(pitch_prob), float(pitch_max_deg)

    @property
    def needs_right_sources(self) -> bool:
        """True when a flip can happen, i.e. the dataset must load the right camera's neighbours."""
        return self.flip_prob > 0

    def __repr__(self) -> str:
        return (f"Augment(flip_prob={self.flip_prob}, color_prob={self.color_prob}, gamma={self.gamma}, "
                f"brightness={self.brightness}, color={self.color}, zoom_prob={self.zoom_prob}, zoom={self.zoom}, "
                f"occluder_prob={self.occluder_prob}, camera_height_m={self.camera_height_m}, "
                f"occluder_plain_prob={self.occluder_plain_prob}, occluders_max={self.occluders_max}, "
                f"pitch_prob={self.pitch_prob}, pitch_max_deg={self.pitch_max_deg})")

    def draw(self, generator: torch.Generator | None = None) -> AugmentParams:
        """Draw one set of parameters: seven uniforms, in the order flip, colour, gamma, brightness, r, g,
        b, then four more (zoom, scale, x, y) when ``zoom_prob > 0``, then eleven per plate of
        ``occluders_max`` (a coin and :class:`~vdepth.data.occluder.OccluderParams`) when
        ``occluder_prob > 0``, then two (a coin and the angle) when ``pitch_prob > 0``."""
        n_zoom = 4 if self.zoom_prob > 0 else 0
        n_occ = (1 + N_OCCLUDER_DRAWS) * self.occluders_max if self.occluder_prob > 0 else 0
        n_pitch = 2 if self.pitch_prob > 0 else 0
        u = torch.rand(7 + n_zoom + n_occ + n_pitch, generator=generator, dtype=torch.float64)
        extra = {}
        if n_zoom:
            extra = dict(zoom=bool(u[7] < self.zoom_prob), zoom_scale=_uniform(u[8], self.zoom),
                        zoom_x=float(u[9]), zoom_y=float(u[10]))
        plates = []
        for k in range(self.occluders_max if n_occ else 0):  # a coin and a plate each
            at = 7 + n_zoom + k * (1 + N_OCCLUDER_DRAWS)
            if u[at] < self.occluder_prob:
                plates.append(OccluderParams.from_uniforms(u[at + 1:at + 1 + N_OCCLUDER_DRAWS].tolist()))
        extra["occluders"] = tuple(plates)
        if n_pitch:
            at = 7 + n_zoom + n_occ
            extra.update(pitch=bool(u[at] < self.pitch_prob),
                         pitch_deg=_uniform(u[at + 1], (-self.pitch_max_deg, self.pitch_max_deg))
                         if self.pitch_max_deg > 0 else 0.0)
        return AugmentParams(
            flip=bool(u[0] < self.flip_prob),
            color=bool(u[1] < self.color_prob),
            gamma=_uniform(u[2], self.gamma),
            brightness=_uniform(u[3], self.brightness),
            channel_gains=tuple(_uniform(x, self.color) for x in u[4:7]),
            **extra,
        )

    def __call__(self, item: dict, generator: torch.Generator | None = None) -> dict:
        return self.apply(item, self.draw(generator))

    def apply(self, item: dict, params: AugmentParams) -> dict:
        """Apply ``params`` to ``item``: flip + swap cameras (and mirror cx), zoom (and rescale K), paste
        the occluder (and add ``temporal_weight`` and ``occluder_disp`` when ``occluder_prob > 0``), turn
        the cameras (pitch), then recolour all frames."""
        for key in ("tgt", "srcs", "right", "K"):
            if key not in item:
                raise KeyError(f"Augment: item lacks {key!r} (expected a SnippetDataset item)")
        check_shape("tgt", item["tgt"], (3, "H", "W"))
        check_shape("srcs", item["srcs"], ("N", 3, *item["tgt"].shape[1:]))
        check_shape("right", item["right"], (3, *item["tgt"].shape[1:]))
        check_shape("K", item["K"], (3, 3))
        out = dict(item)
        if params.flip:
            out = self._flip_swap(out)
        out.pop("srcs_right", None)
        out.pop("gt_depth_right", None)
        out.pop("hint_disp_right", None)
        if params.zoom and params.zoom_scale > 1.0:
            out = _zoom(out, params)
        if params.occluders or self.occluder_prob > 0:  # the keys even without a plate: every item of a batch has them
            out = paste_occluders(out, params.occluders, self.camera_height_m, self.occluder_plain_prob)
        if params.pitch and params.pitch_deg != 0.0:  # after the plates: they stand on the level camera's road
            out = _pitch(out, params.pitch_deg)
        if params.color:
            for key in ("tgt", "srcs", "right"):
                out[key] = _recolour(out[key], params)
        return out

    @staticmethod
    def _flip_swap(item: dict) -> dict:
        if "srcs_right" not in item:
            raise KeyError("Augment: a flip swaps the cameras, so the item needs 'srcs_right' (the right camera's "
                           "neighbours); build the SnippetDataset with augment=... so it loads them")
        check_shape("srcs_right", item["srcs_right"], tuple(item["srcs"].shape))
        W = item["tgt"].shape[-1]
        out = dict(item)
        out["tgt"] = _hflip(item["right"])
        out["right"] = _hflip(item["tgt"])
        out["srcs"] = _hflip(item["srcs_right"])
        K = item["K"].clone()
        K[0, 2] = (W - 1) - K[0, 2]
        out["K"] = K
        if "gt_depth" in item:
            if "gt_depth_right" not in item:
                raise KeyError("Augment: a flip makes the right camera the target, so an item with 'gt_depth' "
                               "needs 'gt_depth_right'")
            out["gt_depth"] = _hflip(item["gt_depth_right"])
        if "hint_disp" in item:  # a hint matched before augmentation (vdepth.data.hints): the right camera's
            if "hint_disp_right" not in item:
                raise KeyError("Augment: a flip makes the right camera the target, so an item with 'hint_disp' "
                               "needs 'hint_disp_right'")
            out["hint_disp"] = _hflip(item["hint_disp_right"])
        return out


def zoom_window(height: int, width: int, params: AugmentParams) -> tuple[int, int, int, int]:
    """``(y0, x0, h, w)``: the integer window a zoom of ``params`` cuts from a ``height x width`` image."""
    h = max(1, min(height, int(round(height / params.zoom_scale))))
    w = max(1, min(width, int(round(width / params.zoom_scale))))
    return int(round(params.zoom_y * (height - h))), int(round(params.zoom_x * (width - w))), h, w


def _zoom(item: dict, params: AugmentParams) -> dict:
    """Cut the window of :func:`zoom_window` from every frame, resize it back, rescale ``K``."""
    H, W = item["tgt"].shape[-2:]
    y0, x0, h, w = zoom_window(H, W, params)
    sy, sx = H / h, W / w

    def resize(t: torch.Tensor, mode: str) -> torch.Tensor:
        flat = t.reshape(-1, *t.shape[-3:]) if t.dim() >= 3 else t[None, None]
        wy0, wx0, wh, ww = y0, x0, h, w
        if tuple(t.shape[-2:]) != (H, W):  # ground truth at its own resolution: the same fraction of it
            gh, gw = t.shape[-2:]
            wy0, wx0 = int(round(y0 * gh / H)), int(round(x0 * gw / W))
            wh, ww = max(1, int(round(h * gh / H))), max(1, int(round(w * gw / W)))
        crop = flat[..., wy0:wy0 + wh, wx0:wx0 + ww]
        kw = {"align_corners": False} if mode == "bilinear" else {}
        return F.interpolate(crop, size=tuple(t.shape[-2:]), mode=mode, **kw).reshape(t.shape)

    out = dict(item)
    for key in ("tgt", "srcs", "right"):
        out[key] = resize(item[key], "bilinear")
    if "gt_depth" in item:
        out["gt_depth"] = resize(item["gt_depth"], "nearest")
    if "hint_disp" in item:  # a width fraction: the window's w columns now span W
        out["hint_disp"] = resize(item["hint_disp"], "nearest") * sx
    K = item["K"].clone()
    K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    K[0, 2] = (K[0, 2] - x0 + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] - y0 + 0.5) * sy - 0.5
    out["K"] = K
    if "focal" in item:
        out["focal"] = K[0, 0].clone().to(item["focal"].dtype).reshape(item["focal"].shape)
    return out


def pitch_source_rays(K: torch.Tensor, height: int, width: int, pitch_deg: float) -> tuple[torch.Tensor, torch.Tensor]:
    """For a camera turned by ``pitch_deg`` about its x-axis: ``(uv, ratio)``, where ``uv`` (``H x W x 2``,
    pixels) is where each pixel ``p'`` of the turned image looks in the original one, ``K R^T K^-1 p'``, and
    ``ratio`` (``H x W``) is ``z' / z``, the turned camera's depth of that point over the original's:
    ``1 / (R^T K^-1 p')_z``."""
    K = K.to(torch.float64)
    R = torch.from_numpy(rot_x(math.radians(pitch_deg)))
    pix = pixel_grid(1, height, width, dtype=torch.float64)[0].reshape(3, -1)  # p'
    rays = R.T @ torch.linalg.inv(K) @ pix                                       # R^T K^-1 p'
    src = K @ rays
    uv = (src[:2] / src[2:]).reshape(2, height, width).permute(1, 2, 0)
    return uv, (1.0 / rays[2]).reshape(height, width)


def _nearest(t: torch.Tensor, uv: torch.Tensor, padding: str) -> torch.Tensor:
    """A map ``t`` (``... x H x W``) read at the pixel positions ``uv`` (``H x W x 2``), nearest pixel."""
    H, W = t.shape[-2:]
    grid = torch.stack([(2 * uv[..., 0] + 1) / W - 1, (2 * uv[..., 1] + 1) / H - 1], dim=-1)
    flat = t.reshape(-1, 1, H, W)
    grid = grid.to(t.dtype)[None].expand(flat.shape[0], H, W, 2)
    return F.grid_sample(flat, grid, mode="nearest", padding_mode=padding, align_corners=False).reshape(t.shape)


def _pitch(item: dict, pitch_deg: float) -> dict:
    """Every camera of ``item`` turned by ``pitch_deg`` about its x-axis (see the module docstring)."""
    H, W = item["tgt"].shape[-2:]
    uv, ratio = pitch_source_rays(item["K"], H, W, pitch_deg)
    out = dict(item)
    for key in ("tgt", "srcs", "right"):  # bilinear, the uncovered rows repeating the border
        frames = item[key].reshape(-1, *item[key].shape[-3:])
        at = uv.permute(2, 0, 1)[None].expand(frames.shape[0], 2, H, W)
        out[key] = sample_pixels(frames, at, padding_mode="border")[0].reshape(item[key].shape)
    for key in ("hint_disp", "occluder_disp"):  # disparities: 1 / depth
        if key in item:
            out[key] = _nearest(item[key], uv, "zeros") / ratio.to(item[key].dtype)
    if "temporal_weight" in item:
        out["temporal_weight"] = _nearest(item["temporal_weight"], uv, "border")
    if "gt_depth" in item:  # at its own resolution: the same rays
        gt = item["gt_depth"]
        gh, gw = gt.shape[-2:]
        guv, gratio = pitch_source_rays(scale_intrinsics(item["K"], gw / W, gh / H), gh, gw, pitch_deg) \
            if (gh, gw) != (H, W) else (uv, ratio)
        out["gt_depth"] = _nearest(gt, guv, "zeros") * gratio.to(gt.dtype)
    return out
