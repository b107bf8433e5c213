"""Pose evaluation: the ATE of a pose network's snippet trajectories against a drive's ground-truth
poses (SfMLearner's protocol; the paper reports no pose numbers), and beside it the depth-consensus
rescaling (:mod:`vdepth.pose_scale`).

:func:`evaluate_pose` runs the pose network over 5-frame snippets and scores them with
:func:`vdepth.metrics.mean_pose_ate` (scale-aligned, unscaled, the scale ratio); the poses come from
:func:`vdepth.data.poses.drive_poses` (the synthetic world's ``poses_02.txt``, KITTI odometry poses or
oxts). ``vdepth evaluate --pose`` and ``vdepth demo``'s pose table call it; re-exported by
:mod:`vdepth.evaluate`, whose pose options and their part of the command live here
(:func:`add_pose_cli_arguments`, :func:`run_pose_cli`). Taught in ``06_evaluation``.
"""
from __future__ import annotations

import argparse
from typing import Sequence

import numpy as np
import torch

from .errors import DataError
from .image import resize_image
from .inference import image_tensor, net_device_dtype, predict_disparity, predict_snippet_trajectory
from .metrics import mean_pose_ate, summary

__all__ = ["read_poses", "evaluate_pose", "evaluate_pose_by_drive", "pose_line", "add_pose_cli_arguments",
           "check_pose_cli_values", "pose_net_for_cli", "run_pose_cli"]


def read_poses(path) -> np.ndarray:
    """``N x 4 x 4`` camera poses ``T_world_cam`` from a KITTI-odometry pose file (12 floats a line):
    :func:`vdepth.synthetic.read_poses`, its errors as :class:`vdepth.errors.DataError`."""
    from .synthetic import read_poses as read_pose_file

    try:
        return read_pose_file(path)
    except (OSError, ValueError) as exc:
        raise DataError(str(exc)) from exc


