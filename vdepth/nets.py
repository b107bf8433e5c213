"""Networks of sec. III-C: the disparity network and the pose + explainability-mask network.

``DepthNet`` is a DispNetS-style encoder-decoder with skip connections that predicts, from the
left image alone, a left and a right disparity at 4 scales ("disparity consensus": the same left
disparity drives the stereo warp of eq. 2 and, through ``z = f b / d``, the temporal warp of eq. 7).
``PoseMaskNet`` predicts the 6-DoF motion target->source for every source frame and, from a decoder
sharing its first 5 layers, the explainability masks of eq. 9.

Output activation: the paper writes "1/sigmoid(x)" for a positive depth, but the
losses warp with disparities, so the network outputs a *bounded disparity*
``d = max_disp * sigmoid(x)`` as a fraction of the image width (scale free: multiply by the width of
a scale to get pixels there). Depth in metres is then ``f b / (d W)`` (:func:`disparity_to_depth_m`).
The output bias is initialised so that the untrained network predicts ``init_disp`` everywhere
(a far, nearly fronto-parallel scene) rather than ``max_disp / 2`` (a wall 2-3 m away): from the
latter, bilinear sampling gives no useful gradient for far regions. Taught in ``05_training``.

Input sizes: any height and width that are multiples of ``2 ** n_levels`` (64 by default). Other
sizes are padded by replication to the next multiple and the outputs cropped back, so any size works.

Encoders (``DepthNet(encoder=...)``): the DispNetS one above (default, the paper's main network) or a
ResNet-18 / ResNet-50 (:mod:`vdepth.resnet`, the paper's "Resnet 18 and Resnet 50" comparison) under
the same decoder and disparity heads; the pose + mask network is the same for all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .geometry import check_shape
from .resnet import IMAGENET_MEAN, IMAGENET_STD, RESNET_ENCODERS, ResNetEncoder

__all__ = ["DepthOutput", "PoseMaskOutput", "DepthNet", "PoseMaskNet", "disparity_to_depth_m", "standardise_images",
           "INPUT_NORMS", "NORMS", "PADDINGS", "BorderPaddedConvTranspose2d", "pad_up_crop"]


@dataclass
class DepthOutput:
    """Disparities as fractions of the image width, 4 scales, full resolution first.

    ``disp_left[i]`` and ``disp_right[i]`` are ``B x 1 x H/2^i x W/2^i``; both are predicted from the
    left image. The same type is returned in training and evaluation.
    """

    disp_left: list[torch.Tensor]
    disp_right: list[torch.Tensor]


@dataclass
class PoseMaskOutput:
    """``pose``: ``B x (N-1) x 6`` vectors of ``T_src_tgt`` (see ``geometry.pose_vec2mat``), sources in
    input order; ``masks``: 4 scales (full first) of ``B x (N-1) x h x w`` explainability in (0, 1), or None."""

    pose: torch.Tensor
    masks: list[torch.Tensor] | None


def disparity_to_depth_m(disp_frac: torch.Tensor, focal_px, baseline_m, min_disp_px: float = 1e-3) -> torch.Tensor:
    """Eq. 1 for network outputs: depth ``f b / (d W)`` in metres, ``d`` a fraction of width ``W``.

    ``focal_px`` is the focal length in pixels *of an image of width W* (any scale: f and W scale
    together), a number or one value per batch item.
    """
    W = disp_frac.shape[-1]
    f = torch.as_tensor(focal_px, dtype=disp_frac.dtype, device=disp_frac.device).reshape(-1, 1, 1, 1)
    b = torch.as_tensor(baseline_m, dtype=disp_frac.dtype, device=disp_frac.device).reshape(-1, 1, 1, 1)
    return f * b / (disp_frac * W).clamp(min=min_disp_px)


# the layers' activations by name: DispNetS's ReLU everywhere but where DepthNet(decoder_activation="elu") puts
# monodepth's ELU in the decoder, whose gradient is never zero (a pixel at which every ReLU of the last decoder
# layer is off gets the head's bias alone, the untrained network's disparity, and no gradient to move it)
ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU}
INPUT_NORMS = ("fixed", "image")  # DepthNet(input_norm=...)


def standardise_images(img: torch.Tensor, min_std: float = 1e-3) -> torch.Tensor:
    """Each image of ``B x C x H x W`` minus its mean, divided by its standard deviation (both over its
    channels and pixels; the deviation at least ``min_std``, so a flat image gives zeros)."""
    mean = img.mean(dim=(1, 2, 3), keepdim=True)
    std = img.std(dim=(1, 2, 3), keepdim=True).clamp(min=min_std)
    return (img - mean) / std


NORMS = ("batch", "group")  # DepthNet(norm=...), PoseMaskNet(norm=...)
GROUPS = 8                  # norm="group": groups per layer (fewer where a layer has fewer channels)


def _norm(c: int, norm: str) -> nn.Module:
    """Batch norm (sec. IV-A) or group norm of ``gcd(GROUPS, c)`` groups (Wu and He 2018; not in the paper):
    each image normalised alone, the same in training and at test time, no running statistics."""
    return nn.BatchNorm2d(c) if norm == "batch" else nn.GroupNorm(math.gcd(GROUPS, c), c)


def _check_norm(norm: str, net: str) -> None:
    if norm not in NORMS:
        raise ValueError(f"{net}: norm must be one of {list(NORMS)}, got {norm!r}")


PADDINGS = ("zeros", "reflect")  # DepthNet(padding=...)


def pad_up_crop(up, x: torch.Tensor, border_mode: str) -> torch.Tensor:
    """``up`` (a 4x4, stride-2, padding-1 up-convolution) of ``x`` padded by one pixel per side with
    ``border_mode`` (``F.pad``'s), the two extra output pixels per side cropped away: the same size as
    ``up(x)``, with every output pixel given the same number of input taps."""
    return up(F.pad(x, (1, 1, 1, 1), mode=border_mode))[..., 2:-2, 2:-2]


class BorderPaddedConvTranspose2d(nn.ConvTranspose2d):
    """The decoder's 4x4, stride-2, padding-1 up-convolution with its border filled by ``border_mode``
    (``F.pad``'s ``"reflect"``) instead of zeros: the input padded by one pixel per side, the same
    transposed convolution, and the two extra output pixels per side cropped away. A plain transposed
    convolution gives its first and last output rows fewer input taps than the others, a mark of the border;
    here every output pixel gets the same count. The weights are a plain ``ConvTranspose2d``'s."""

    def __init__(self, c_in: int, c_out: int, border_mode: str = "reflect"):
        super().__init__(c_in, c_out, 4, stride=2, padding=1, bias=False)
        self.border_mode = border_mode

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        return pad_up_crop(super().forward, x, self.border_mode)


def _conv_bn(c_in: int, c_out: int, k: int, stride: int = 1, activation: str = "relu",
             norm: str = "batch", padding: str = "zeros") -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2, bias=False, padding_mode=padding),
        _norm(c_out, norm),
        ACTIVATIONS[activation](inplace=True),
    )


