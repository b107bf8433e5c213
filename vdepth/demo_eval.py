"""Stage 3 of ``vdepth demo`` (sec. IV-B): everything the report scores, on the protocol of the preset.

Checkpoints and settings are chosen on the training drives' held-out frames only (``data.holdout_frames``);
the evaluation drives (``data.eval_drives``) are never seen by training. The stage scores

* **cross-drive**: each evaluation drive alone against its LiDAR (the KITTI preset: 2011_09_30_drive_0016
  and ``sfnd``), metric and median-scaled, beside the constant (each image's LiDAR median) and the
  drive's row oracle (:mod:`vdepth.per_drive`); every flip post-processing variant; the untrained network;
* **in-domain**: the held-out end of each training drive, against its LiDAR where it has scans
  (drive 0009), else against SGBM's depth (drive 0001: a classical reference, not ground truth);
* **Eigen**: the frames of the 697-frame Eigen test split present here, on drives not trained on
  (``--split-present`` of ``vdepth evaluate``), for the paper's Table 2;
* **pose**: the ATE of 5-frame snippets on each drive with ground-truth poses (odometry, oxts), scale-aligned
  and unscaled, with the scale ratio, and unscaled after the depth-consensus rescaling (:mod:`vdepth.pose_scale`);
  on a training drive's held-out frames also with frames two apart.
"""
from __future__ import annotations

from pathlib import Path

from .runs import JobError, data_root, eval_device, evaluate_checkpoint, training_drive_names

__all__ = ["EVALUATION_PROTOCOL", "evaluate_run", "held_out_in_domain", "eigen_present", "pose_by_drive"]

# Bumped when the evaluation stage computes something new, so that a finished demo re-evaluates
# (and re-draws) on its next run instead of reusing results of the older protocol.
EVALUATION_PROTOCOL = 6  # 3: per-drive tables with the row oracle, in-domain LiDAR/SGBM, Eigen present subset, pose per drive; 4: + held-out pose at frame steps 1 and 2; 5: + the depth-consensus pose scale; 6: + the pose refined by direct alignment (vdepth.pose_refine)


def _slim(r: dict) -> dict:
    return {"mean": r["mean"], "median_ratio": r.get("median_ratio"),
            "by_drive": {n: {"n_frames": t["n_frames"], "mean": t["mean"]} for n, t in r["by_drive"].items()}}


def evaluate_run(cfg, checkpoint, post_process: str) -> dict:
    """The demo's evaluation of ``checkpoint`` (a path, or a list of paths: an ensemble, :mod:`vdepth.ensemble`;
    module docstring); JSON-ready."""
    import torch

    from .inference import POST_PROCESS_MODES
    from .models import build_models

    model = evaluate_checkpoint(cfg, checkpoint, post_process, with_pose=cfg.data.root == "synthetic")
    variants = {post_process: _slim(model)}
    for mode in POST_PROCESS_MODES:
        if mode != post_process:
            variants[mode] = _slim(evaluate_checkpoint(cfg, checkpoint, mode, with_pose=False, row_oracle=False))
    torch.manual_seed(cfg.runtime.seed)
    untrained_net, _ = build_models(cfg)
    untrained = evaluate_checkpoint(cfg, None, post_process, depth_net=untrained_net, with_pose=False, row_oracle=False)
    out = {"protocol": EVALUATION_PROTOCOL, "model": model, "post_process_variants": variants, "untrained": _slim(untrained)}
    if cfg.data.root != "synthetic":
        out["in_domain"] = held_out_in_domain(cfg, checkpoint, untrained_net, post_process)
        out["eigen"] = eigen_present(cfg, checkpoint, post_process)
        out["pose_by_drive"] = pose_by_drive(cfg, checkpoint)
    return out


def held_out_in_domain(cfg, checkpoint, untrained_net, post_process: str) -> dict | None:
    """The held-out end of each training drive (``data.holdout_frames``, frames no training snippet
    touched): against LiDAR where the drive has scans (with the constant and the row oracle over those
    frames), else against SGBM on the full-size stereo pair. None without held-out frames."""
    from .data.kitti import find_drives
    from .evaluate import evaluate_drives
    from .inference import load_for_inference
    from .per_drive import tables_by_drive
    from .stereo_reference import drive_against_sgbm
    from .training.datasets import holdout_frames_by_drive

    d = cfg.data
    if not d.holdout_frames:
        return None
    root = data_root(cfg)
    drives = {dr.name: dr for dr in find_drives(root)}
    net = load_for_inference(checkpoint, "cpu")[0]
    out = {}
    for name, frames in holdout_frames_by_drive(cfg).items():
        dr = drives[name]
        with_gt = [f for f in frames if f in set(dr.velodyne_frames) | set(dr.gt_depth_frames)]
        if with_gt:
            split = [(dr.rel, int(f), "l") for f in with_gt]
            res = evaluate_drives(net.to(eval_device(cfg)), root, split=split, height=d.height, width=d.width,
                                  post_process=post_process, median_scaling="both")
            table = tables_by_drive(res)[name]
            base = evaluate_drives(untrained_net.to(eval_device(cfg)), root, split=split, height=d.height,
                                   width=d.width, post_process=post_process, median_scaling=False)
            out[name] = {"reference": "lidar", "frames": [with_gt[0], with_gt[-1]], "n_frames": table["n_frames"],
                         "mean": table["mean"], "median_ratio": table.get("median_ratio"),
                         "untrained": {"metric": base["mean"]["metric"]}}
        else:
            args = (dr, frames, d.height, d.width, post_process)
            model, untrained = drive_against_sgbm(net, *args), drive_against_sgbm(untrained_net.cpu(), *args)
            out[name] = {"reference": "sgbm", "frames": model.pop("frames"), "n_frames": len(frames),
                         "mean": {k: model[k] for k in ("metric", "median_scaled", "constant_ref_median")},
                         "untrained": {"metric": untrained["metric"]}}
    return out


