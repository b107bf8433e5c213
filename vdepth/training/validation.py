"""Validation during training (``05_training``): held-out photometric errors and depth metrics, the
metric that picks ``best.pt``, and the disparity samples written under ``<out_dir>/samples``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..atomic import atomic_write_bytes
from ..geometry import pose_vec2mat
from ..losses import LossConfig, photometric_error, stereo_appearance, total
from ..metrics import METRIC_NAMES, depth_metrics
from ..nets import DepthNet, PoseMaskNet, disparity_to_depth_m
from ..warp import inverse_warp
from .step import forward_nets, to_device

__all__ = ["validate", "save_sample", "colorize_bgr", "better", "val_metric"]


@torch.no_grad()
def validate(depth_net: DepthNet, pose_net: PoseMaskNet | None, loader, loss_cfg: LossConfig,
             device: torch.device, max_batches: int = 0) -> dict[str, float]:
    """Held-out photometric errors and, where ground truth exists, depth metrics (networks in eval mode).

    ``photo_temporal``: eq. 7 at full resolution, L1, no mask, mean over sources (needs the pose net);
    ``photo_stereo``: eq. 2 at full resolution, L1 (needs the right image); ``photometric``: their sum;
    ``loss``: eq. 11 with the training weights (when both are available); depth metrics of
    ``vdepth.metrics.depth_metrics`` in metres (no scaling: the paper's claim) and median-scaled
    (suffix ``_med``), averaged over frames with ground truth. Taught in ``05_training``.
    """
    was = depth_net.training, pose_net.training if pose_net is not None else None
    depth_net.eval()
    if pose_net is not None:
        pose_net.eval()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}

    def add(key, value, n=1):
        sums[key] = sums.get(key, 0.0) + float(value) * n
        counts[key] = counts.get(key, 0) + n

    try:
        for b, batch in enumerate(loader):
            if max_batches and b >= max_batches:
                break
            batch = to_device(batch, device)
            n = batch["tgt"].shape[0]
            depth, pose = forward_nets(depth_net, pose_net if "srcs" in batch else None, batch)
            dl = depth.disp_left[0]
            W = dl.shape[-1]
            photo = 0.0
            if pose is not None:
                depth_m = disparity_to_depth_m(dl, batch["K"][:, 0, 0], batch["baseline"].reshape(-1))
                errs = [photometric_error(batch["tgt"], inverse_warp(batch["srcs"][:, s], depth_m,
                                                                      pose_vec2mat(pose.pose[:, s]), batch["K"],
                                                                      loss_cfg.padding_mode)[0]).mean()
                        for s in range(batch["srcs"].shape[1])]
                v = float(sum(errs) / len(errs))
                add("photo_temporal", v, n)
                photo += v
            if "right" in batch:
                v = float(stereo_appearance(batch["tgt"], batch["right"], dl * W, depth.disp_right[0] * W,
                                            0.0, loss_cfg.padding_mode))
                add("photo_stereo", v, n)
                photo += v
            add("photometric", photo, n)
            if "right" in batch and (pose is not None or not loss_cfg.use_temporal):
                add("loss", float(total(batch, depth, pose, loss_cfg)["total"]), n)
            if "gt_depth" in batch:
                gt = batch["gt_depth"]
                # gt_hw (vdepth.data.snippets.collate_snippets): each item's own size in a batch of mixed sizes
                sizes = batch["gt_hw"].tolist() if "gt_hw" in batch else [tuple(gt.shape[-2:])] * n
                for i in range(n):
                    h, w = (int(v) for v in sizes[i])
                    g = gt[i, 0, :h, :w].cpu().numpy()
                    if not (g > 0).any():
                        continue
                    disp_up = F.interpolate(dl[i:i + 1], size=(h, w), mode="bilinear", align_corners=False)
                    focal0 = batch["focal"].reshape(-1)[i:i + 1] * w / W
                    p = disparity_to_depth_m(disp_up, focal0, batch["baseline"].reshape(-1)[i:i + 1])[0, 0].float().cpu().numpy()
                    try:
                        for suffix, med in (("", False), ("_med", True)):
                            m = depth_metrics(g, p, median_scaling=med)
                            for k in METRIC_NAMES:
                                add(k + suffix, m[k])
                    except ValueError:  # no valid pixel after the crop and depth caps
                        continue
    finally:
        depth_net.train(was[0])
        if pose_net is not None:
            pose_net.train(was[1])
    return {k: sums[k] / counts[k] for k in sums}


def colorize_bgr(disp: np.ndarray) -> np.ndarray:
    """BGR uint8 image of a disparity map (:func:`vdepth.viz.colorize_disparity`), for OpenCV to write."""
    import cv2

    from ..viz import colorize_disparity  # matplotlib: imported when the first sample is written

    return cv2.cvtColor(np.asarray(colorize_disparity(disp)), cv2.COLOR_RGB2BGR)


@torch.no_grad()
def save_sample(depth_net: DepthNet, img: torch.Tensor, path: Path) -> None:
    """The image above its colourised left disparity, one PNG, written atomically."""
    import cv2

    was = depth_net.training
    depth_net.eval()
    try:
        disp = depth_net(img[None]).disp_left[0][0, 0].float().cpu().numpy()
    finally:
        depth_net.train(was)
    rgb = (img.permute(1, 2, 0).float().cpu().numpy().clip(0, 1) * 255).astype(np.uint8)
    both = np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), colorize_bgr(disp)], axis=0)
    ok, buf = cv2.imencode(".png", both)
    if ok:
        atomic_write_bytes(path, buf.tobytes())


def better(metric_name: str, new: float, old: float | None) -> bool:
    """Whether ``new`` improves on ``old`` (None: nothing yet); the delta metrics grow, the others shrink."""
    if old is None:
        return True
    higher_is_better = metric_name.startswith(("a1", "a2", "a3", "delta"))
    return new > old if higher_is_better else new < old


def val_metric(metrics: dict) -> tuple[str | None, float | None]:
    """``(name, value)`` that picks ``best.pt``: Abs Rel where there is ground truth, else the validation
    loss, else the photometric error (then the same on the held-out frames); ``(None, None)`` if none."""
    for key in ("abs_rel", "loss", "photometric", "holdout_abs_rel", "holdout_loss", "holdout_photometric"):
        if key in metrics:
            return key, metrics[key]
    return None, None
