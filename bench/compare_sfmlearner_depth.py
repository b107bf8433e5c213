"""Depth quality of SfmLearner-Pytorch beside vdepth on the same frames and wall-clock budget; JSON lines.

    python bench/compare_sfmlearner_depth.py --anchor /path/to/SfmLearner-Pytorch --minutes 14 --out runs/peer \\
        [--ours runs/demo/train/last.pt] [--anchor-pythonpath DIR]

The anchor is a checkout of ClementPinard/SfmLearner-Pytorch; nothing of it lives in this repository. Three steps:

1. **Export** (:func:`export_training_frames`): the training frames of the KITTI preset
   (``configs/kitti_subset_cpu.toml``: ``data.train_drives`` minus the last ``data.holdout_frames``
   frames of each) read with :mod:`vdepth.data.kitti`, written in the layout the anchor's
   ``datasets/sequence_folders.py`` reads, the one its ``data/prepare_train_data.py`` writes for KITTI raw:
   one folder per drive and camera (``<drive>_02`` left, ``<drive>_03`` right) of ``<frame id>.jpg``
   resized to 416 x 128 and a ``cam.txt`` with the rectified 3x3 intrinsics (``P_rect_0x``) scaled to
   that size, and ``train.txt``. ``val.txt`` lists the held-out frames (``<drive>_02_holdout``), the only
   frames its validation sees, as vdepth's own validation does. Every frame is kept (no static-frame
   filter, since vdepth trains on all of them).
2. **Train** (:func:`train_anchor`): the anchor's own, unmodified ``train.py`` with its README settings
   (``-b4 -m0.2 -s0.1 --sequence-length 3 --log-output``, default lr 2e-4), ``--epoch-size``
   steps per epoch so that it writes a checkpoint often, ``-j 0`` (data loading in the training
   process, like vdepth's ``runtime.num_workers = 0``), ``OMP_NUM_THREADS=--threads``, for ``--minutes``
   of wall clock from the start of its process; then it is frozen (SIGSTOP) and its latest complete
   ``dispnet_checkpoint.pth.tar`` (one that loads: a write caught half-way does not) is the one
   scored, before SIGINT ends it (SIGTERM 20 s later if it is still there). ``steps`` is that
   checkpoint's epoch times ``--epoch-size``, ``steps_logged`` the rows of its ``progress_log_full.csv``
   (one per step) at the deadline.
3. **Score** (:func:`score_anchor`): its DispNetS in eval mode on every LiDAR frame of ``--eval-drives``
   (default the preset's ``data.eval_drives``), the left image resized to 416 x 128 and normalised as its
   training normalises it, scored by :func:`vdepth.evaluate.evaluate_drives` itself (no flip
   post-processing; its disparity resized to the ground truth's size, then inverted), median-scaled
   per image: the same frames, ground truth, crop (Garg) and range (1e-3..80 m) as ``vdepth
   evaluate``. (Its own ``test_disp.py`` resizes the depth instead.) ``--ours CKPT`` adds a vdepth checkpoint's
   metric and median-scaled numbers on the same frames (:func:`vdepth.evaluate.evaluate_drives`).

One ``"bench": "compare_sfmlearner_depth"`` line per drive goes to stdout and to
``OUT/results.jsonl``; ``OUT/anchor_train.json`` holds the run (steps, minutes, load average, command).
The anchor's train.py needs packages vdepth does not (``tensorboardX path imageio blessings progressbar2
scikit-image``): install them into a folder of their own (``pip install --target DIR ...``, then delete the
``numpy`` and ``PIL`` it brought, so the anchor uses the environment's) and pass ``--anchor-pythonpath DIR``;
it is put on the PYTHONPATH of the anchor's process only, after a ``sitecustomize.py`` this script writes
into the run folder: with matplotlib 3.9 or newer it puts back ``matplotlib.cm.get_cmap``, which the
anchor's ``utils.py`` calls (its code runs unmodified).
"""
from __future__ import annotations

import argparse
import csv
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vdepth.atomic import atomic_write_text  # noqa: E402 (after the repository is on the path)

