"""ResNet-18 / ResNet-50 encoders for :class:`~vdepth.nets.DepthNet` (the paper's "Resnet 18 and Resnet 50").

He et al., "Deep Residual Learning for Image Recognition", CVPR 2016: a 7x7 stride-2 stem and a 3x3
stride-2 max pool, then four stages of residual blocks (``BasicBlock`` x [2, 2, 2, 2] for ResNet-18,
``Bottleneck`` x [3, 4, 6, 3] for ResNet-50; the stride of a bottleneck sits on its 3x3 convolution,
"ResNet v1.5"). Written here from the paper; the module and parameter names are torchvision's
(``conv1``, ``bn1``, ``layer1.0.conv1``, ..., ``layer4.2.downsample.1.running_var``), so an ImageNet
state dict saved by torchvision loads as it is (:func:`load_resnet_weights`; its ``fc.*`` classifier
is ignored). Nothing here needs torchvision.

The encoder returns five feature maps, the skip connections of the DispNetS-style decoder: the
stem after its ReLU (1/2 of the input size) and the outputs of ``layer1`` .. ``layer4`` (1/4 .. 1/32),
with :attr:`ResNetEncoder.channels` channels (ResNet-18: 64, 64, 128, 256, 512; ResNet-50: 64, 256,
512, 1024, 2048). Inputs whose sides are multiples of 32 give exact halvings; ``DepthNet`` pads
other sizes. ImageNet weights expect ImageNet-normalised input (``IMAGENET_MEAN``, ``IMAGENET_STD``
on RGB in [0, 1]); ``DepthNet`` applies that normalisation when it is built with ``imagenet_input``.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn as nn

__all__ = ["RESNET_ENCODERS", "IMAGENET_MEAN", "IMAGENET_STD", "BasicBlock", "Bottleneck", "ResNetEncoder",
           "load_resnet_weights"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB mean and std of ImageNet, what torchvision's weights were trained on
IMAGENET_STD = (0.229, 0.224, 0.225)


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)


def _conv1x1(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions and an identity (or 1x1 projection) shortcut: ``relu(bn2(conv2(relu(bn1(conv1 x)))) + x)``."""

    expansion = 1

    def __init__(self, c_in: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(c_in, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _projection(c_in, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + shortcut)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (carrying the stride), 1x1 expand by 4, and a shortcut (ResNet-50's block)."""

    expansion = 4

    def __init__(self, c_in: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv1x1(c_in, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _projection(c_in, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + shortcut)


def _projection(c_in: int, c_out: int, stride: int) -> nn.Sequential | None:
    """The shortcut's 1x1 convolution + batch norm (``downsample.0``, ``downsample.1``) where the shape changes."""
    if stride == 1 and c_in == c_out:
        return None
    return nn.Sequential(_conv1x1(c_in, c_out, stride), nn.BatchNorm2d(c_out))


# name -> (block, blocks per stage)
RESNET_ENCODERS = {"resnet18": (BasicBlock, (2, 2, 2, 2)), "resnet50": (Bottleneck, (3, 4, 6, 3))}


class ResNetEncoder(nn.Module):
    """The convolutional part of ResNet-18 or ResNet-50 (no pooling head, no ``fc``); see the module docstring.

    ``forward(x)`` takes ``B x 3 x H x W`` (already normalised) and returns the list of five feature
    maps ``[stem, layer1, layer2, layer3, layer4]`` at 1/2, 1/4, 1/8, 1/16 and 1/32 of the input.
    """

    def __init__(self, name: str = "resnet18"):
        super().__init__()
        if name not in RESNET_ENCODERS:
            raise ValueError(f"ResNetEncoder: expected one of {sorted(RESNET_ENCODERS)}, got {name!r}")
        block, counts = RESNET_ENCODERS[name]
        self.name = name
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        c_in, channels = 64, [64]
        for i, (planes, n) in enumerate(zip((64, 128, 256, 512), counts)):
            blocks = []
            for b in range(n):
                blocks.append(block(c_in, planes, stride=2 if (b == 0 and i > 0) else 1))
                c_in = planes * block.expansion
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            channels.append(c_in)
        self.channels: tuple[int, ...] = tuple(channels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        stem = self.relu(self.bn1(self.conv1(x)))
        feats = [stem]
        x = self.maxpool(stem)
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            feats.append(x)
        return feats


def _shape(t) -> str:
    return " x ".join(map(str, t.shape)) if hasattr(t, "shape") else type(t).__name__


def load_resnet_weights(encoder: ResNetEncoder, path: str | os.PathLike) -> dict:
    """Load an ImageNet state dict in torchvision's format (``torch.save(model.state_dict())`` of
    ``torchvision.models.resnet18/50``) into ``encoder``, keys matched strictly.

    The classifier (``fc.weight``, ``fc.bias``) is ignored; ``num_batches_tracked`` may be absent (older
    torchvision files lack it). A missing file, a file that is not a dict of tensors, an unknown or
    missing key, or a tensor of the wrong shape raises ``ValueError`` (``FileNotFoundError``) naming the
    file and the key. Returns ``{"path", "n_tensors"}`` (tensors loaded).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model.encoder_weights file not found (a torchvision {encoder.name} state dict)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same thing here
        raise ValueError(f"{path}: not a readable torch state dict ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise ValueError(f"{path}: expected a state dict (a dict of parameter name -> tensor), got {type(state).__name__}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    expected = encoder.state_dict()
    unknown = sorted(set(state) - set(expected))
    missing = sorted(k for k in set(expected) - set(state) if not k.endswith("num_batches_tracked"))
    if unknown or missing:
        parts = ([f"unknown key {unknown[0]!r}" + (f" (+{len(unknown) - 1} more)" if len(unknown) > 1 else "")]
                 if unknown else []) + ([f"missing key {missing[0]!r}" + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else "")]
                                        if missing else [])
        raise ValueError(f"{path}: not a torchvision {encoder.name} state dict: {'; '.join(parts)}")
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{path}: key {key!r} holds a {type(value).__name__}, expected a tensor")
        if value.shape != expected[key].shape:
            raise ValueError(f"{path}: key {key!r} has shape {_shape(value)}, expected {_shape(expected[key])} "
                             f"for {encoder.name}")
    encoder.load_state_dict(state, strict=False)  # keys checked above; absent num_batches_tracked keep their value
    return {"path": str(path), "n_tensors": len(state)}