def _upconv_bn(c_in: int, c_out: int, activation: str = "relu", norm: str = "batch",
               padding: str = "zeros") -> nn.Sequential:
    """x2 up-sampling: a 4x4 stride-2 transposed convolution (exactly doubles the size)."""
    deconv = nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1, bias=False) if padding == "zeros" \
        else BorderPaddedConvTranspose2d(c_in, c_out, padding)
    return nn.Sequential(
        deconv,
        _norm(c_out, norm),
        ACTIVATIONS[activation](inplace=True),
    )


def _gaussian_init(module: nn.Module, std: float) -> None:
    """Gaussian random initialisation (sec. IV-A), He-scaled per layer unless ``std`` is given."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            fan_in = m.weight[0].numel() if isinstance(m, nn.Conv2d) else m.weight.shape[0] * m.weight[0, 0].numel()
            nn.init.normal_(m.weight, 0.0, std if std > 0 else math.sqrt(2.0 / fan_in))
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def _pad_to_multiple(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, int, int]:
    H, W = x.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, H, W


class DepthNet(nn.Module):
    """DispNetS-style disparity network (sec. III-C, Fig. 4a): left image -> left and right disparity.

    Args:
        max_disp: upper bound of the disparity as a fraction of image width (0.3 in monodepth).
        init_disp: disparity (fraction of width) the untrained network predicts everywhere.
        base_channels: width of the first encoder stage; stage i has ``base * 2^i`` channels, capped at 512.
        n_levels: number of stride-2 encoder stages (6: inputs are multiples of 64).
        residual: each finer scale predicts a correction of the up-sampled coarser prediction (in
            logit space) instead of a fresh value, so that the wide-basin signal of the coarse scales
            reaches the fine ones from the first step (not in the paper; measured in ``05_training``).
            ``"detach"`` does the same but lets no fine-scale gradient into the coarse prediction.
        coord_channel: append the normalised image row (-1 at the top, +1 at the bottom) as a fourth
            input channel, so the ground-plane prior "lower is nearer" is one weight away (not in
            the paper; a horizontal flip leaves it unchanged). DispNetS encoder only.
        encoder: ``"dispnet"`` (the stride-2 convolution pairs above) or ``"resnet18"`` / ``"resnet50"``
            (:class:`vdepth.resnet.ResNetEncoder`, the paper's "Resnet 18 and Resnet 50"; its five
            feature maps, 1/2 .. 1/32, are the skips, so ``n_levels`` is 5 and inputs are padded to
            multiples of 32). The decoder, its widths at each resolution (from ``base_channels``) and
            the disparity heads are the same for every encoder.
        imagenet_input: ResNet encoders only: normalise the input with ImageNet's mean and std (for
            weights trained on ImageNet, ``vdepth.resnet.load_resnet_weights``) instead of subtracting
            0.45. The mean and std are buffers (``input_mean``, ``input_std``), so a checkpoint carries
            the normalisation its weights were trained with.
        decoder_activation: ``"relu"`` (DispNetS's) or ``"elu"`` (monodepth's) after every up-convolution
            and decoder convolution; the encoder keeps its ReLUs. With ReLU, where all the last decoder
            layer's features are zero the head outputs its bias alone (about ``init_disp``) and passes no
            gradient back: a depth floor the far field and the sky stay on (not in the paper).
        input_norm: ``"fixed"`` (the input minus 0.45, or ImageNet's mean and std with ``imagenet_input``) or
            ``"image"``: each image standardised to zero mean and unit standard deviation over its channels and
            pixels, so that a global exposure gain does not reach the network (not in the paper).
        norm: ``"batch"`` (sec. IV-A) or ``"group"``: group norm instead in the DispNetS encoder and the decoder
            (not in the paper; a ResNet encoder keeps its batch norms).
        padding: ``"zeros"`` (DispNetS's) or ``"reflect"`` (monodepth2's): how every convolution of the encoder
            (a ResNet's too), the decoder and the heads, and every up-convolution
            (:class:`BorderPaddedConvTranspose2d`), fills the border of its input. Zeros mark the border, and a
            small image's deep features are mostly border (a 64-row input's deepest map has 2 rows), so each
            feature can tell its own row: the ground-plane prior comes free. Reflection shows the border as more
            image (not in the paper). Inputs must then be at least ``2 ** (n_levels + 1)`` pixels in each
            direction after the padding to a multiple of ``2 ** n_levels``, so the deepest map has 2 pixels.
    """

    def __init__(self, max_disp: float = 0.3, init_disp: float = 0.01, base_channels: int = 32,
                 n_levels: int = 6, init_std: float = 0.0, residual: bool | str = False,
                 coord_channel: bool = False, encoder: str = "dispnet", imagenet_input: bool = False,
                 decoder_activation: str = "relu", input_norm: str = "fixed", norm: str = "batch",
                 padding: str = "zeros"):
        super().__init__()
        _check_norm(norm, "DepthNet")
        if padding not in PADDINGS:
            raise ValueError(f"DepthNet: padding must be one of {list(PADDINGS)}, got {padding!r}")
        self.padding = padding
        if input_norm not in INPUT_NORMS:
            raise ValueError(f"DepthNet: input_norm must be one of {list(INPUT_NORMS)}, got {input_norm!r}")
        self.input_norm = input_norm
        if decoder_activation not in ACTIVATIONS:
            raise ValueError(f"DepthNet: decoder_activation must be one of {sorted(ACTIVATIONS)}, "
                             f"got {decoder_activation!r}")
        if encoder != "dispnet" and encoder not in RESNET_ENCODERS:
            raise ValueError(f"DepthNet: encoder must be one of {['dispnet', *sorted(RESNET_ENCODERS)]}, got {encoder!r}")
        if encoder != "dispnet" and coord_channel:
            raise ValueError(f"DepthNet: coord_channel needs encoder='dispnet' (a ResNet's conv1 takes 3 channels), "
                             f"got encoder={encoder!r}")
        if encoder == "dispnet" and imagenet_input:
            raise ValueError("DepthNet: imagenet_input applies to the ResNet encoders, got encoder='dispnet'")
        if not 0 < init_disp < max_disp:
            raise ValueError(f"DepthNet: expected 0 < init_disp < max_disp, got init_disp={init_disp}, max_disp={max_disp}")
        if n_levels < 4:
            raise ValueError(f"DepthNet: n_levels must be >= 4 (4 output scales), got {n_levels}")
        if residual not in (False, True, "detach"):
            raise ValueError(f"DepthNet: residual must be False, True or 'detach', got {residual!r}")
        self.max_disp, self.n_levels, self.residual = float(max_disp), int(n_levels), residual
        self.coord_channel = bool(coord_channel)
        self.encoder_name = encoder
        if encoder == "dispnet":
            chans = [min(base_channels * 2 ** i, 512) for i in range(n_levels)]
            kernels = [7, 5] + [3] * (n_levels - 2)
            self.enc = nn.ModuleList()
            c_prev = 4 if self.coord_channel else 3
            for c, k in zip(chans, kernels):
                self.enc.append(nn.Sequential(_conv_bn(c_prev, c, k, stride=2, norm=norm, padding=padding),
                                              _conv_bn(c, c, k, norm=norm, padding=padding)))
                c_prev = c
        else:
            self.encoder = ResNetEncoder(encoder)
            chans, self.n_levels = list(self.encoder.channels), len(self.encoder.channels)
            mean, std = (IMAGENET_MEAN, IMAGENET_STD) if imagenet_input else ((0.45,) * 3, (1.0,) * 3)
            self.register_buffer("input_mean", torch.tensor(mean).view(1, 3, 1, 1))
            self.register_buffer("input_std", torch.tensor(std).view(1, 3, 1, 1))
        n_levels = self.n_levels
        # Decoder level j (from deepest) up-samples to the resolution of encoder stage n-2-j (or the input);
        # its width at resolution 1/2^r is DispNetS's: min(base 2^(r-1), 512), and max(base / 2, 8) at r = 0.
        self.up, self.iconv, self.pred = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        dec_chans = [min(base_channels * 2 ** (i - 1), 512) if i > 0 else max(base_channels // 2, 8)
                     for i in range(n_levels)][::-1]
        c_in = chans[-1]
        for j, c in enumerate(dec_chans):
            skip = chans[n_levels - 2 - j] if j < n_levels - 1 else 0
            res_index = n_levels - 1 - j  # output resolution 1/2^res_index
            with_disp = res_index < 3  # disparities of the coarser scale feed the finer ones
            self.up.append(_upconv_bn(c_in, c, decoder_activation, norm=norm, padding=padding))
            self.iconv.append(_conv_bn(c + skip + (2 if with_disp else 0), c, 3, activation=decoder_activation, norm=norm,
                                       padding=padding))
            if res_index < 4:
                self.pred.append(nn.Conv2d(c, 2, 3, padding=1, padding_mode=padding))
            c_in = c
        if padding != "zeros" and encoder != "dispnet":
            for m in self.encoder.modules():
                if isinstance(m, nn.Conv2d) and any(p > 0 for p in m.padding):
                    m.padding_mode = padding  # every padded convolution of the ResNet too (its max pool keeps -inf)
        _gaussian_init(self, init_std)
        bias = math.log(init_disp / (max_disp - init_disp))  # sigmoid(bias) * max_disp == init_disp
        for i, p in enumerate(self.pred):
            nn.init.normal_(p.weight, 0.0, 1e-3)
            nn.init.constant_(p.bias, bias if (i == 0 or not self.residual) else 0.0)

    def forward(self, img: torch.Tensor) -> DepthOutput:
        check_shape("img", img, ("B", 3, "H", "W"))
        if self.input_norm == "image":
            img = standardise_images(img)
        x, H, W = _pad_to_multiple(img, 2 ** self.n_levels)
        if self.padding != "zeros" and min(x.shape[-2:]) < 2 ** (self.n_levels + 1):
            raise ValueError(f"DepthNet: padding={self.padding!r} with n_levels={self.n_levels} needs inputs of at least "
                             f"{2 ** (self.n_levels + 1)} pixels in each direction (the deepest map 2 pixels), got "
                             f"{H}x{W}")
        if self.encoder_name == "dispnet":
            if self.input_norm == "fixed":
                x = x - 0.45  # centre the [0, 1] input
            if self.coord_channel:
                rows = torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype).view(1, 1, H, 1)
                rows = F.pad(rows, (0, 0, 0, x.shape[-2] - H), mode="replicate")
                x = torch.cat([x, rows.expand(x.shape[0], 1, x.shape[-2], x.shape[-1])], dim=1)
            feats = []
            for stage in self.enc:
                x = stage(x)
                feats.append(x)
        else:
            if self.input_norm == "fixed":
                x = (x - self.input_mean.to(x.dtype)) / self.input_std.to(x.dtype)
            feats = self.encoder(x)
            x = feats[-1]
        outs: list[torch.Tensor] = []
        disp, logit = None, None
        for j, (up, iconv) in enumerate(zip(self.up, self.iconv)):
            x = up(x)
            parts = [x]
            if j < self.n_levels - 1:
                parts.append(feats[self.n_levels - 2 - j])
            if disp is not None:
                coarse_disp = disp.detach() if self.residual == "detach" else disp
                parts.append(F.interpolate(coarse_disp, scale_factor=2, mode="bilinear", align_corners=False))
            x = iconv(torch.cat(parts, dim=1))
            res_index = self.n_levels - 1 - j
            if res_index < 4:
                new_logit = self.pred[3 - res_index](x)
                if self.residual and logit is not None:
                    coarse = logit.detach() if self.residual == "detach" else logit
                    new_logit = new_logit + F.interpolate(coarse, scale_factor=2, mode="bilinear", align_corners=False)
                logit = new_logit
                disp = self.max_disp * torch.sigmoid(logit)
                outs.append(disp)
        outs = outs[::-1]  # full resolution first
        cropped = [o[..., : math.ceil(H / 2 ** i), : math.ceil(W / 2 ** i)] for i, o in enumerate(outs)]
        return DepthOutput([c[:, 0:1] for c in cropped], [c[:, 1:2] for c in cropped])


class PoseMaskNet(nn.Module):
    """Pose and explainability network (sec. III-C, Fig. 4b; SfMLearner's design).

    Input: target and ``N-1`` sources concatenated on channels. Pose: 7 stride-2 convolutions, a 1x1
    convolution to ``6 (N-1)`` channels and global average pooling, scaled by ``pose_scale`` (0.01 as
    in SfMLearner, so the untrained network predicts near-identity motion). ``translation_scale``
    (None = ``pose_scale``) scales the translation alone: SfMLearner's 0.01 suits its scale-free
    depth, but with metric depth a 1 m step between frames needs a raw output near 100, which Adam
    takes hundreds of steps to reach; rotations between frames stay small either way. Mask: 5 transposed
    convolutions on the first 5 encoder layers (with skips), 4 scales of ``2 (N-1)`` channels with a
    softmax over each pair; the second channel of each pair is the mask (eq. 9).
    Inputs: multiples of 32 in height and width (others are padded and cropped back). ``norm``: ``"batch"``
    (sec. IV-A) or ``"group"`` (group norm instead; not in the paper).
    """

    def __init__(self, n_frames: int = 3, with_mask: bool = True, pose_scale: float = 0.01, init_std: float = 0.0,
                 translation_scale: float | None = None, norm: str = "batch"):
        super().__init__()
        _check_norm(norm, "PoseMaskNet")
        if n_frames < 2:
            raise ValueError(f"PoseMaskNet: n_frames must be >= 2, got {n_frames}")
        self.n_src, self.with_mask, self.pose_scale = n_frames - 1, bool(with_mask), float(pose_scale)
        self.translation_scale = float(pose_scale if translation_scale is None else translation_scale)
        chans = [16, 32, 64, 128, 256, 256, 256]
        kernels = [7, 5, 3, 3, 3, 3, 3]
        self.enc = nn.ModuleList()
        c_prev = 3 * n_frames
        for c, k in zip(chans, kernels):
            self.enc.append(_conv_bn(c_prev, c, k, stride=2, norm=norm))
            c_prev = c
        self.pose_pred = nn.Conv2d(chans[-1], 6 * self.n_src, 1)
        if self.with_mask:
            up_chans = [256, 128, 64, 32, 16]
            self.mask_up = nn.ModuleList()
            c_in = chans[4]
            for i, c in enumerate(up_chans):
                skip = chans[3 - i] if i < 4 else 0
                self.mask_up.append(nn.ModuleDict({"up": _upconv_bn(c_in, c, norm=norm),
                                                   "fuse": _conv_bn(c + skip, c, 3, norm=norm)}))
                c_in = c
            self.mask_pred = nn.ModuleList([nn.Conv2d(c, 2 * self.n_src, 3, padding=1) for c in up_chans[1:]])
        _gaussian_init(self, init_std)
        nn.init.normal_(self.pose_pred.weight, 0.0, 1e-3)
        if self.with_mask:
            for p in self.mask_pred:  # start from "everything explainable" (mask ~ 0.88)
                nn.init.normal_(p.weight, 0.0, 1e-3)
                p.bias.data.view(self.n_src, 2).copy_(torch.tensor([0.0, 2.0]))

    def forward(self, tgt: torch.Tensor, srcs: torch.Tensor) -> PoseMaskOutput:
        check_shape("tgt", tgt, ("B", 3, "H", "W"))
        check_shape("srcs", srcs, (tgt.shape[0], self.n_src, 3, tgt.shape[2], tgt.shape[3]))
        x = torch.cat([tgt, srcs.flatten(1, 2)], dim=1)
        x, H, W = _pad_to_multiple(x, 32)  # the mask decoder mirrors 5 stride-2 layers
        x = x - 0.45
        feats = []
        for conv in self.enc:
            x = conv(x)
            feats.append(x)
        raw = self.pose_pred(x).mean(dim=(2, 3)).view(-1, self.n_src, 6)
        pose = torch.cat([self.translation_scale * raw[..., :3], self.pose_scale * raw[..., 3:]], dim=-1)
        masks = None
        if self.with_mask:
            x, masks = feats[4], []
            for i, block in enumerate(self.mask_up):
                x = block["up"](x)
                if i < 4:
                    x = torch.cat([x, feats[3 - i]], dim=1)
                x = block["fuse"](x)
                if i >= 1:
                    logits = self.mask_pred[i - 1](x)
                    b, _, h, w = logits.shape
                    prob = torch.softmax(logits.view(b, self.n_src, 2, h, w), dim=2)[:, :, 1]
                    masks.append(prob)
            masks = masks[::-1]
            masks = [m[..., : math.ceil(H / 2 ** i), : math.ceil(W / 2 ** i)] for i, m in enumerate(masks)]
        return PoseMaskOutput(pose, masks)
