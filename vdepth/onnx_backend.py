"""ONNX Runtime inference backend: an exported depth network (``vdepth.export``) behind DepthNet's interface.

:class:`OnnxDepthNet` is a parameter-free ``nn.Module`` whose forward runs an ONNX Runtime session and
returns a :class:`~vdepth.nets.DepthOutput` holding the full-resolution scale only (``disp_left[0]``,
``disp_right[0]``): what ``vdepth.evaluate.predict_disparity`` and ``vdepth.predict`` read. So
``vdepth predict --backend onnxruntime`` runs the same code path with a different network. The
session runs on the CPU (``CPUExecutionProvider``) with ``threads`` intra-op threads (default
``torch.get_num_threads()``), all graph optimisations on.

Needs the optional extra: ``pip install -e '.[deploy]'`` (``onnxruntime``, ``onnx``).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .errors import InputError
from .nets import DepthOutput

__all__ = ["OnnxDepthNet", "onnx_depth_net"]

_MISSING = "the onnxruntime backend needs onnxruntime: pip install -e '.[deploy]'"


def _ort():
    try:
        import onnxruntime
    except ImportError as exc:
        raise ImportError(_MISSING) from exc
    return onnxruntime


class OnnxDepthNet(nn.Module):
    """An ONNX Runtime session of an exported DepthNet (``image -> disp_left, disp_right``).

    ``height`` and ``width`` are the size the graph was exported at (read from the file); inputs of
    another size raise :class:`~vdepth.errors.InputError` (a ``ValueError``) naming the file. Any batch size.
    """

    def __init__(self, path, threads: int | None = None):
        super().__init__()
        ort = _ort()
        self.path = str(path)
        if not Path(self.path).is_file():
            raise InputError(f"{self.path}: ONNX file not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads or torch.get_num_threads())
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(self.path, opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise InputError(f"{self.path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
        inputs, outputs = self.session.get_inputs(), [o.name for o in self.session.get_outputs()]
        if [i.name for i in inputs] != ["image"] or outputs != ["disp_left", "disp_right"]:
            raise InputError(f"{self.path}: expected a vdepth export (input 'image', outputs 'disp_left', 'disp_right'), "
                             f"got inputs {[i.name for i in inputs]} and outputs {outputs}")
        shape = inputs[0].shape
        if len(shape) != 4 or not all(isinstance(s, int) for s in shape[1:]) or shape[1] != 3:
            raise InputError(f"{self.path}: expected an input of B x 3 x H x W with a fixed H and W, got {shape}")
        self.height, self.width = int(shape[2]), int(shape[3])

    def disparity(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(disp_left, disp_right)``, each ``B x 1 x H x W`` float32, of ``B x 3 x H x W`` float32 images."""
        if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != (self.height, self.width):
            raise InputError(f"{self.path}: expected images of B x 3 x {self.height} x {self.width}, got "
                             f"{tuple(images.shape)} (the size is fixed at export: vdepth export --height --width)")
        left, right = self.session.run(None, {"image": np.ascontiguousarray(images, dtype=np.float32)})
        return left, right

    def forward(self, images: torch.Tensor) -> DepthOutput:
        left, right = self.disparity(images.detach().cpu().float().numpy())
        dev = images.device
        return DepthOutput([torch.from_numpy(left).to(dev)], [torch.from_numpy(right).to(dev)])


def onnx_depth_net(depth_net: nn.Module, height: int, width: int, onnx_path=None,
                   threads: int | None = None) -> OnnxDepthNet:
    """The ONNX Runtime backend for ``depth_net``: ``onnx_path`` when given (its size must be
    ``height x width``), else ``depth_net`` exported now into a temporary folder (``vdepth.export``)."""
    _ort()
    if onnx_path is None:  # exported into a temporary folder, removed once the session has read the file
        from .export import export_onnx

        with tempfile.TemporaryDirectory(prefix="vdepth_onnx_") as tmp:
            export_onnx(depth_net.cpu(), Path(tmp) / "depth.onnx", height, width)
            return OnnxDepthNet(Path(tmp) / "depth.onnx", threads)
    net = OnnxDepthNet(onnx_path, threads)
    if (net.height, net.width) != (int(height), int(width)):
        raise InputError(f"{onnx_path}: exported for {net.height} x {net.width} input, but the run uses {height} x {width} "
                         "(export again with --height/--width, or pass the same size to predict)")
    return net
