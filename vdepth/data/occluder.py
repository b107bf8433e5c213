"""Stereo occluder augmentation (not in the paper): a plate standing on the road, pasted into both views.

One short drive teaches a depth network that depth is a function of the image row: nothing in
drive 0001 stands in front of the camera, so on a clip where vans and trucks fill the view the
network still predicts the road's far rows behind them. This augmentation puts such objects into
the training pairs with their exact stereo geometry.

A fronto-parallel plate at depth ``Z`` (metres) whose bottom edge stands on the road (a flat road,
the camera ``h`` metres above it, the optical axis level) touches the image at row
``y_b = c_y + f_y h / Z`` and has the disparity ``d = f_x b / Z = f_x b (y_b - c_y) / (f_y h)``
pixels. Its texture, a window cut from one of the snippet's frames, is pasted into the left
(target) view at ``x`` and into the right view at ``x - d``: the pair is again a rectified view of a
rigid scene, so eq. 2 and eq. 3 supervise the plate with the disparity the contact row implies, and
a monocular network can only lower the loss by learning the cue that transfers: an object is as far
as the road where it stands. The disparity is rounded to whole pixels (the paste is exact) and the
contact row follows from it.

The plate does not move with the scene in the temporal neighbours, so eq. 7/9 cannot explain it:
``temporal_weight`` (``1 x H x W``, 0 on the plate) removes it from the temporal loss
(``vdepth.losses.total``); ``occluder_disp`` holds its disparity, which the depth hints use as an
exact hint (``vdepth.data.hints``). Exact ground truth (``gt_depth``), when present, gets ``Z`` on the plate.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import check_shape

__all__ = ["OccluderParams", "occluder_box", "paste_occluder", "paste_occluders", "plain_texture", "N_OCCLUDER_DRAWS"]

N_OCCLUDER_DRAWS = 10  #: uniforms one draw consumes (Augment keeps its count fixed whatever the coins show)

_HEIGHT_M = (1.0, 4.0)   # plate height in metres (a car to a truck)
_WIDTH_M = (1.0, 4.0)    # plate width in metres
_TOP_ROWS = 0.15         # contact rows start this fraction of the way from c_y to the bottom row (no far dots) ...
_BELOW = 0.5             # ... and end this fraction of those rows below the image (near plates cut off by its bottom)


@dataclass(frozen=True)
class OccluderParams:
    """One draw in [0, 1): ``contact`` (row of the bottom edge), ``x`` (left edge), ``height``,
    ``width`` (metres, within their ranges), ``source`` (which frame gives the texture), ``src_x``,
    ``src_y`` (where its window is cut); ``mirror`` > 0.5 mirrors the texture; ``plain`` below the
    paste's ``plain_prob`` makes it a plain plate, lightened towards white by ``shade``."""

    contact: float
    x: float
    height: float
    width: float
    source: float
    src_x: float
    src_y: float
    mirror: float
    plain: float = 1.0
    shade: float = 0.0

    @classmethod
    def from_uniforms(cls, u) -> "OccluderParams":
        if len(u) != N_OCCLUDER_DRAWS:
            raise ValueError(f"OccluderParams: expected {N_OCCLUDER_DRAWS} uniforms, got {len(u)}")
        return cls(*(float(x) for x in u))


def _lerp(u: float, lo_hi: tuple[float, float]) -> float:
    return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * u


def occluder_box(K: torch.Tensor, baseline_m: float, camera_height_m: float, height: int, width: int,
                 p: OccluderParams) -> dict | None:
    """Where the plate of ``p`` lands in a ``height x width`` left view with intrinsics ``K``.

    The contact row is drawn from ``c_y + 0.15 (y_max - c_y)`` (far) to ``y_max + 0.5 (y_max - c_y)``
    (1.5 times the bottom row's disparity: a plate that near stands below the image, which cuts it off).
    Returns ``{"y0", "y1", "x0", "x1"}`` (left view, half-open, clipped to the image),
    ``"disp_px"`` (whole pixels, right view at ``x - disp_px``) and ``"depth_m"``; None when the
    horizon ``c_y`` is below the image or the plate would have no pixel.
    """
    check_shape("K", K, (3, 3))
    fx, fy, cy = float(K[0, 0]), float(K[1, 1]), float(K[1, 2])
    lowest = height - 1.0
    if cy >= lowest - 1:
        return None
    y_contact = cy + (_TOP_ROWS + (1 + _BELOW - _TOP_ROWS) * p.contact) * (lowest - cy)
    per_row = fx * baseline_m / (fy * camera_height_m)  # disparity (px) per row below the horizon
    disp_px = max(1, int(round(per_row * (y_contact - cy))))
    y_contact = cy + disp_px / per_row
    depth_m = fx * baseline_m / disp_px
    h_px = max(1, int(round(fy * _lerp(p.height, _HEIGHT_M) / depth_m)))
    w_px = max(1, int(round(fx * _lerp(p.width, _WIDTH_M) / depth_m)))
    bottom = int(round(y_contact)) + 1  # one past the plate's bottom row, maybe below the image
    y1, y0 = min(height, bottom), max(0, bottom - h_px)
    w_px = min(w_px, width)
    x0 = int(round(p.x * (width - w_px)))
    if y1 <= y0:
        return None
    return {"y0": y0, "y1": y1, "x0": x0, "x1": x0 + w_px, "disp_px": disp_px, "depth_m": depth_m}


