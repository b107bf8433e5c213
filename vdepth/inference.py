"""Running a trained depth or pose network: flip post-processing, metric depth at the ground truth's
resolution, snippet trajectories, and loading a checkpoint for inference. Shared by
:mod:`vdepth.evaluate`, :mod:`vdepth.predict` and :mod:`vdepth.stereo_reference`; taught in ``06_evaluation``.

Metric depth (the paper's claim: no scaling needed). The network predicts a disparity ``d`` as a
fraction of image width; that fraction is resized (bilinear) to the ground truth's resolution
``H0 x W0`` -- the disparity, not the depth, as sec. IV-B says -- and converted with eq. 1 at that
resolution: ``z = f0 b / (d W0)``, ``f0`` the focal length in pixels of the ``W0``-wide image.

Flip post-processing (sec. IV-B): the network also sees the mirrored image; its
disparity, mirrored back, has its disocclusion ramps on the other side. The two are blended with
monodepth's ramp masks: a pure 5% band at each border, a linear 5% transition, the mean in the
middle. ``"paper"`` keeps the *original* disparity in the left band (the text's assignment);
``"swapped"`` keeps the *mirrored-back* one there (monodepth's code; a left disparity's ramps lie
on its left side, so this is the assignment that removes them); ``"mean"`` is the plain average.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import checkpoint_paths, load_depth_net
from .errors import CheckpointError, DeviceError, InputError
from .geometry import check_shape, invert_pose, pose_vec2mat
from .nets import disparity_to_depth_m

__all__ = [
    "POST_PROCESS_MODES",
    "DEFAULT_POST_PROCESS",
    "flip_blend_masks",
    "predict_disparity",
    "disparity_to_gt_depth",
    "image_tensor",
    "net_device_dtype",
    "predict_snippet_trajectory",
    "config_input_size",
    "load_for_inference",
    "inference_device",
]

POST_PROCESS_MODES = ("none", "paper", "swapped", "mean")
# Both assignments of the 5% bands are implemented ("paper" as the text has it, "swapped"); the default is the
# one that by construction removes left-side disocclusion ramps, until a measurement (notebook 06) says otherwise.
DEFAULT_POST_PROCESS = "swapped"


def flip_blend_masks(width: int, device=None, dtype=None) -> tuple[torch.Tensor, torch.Tensor]:
    """monodepth's ramp masks ``(left, right)``, each of shape ``width``.

    ``left`` is 1 on the leftmost 5% of columns, falls linearly to 0 at 10%, 0 beyond;
    ``right`` is its mirror image. The blend is ``left * A + right * B + (1 - left - right) * mean``.
    """
    x = torch.linspace(0.0, 1.0, int(width), device=device, dtype=dtype)
    left = 1.0 - torch.clamp(20.0 * (x - 0.05), 0.0, 1.0)
    return left, left.flip(0)


@torch.no_grad()
def predict_disparity(depth_net: torch.nn.Module, images: torch.Tensor, post_process: str = "none") -> torch.Tensor:
    """Left disparity (fraction of image width), ``B x 1 x H x W``, of ``B x 3 x H x W`` images.

    Any input size (the network pads internally). The network is run in evaluation mode (its
    training flag is restored afterwards) without gradients. ``post_process`` (sec. IV-B, module
    docstring): ``"none"``, ``"paper"`` (original disparity in the left 5%, mirrored-back in the
    right 5%), ``"swapped"`` (the opposite), ``"mean"`` (plain average); the flip variants cost a
    second forward pass (done in one batch with the first). Taught in ``06_evaluation``.
    """
    check_shape("images", images, ("B", 3, "H", "W"))
    if post_process not in POST_PROCESS_MODES:
        raise ValueError(f"post_process: expected one of {POST_PROCESS_MODES}, got {post_process!r}")
    was_training = depth_net.training
    depth_net.eval()
    try:
        if post_process == "none":
            return depth_net(images).disp_left[0]
        B = images.shape[0]
        both = depth_net(torch.cat([images, images.flip(-1)], dim=0)).disp_left[0]
        disp, disp_flipped_back = both[:B], both[B:].flip(-1)
    finally:
        depth_net.train(was_training)
    mean = 0.5 * (disp + disp_flipped_back)
    if post_process == "mean":
        return mean
    left, right = flip_blend_masks(disp.shape[-1], disp.device, disp.dtype)
    left, right = left.view(1, 1, 1, -1), right.view(1, 1, 1, -1)
    if post_process == "paper":
        on_left, on_right = disp, disp_flipped_back
    else:  # swapped
        on_left, on_right = disp_flipped_back, disp
    return left * on_left + right * on_right + (1.0 - left - right) * mean


def disparity_to_gt_depth(disp_frac: torch.Tensor, gt_hw: tuple[int, int], focal_px_gt, baseline_m,
                          min_disp_px: float = 1e-3) -> torch.Tensor:
    """Metric depth at the ground truth's resolution from a network disparity (sec. IV-B, eq. 1).

    ``disp_frac`` (``B x 1 x h x w``, fraction of width) is resized bilinearly to ``gt_hw`` --
    the disparity, not the depth -- then ``z = f0 b / (d W0)`` with ``f0 = focal_px_gt`` the focal
    length in pixels of the ``W0``-wide ground-truth image. Returns ``B x 1 x H0 x W0`` metres.
    """
    check_shape("disp_frac", disp_frac, ("B", 1, "h", "w"))
    H0, W0 = int(gt_hw[0]), int(gt_hw[1])
    if tuple(disp_frac.shape[-2:]) != (H0, W0):
        disp_frac = F.interpolate(disp_frac, size=(H0, W0), mode="bilinear", align_corners=False)
    return disparity_to_depth_m(disp_frac, focal_px_gt, baseline_m, min_disp_px=min_disp_px)


def image_tensor(images: Sequence[np.ndarray], device, dtype) -> torch.Tensor:
    """``B x 3 x H x W`` tensor on ``device`` of ``B`` same-size ``H x W x 3`` images (values kept as they are)."""
    arr = np.stack([np.ascontiguousarray(im, dtype=np.float32) for im in images])
    return torch.from_numpy(arr).permute(0, 3, 1, 2).to(device=device, dtype=dtype)


def net_device_dtype(net: torch.nn.Module):
    """``(device, dtype)`` of a network's first parameter (CPU float32 for a network without any)."""
    for p in net.parameters():
        return p.device, p.dtype
    return torch.device("cpu"), torch.float32


