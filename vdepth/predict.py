"""``vdepth predict``: an image, a folder of images or a video -> colourised disparity and metric depth.

For every input frame the network sees the frame resized to its training size (``height x
width``); its disparity (a fraction of width, optionally flip post-processed as in sec. IV-B) is
resized back to the input's resolution ``H x W`` and converted with eq. 1,
``z = f b / (d W)`` -- ``f`` the focal length in pixels *of the input image*, ``b`` the stereo
baseline the network was trained with. Because ``d`` is a fraction of width, only ``f / W`` and
``b`` matter: by default both come from the checkpoint (its training calibration; an input of a
different size is assumed to have the same field of view), ``--focal`` (pixels at the input's
resolution) and ``--baseline`` (metres) override them.

Outputs in ``--out DIR``: for an image ``NAME.ext``: ``NAME_disp.png`` (colourised disparity) and
``NAME_depth.npy`` (float32 metres, ``H x W``); for a folder, the same for every image in it (images
whose names differ only in the extension keep it: ``a.jpg_disp.png``, ``a.png_disp.png``); for
a video ``NAME.mp4``: ``NAME_disp.mp4`` (or ``NAME_disp/<frame>.png`` with ``--frames``) and
``NAME_depth/<frame>.npy``. Used in ``06_evaluation`` and by ``make demo``.
"""
from __future__ import annotations

import argparse
import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .atomic import atomic_path, atomic_write_bytes
from .checkpoint import checkpoint_paths
from .errors import InputError, OutputError, check_positive, writable_folder
from .image import resize_image, truncation_problem
from .inference import DEFAULT_POST_PROCESS, POST_PROCESS_MODES, load_for_inference, predict_disparity

