"""An inference-only copy of a network that computes the same function with cheaper layers.

Three rewrites, each exact up to floating-point round-off (the order of the sums changes, nothing else):

* :func:`fold_batch_norm`: eval-mode batch norm is ``s y + t`` per channel (running statistics), so a
  ``Conv2d``/``ConvTranspose2d`` followed by ``BatchNorm2d`` becomes one biased convolution.
* :class:`SubpixelConvTranspose2d`: the decoder's 4x4, stride-2, padding-1 transposed convolution
  is four 2x2 convolutions, one per output phase ``(y mod 2, x mod 2)``, interleaved (a pixel
  shuffle). Output row ``2m`` sums input rows ``m-1, m`` with kernel rows ``3, 1``; row ``2m+1``
  sums rows ``m, m+1`` with kernel rows ``2, 0`` (the same for columns). The same multiply-adds as
  plain convolutions: ONNX Runtime ran the transposed ones at about 30 G multiply-adds/s against
  55-75 for plain ones here, though the interleaving takes most of that back (1 % net).
* :class:`ChannelSplitConv2d`: a convolution whose input channel count is not a multiple of 16
  (the decoder's ``features + skip + 2 disparities``) is the sum of a convolution over the first
  multiple of 16 channels and a small one over the rest (a convolution is linear in its input
  channels), so blocked-layout CPU kernels (ONNX Runtime's NCHWc) take their fast path for the
  bulk. (Zero-padding the input to 16k channels instead measured about 5 % slower.)

:func:`inference_copy` applies all three. It is what ``vdepth export`` writes to ONNX (ONNX Runtime,
1 thread, 416 x 128, batch 1, measured alternately: batch norm folded 91 ms per image, + split
convolutions 79, + sub-pixel 78; ``bench/README.md``). ``bench/inference.py --optimize`` runs it with the
torch backend, where it measured slower than the plain network in channels_last (122 against 99 ms):
eager PyTorch pays for the extra pads, slices and the stack.
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

from .nets import pad_up_crop

__all__ = ["fold_batch_norm", "SubpixelConvTranspose2d", "ChannelSplitConv2d", "inference_copy"]

# output phase a (row or column parity) -> the two kernel taps it uses, for input offsets (a - 1, a)
_PHASE_TAPS = ((3, 1), (2, 0))


def _fold_pair(conv: nn.Module, bn: nn.BatchNorm2d) -> nn.Module:
    """A copy of ``conv`` computing ``bn(conv(x))`` with ``bn``'s running statistics (eval mode)."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("fold_batch_norm: a BatchNorm2d without running statistics cannot be folded")
    inv_std = torch.rsqrt(bn.running_var + bn.eps)
    scale = bn.weight.detach() * inv_std if bn.affine else inv_std
    shift = (bn.bias.detach() if bn.affine else 0.0) - bn.running_mean * scale
    folded = copy.deepcopy(conv)
    w = conv.weight.detach()
    if isinstance(conv, nn.ConvTranspose2d):
        if conv.groups != 1:
            raise ValueError("fold_batch_norm: grouped transposed convolutions are not supported")
        w = w * scale.view(1, -1, 1, 1)  # weight is C_in x C_out x k x k
    else:
        w = w * scale.view(-1, 1, 1, 1)  # weight is C_out x C_in/groups x k x k
    bias = shift if conv.bias is None else conv.bias.detach() * scale + shift
    folded.weight = nn.Parameter(w.clone(), requires_grad=False)
    folded.bias = nn.Parameter(bias.clone(), requires_grad=False)
    return folded


def _sequentials(net: nn.Module):
    return [m for m in net.modules() if isinstance(m, nn.Sequential)]


def fold_batch_norm(net: nn.Module) -> nn.Module:
    """An eval-mode copy of ``net`` with each ``Conv2d``/``ConvTranspose2d`` followed by a ``BatchNorm2d``
    (inside an ``nn.Sequential``) replaced by one biased convolution and an ``nn.Identity``.

    ``BN(y) = gamma (y - mean) / sqrt(var + eps) + beta`` with the running ``mean`` and ``var`` is
    ``s y + t`` per output channel: it folds into the weights (times ``s``) and the bias (``s b + t``).
    """
    out = copy.deepcopy(net).eval()
    for seq in _sequentials(out):
        children = list(seq._modules.items())
        for (name_a, a), (name_b, b) in zip(children, children[1:]):
            if isinstance(a, (nn.Conv2d, nn.ConvTranspose2d)) and isinstance(b, nn.BatchNorm2d):
                seq._modules[name_a] = _fold_pair(a, b)
                seq._modules[name_b] = nn.Identity()
    for p in out.parameters():
        p.requires_grad_(False)
    return out