@torch.no_grad()
def predict_snippet_trajectory(pose_net: torch.nn.Module, frames: torch.Tensor) -> torch.Tensor:
    """Camera poses ``T_0_i`` (``N x 4 x 4``, camera i -> camera 0) of an ``N x 3 x H x W`` snippet.

    A pose network over ``N`` frames (``pose_net.n_src == N - 1``) sees the snippet at once with the
    middle frame as target. A 3-frame network is run on every triple centred inside the snippet and
    its frame-to-frame motions are chained: ``T_0_i = T_0_1 T_1_2 ... T_{i-1}_i``, taking
    ``T_{j}_{j+1}`` from the triple centred at ``j+1`` (source ``t-1``) and, for the last pair, the
    inverse of ``T_{j+1}_{j}`` from the triple centred at ``j`` (source ``t+1``).
    """
    check_shape("frames", frames, ("N", 3, "H", "W"))
    N = frames.shape[0]
    n_src = int(getattr(pose_net, "n_src", 2))
    was_training = pose_net.training
    pose_net.eval()
    try:
        eye = torch.eye(4, dtype=torch.float64)
        if n_src == N - 1:
            m = (N - 1) // 2
            srcs = torch.cat([frames[:m], frames[m + 1:]])[None]
            T_src_tgt = pose_vec2mat(pose_net(frames[m:m + 1], srcs).pose[0].double())
            T_i_m = [*T_src_tgt[:m], eye, *T_src_tgt[m:]]
            T_0_m = T_i_m[0]
            return torch.stack([T_0_m @ invert_pose(T[None])[0] for T in T_i_m])
        if n_src != 2:
            raise ValueError(f"predict_snippet_trajectory: the pose network takes {n_src + 1} frames; snippets must have 3 or {n_src + 1} frames, got {N}")
        if N < 3:
            raise ValueError(f"predict_snippet_trajectory: a snippet needs at least 3 frames, got {N}")
        centres = list(range(1, N - 1))
        tgt = frames[centres]
        srcs = torch.stack([torch.stack([frames[c - 1], frames[c + 1]]) for c in centres])
        T = pose_vec2mat(pose_net(tgt, srcs).pose.reshape(-1, 6).double()).view(len(centres), 2, 4, 4)
        # T[k, 0] = T_{c-1}_c, T[k, 1] = T_{c+1}_c for centre c = k + 1.
        chain = [eye]
        for j in range(N - 1):
            if j + 1 <= N - 2:
                step = T[j, 0]  # centre j+1: T_j_{j+1}
            else:
                step = invert_pose(T[j - 1, 1][None])[0]  # centre j: T_{j+1}_j, inverted
            chain.append(chain[-1] @ step)
        return torch.stack(chain)
    finally:
        pose_net.train(was_training)