ANCHOR_HW = (128, 416)  # the anchor's training and test size (its README, prepare_train_data.py defaults)
ANCHOR_FILES = ("train.py", "models/__init__.py", "datasets/sequence_folders.py")
# its README's training command (the data folder first, then these); --epoch-size and -j are added
ANCHOR_README_ARGS = ["-b4", "-m0.2", "-s0.1", "--sequence-length", "3", "--log-output"]
CAMS = {2: "02", 3: "03"}


class AnchorError(RuntimeError):
    pass


def check_anchor(anchor_dir) -> Path:
    d = Path(anchor_dir).expanduser().resolve()
    if not d.is_dir():
        raise AnchorError(f"--anchor {anchor_dir}: not a directory (expected a checkout of ClementPinard/SfmLearner-Pytorch)")
    for rel in ANCHOR_FILES:
        if not (d / rel).is_file():
            raise AnchorError(f"--anchor {d}: {rel} not found (expected a checkout of ClementPinard/SfmLearner-Pytorch)")
    return d


# --------------------------------------------------------------------------------------------
# 1. export
# --------------------------------------------------------------------------------------------

def training_frames(cfg) -> dict[str, tuple[list[str], list[str]]]:
    """``{drive name: (training frame ids, held-out frame ids)}``: each of ``data.train_drives`` but its
    last ``data.holdout_frames`` frames, the frames no training snippet of the preset touches."""
    from vdepth.data import kitti

    d = cfg.data
    found = kitti.find_drives(os.path.expandvars(d.root))
    out = {}
    for name in d.train_drives:
        drive = kitti.get_drive(found, name)
        frames = sorted(drive.frames)
        n = int(d.holdout_frames)
        out[name] = (frames[:-n] if n else frames, frames[-n:] if n else [])
    return out


