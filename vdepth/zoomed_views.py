"""Zoomed views at test time (beyond the paper): the depth of an image fused with the depths its network
gives for zoom-ins of it, the same zoom-ins the training's augmentation shows it (``vdepth.data.augment``).

A window of ``h x w`` pixels of the ``H x W`` input, resized back to ``H x W`` (bilinear, as the training's
zoom), is an image taken with the focal length ``W / w`` times longer. The network's disparity ``d'`` of it
is a fraction of the zoomed width, and eq. 1 (``z = f b / (d W)``) gives the same depth ``z`` as the
disparity ``d = d' w / W`` of the input image: each window's disparity, resized to ``h x w`` and multiplied
by ``w / W``, is a second estimate of the input's disparity on that window. :class:`ZoomedViews` uses the
four corner windows of one zoom factor, so every pixel has the input's own estimate and one to four zoomed
ones, and fuses them per pixel by the harmonic mean of the disparities, the mean of their depths (as
:mod:`vdepth.ensemble` fuses networks). Only the full-resolution scale is returned, the one every
evaluation reads. Wrapping a network (or an ensemble) leaves its call and its output type unchanged,
so flip post-processing, ``vdepth evaluate --zoomed-views S`` and the pose refinement run it as they
run a :class:`vdepth.nets.DepthNet`.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .geometry import check_shape
from .nets import DepthOutput

__all__ = ["ZoomedViews", "corner_windows", "zoom_in", "zoomed_to_window", "window_scales"]


def corner_windows(height: int, width: int, zoom: float) -> list[tuple[int, int, int, int]]:
    """``(y0, x0, h, w)`` of the four corner windows of a ``zoom``-times zoom-in of a ``height x width``
    image: top left, top right, bottom left, bottom right (sizes rounded as ``vdepth.data.augment.zoom_window``)."""
    if not zoom > 1.0:
        raise ValueError(f"zoomed views: expected a zoom factor > 1, got {zoom}")
    h = max(1, min(height, int(round(height / zoom))))
    w = max(1, min(width, int(round(width / zoom))))
    return [(y0, x0, h, w) for y0 in (0, height - h) for x0 in (0, width - w)]


def zoom_in(images: torch.Tensor, window: tuple[int, int, int, int]) -> torch.Tensor:
    """The window ``(y0, x0, h, w)`` of ``B x C x H x W`` images resized back to ``H x W`` (bilinear, as the
    training's zoom-ins, ``vdepth.data.augment``): the view of a focal length ``W / w`` times longer."""
    y0, x0, h, w = window
    return F.interpolate(images[..., y0:y0 + h, x0:x0 + w], size=tuple(images.shape[-2:]), mode="bilinear",
                         align_corners=False)


def zoomed_to_window(disp_zoomed: torch.Tensor, window: tuple[int, int, int, int]) -> torch.Tensor:
    """A disparity of :func:`zoom_in`'s view (a fraction of the zoomed width) as the whole image's disparity
    on the window: resized to ``h x w`` and times ``w / W`` (eq. 1 with the focal length ``W / w`` times longer)."""
    _, _, h, w = window
    W = disp_zoomed.shape[-1]
    return F.interpolate(disp_zoomed, size=(h, w), mode="bilinear", align_corners=False) * (w / W)


@torch.no_grad()
def window_scales(net: nn.Module, images: torch.Tensor, zoom: float = 1.25) -> torch.Tensor:
    """How far ``net`` sees each zoom: per image and corner window (:func:`corner_windows` order), the median
    over the window of its rescaled zoomed disparity over the image's own, ``B x 4``. 1 for a network that
    gives every view the same depth; ``w / W`` (``1 / zoom``) for one blind to the zoom; top windows above 1
    and bottom ones below (nearer from the top windows, farther from the bottom ones) for one that reads
    depth from the image row, since a window moves the scene's rows. ``net`` is run as it is (set its mode)."""
    check_shape("images", images, ("B", 3, "H", "W"))
    H, W = images.shape[-2:]
    own = net(images).disp_left[0]
    out = []
    for window in corner_windows(H, W, zoom):
        y0, x0, h, w = window
        back = zoomed_to_window(net(zoom_in(images, window)).disp_left[0], window)
        ratio = back / own[..., y0:y0 + h, x0:x0 + w].clamp_min(1e-12)
        out.append(ratio.flatten(1).median(dim=1).values)
    return torch.stack(out, dim=1)


class ZoomedViews(nn.Module):
    """``net``'s full-resolution disparities fused with those of its four corner zoom-ins by ``zoom``
    (module docstring). Evaluation only: the wrapped network is run as it is (the caller sets its mode)."""

    def __init__(self, net: nn.Module, zoom: float = 1.25):
        super().__init__()
        corner_windows(8, 8, zoom)  # validates the factor
        self.net = net
        self.zoom = float(zoom)
        self.eval()

    def forward(self, img: torch.Tensor) -> DepthOutput:
        check_shape("img", img, ("B", 3, "H", "W"))
        own = self.net(img)
        left, right = own.disp_left[0], own.disp_right[0]
        inv_left, inv_right = 1.0 / left.clamp_min(1e-12), 1.0 / right.clamp_min(1e-12)
        count = torch.ones_like(left)
        windows = corner_windows(*img.shape[-2:], self.zoom)
        zoomed = self.net(torch.cat([zoom_in(img, window) for window in windows]))  # every window of every image
        B = img.shape[0]
        for k, window in enumerate(windows):
            y0, x0, h, w = window
            for inv, disp in ((inv_left, zoomed.disp_left[0]), (inv_right, zoomed.disp_right[0])):
                inv[..., y0:y0 + h, x0:x0 + w] += 1.0 / zoomed_to_window(disp[k * B:(k + 1) * B], window).clamp_min(1e-12)
            count[..., y0:y0 + h, x0:x0 + w] += 1.0
        return DepthOutput([count / inv_left], [count / inv_right])

    def train(self, mode: bool = True):
        if mode:
            raise RuntimeError("ZoomedViews: a test-time fusion, not trained; train the network it wraps")
        return super().train(False)