def evaluate_pose(pose_net: torch.nn.Module, root, drives: Sequence[str] | None = None, *, height: int, width: int,
                  snippet_length: int = 5, stride: int | None = None, max_snippets: int | None = None,
                  frame_step: int = 1, first_frame: int = 0, depth_net: torch.nn.Module | None = None,
                  automask: bool = False, max_depth_m: float | None = None, refine: bool = False,
                  refine_options: dict | None = None, network_scale: float = 1.0) -> dict:
    """ATE (:func:`mean_pose_ate`: scale-aligned, unscaled and the scale ratio) of a pose network on
    ``snippet_length``-frame snippets of drives with ground-truth poses
    (:func:`vdepth.data.poses.drive_poses`: the synthetic world's ``poses_02.txt``, KITTI odometry
    poses or oxts GPS/IMU records, as camera-2 poses). Snippets start every ``stride`` frames
    (default: ``snippet_length``, non-overlapping), from the drive's ``first_frame``-th frame on; the
    frames of a snippet are ``frame_step`` apart (2: twice the motion per frame pair). Returns
    :func:`mean_pose_ate`'s dict, ``drives``, ``pose_sources``, ``snippet_length`` and ``frame_step``.
    With a ``depth_net`` also ``consensus``: the unscaled ATE (``mean_unscaled``, ``std_unscaled``,
    ``per_snippet_unscaled``) and ``scale_ratio`` after each snippet's translations are multiplied by
    its depth-consensus factor (:func:`vdepth.pose_scale.consensus_scale`, the snippet's metric depth at
    ``height x width`` with each drive's own calibration), and those factors (``factor``: a summary);
    ``automask`` leaves out of it the pixels that move with the camera
    (:func:`vdepth.pose_scale.moving_with_camera_mask`), ``max_depth_m`` (metres; None: no limit) those
    whose depth is not below it, and the result says which (``consensus["automask"]``, ``consensus["max_depth_m"]``). With a ``depth_net``
    and ``refine``, also ``refined``: both ATEs and the scale ratio of the trajectories whose motions
    :func:`vdepth.pose_refine.refine_trajectory` refined by direct alignment with the metric depth
    (``refine_options``: its keyword arguments, e.g. ``{"lr_decay": True}``). ``network_scale``
    multiplies the pose network's translations before anything else (a stress test: a network that
    misjudges the speed by that factor; 1 leaves them as they are).
    """
    from .data import kitti
    from .data.poses import drive_poses, pose_source
    from .nets import disparity_to_depth_m
    from .pose_refine import refine_trajectory
    from .pose_scale import consensus_scale, rescale_translations

    found = kitti.find_drives(root)
    chosen = [d for d in found if pose_source(d) is not None and (drives is None or d.name in drives)]
    if not chosen:
        raise FileNotFoundError(f"evaluate_pose: no drive under {root} has ground-truth poses (poses_02.txt, "
                                f"odometry_poses.txt or oxts/)" + (f" among {list(drives)}" if drives else ""))
    device, dtype = net_device_dtype(pose_net)
    if not 0 < float(network_scale) < float("inf"):
        raise DataError(f"evaluate_pose: network_scale must be a positive factor, got {network_scale}")
    if int(frame_step) < 1 or int(first_frame) < 0:
        raise DataError(f"evaluate_pose: frame_step must be >= 1 and first_frame >= 0, got {frame_step}, {first_frame}")
    stride = stride or snippet_length
    span = (snippet_length - 1) * frame_step
    preds, gts, rescaled, factors, refined = [], [], [], [], []
    for d in chosen:
        T_world_cam = drive_poses(d)
        camera = kitti.drive_camera(d, height, width) if depth_net is not None else None
        for start in range(first_frame, len(d.frames) - span, stride):
            idx = list(range(start, start + span + 1, frame_step))
            imgs = image_tensor([resize_image(kitti.load_image(kitti.left_path(d, d.frames[i])), height, width)
                                 for i in idx], device, dtype)
            trajectory = predict_snippet_trajectory(pose_net, imgs)
            if network_scale != 1.0:
                trajectory = rescale_translations(trajectory, network_scale)
            preds.append(trajectory.cpu().numpy())
            gts.append(T_world_cam[idx])
            if camera is not None:
                disp = predict_disparity(depth_net, imgs.to(*net_device_dtype(depth_net)))
                depth_m = disparity_to_depth_m(disp, camera.focal_px, camera.baseline_m).to(imgs)
                K = torch.as_tensor(camera.K, dtype=imgs.dtype, device=imgs.device)
                factor, _ = consensus_scale(imgs, depth_m, trajectory.to(imgs.device), K, automask=automask,
                                            max_depth_m=max_depth_m)
                factors.append(factor)
                rescaled.append(rescale_translations(trajectory, factor).cpu().numpy())
                if refine:
                    refined.append(refine_trajectory(imgs, depth_m, trajectory.to(imgs.device), K,
                                                     **(refine_options or {})).cpu().numpy())
            if max_snippets is not None and len(preds) >= max_snippets:
                break
        if max_snippets is not None and len(preds) >= max_snippets:
            break
    if not preds:
        raise DataError(f"evaluate_pose: no {snippet_length}-frame snippet in {[d.name for d in chosen]} "
                        f"({', '.join(str(len(d.frames)) for d in chosen)} frames)")
    out = mean_pose_ate(preds, gts)
    if depth_net is not None:
        after = mean_pose_ate(rescaled, gts)
        out["consensus"] = {k: after[k] for k in ("mean_unscaled", "std_unscaled", "per_snippet_unscaled", "scale_ratio")}
        out["consensus"]["factor"] = summary(factors)
        out["consensus"]["automask"] = bool(automask)
        out["consensus"]["max_depth_m"] = max_depth_m
    if refined:
        r = mean_pose_ate(refined, gts)
        out["refined"] = {k: r[k] for k in ("mean", "std", "per_snippet", "mean_unscaled", "std_unscaled",
                                            "per_snippet_unscaled", "scale_ratio")}
        out["refined"]["options"] = dict(refine_options or {})
    out["drives"] = [d.name for d in chosen]
    out["pose_sources"] = {d.name: pose_source(d) for d in chosen}
    out["snippet_length"] = snippet_length
    out["network_scale"] = float(network_scale)
    out["frame_step"] = int(frame_step)
    return out


