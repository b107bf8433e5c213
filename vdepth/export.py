"""``vdepth export``: a checkpoint's depth network as an ONNX file for ``vdepth predict --backend onnxruntime``.

What is exported: :class:`~vdepth.nets.DepthNet` in evaluation mode, rewritten by
``vdepth.inference_net.inference_copy`` (every batch norm folded into the convolution before it;
transposed convolutions as four 2x2 convolutions and a pixel shuffle; decoder inputs padded with
zero channels to a multiple of 16 -- the same function up to round-off), wrapped so that the graph
returns the two full-resolution outputs, ``disp_left`` and ``disp_right`` (``B x 1 x H x W``,
fractions of the image width, as ``DepthOutput.disp_left[0]`` / ``disp_right[0]``). The input
``image`` is ``B x 3 x H x W`` RGB in [0, 1] at the size given at export (the checkpoint's training
size by default); the batch axis is dynamic (one image, a flip pair, a batch of video frames). ONNX
opset :data:`OPSET` (17), TorchScript-based exporter (``torch.onnx.export(..., dynamo=False)``, which
needs neither ``onnx`` nor ``onnxscript``). The file is written atomically.

    vdepth export --checkpoint runs/kitti_subset_cpu/best.pt --out depth.onnx

The rewrites change nothing but round-off: the exported graph's outputs equal the torch network's to
about 1e-6 relative (``tests/test_export.py`` checks 1e-4 with ONNX Runtime).
"""
from __future__ import annotations

import argparse
import io
import warnings
from pathlib import Path

import torch
import torch.nn as nn

from .atomic import atomic_write_bytes
from .errors import OutputError
from .inference_net import inference_copy
from .nets import DepthNet

__all__ = ["OPSET", "DepthExport", "export_onnx", "add_cli_arguments", "run_cli"]

OPSET = 17
MIN_OPSET = 11  # before 11, ONNX bilinear Upsample has no half-pixel coordinates: 9 and 10 export, but their
                # disparity differs from torch's by about 1e-3 (tests/test_export.py); 8 cannot export


class DepthExport(nn.Module):
    """``image B x 3 x H x W -> (disp_left, disp_right)`` at full resolution: what the ONNX graph computes."""

    def __init__(self, depth_net: DepthNet):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.depth_net(image)
        return out.disp_left[0], out.disp_right[0]


def export_onnx(depth_net: DepthNet, path, height: int, width: int, opset: int = OPSET) -> dict:
    """Write ``depth_net`` (``inference_copy``: eval mode, batch norm folded; dynamic batch) to ``path`` as ONNX.

    ``height`` x ``width`` is the input size the graph is traced at and accepts. Returns
    ``{"path", "opset", "height", "width", "bytes"}``. ``depth_net`` is not modified.
    """
    if height < 1 or width < 1:
        raise ValueError(f"export_onnx: expected a positive height and width, got {height} x {width}")
    model = DepthExport(inference_copy(depth_net)).eval()  # eval BEFORE export: the exporter restores the mode it finds
    p = next(iter(model.parameters()))
    example = torch.rand(1, 3, int(height), int(width), dtype=p.dtype, device=p.device)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape arithmetic: the size is fixed at export
        torch.onnx.export(model, (example,), buf, dynamo=False, opset_version=opset, do_constant_folding=True,
                          input_names=["image"], output_names=["disp_left", "disp_right"],
                          dynamic_axes={"image": {0: "batch"}, "disp_left": {0: "batch"}, "disp_right": {0: "batch"}})
    data = buf.getvalue()
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data)
    except OSError as exc:  # the message names the file asked for, not the temporary one
        raise OutputError(f"{path}: cannot be written ({exc.strerror or exc})") from exc
    return {"path": str(path), "opset": opset, "height": int(height), "width": int(width), "bytes": len(data)}


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vdepth export``."""
    parser.add_argument("--checkpoint", required=True, help="checkpoint (.pt) written by vdepth train")
    parser.add_argument("--out", required=True, help="the .onnx file to write")
    parser.add_argument("--height", type=int, default=None, help="input height (default: the checkpoint's training size)")
    parser.add_argument("--width", type=int, default=None, help="input width (default: the checkpoint's training size)")
    parser.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")


def _max_opset() -> int:
    """The newest opset torch's (TorchScript) ONNX exporter writes."""
    try:
        from torch.onnx._constants import ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET
    except ImportError:  # a torch that moved the constant: the one the version tested with had
        return 20
    return int(ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET)


def check_cli_values(args: argparse.Namespace) -> None:
    """An :class:`~vdepth.errors.InputError` or :class:`~vdepth.errors.OutputError` naming the option of an
    impossible value, before the checkpoint is loaded: ``--opset`` outside what the graph and torch export
    (the decoder's bilinear up-sampling matches torch's from opset 11), ``--out`` that is a folder or cannot be written."""
    from .errors import InputError, writable_folder

    top = _max_opset()
    if not MIN_OPSET <= args.opset <= top:
        raise InputError(f"--opset: expected an ONNX opset from {MIN_OPSET} to {top}, got {args.opset}")
    out = Path(args.out)
    if out.is_dir():
        raise OutputError(f"--out: {out} is a folder; name the .onnx file to write")
    problem = writable_folder(out.parent, "--out")
    if problem:
        raise OutputError(problem)


def run_cli(args: argparse.Namespace) -> int:
    """``vdepth export``: 0 on success. A bad checkpoint or option raises one of the project's errors
    (:mod:`vdepth.errors`): ``vdepth`` reports it as one line and exit status 2."""
    from .inference import load_for_inference

    check_cli_values(args)
    net, _, height, width = load_for_inference(args.checkpoint, "cpu", args.height, args.width)
    info = export_onnx(net, args.out, height, width, args.opset)
    print(f"vdepth export: {args.checkpoint} -> {info['path']} (opset {info['opset']}, input B x 3 x {height} x {width}, "
          f"batch dynamic, batch norm folded, {info['bytes'] / 2 ** 20:.1f} MiB)")
    return 0