__all__ = [
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "InputError",
    "Camera",
    "camera_from_config",
    "read_image",
    "list_inputs",
    "predict_frame",
    "predict_path",
    "output_stems",
    "check_cli_values",
    "add_cli_arguments",
    "run_cli",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass
class Camera:
    """What eq. 1 needs: the focal length as a fraction of image width (``fx / W``) and the baseline."""

    focal_over_width: float
    baseline_m: float
    source: str = ""

    def focal_px(self, width: int) -> float:
        """Focal length in pixels of a ``width``-wide image with the same field of view."""
        return self.focal_over_width * float(width)


def _get(config, key, default=None):
    if config is None:
        return default
    if isinstance(config, dict):
        return config.get(key, default)
    return getattr(config, key, default)


def _training_root(config) -> str | None:
    """The training data root of a ``vdepth.train.Config`` (``data.root``; the synthetic world's folder
    for ``"synthetic"``), with ``$VARS`` and ``~`` expanded; None when the config names none."""
    data = _get(config, "data") or config
    root = _get(data, "root") or _get(data, "data_root") or _get(data, "kitti_root")
    if not isinstance(root, (str, os.PathLike)) or not str(root):
        return None
    if str(root) == "synthetic":
        out_dir = _get(_get(config, "runtime"), "out_dir", "runs/train")
        root = _get(data, "synthetic_dir") or str(Path(out_dir) / "synthetic_world")
    return os.path.expanduser(os.path.expandvars(str(root)))


def camera_from_config(config, checkpoint: dict | None = None) -> Camera | None:
    """The training camera from a checkpoint's config (or the checkpoint dict itself), or None.

    Looks for ``focal_over_width`` and ``baseline_m`` (at the top level or in a ``camera`` dict)
    first (what :func:`vdepth.train.fit` stores), then -- for checkpoints written before it stored one --
    reads the calibration of the training data root when that is an absolute path (``data.root``; the
    first of ``data.train_drives`` if set, else the first drive) with ``vdepth.data.kitti.read_calib``.
    Returns None when neither is available (the training data is not on this machine, or its root is
    relative and so would depend on the current folder).
    """
    for src in (_get(checkpoint, "camera"), checkpoint, _get(config, "camera"), config):
        f, b = _get(src, "focal_over_width"), _get(src, "baseline_m")
        if f and b:
            return Camera(float(f), float(b), "checkpoint")
    root = _training_root(config)
    # a relative root (a synthetic run's "<out_dir>/synthetic_world") would depend on the current folder
    if root is None or not os.path.isabs(root) or not Path(root).is_dir():
        return None
    try:
        from .data import kitti

        drives = kitti.find_drives(root)
        wanted = list(_get(_get(config, "data"), "train_drives") or [])
        drives = [d for d in drives if d.name in wanted] or drives
        date_dir = Path(drives[0].path).parent
        calib = kitti.read_calib(date_dir)
    except (OSError, ValueError):
        return None
    return Camera(float(calib.K_02[0, 0]) / calib.image_size_hw[1], float(calib.baseline_m), f"calibration of {date_dir}")


def read_image(path) -> np.ndarray:
    """``H x W x 3`` float32 RGB in [0, 1]; :class:`InputError` naming the path if unreadable."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: image not found")
    if problem := truncation_problem(path):
        raise InputError(f"{path}: {problem}")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot decode image (expected one of {', '.join(IMAGE_EXTENSIONS)})")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def list_inputs(path) -> tuple[str, list[Path]]:
    """``("image", [path])``, ``("folder", sorted images)`` or ``("video", [path])``; :class:`InputError` otherwise."""
    path = Path(path)
    if path.is_dir():
        images = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not images:
            raise InputError(f"{path}: folder holds no image ({', '.join(IMAGE_EXTENSIONS)})")
        return "folder", images
    if not path.is_file():
        raise InputError(f"{path}: input not found (expected an image, a folder of images or a video)")
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        return "image", [path]
    if path.suffix.lower() in VIDEO_EXTENSIONS:
        return "video", [path]
    raise InputError(f"{path}: unknown input type {path.suffix!r}; expected an image ({', '.join(IMAGE_EXTENSIONS)}), "
                     f"a video ({', '.join(VIDEO_EXTENSIONS)}) or a folder")


def output_stems(paths: list[Path]) -> list[str]:
    """The name each input's outputs start with: its stem, or its whole name when stems clash
    (``a.jpg`` and ``a.png`` give ``a.jpg_disp.png`` and ``a.png_disp.png``, not one ``a_disp.png``)."""
    stems = [p.stem.lower() for p in paths]
    return [p.name if stems.count(p.stem.lower()) > 1 else p.stem for p in paths]


def _video_frames(path: Path, max_frames: int | None) -> tuple[Iterator[np.ndarray], int, float]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open video (OpenCV VideoCapture failed)")
    ok, first = cap.read()
    if not ok or first is None:
        cap.release()
        raise InputError(f"{path}: video has no readable frame")
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 10.0
    if max_frames is not None:
        total = min(total, max_frames) if total > 0 else max_frames

    def gen():
        try:
            frame, n = first, 0
            while frame is not None and (max_frames is None or n < max_frames):
                yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
                n += 1
                ok, frame = cap.read()
                if not ok:
                    frame = None
        finally:
            cap.release()

    return gen(), total, fps


@torch.no_grad()
def predict_frame(depth_net: torch.nn.Module, image: np.ndarray, height: int, width: int,
                  camera: Camera | None = None, focal_px: float | None = None, baseline_m: float | None = None,
                  post_process: str = DEFAULT_POST_PROCESS) -> tuple[np.ndarray, np.ndarray | None]:
    """Disparity (fraction of width) and metric depth (metres, or None without a camera) at the input's size.

    ``image``: ``H x W x 3`` float RGB in [0, 1], any size. The network sees it at ``height x width``;
    the disparity is resized (bilinear) back to ``H x W`` and converted with eq. 1 using
    ``focal_px`` (pixels at ``W``; default ``camera.focal_px(W)``) and ``baseline_m`` (default ``camera.baseline_m``).
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image: expected H x W x 3 RGB, got shape {image.shape}")
    if focal_px is not None:
        check_positive("focal_px", focal_px, unit=" (pixels)")
    if baseline_m is not None:
        check_positive("baseline_m", baseline_m, unit=" (metres)")
    H, W = image.shape[:2]
    p = next(iter(depth_net.parameters()), None)
    device, dtype = (p.device, p.dtype) if p is not None else (torch.device("cpu"), torch.float32)
    x = torch.from_numpy(np.ascontiguousarray(resize_image(image, height, width), dtype=np.float32))
    x = x.permute(2, 0, 1)[None].to(device=device, dtype=dtype)
    disp = predict_disparity(depth_net, x, post_process).float()
    if disp.shape[-2:] != (H, W):
        disp = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
    disp_np = disp[0, 0].cpu().numpy()
    if not np.isfinite(disp_np).all():
        raise InputError(f"the network's disparity is not finite at {int((~np.isfinite(disp_np)).sum())} pixels")
    f = focal_px if focal_px is not None else (camera.focal_px(W) if camera is not None else None)
    b = baseline_m if baseline_m is not None else (camera.baseline_m if camera is not None else None)
    if f is None or b is None:
        return disp_np, None
    depth = (f * b / np.maximum(disp_np * W, 1e-3)).astype(np.float32)
    return disp_np, depth


_atomic_write = atomic_write_bytes


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    _atomic_write(path, buf.tobytes())


def _write_npy(path: Path, array: np.ndarray) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, array)
    _atomic_write(path, buf.getvalue())