def _write_scene(folder: Path, drive, frames: list[str], cam: int, calib, height: int, width: int) -> int:
    import cv2

    from vdepth.data import kitti
    from vdepth.image import resize_image

    folder.mkdir(parents=True, exist_ok=True)
    size_h, size_w = None, None
    for frame in frames:
        image = kitti.read_image_uint8(kitti.camera_path(drive, frame, cam))
        size_h, size_w = image.shape[:2]
        small = resize_image(image, height, width)
        if not cv2.imwrite(str(folder / f"{frame}.jpg"), cv2.cvtColor(small, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{folder / (frame + '.jpg')}: cv2.imwrite failed")
    K = np.array(calib.K(cam), dtype=np.float64).copy()  # left 3x3 of P_rect_0x, at the image's size
    K[0] *= width / size_w
    K[1] *= height / size_h
    atomic_write_text(folder / "cam.txt", "\n".join(" ".join(f"{v:.18e}" for v in row) for row in K) + "\n")
    return len(frames)


def export_training_frames(cfg, out_dir, height: int = ANCHOR_HW[0], width: int = ANCHOR_HW[1],
                           right_camera: bool = True) -> dict:
    """Write the preset's training frames in the anchor's sequence-folder layout under ``out_dir``
    (module docstring); returns ``{"train_scenes", "val_scenes", "train_frames", "val_frames", "frames_by_drive"}``."""
    from vdepth.data import kitti

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    found = {d.name: d for d in kitti.find_drives(os.path.expandvars(cfg.data.root))}
    train_scenes, val_scenes, n_train, n_val, by_drive = [], [], 0, 0, {}
    for name, (train_ids, held_ids) in training_frames(cfg).items():
        drive = found[name]
        calib = kitti.read_calib(Path(drive.path).parent)
        cams = [2, 3] if right_camera and drive.has_right else [2]
        for cam in cams:
            scene = f"{name}_{CAMS[cam]}"
            n_train += _write_scene(out / scene, drive, train_ids, cam, calib, height, width)
            train_scenes.append(scene)
        if held_ids:
            scene = f"{name}_02_holdout"
            n_val += _write_scene(out / scene, drive, held_ids, 2, calib, height, width)
            val_scenes.append(scene)
        by_drive[name] = {"train": [train_ids[0], train_ids[-1], len(train_ids)],
                          "holdout": [held_ids[0], held_ids[-1], len(held_ids)] if held_ids else None}
    atomic_write_text(out / "train.txt", "".join(f"{s}\n" for s in train_scenes))
    atomic_write_text(out / "val.txt", "".join(f"{s}\n" for s in val_scenes))
    return {"train_scenes": train_scenes, "val_scenes": val_scenes, "train_frames": n_train, "val_frames": n_val,
            "frames_by_drive": by_drive}


# --------------------------------------------------------------------------------------------
# 2. train (the anchor's own train.py, stopped after --minutes)
# --------------------------------------------------------------------------------------------

def _latest_checkpoints(run_dir: Path) -> list[Path]:
    return sorted(run_dir.glob("checkpoints/**/dispnet_checkpoint.pth.tar"), key=lambda p: p.stat().st_mtime)


def _count_steps(run_dir: Path) -> int:
    logs = sorted(run_dir.glob("checkpoints/**/progress_log_full.csv"))
    if not logs:
        return 0
    with open(logs[-1], newline="") as f:
        return max(0, sum(1 for _ in csv.reader(f, delimiter="\t")) - 1)  # minus the header row


def _try_load(path: Path):
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # noqa: BLE001 - a checkpoint caught mid-write: keep the previous one
        return None


# The anchor's utils.py calls matplotlib.cm.get_cmap, which matplotlib 3.9 removed: a sitecustomize on the
# anchor's PYTHONPATH (its process only) puts it back, so its own code runs unmodified.
MATPLOTLIB_SHIM = """\
try:
    import matplotlib.cm
    if not hasattr(matplotlib.cm, "get_cmap"):
        def get_cmap(name=None, lut=None):
            cmap = matplotlib.colormaps[name or matplotlib.rcParams["image.cmap"]]
            return cmap if lut is None else cmap.resampled(lut)
        matplotlib.cm.get_cmap = get_cmap
except ImportError:
    pass
"""


def write_matplotlib_shim(folder: Path) -> Path:
    """``folder/sitecustomize.py`` restoring ``matplotlib.cm.get_cmap`` where it is gone; returns ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "sitecustomize.py", MATPLOTLIB_SHIM)
    return folder


def train_anchor(anchor: Path, data_dir: Path, run_dir: Path, minutes: float, *, epoch_size: int = 50,
                 threads: int = 1, pythonpath: str | None = None, poll_s: float = 2.0) -> dict:
    """Run the anchor's ``train.py`` on ``data_dir`` for ``minutes`` of wall clock (module docstring)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(anchor / "train.py"), str(data_dir.resolve()), *ANCHOR_README_ARGS,
           "--epoch-size", str(epoch_size), "-j", "0"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
               LINES="40", COLUMNS="160")  # its progress bars ask the terminal's size; none here
    shim = write_matplotlib_shim(run_dir / "shim")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(shim), pythonpath, str(anchor)) if p)
    log = open(run_dir / "train_stdout.log", "w")
    kept = run_dir / "dispnet_latest_complete.pth.tar"
    kept_epoch, seen_mtime = None, None
    load_start = os.getloadavg()[0]
    t0 = time.time()
    # SIGINT back to its default in the child: a background shell hands its jobs SIGINT ignored
    proc = subprocess.Popen(cmd, cwd=run_dir, env=env, stdout=log, stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = t0 + 60.0 * minutes

    def keep_latest(running: bool = True):
        """Copy the newest checkpoint that loads (a file caught mid-write does not)."""
        nonlocal kept_epoch, seen_mtime
        ckpts = _latest_checkpoints(run_dir)
        if not ckpts:
            return
        mtime = ckpts[-1].stat().st_mtime
        if mtime == seen_mtime or (running and time.time() - mtime < 1.0):  # unchanged, or perhaps being written
            return
        state = _try_load(ckpts[-1])
        if state is not None and "state_dict" in state:
            shutil.copyfile(ckpts[-1], kept)
            kept_epoch, seen_mtime = int(state.get("epoch", -1)), mtime

    while time.time() < deadline and proc.poll() is None:
        time.sleep(min(poll_s, max(0.0, deadline - time.time())))
        keep_latest()
    if proc.poll() is None:
        # frozen at the deadline, so that what it has written by then, and only that, is what counts
        proc.send_signal(signal.SIGSTOP)
        stop_s = time.time() - t0
        keep_latest(running=False)
        steps = _count_steps(run_dir)
        stopped_by = "SIGINT"
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGCONT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.terminate()
            stopped_by = "SIGTERM"
            proc.wait(timeout=60)
    else:
        stop_s, stopped_by = time.time() - t0, "exited"
        keep_latest(running=False)
        steps = _count_steps(run_dir)
    log.close()
    return {"command": " ".join(cmd), "cwd": str(run_dir), "threads": threads, "epoch_size": epoch_size,
            "minutes": minutes, "wall_s_to_stopped": round(stop_s, 1), "stopped_by": stopped_by,
            "returncode": proc.returncode, "steps_logged": steps,
            "checkpoint": str(kept) if kept_epoch is not None else None, "checkpoint_epoch": kept_epoch,
            "checkpoint_steps": None if kept_epoch is None else kept_epoch * epoch_size,
            "checkpoint_written_s": None if seen_mtime is None else round(seen_mtime - t0, 1),
            "load_avg_1m_start": round(load_start, 2), "load_avg_1m_end": round(os.getloadavg()[0], 2)}


# --------------------------------------------------------------------------------------------
# 3. score
# --------------------------------------------------------------------------------------------

def load_anchor_dispnet(anchor: Path, checkpoint):
    """The anchor's ``models.DispNetS`` with the weights of its ``dispnet_*.pth.tar``, in eval mode."""
    import torch

    if str(anchor) not in sys.path:
        sys.path.insert(0, str(anchor))
    models = importlib.import_module("models")
    if not str(Path(models.__file__).resolve()).startswith(str(anchor)):
        raise AnchorError(f"--anchor {anchor}: 'models' resolved to {models.__file__}")
    net = models.DispNetS()
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "state_dict" not in state:
        raise AnchorError(f"{checkpoint}: expected the anchor's checkpoint (a dict with 'state_dict')")
    net.load_state_dict(state["state_dict"])
    return net.eval()


def score_anchor(disp_net, root, drives, *, min_depth: float = 1e-3, max_depth: float = 80.0,
                 crop="garg") -> dict[str, dict]:
    """``{drive: {"median_scaled": mean metrics, "n_frames", "skipped"}}`` of the anchor's DispNetS
    (module docstring, step 3), through :func:`vdepth.evaluate.evaluate_drives`: the same frames, ground
    truth, resizing and crop as ``vdepth evaluate``, no flip post-processing, median-scaled per image."""
    import types

    import torch

    from vdepth.evaluate import evaluate_drives

    class AnchorAsDepthNet(torch.nn.Module):
        """[0, 1] images in, the anchor's normalisation (mean 0.5, std 0.5), its disparity out as
        ``disp_left[0]``: scale-free, which median scaling makes irrelevant."""

        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, images):
            disp = self.net((images - 0.5) / 0.5)
            disp = disp[0] if isinstance(disp, (list, tuple)) else disp
            return types.SimpleNamespace(disp_left=[disp.reshape(images.shape[0], 1, *disp.shape[-2:])])

    net = AnchorAsDepthNet(disp_net).eval()
    out = {}
    for name in drives:
        r = evaluate_drives(net, root, [name], height=ANCHOR_HW[0], width=ANCHOR_HW[1], post_process="none",
                            median_scaling=True, crop=crop, min_depth=min_depth, max_depth=max_depth)
        out[name] = {"median_scaled": r["mean"]["median_scaled"], "n_frames": r["settings"]["n_frames"],
                     "skipped": r["settings"]["skipped"]}
    return out