def evaluate_pose_by_drive(pose_net: torch.nn.Module, root, drives: Sequence[str] | None = None, **kwargs) -> dict:
    """:func:`evaluate_pose` on each drive with ground-truth poses alone (``{drive: result}``, each with
    both ATEs and the scale ratio); ``{}`` when none has poses."""
    from .data import kitti
    from .data.poses import pose_source

    names = [d.name for d in kitti.find_drives(root) if pose_source(d) is not None and (drives is None or d.name in drives)]
    return {n: evaluate_pose(pose_net, root, drives=[n], **kwargs) for n in names}


def pose_line(name: str, p: dict) -> str:
    """One line of a pose result: both ATEs (metres) and the scale ratio median(gt/pred)."""
    apart = f" of frames {p['frame_step']} apart" if p.get("frame_step", 1) > 1 else ""
    if p.get("network_scale", 1.0) != 1.0:
        apart += f", the network's translations times {p['network_scale']:g}"
    line = (f"{name} ({', '.join(p['pose_sources'].values())}): ATE over {p['n']} {p['snippet_length']}-frame snippets{apart} "
            f"scale-aligned {p['mean']:.4f} +- {p['std']:.4f} m, unscaled {p['mean_unscaled']:.4f} "
            f"+- {p['std_unscaled']:.4f} m, scale ratio {p['scale_ratio']['median']:.3f} (1.0 = metric)")
    if c := p.get("consensus"):
        masked = (", auto-masked" if c.get("automask") else "") + \
            (f", pixels nearer than {c['max_depth_m']:g} m" if c.get("max_depth_m") is not None else "")
        line += (f"; depth consensus{masked} (factor {c['factor']['median']:.3f}): unscaled {c['mean_unscaled']:.4f} "
                 f"+- {c['std_unscaled']:.4f} m, scale ratio {c['scale_ratio']['median']:.3f}")
    if r := p.get("refined"):
        opts = r.get("options") or {}
        how = (", auto-masked" if opts.get("automask") else "") + \
            (f", pixels nearer than {opts['max_depth_m']:g} m" if opts.get("max_depth_m") is not None else "") + \
            (", rates decayed" if opts.get("lr_decay") else "") + \
            (f", started at {'/'.join(f'{f:g}' for f in opts['starts'])}x" if opts.get("starts") else "") + \
            (f", inside the {opts['crop']} crop" if opts.get("crop") else "") + \
            (f", the worst {opts['trim']:.0%} trimmed" if opts.get("trim") else "")
        line += (f"; refined by direct alignment{how}: scale-aligned {r['mean']:.4f} m, unscaled {r['mean_unscaled']:.4f} "
                 f"+- {r['std_unscaled']:.4f} m, scale ratio {r['scale_ratio']['median']:.3f}")
    return line


# --------------------------------------------------------------------------------------------
# The pose part of ``vdepth evaluate``
# --------------------------------------------------------------------------------------------