def predict_path(depth_net: torch.nn.Module, input_path, out_dir, *, height: int, width: int,
                 camera: Camera | None = None, focal_px: float | None = None, baseline_m: float | None = None,
                 post_process: str = DEFAULT_POST_PROCESS, save_depth: bool = True, video_frames: bool = False,
                 max_frames: int | None = None, vmax: float | None = None, progress: bool = True) -> dict:
    """Run :func:`predict_frame` over an image, a folder or a video and write the outputs (module docstring).

    ``focal_px`` is in pixels of the *input* resolution (one value for every input). With
    ``save_depth`` a camera (or ``focal_px`` and ``baseline_m``) is required. ``vmax``: fixed top
    of the disparity colour scale (fraction of width); default per image for images, and for a
    video the first frame's 95th percentile, kept for the whole video (no flicker).
    Returns ``{"kind", "n_frames", "written": [paths]}``.
    """
    from tqdm import tqdm

    from .viz import colorize_disparity

    kind, paths = list_inputs(input_path)
    if max_frames is not None and max_frames < 1:
        raise InputError(f"max_frames: expected a frame count >= 1, got {max_frames}")
    if vmax is not None:
        check_positive("vmax", vmax, unit=" (fraction of width)")
    has_cam = (focal_px is not None or camera is not None) and (baseline_m is not None or camera is not None)
    if save_depth and not has_cam:
        raise InputError("predict: metric depth needs the focal length and baseline: the checkpoint has no calibration, "
                         "pass focal_px (pixels at the input resolution) and baseline_m (metres), or save_depth=False")
    out_dir = Path(out_dir)
    if kind == "folder" and out_dir.resolve() == Path(input_path).resolve():
        raise InputError(f"{out_dir}: the output folder is the input folder; its outputs would be read as inputs "
                         f"by the next run: choose another --out")
    written: list[str] = []  # images: the folder is made by the first write (a bad first image leaves none)
    kw = dict(height=height, width=width, camera=camera, focal_px=focal_px, baseline_m=baseline_m, post_process=post_process)

    if kind in ("image", "folder"):
        for p, stem in zip(tqdm(paths, desc="predict", unit="image", disable=not progress), output_stems(paths)):
            image = read_image(p)
            try:
                disp, depth = predict_frame(depth_net, image, **kw)
            except InputError as e:
                raise InputError(f"{p}: {e}") from None
            png = out_dir / f"{stem}_disp.png"
            _write_png(png, colorize_disparity(disp, vmax=vmax))
            written.append(str(png))
            if save_depth:
                npy = out_dir / f"{stem}_depth.npy"
                _write_npy(npy, depth)
                written.append(str(npy))
        return {"kind": kind, "n_frames": len(paths), "written": written}

    video = paths[0]
    frames, total, fps = _video_frames(video, max_frames)
    out_dir.mkdir(parents=True, exist_ok=True)
    depth_dir = out_dir / f"{video.stem}_depth"
    writer, n_done = None, 0
    final_video = out_dir / f"{video.stem}_disp.mp4"
    # the video is written to a temporary file beside it, released and renamed as the block ends
    # (removed instead on an error or an interruption); the exit stack runs release before the rename
    with contextlib.ExitStack() as video_file:
        for n, rgb in enumerate(tqdm(frames, total=total or None, desc="predict", unit="frame", disable=not progress)):
            try:
                disp, depth = predict_frame(depth_net, rgb, **kw)
            except InputError as e:
                raise InputError(f"{video} frame {n}: {e}") from None
            if vmax is None:
                vmax = float(np.percentile(disp, 95.0)) or 1.0
            colour = colorize_disparity(disp, vmax=vmax)
            if video_frames:
                png = out_dir / f"{video.stem}_disp" / f"{n:06d}.png"
                _write_png(png, colour)
                written.append(str(png))
            else:
                if writer is None:
                    tmp_video = video_file.enter_context(atomic_path(final_video, suffix=".mp4"))
                    h, w = colour.shape[:2]
                    writer = cv2.VideoWriter(str(tmp_video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                    video_file.callback(writer.release)
                    if not writer.isOpened():
                        raise OSError(f"{final_video}: OpenCV VideoWriter (mp4v) could not be opened; use --frames")
                writer.write(np.ascontiguousarray(colour[..., ::-1]))
            if save_depth:
                npy = depth_dir / f"{n:06d}.npy"
                _write_npy(npy, depth)
                written.append(str(npy))
            n_done = n + 1
    if writer is not None:
        written.insert(0, str(final_video))
    return {"kind": kind, "n_frames": n_done, "fps": fps, "written": written}


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth predict``."""
    parser.add_argument("input", help="an image, a folder of images, or a video file")
    parser.add_argument("--checkpoint", required=True, nargs="+", metavar="PT",
                        help="checkpoint (.pt) written by vdepth train; several (one training camera): their "
                             "ensemble, depths averaged (vdepth.ensemble), e.g. the KITTI demo's "
                             "runs/demo/train/last.pt runs/demo/train_member1/last.pt")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--focal", type=float, default=None,
                        help="focal length in pixels AT THE INPUT'S RESOLUTION (default: the checkpoint's training "
                             "calibration, scaled to the input width, i.e. the same field of view)")
    parser.add_argument("--baseline", type=float, default=None,
                        help="stereo baseline in metres the depth is measured in (default: the checkpoint's; KITTI 0.54)")
    parser.add_argument("--height", type=int, default=None, help="network input height (default: the checkpoint's config)")
    parser.add_argument("--width", type=int, default=None, help="network input width (default: the checkpoint's config)")
    parser.add_argument("--post-process", choices=POST_PROCESS_MODES, default=DEFAULT_POST_PROCESS,
                        help=f"flip post-processing (sec. IV-B; default {DEFAULT_POST_PROCESS})")
    parser.add_argument("--no-depth", action="store_true", help="write the colourised disparity only (no metric depth .npy)")
    parser.add_argument("--frames", action="store_true", help="for a video: write PNG frames instead of an .mp4")
    parser.add_argument("--max-frames", type=int, default=None, help="for a video: stop after this many frames")
    parser.add_argument("--vmax", type=float, default=None, help="top of the disparity colour scale (fraction of width)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--backend", choices=("torch", "onnxruntime"), default="torch",
                        help="torch (default) or onnxruntime (CPU; pip install -e '.[deploy]'; vdepth.onnx_backend)")
    parser.add_argument("--onnx", default=None, help="with --backend onnxruntime: a file from vdepth export "
                        "(default: export the checkpoint now, into a temporary folder)")


def check_cli_values(args: argparse.Namespace) -> None:
    """:class:`InputError` naming the option whose value is impossible (before anything is loaded)."""
    for name, unit in (("focal", " (pixels)"), ("baseline", " (metres)"), ("vmax", " (fraction of width)")):
        if getattr(args, name) is not None:
            check_positive(f"--{name}", getattr(args, name), unit=unit)
    for name in ("height", "width", "max_frames"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise InputError(f"--{name.replace('_', '-')}: expected an integer >= 1, got {value}")


def _onnx_backend(net, height: int, width: int, onnx_path):
    """``--backend onnxruntime``: the ONNX Runtime depth network; an :class:`InputError` naming the option
    when onnxruntime is not installed."""
    try:
        from .onnx_backend import onnx_depth_net

        return onnx_depth_net(net, height, width, onnx_path)
    except ImportError as exc:
        raise InputError(f"--backend onnxruntime: {exc}") from exc


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth predict``: returns 0 on success. A bad input raises one of the project's errors
    (:mod:`vdepth.errors`), which ``vdepth`` reports as one line and exit status 2."""
    paths = checkpoint_paths(args.checkpoint)  # one, or an ensemble's members
    check_cli_values(args)
    if len(paths) > 1 and args.backend == "onnxruntime":
        raise InputError("--backend onnxruntime: one checkpoint (vdepth export writes one network); an ensemble "
                         "of several runs on the torch backend")
    list_inputs(args.input)
    if problem := writable_folder(args.out):
        raise OutputError(problem)
    net, config, height, width = load_for_inference(paths, args.device, args.height, args.width)
    if args.backend == "onnxruntime":
        net = _onnx_backend(net, height, width, args.onnx)
    elif args.onnx is not None:
        raise InputError("--onnx: applies to --backend onnxruntime only")
    camera = None
    if not args.no_depth and (args.focal is None or args.baseline is None):
        from .checkpoint import load_checkpoint

        loaded = [load_checkpoint(p) for p in paths]  # each member's own training camera
        cameras = [camera_from_config(config if k == 0 else c.get("config"), c) for k, c in enumerate(loaded)]
        camera = cameras[0]
        if camera is not None and any(c is None or (c.focal_over_width, c.baseline_m) !=
                                      (camera.focal_over_width, camera.baseline_m) for c in cameras[1:]):
            raise InputError("--checkpoint: the ensemble's members were trained with different cameras ("
                             + ", ".join(f"{p}: {'none' if c is None else f'f/W {c.focal_over_width:.4f}, b {c.baseline_m:.4f} m'}"
                                         for p, c in zip(paths, cameras)) + "); pass --focal and --baseline")
        if camera is None:
            raise InputError("metric depth needs the focal length and baseline, and the checkpoint has no "
                             "calibration: pass --focal (pixels at the input resolution) and --baseline (metres), "
                             "or --no-depth")
    result = predict_path(net, args.input, args.out, height=int(height), width=int(width), camera=camera,
                          focal_px=args.focal, baseline_m=args.baseline, post_process=args.post_process,
                          save_depth=not args.no_depth, video_frames=args.frames, max_frames=args.max_frames,
                          vmax=args.vmax)
    src = "" if camera is None else f" (camera: {camera.source})"
    print(f"vdepth predict: {result['n_frames']} {result['kind']} frame(s) -> {args.out}{src}")
    return 0