def score_ours(checkpoint: list, root, drives) -> dict[str, dict]:
    """``{drive: {"metric", "median_scaled", "n_frames"}}`` of a vdepth checkpoint (a list of one path, or an
    ensemble's paths), as ``vdepth evaluate``."""
    from vdepth.checkpoint import load_depth_net
    from vdepth.evaluate import evaluate_drives

    net, cfg = load_depth_net(checkpoint)  # several: their ensemble
    net.eval()
    out = {}
    for name in drives:
        r = evaluate_drives(net, root, [name], height=cfg.data.height, width=cfg.data.width, median_scaling="both")
        out[name] = {"metric": r["mean"]["metric"], "median_scaled": r["mean"]["median_scaled"],
                     "n_frames": r["settings"]["n_frames"], "height": cfg.data.height, "width": cfg.data.width}
    return out


def _short(m: dict) -> dict:
    return {k: round(float(v), 4) for k, v in m.items() if k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")}


def result_lines(anchor_scores: dict, ours_scores: dict | None, train_info: dict | None, ours=None) -> list[dict]:
    """One JSON record per drive: the anchor's median-scaled means, its steps and minutes, and beside
    them (``ours_*``) the vdepth checkpoint's median-scaled and metric means on the same frames when given."""
    lines = []
    for name, s in anchor_scores.items():
        rec = {"bench": "compare_sfmlearner_depth", "drive": name, "n_frames": s["n_frames"],
               "sfmlearner_median_scaled": _short(s["median_scaled"])}
        if train_info:
            rec.update(steps=train_info.get("checkpoint_steps"), steps_logged=train_info.get("steps_logged"),
                       minutes=train_info.get("minutes"), checkpoint_written_s=train_info.get("checkpoint_written_s"),
                       threads=train_info.get("threads"))
        if ours_scores and name in ours_scores:
            o = ours_scores[name]
            from vdepth.checkpoint import checkpoint_label

            rec.update(ours=checkpoint_label(ours), ours_n_frames=o["n_frames"], ours_hw=[o["height"], o["width"]],
                       ours_median_scaled=_short(o["median_scaled"]), ours_metric=_short(o["metric"]))
        lines.append(rec)
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--anchor", required=True, help="checkout of ClementPinard/SfmLearner-Pytorch")
    p.add_argument("--minutes", type=float, default=14.0, help="wall-clock budget of the anchor's training")
    p.add_argument("--out", required=True, help="folder for the exported data, the anchor's run and results.jsonl")
    p.add_argument("--config", default=str(ROOT / "configs" / "kitti_subset_cpu.toml"),
                   help="the vdepth preset whose training frames and evaluation drives are used")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--ours", nargs="+", metavar="PT",
                   help="a vdepth checkpoint scored on the same frames (optional); several: their ensemble, depths "
                        "averaged (vdepth.ensemble), e.g. the demo's runs/demo/train/last.pt runs/demo/train_member1/last.pt")
    p.add_argument("--eval-drives", nargs="+", help="default: the preset's data.eval_drives")
    p.add_argument("--epoch-size", type=int, default=50, help="the anchor's steps per epoch (one checkpoint each)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--anchor-pythonpath", help="folder with the anchor's extra packages (tensorboardX, path, ...)")
    p.add_argument("--anchor-checkpoint", help="score this dispnet checkpoint instead of training")
    p.add_argument("--no-right-camera", action="store_true", help="export the left camera only")
    args = p.parse_args(argv)

    from vdepth.config import load_config

    try:
        anchor = check_anchor(args.anchor)
    except AnchorError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.minutes <= 0 or args.epoch_size < 1 or args.threads < 1:
        print("error: --minutes must be > 0, --epoch-size and --threads >= 1", file=sys.stderr)
        return 2
    cfg = load_config(args.config, args.overrides)
    root = os.path.expandvars(cfg.data.root)
    drives = args.eval_drives or list(cfg.data.eval_drives)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train_info = None
    checkpoint = args.anchor_checkpoint
    if checkpoint is None:
        export = export_training_frames(cfg, out / "anchor_data", right_camera=not args.no_right_camera)
        print(json.dumps({"bench": "compare_sfmlearner_depth_export", **export}), flush=True)
        train_info = train_anchor(anchor, out / "anchor_data", out / "anchor_run", args.minutes,
                                  epoch_size=args.epoch_size, threads=args.threads, pythonpath=args.anchor_pythonpath)
        train_info["export"] = export
        atomic_write_text(out / "anchor_train.json", json.dumps(train_info, indent=1) + "\n")
        print(json.dumps({"bench": "compare_sfmlearner_depth_train", **{k: v for k, v in train_info.items() if k != "export"}}),
              flush=True)
        checkpoint = train_info["checkpoint"]
        if checkpoint is None:
            print(f"error: the anchor wrote no complete checkpoint in {args.minutes} minutes "
                  f"(see {out / 'anchor_run' / 'train_stdout.log'})", file=sys.stderr)
            return 1
    import torch

    torch.set_num_threads(args.threads)
    anchor_scores = score_anchor(load_anchor_dispnet(anchor, checkpoint), root, drives)
    ours_scores = score_ours(args.ours, root, drives) if args.ours else None
    lines = result_lines(anchor_scores, ours_scores, train_info, args.ours)
    atomic_write_text(out / "results.jsonl", "".join(json.dumps(r) + "\n" for r in lines))
    for r in lines:
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