def add_pose_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """``vdepth evaluate``'s pose options: ``--pose`` and how its snippets and depth consensus are made."""
    parser.add_argument("--pose", action="store_true",
                        help="also report the pose network's ATE on 5-frame snippets of drives with ground-truth poses (synthetic poses_02.txt, KITTI odometry poses, oxts), "
                             "unscaled also after the depth-consensus rescaling (vdepth.pose_scale)")
    parser.add_argument("--pose-frame-step", type=int, default=1, metavar="N",
                        help="with --pose: the frames of a snippet are N apart (2: twice the motion per frame pair; "
                             "a pose network that learned one speed shows a scale ratio near N)")
    parser.add_argument("--pose-from", type=int, default=0, metavar="I",
                        help="with --pose: snippets start at the drive's I-th frame (0-based) or later, e.g. 39 for the "
                             "held-out end of drive 0009 in the KITTI preset")
    parser.add_argument("--pose-stride", type=int, default=None, metavar="N",
                        help="with --pose: a snippet starts every N frames (default: its length, so they do not "
                             "overlap; 1: every frame, as the demo scores the held-out frames)")
    parser.add_argument("--consensus-mask", choices=["none", "auto"], default="none",
                        help="with --pose: the depth consensus scores every pixel (none, the default) or leaves out those "
                             "that move with the camera (auto: monodepth2's auto-mask, vdepth.pose_scale.moving_with_camera_mask)")
    parser.add_argument("--pose-refine", action="store_true",
                        help="with --pose: also the trajectories refined by direct alignment with the metric depth "
                             "(vdepth.pose_refine: each consecutive motion, all six degrees of freedom)")
    refine = parser.add_argument_group("pose refinement options (with --pose --pose-refine; none is the default, "
                                       "docs/results.md has the rule that judged each)")
    refine.add_argument("--pose-refine-decay", action="store_true",
                        help="with --pose-refine: the refinement's learning rates decay to zero along a half cosine")
    refine.add_argument("--pose-refine-mask", choices=["none", "auto"], default="none",
                        help="with --pose-refine: the refinement scores every pixel valid at the start (none, the default) "
                             "or only those the starting motion reconstructs better than the unwarped frame (auto: monodepth2's auto-mask)")
    refine.add_argument("--pose-refine-max-depth", type=float, default=None, metavar="M",
                        help="with --pose-refine: the refinement scores only the pixels whose predicted depth is below M "
                             "metres (default: every pixel)")
    refine.add_argument("--pose-refine-crop", choices=["none", "garg"], default="none",
                        help="with --pose-refine: the refinement scores every pixel (none, the default) or only those inside "
                             "the Garg crop (garg: the evaluation crop of the Eigen-split tables, below the sky)")
    refine.add_argument("--pose-refine-trim", type=float, default=0.0, metavar="F",
                        help="with --pose-refine: halfway through, drop the share F of each pair's pixels that fit worst "
                             "(a trimmed estimator; default 0: none)")
    refine.add_argument("--pose-refine-starts", default=None, metavar="F,F,...",
                        help="with --pose-refine: refine each motion from its translation times each factor (e.g. 0.8,1,1.25) "
                             "and keep the best-fitting result (default: 1, the network's motion as it is)")
    parser.add_argument("--pose-network-scale", type=float, default=1.0, metavar="F",
                        help="with --pose: multiply the pose network's translations by F before everything else "
                             "(a stress test of the consensus and the refinement: a network that misjudges the speed)")
    parser.add_argument("--consensus-max-depth", type=float, default=None, metavar="M",
                        help="with --pose: the depth consensus scores only the pixels whose predicted depth is below M "
                             "metres (default: every pixel)")


def _factors(option: str, text: str) -> tuple[float, ...]:
    """Comma-separated positive factors, or an :class:`~vdepth.errors.InputError` naming ``option``."""
    from .errors import InputError

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(0 < v < float("inf") for v in values):
        raise InputError(f"{option}: expected comma-separated positive factors, e.g. 0.8,1,1.25, got {text!r}")
    return values


def check_pose_cli_values(args: argparse.Namespace) -> None:
    """An :class:`~vdepth.errors.InputError` naming the pose option of an impossible value."""
    from .errors import InputError

    if args.pose_frame_step < 1:
        raise InputError(f"--pose-frame-step: expected an integer >= 1 (frames apart), got {args.pose_frame_step}")
    if args.pose_from < 0:
        raise InputError(f"--pose-from: expected a frame index >= 0, got {args.pose_from}")
    if args.pose_stride is not None and args.pose_stride < 1:
        raise InputError(f"--pose-stride: expected an integer >= 1 (frames between snippet starts), got {args.pose_stride}")
    for flag, value, what in (("--consensus-max-depth", args.consensus_max_depth, "number of metres"),
                              ("--pose-refine-max-depth", args.pose_refine_max_depth, "number of metres"),
                              ("--pose-network-scale", args.pose_network_scale, "factor")):
        if value is not None and not 0 < value < float("inf"):
            raise InputError(f"{flag}: expected a positive {what}, got {value}")
    if args.pose_refine_starts is not None:
        _factors("--pose-refine-starts", args.pose_refine_starts)
    if not 0 <= args.pose_refine_trim < 1:
        raise InputError(f"--pose-refine-trim: expected a fraction in [0, 1), got {args.pose_refine_trim}")
    for flag, given in (("--pose-refine-decay", args.pose_refine_decay), ("--pose-refine-mask", args.pose_refine_mask != "none"),
                        ("--pose-refine-max-depth", args.pose_refine_max_depth is not None),
                        ("--pose-refine-starts", args.pose_refine_starts is not None),
                        ("--pose-refine-crop", args.pose_refine_crop != "none"),
                        ("--pose-refine-trim", args.pose_refine_trim != 0)):
        if given and not args.pose_refine:
            raise InputError(f"{flag} applies to --pose-refine")