class SubpixelConvTranspose2d(nn.Module):
    """``ConvTranspose2d(C_in, C_out, 4, stride=2, padding=1)`` as four 2x2 convolutions and a pixel shuffle.

    ``phase_weights[2a + b]`` (``C_out x C_in x 2 x 2``) produces output pixels ``(2m + a, 2n + b)``
    from the input padded by one pixel on the side that phase looks towards (module docstring).
    """

    def __init__(self, deconv: nn.ConvTranspose2d):
        super().__init__()
        if (deconv.kernel_size, deconv.stride, deconv.padding, deconv.output_padding, deconv.dilation, deconv.groups) != \
                ((4, 4), (2, 2), (1, 1), (0, 0), (1, 1), 1):
            raise ValueError("SubpixelConvTranspose2d: expected kernel 4, stride 2, padding 1, no output padding, "
                             f"dilation 1, groups 1; got {deconv}")
        w = deconv.weight.detach()  # C_in x C_out x 4 x 4
        phases = []
        for a in range(2):
            for b in range(2):
                k = w[:, :, list(_PHASE_TAPS[a])][:, :, :, list(_PHASE_TAPS[b])]
                phases.append(k.transpose(0, 1).contiguous())
        self.phase_weights = nn.ParameterList([nn.Parameter(k, requires_grad=False) for k in phases])
        b = deconv.bias.detach() if deconv.bias is not None else w.new_zeros(w.shape[1])
        self.bias = nn.Parameter(b.clone(), requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        for a in range(2):
            for b in range(2):
                xp = F.pad(x, (1 - b, b, 1 - a, a))  # (left, right, top, bottom)
                outs.append(F.conv2d(xp, self.phase_weights[2 * a + b], self.bias))
        y = torch.stack(outs, dim=2)  # B x C_out x 4 x H x W, phase index 2a + b
        B, C, _, H, W = y.shape
        return F.pixel_shuffle(y.reshape(B, 4 * C, H, W), 2)


class ChannelSplitConv2d(nn.Module):
    """``conv`` as the sum of a convolution over its first ``k`` input channels (``k`` the largest
    multiple of ``multiple``) and one over the remaining few (module docstring)."""

    def __init__(self, conv: nn.Conv2d, multiple: int = 16):
        super().__init__()
        if conv.groups != 1 or conv.in_channels <= multiple:
            raise ValueError(f"ChannelSplitConv2d: expected an ungrouped convolution with more than {multiple} "
                             f"input channels, got {conv}")
        self.k = conv.in_channels - conv.in_channels % multiple
        w = conv.weight.detach()
        kw = dict(kernel_size=conv.kernel_size, stride=conv.stride, padding=conv.padding, dilation=conv.dilation,
                  padding_mode=conv.padding_mode)
        self.main = nn.Conv2d(self.k, conv.out_channels, bias=conv.bias is not None, **kw)
        self.rest = nn.Conv2d(conv.in_channels - self.k, conv.out_channels, bias=False, **kw)
        self.main.weight = nn.Parameter(w[:, : self.k].clone(), requires_grad=False)
        self.rest.weight = nn.Parameter(w[:, self.k:].clone(), requires_grad=False)
        if conv.bias is not None:
            self.main.bias = nn.Parameter(conv.bias.detach().clone(), requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.main(x[:, : self.k]) + self.rest(x[:, self.k:])


class _BorderPadded(nn.Module):
    """``up`` (a x2 up-convolution) of the input padded by one pixel per side with ``mode``, two output pixels
    per side cropped away (:func:`vdepth.nets.pad_up_crop`), as :class:`vdepth.nets.BorderPaddedConvTranspose2d`
    does around a plain one."""

    def __init__(self, up: nn.Module, mode: str):
        super().__init__()
        self.up, self.mode = up, mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return pad_up_crop(self.up, x, self.mode)


def inference_copy(net: nn.Module, channel_multiple: int = 16) -> nn.Module:
    """An eval-mode, gradient-free copy of ``net`` with all three rewrites of the module docstring."""
    out = fold_batch_norm(net)
    for seq in _sequentials(out):
        for name, m in list(seq._modules.items()):
            if isinstance(m, nn.ConvTranspose2d) and m.kernel_size == (4, 4) and m.stride == (2, 2) \
                    and m.padding == (1, 1) and m.output_padding == (0, 0) and m.groups == 1:
                border_mode = getattr(m, "border_mode", "zeros")  # nets.BorderPaddedConvTranspose2d: pad, up, crop
                seq._modules[name] = SubpixelConvTranspose2d(m) if border_mode == "zeros" \
                    else _BorderPadded(SubpixelConvTranspose2d(m), border_mode)
            elif isinstance(m, nn.Conv2d) and m.groups == 1 and m.in_channels > channel_multiple \
                    and m.in_channels % channel_multiple:
                seq._modules[name] = ChannelSplitConv2d(m, channel_multiple)
    return out.eval()