def eigen_present(cfg, checkpoint, post_process: str, split: str = "eigen") -> dict:
    """The frames of the Eigen test split (``$VDEPTH_SPLITS_DIR/eigen_test_files.txt``) present under the
    run's root on drives it did not train on: ``{"n_frames", "split_total", "present_on_training_drives",
    "by_drive", "mean"}``, or ``{"error"}`` when the split file or its frames are not there."""
    from .checkpoint import load_depth_net
    from .data.kitti import read_split
    from .evaluate import evaluate_drives, resolve_split
    from .per_drive import tables_by_drive

    root, d = data_root(cfg), cfg.data
    try:
        path = resolve_split(split)
        entries = read_split(path)
    except (OSError, ValueError) as e:
        return {"error": str(e)}
    trained = set(training_drive_names(cfg, with_mixed=False))
    names = sorted({rel.split("/")[-1] for rel, _, _ in entries} - trained)
    net, _ = load_depth_net(checkpoint)
    try:
        res = evaluate_drives(net.to(eval_device(cfg)).eval(), root, split=str(path), drives=names, height=d.height,
                              width=d.width, post_process=post_process, median_scaling="both", split_present=True)
    except (OSError, ValueError) as e:
        return {"error": str(e), "split": str(path)}
    s = res["settings"]
    # frames present here but on drives that training saw, left out of the table
    on_training = s["split_total"] - s["split_missing"] - s["n_frames"] - len(s["skipped"])
    return {"split": Path(path).name, "split_total": s["split_total"], "n_frames": s["n_frames"],
            "present_on_training_drives": on_training, "drives": s["drives"], "mean": res["mean"],
            "by_drive": tables_by_drive(res), "frames": [(f["drive"], f["frame"]) for f in res["frames"]]}


def pose_by_drive(cfg, checkpoint) -> dict:
    """:func:`vdepth.pose_eval.evaluate_pose_by_drive` of the checkpoint's pose network on every drive of
    the run's root with ground-truth poses (5-frame snippets); ``{}`` without a pose network."""
    from .checkpoint import load_depth_net, load_pose_net
    from .pose_eval import evaluate_pose_by_drive
    from .training.datasets import holdout_frames_by_drive

    pose_net = load_pose_net(checkpoint)
    if pose_net is None:
        return {}
    pose_net = pose_net.to(eval_device(cfg)).eval()
    depth_net = load_depth_net(checkpoint)[0].to(eval_device(cfg)).eval()
    try:
        res = evaluate_pose_by_drive(pose_net, data_root(cfg), height=cfg.data.height, width=cfg.data.width,
                                     snippet_length=5, depth_net=depth_net, refine=True)
    except (OSError, ValueError) as e:
        raise JobError(f"pose evaluation under {data_root(cfg)}: {e}") from None
    trained = set(training_drive_names(cfg, with_mixed=False))
    out = {n: {**_pose_fields(p), "trained_on": n in trained} for n, p in res.items()}
    held = holdout_frames_by_drive(cfg) if cfg.data.holdout_frames else {}
    for n in out:
        if n in held:
            out[n]["held_out"] = _held_out_pose(cfg, pose_net, n, held[n], depth_net)
    return out


_POSE_KEYS = ("mean", "std", "n", "snippet_length", "mean_unscaled", "std_unscaled", "scale_ratio", "pose_sources")
_CONSENSUS_KEYS = ("mean_unscaled", "std_unscaled", "scale_ratio", "factor")
_REFINED_KEYS = ("mean", "std", "mean_unscaled", "std_unscaled", "scale_ratio")
HELD_OUT_FRAME_STEPS = (1, 2)  #: frames 1 and 2 apart: the second doubles the motion the pose network must read


def _pose_fields(p: dict) -> dict:
    out = {k: p[k] for k in _POSE_KEYS}
    if "consensus" in p:  # vdepth.pose_scale: the translations rescaled to agree with the metric depth
        out["consensus"] = {k: p["consensus"][k] for k in _CONSENSUS_KEYS}
    if "refined" in p:  # vdepth.pose_refine: each motion refined by direct alignment with the metric depth
        out["refined"] = {k: p["refined"][k] for k in _REFINED_KEYS}
    return out


def _held_out_pose(cfg, pose_net, name: str, held_frames: list[str], depth_net=None) -> dict:
    """ATE of every 5-frame snippet from the first of a training drive's held-out frames
    (``held_frames``, :func:`vdepth.training.datasets.holdout_frames_by_drive`) to the drive's end,
    of consecutive frames and of frames two apart: ``{"first_frame", "by_step": {step: result}}``. At two
    apart the car moves twice as far per frame pair; a pose network that learned one speed shows it
    there as a scale ratio near 2."""
    from .data.kitti import find_drives
    from .pose_eval import evaluate_pose

    drive = {d.name: d for d in find_drives(data_root(cfg))}[name]
    first = drive.frames.index(held_frames[0])
    by_step = {}
    for step in HELD_OUT_FRAME_STEPS:
        try:
            by_step[str(step)] = _pose_fields(evaluate_pose(
                pose_net, data_root(cfg), drives=[name], height=cfg.data.height, width=cfg.data.width,
                snippet_length=5, stride=1, frame_step=step, first_frame=first, depth_net=depth_net,
                refine=depth_net is not None))
        except ValueError:  # too few held-out frames for a snippet this wide
            continue
    return {"first_frame": drive.frames[first], "by_step": by_step}