def refine_options_for_cli(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`vdepth.pose_refine.refine_trajectory` the refinement options ask for."""
    options = {}
    if args.pose_refine_decay:
        options["lr_decay"] = True
    if args.pose_refine_mask == "auto":
        options["automask"] = True
    if args.pose_refine_max_depth is not None:
        options["max_depth_m"] = args.pose_refine_max_depth
    if args.pose_refine_starts is not None:
        options["starts"] = _factors("--pose-refine-starts", args.pose_refine_starts)
    if args.pose_refine_crop != "none":
        options["crop"] = args.pose_refine_crop
    if args.pose_refine_trim:
        options["trim"] = args.pose_refine_trim
    return options


def pose_net_for_cli(args: argparse.Namespace):
    """``--pose``: the checkpoint's pose network, or an :class:`~vdepth.errors.InputError` when it has none
    or no drive under ``--data`` has ground-truth poses (checked before any depth is evaluated)."""
    from .checkpoint import checkpoint_paths, load_pose_net
    from .data.kitti import find_drives
    from .data.poses import pose_source
    from .errors import InputError

    pose_net = load_pose_net(args.checkpoint)
    if pose_net is None:
        raise InputError("--pose: the checkpoint has no pose network" if len(checkpoint_paths(args.checkpoint)) == 1
                         else "--pose: a checkpoint of the ensemble has no pose network")
    if not any(pose_source(d) is not None and (args.drives is None or d.name in args.drives)
               for d in find_drives(args.data)):
        raise InputError(f"--pose: no drive under {args.data} has ground-truth poses (poses_02.txt, "
                         f"odometry_poses.txt or oxts/)")
    return pose_net


def run_pose_cli(args: argparse.Namespace, pose_net: torch.nn.Module, depth_net: torch.nn.Module,
                 height: int, width: int) -> dict:
    """``vdepth evaluate --pose``: each drive's ATE (and the depth consensus with ``depth_net``) printed,
    and ``{"pose_by_drive", "pose"}`` (the drives pooled when there are several) for the JSON."""
    pose_net = pose_net.to(next(depth_net.parameters()).device)
    snippets = dict(snippet_length=5, max_snippets=args.max_frames, frame_step=args.pose_frame_step,
                    first_frame=args.pose_from, stride=args.pose_stride, depth_net=depth_net,
                    automask=args.consensus_mask == "auto", max_depth_m=args.consensus_max_depth, refine=args.pose_refine,
                    refine_options=refine_options_for_cli(args), network_scale=args.pose_network_scale)
    out = {"pose_by_drive": evaluate_pose_by_drive(pose_net, args.data, drives=args.drives, height=height, width=width,
                                                   **snippets)}
    for name, p in out["pose_by_drive"].items():
        print("pose " + pose_line(name, p))
    if len(out["pose_by_drive"]) > 1:
        out["pose"] = evaluate_pose(pose_net, args.data, drives=list(out["pose_by_drive"]), height=height, width=width,
                                    **snippets)
        print("pose, pooled (extra line): " + pose_line("all", out["pose"]))
    else:
        out["pose"] = next(iter(out["pose_by_drive"].values()))
    return out