def _config_get(config, key, default=None):
    if config is None:
        return default
    if isinstance(config, dict):
        return config.get(key, default)
    return getattr(config, key, default)


def config_input_size(config) -> tuple[int | None, int | None]:
    """Training ``(height, width)`` of a ``vdepth.train.Config`` (``data.height``, ``data.width``) or a flat dict."""
    data = _config_get(config, "data")
    h = _config_get(data, "height") or _config_get(config, "height")
    w = _config_get(data, "width") or _config_get(config, "width")
    return (int(h) if h else None), (int(w) if w else None)


def inference_device(name: str | None) -> torch.device:
    """``--device``: a torch device name (None: CUDA when available, else CPU); a :class:`DeviceError`
    when it is malformed (``gpu0``) or names CUDA on a machine without it."""
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise DeviceError(f"--device: {name!r} is not a torch device (expected cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"--device: {name!r} requested but torch.cuda.is_available() is False")
    return device


def load_for_inference(checkpoint, device=None, height=None, width=None):
    """The depth network of ``checkpoint`` on ``device`` and the input size to run it at.

    ``height``/``width`` default to the training size in the checkpoint's config. Returns
    ``(net, config, height, width)``; a missing or unreadable checkpoint, or no size anywhere, raises
    ``ValueError`` with a message naming the file. Shared by ``vdepth evaluate`` and ``vdepth predict``.
    Several checkpoints (a list or tuple): their ensemble (:mod:`vdepth.ensemble`) and the first one's config.
    """
    paths = checkpoint_paths(checkpoint)
    for path in paths:
        if path.is_dir():
            raise CheckpointError(f"checkpoint {path} is a folder; name the .pt file (e.g. {path / 'last.pt'})")
        if not path.is_file():
            raise CheckpointError(f"checkpoint {path} not found")
    ckpt = paths if len(paths) > 1 else paths[0]
    for name, value in (("--height", height), ("--width", width)):
        if value is not None and not int(value) >= 1:  # 0 is not "the default"
            raise InputError(f"{name}: expected an integer >= 1, got {value}")
    torch_device = inference_device(device)
    try:
        net, config = load_depth_net(ckpt)
    except CheckpointError:
        raise
    except (OSError, ValueError) as exc:
        raise CheckpointError(str(exc)) from exc
    net = net.to(torch_device)
    cfg_h, cfg_w = config_input_size(config)
    height, width = height or cfg_h, width or cfg_w
    if not height or not width:
        raise CheckpointError(f"{paths[0]}: the checkpoint's config has no height/width; pass --height and --width")
    return net, config, int(height), int(width)