def plain_texture(window: torch.Tensor, shade: float) -> torch.Tensor:
    """A plain plate the size of ``window`` (``3 x h x w``): the window's mean colour, lightened towards
    white by ``shade`` in [0, 1), darkening by a quarter from top to bottom (a van's or a tanker's
    side: nothing for a matcher or eq. 2 to lock onto inside it, only its outline)."""
    colour = window.mean(dim=(1, 2), keepdim=True)
    colour = colour + shade * (1 - colour)
    h = window.shape[1]
    fall = 1 - 0.25 * torch.arange(h, dtype=window.dtype).reshape(1, h, 1) / max(h - 1, 1)
    return (colour * fall).expand_as(window).clone()


def paste_occluder(item: dict, p: OccluderParams, camera_height_m: float, plain_prob: float = 0.0) -> dict:
    """Paste the plate of ``p`` into ``item``'s ``tgt`` and ``right`` (a new dict; the input is kept); a
    plain one (:func:`plain_texture`) when ``p.plain < plain_prob``.

    Adds ``temporal_weight`` (``1 x H x W``, 0 where the target shows the plate) and
    ``occluder_disp`` (``1 x H x W``, the plate's disparity as a fraction of the width, 0 elsewhere:
    known by construction, an exact depth hint, ``vdepth.data.hints``), and writes the plate's depth
    into ``gt_depth`` when the item has it (at the ground truth's own resolution). An item that has
    these keys already (an earlier plate) keeps them outside the new plate.
    """
    tgt, right, srcs = item["tgt"], item["right"], item["srcs"]
    check_shape("tgt", tgt, (3, "H", "W"))
    H, W = tgt.shape[-2:]
    out = dict(item)
    weight = item["temporal_weight"].clone() if "temporal_weight" in item else torch.ones(1, H, W, dtype=tgt.dtype)
    box = occluder_box(item["K"], float(item["baseline"]), camera_height_m, H, W, p)
    out["occluder_disp"] = (item["occluder_disp"].clone() if "occluder_disp" in item
                            else torch.zeros(1, H, W, dtype=tgt.dtype))
    if box is None:
        out["temporal_weight"] = weight
        return out
    y0, y1, x0, x1, d = box["y0"], box["y1"], box["x0"], box["x1"], box["disp_px"]
    h, w = y1 - y0, x1 - x0
    frames = torch.cat([tgt[None], srcs], 0)
    src = frames[min(int(p.source * len(frames)), len(frames) - 1)]
    sy, sx = int(round(p.src_y * (H - h))), int(round(p.src_x * (W - w)))
    texture = src[:, sy:sy + h, sx:sx + w]
    if p.mirror > 0.5:
        texture = texture.flip(-1)
    if p.plain < plain_prob:
        texture = plain_texture(texture, p.shade)
    left = tgt.clone()
    left[:, y0:y1, x0:x1] = texture
    new_right = right.clone()
    rx0, rx1 = x0 - d, x1 - d  # the same plate in the right view, clipped to it
    c0, c1 = max(0, rx0), min(W, rx1)
    if c1 > c0:
        new_right[:, y0:y1, c0:c1] = texture[:, :, c0 - rx0:c1 - rx0]
    weight[:, y0:y1, x0:x1] = 0
    out["tgt"], out["right"], out["temporal_weight"] = left, new_right, weight
    out["occluder_disp"][:, y0:y1, x0:x1] = d / W
    if "gt_depth" in item:
        gt = item["gt_depth"].clone()
        gh, gw = gt.shape[-2:]
        gy0, gy1 = int(round(y0 * gh / H)), int(round(y1 * gh / H))
        gx0, gx1 = int(round(x0 * gw / W)), int(round(x1 * gw / W))
        gt[..., gy0:gy1, gx0:gx1] = box["depth_m"]
        out["gt_depth"] = gt
    return out


def paste_occluders(item: dict, plates, camera_height_m: float, plain_prob: float = 0.0) -> dict:
    """Paste several plates (:func:`paste_occluder`), the farthest first: a nearer plate covers a farther
    one in both views, as it would in a real pair. An empty ``plates`` still adds the (empty) keys."""
    H, W = item["tgt"].shape[-2:]

    def depth_of(p: OccluderParams) -> float:
        box = occluder_box(item["K"], float(item["baseline"]), camera_height_m, H, W, p)
        return float("inf") if box is None else box["depth_m"]

    out = dict(item)
    out.setdefault("temporal_weight", torch.ones(1, H, W, dtype=item["tgt"].dtype))
    out.setdefault("occluder_disp", torch.zeros(1, H, W, dtype=item["tgt"].dtype))
    for p in sorted(plates, key=depth_of, reverse=True):
        out = paste_occluder(out, p, camera_height_m, plain_prob)
    return out
