"""Tests for vdepth.nets (sec. III-C): DepthNet, PoseMaskNet and disparity_to_depth_m.

Grouped shape / invariants (init values, bounds, padding, options) / architecture (counted from
the modules that actually run: hooks record which convolution feeds which batch norm) /
gradients / exceptions. Networks are tiny (base_channels 4, images 64 x 128 or smaller) so the
file runs in seconds on a 2-core CPU.
"""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from vdepth.nets import (BorderPaddedConvTranspose2d, DepthNet, DepthOutput, PoseMaskNet, PoseMaskOutput,
                         disparity_to_depth_m, standardise_images)

BASE = 4  # DepthNet base_channels: small and fast
SIZES_64 = [(64, 64), (64, 128)]  # multiples of 64
SIZES_ODD = [(37, 50), (50, 70)]  # padded to a multiple of 64, cropped back


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny tensors gain nothing from intra-op threads; on a loaded 2-core machine two threads made
    each forward ~100x slower (spin-waiting). Restored afterwards for the rest of the session."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def rand_images(batch, height, width, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, height, width, generator=gen, dtype=torch.float64).to(dtype)


def scale_sizes(height, width, n=4):
    return [(math.ceil(height / 2 ** i), math.ceil(width / 2 ** i)) for i in range(n)]


def run_with_hooks(net: nn.Module, *inputs):
    """Forward ``net`` recording every Conv2d / ConvTranspose2d / BatchNorm2d call in execution order.

    Returns ``(output, calls)``; each call is ``(module, input_tensor, output_tensor)``.
    """
    calls, handles = [], []

    def hook(module, args, output):
        calls.append((module, args[0], output))

    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.BatchNorm2d)):
            handles.append(m.register_forward_hook(hook))
    try:
        out = net(*inputs)
    finally:
        for h in handles:
            h.remove()
    return out, calls


def split_convs_by_batch_norm(calls):
    """Convolution calls whose output is the input of a BatchNorm2d call, and those whose output is not."""
    bn_inputs = [inp for m, inp, _ in calls if isinstance(m, nn.BatchNorm2d)]
    with_bn, without_bn = [], []
    for m, inp, out in calls:
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            (with_bn if any(out is b for b in bn_inputs) else without_bn).append((m, inp, out))
    return with_bn, without_bn


def all_outputs(out: DepthOutput):
    return list(out.disp_left) + list(out.disp_right)


# ================================================================================================
# DepthNet: shape


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("size", SIZES_64 + SIZES_ODD)
def test_depthnet_four_scales_full_resolution_first(size, batch, dtype):
    H, W = size
    net = DepthNet(base_channels=BASE).to(dtype).eval()
    out = net(rand_images(batch, H, W, dtype))
    assert isinstance(out, DepthOutput)
    assert len(out.disp_left) == 4 and len(out.disp_right) == 4
    for (h, w), dl, dr in zip(scale_sizes(H, W), out.disp_left, out.disp_right):
        assert tuple(dl.shape) == (batch, 1, h, w)
        assert tuple(dr.shape) == (batch, 1, h, w)
        assert dl.dtype == dtype and dr.dtype == dtype
        assert torch.isfinite(dl).all() and torch.isfinite(dr).all()


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_depthnet_same_type_in_train_and_eval(mode):
    net = DepthNet(base_channels=BASE)
    getattr(net, mode)()
    out = net(rand_images(3, 64, 128))
    assert type(out) is DepthOutput
    assert isinstance(out.disp_left, list) and isinstance(out.disp_right, list)
    assert [tuple(d.shape) for d in out.disp_left] == [(3, 1, h, w) for h, w in scale_sizes(64, 128)]


def test_depthnet_batch_one_trains_at_64x128():
    net = DepthNet(base_channels=BASE).train()
    out = net(rand_images(1, 64, 128))
    assert tuple(out.disp_left[0].shape) == (1, 1, 64, 128)


@pytest.mark.parametrize("size", SIZES_ODD)
def test_depthnet_odd_size_is_padded_and_cropped_back_top_left(size):
    """An odd-size input gives the same disparities as the replicate-padded input cropped at the top left."""
    H, W = size
    net = DepthNet(base_channels=BASE).double().eval()
    img = rand_images(2, H, W, torch.float64)
    Hp, Wp = math.ceil(H / 64) * 64, math.ceil(W / 64) * 64
    padded = F.pad(img, (0, Wp - W, 0, Hp - H), mode="replicate")
    out, out_padded = net(img), net(padded)
    for i, (h, w) in enumerate(scale_sizes(H, W)):
        torch.testing.assert_close(out.disp_left[i], out_padded.disp_left[i][..., :h, :w])
        torch.testing.assert_close(out.disp_right[i], out_padded.disp_right[i][..., :h, :w])


# ================================================================================================
# DepthNet: invariants (initial value, bounds)


@pytest.mark.parametrize("residual", [False, True, "detach"])
@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("max_disp,init_disp", [(0.3, 0.01), (0.5, 0.1)])
def test_untrained_depthnet_predicts_init_disp_everywhere(max_disp, init_disp, mode, residual):
    net = DepthNet(max_disp=max_disp, init_disp=init_disp, base_channels=BASE, residual=residual)
    getattr(net, mode)()
    with torch.no_grad():
        out = net(rand_images(3, 64, 128))
    for d in all_outputs(out):
        rel = (d / init_disp - 1).abs().max().item()
        assert rel < 0.1, f"untrained disparity deviates from init_disp={init_disp} by {rel:.3f} (relative)"


@pytest.mark.parametrize("max_disp", [0.1, 0.3])
def test_depthnet_output_is_bounded_in_open_interval(max_disp):
    """With large random prediction heads (logits of several units) the outputs fill (0, max_disp)."""
    net = DepthNet(max_disp=max_disp, init_disp=0.5 * max_disp, base_channels=BASE).double().eval()
    _, calls = run_with_hooks(net, rand_images(1, 64, 64, torch.float64))
    _, heads = split_convs_by_batch_norm(calls)
    with torch.no_grad():
        for m, _, _ in heads:
            m.weight.normal_(0.0, 1.0)
            m.bias.normal_(0.0, 3.0)
        out = net(rand_images(3, 64, 128, torch.float64))
    values = torch.cat([d.flatten() for d in all_outputs(out)])
    assert values.min() > 0 and values.max() < max_disp
    assert values.max() - values.min() > 0.5 * max_disp, "the bound should be reached by large logits"
    # Extreme inputs saturate the activation but never leave [0, max_disp].
    with torch.no_grad():
        out = net(1e3 * rand_images(2, 64, 64, torch.float64) - 500)
    values = torch.cat([d.flatten() for d in all_outputs(out)])
    assert torch.isfinite(values).all() and values.min() >= 0 and values.max() <= max_disp


# ================================================================================================
# DepthNet: architecture (counted from the modules that run)


def test_depthnet_batch_norm_on_every_layer_but_the_outputs():
    net = DepthNet(base_channels=BASE).train()
    _, calls = run_with_hooks(net, rand_images(2, 64, 64))
    with_bn, heads = split_convs_by_batch_norm(calls)
    assert len(with_bn) > 10
    for m, _, out in with_bn:
        assert m.bias is None, f"{m}: a convolution followed by batch norm needs no bias"
    bns = [m for m, _, _ in calls if isinstance(m, nn.BatchNorm2d)]
    assert len(bns) == len(with_bn), "one batch norm per hidden convolution"
    # The only convolutions without batch norm are the 4 prediction heads (left + right disparity).
    assert len(heads) == 4, f"expected 4 prediction heads without batch norm, found {len(heads)}: {[m for m, _, _ in heads]}"
    for m, _, out in heads:
        assert isinstance(m, nn.Conv2d) and m.out_channels == 2 and m.bias is not None
    head_sizes = sorted((out.shape[-2], out.shape[-1]) for _, _, out in heads)
    assert head_sizes == sorted(scale_sizes(64, 64))
    # Every Conv2d / ConvTranspose2d of the module ran (no dead layers hide from the count).
    n_convs = sum(isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) for m in net.modules())
    assert n_convs == len(with_bn) + len(heads)


def test_depthnet_transposed_convolutions_double_the_size():
    net = DepthNet(base_channels=BASE).eval()
    _, calls = run_with_hooks(net, rand_images(1, 64, 128))
    ups = [(inp, out) for m, inp, out in calls if isinstance(m, nn.ConvTranspose2d)]
    assert len(ups) == 6  # one per encoder stage (n_levels = 6)
    for inp, out in ups:
        assert out.shape[-2:] == (2 * inp.shape[-2], 2 * inp.shape[-1])


# ================================================================================================
# DepthNet: options


@pytest.mark.parametrize("residual", [True, "detach"])
def test_residual_options_run_and_train(residual):
    net = DepthNet(base_channels=BASE, residual=residual).train()
    out = net(rand_images(2, 64, 128))
    assert [tuple(d.shape) for d in out.disp_right] == [(2, 1, h, w) for h, w in scale_sizes(64, 128)]
    sum(d.mean() for d in all_outputs(out)).backward()
    assert all(p.grad is not None for p in net.parameters())


def _head_grad_from_full_resolution(net):
    """Gradient of the full-resolution output w.r.t. the coarsest (1/8) prediction head's parameters."""
    out, calls = run_with_hooks(net, rand_images(2, 64, 128))
    _, heads = split_convs_by_batch_norm(calls)
    coarsest = min(heads, key=lambda c: c[2].shape[-1])[0]
    assert coarsest.weight.shape[0] == 2
    loss = out.disp_left[0].sum() + out.disp_right[0].sum()
    grads = torch.autograd.grad(loss, list(coarsest.parameters()), allow_unused=True)
    return sum(0.0 if g is None else g.abs().sum().item() for g in grads)


def test_residual_true_passes_full_resolution_gradient_to_coarsest_head():
    assert _head_grad_from_full_resolution(DepthNet(base_channels=BASE, residual=True).train()) > 1e-3


def test_residual_detach_stops_full_resolution_gradient_at_coarsest_head():
    """BUG (nets.py, reported to the lead): ``residual="detach"`` promises "no fine-scale gradient
    into the coarse prediction", but the coarse *disparity* is also concatenated, undetached, into
    the next decoder level's input (``parts.append(F.interpolate(disp, ...))``), so the
    full-resolution loss still reaches the coarsest head's parameters through that path."""
    leak = _head_grad_from_full_resolution(DepthNet(base_channels=BASE, residual="detach").train())
    assert leak == 0.0, (f"residual='detach': full-resolution gradient reaches the coarsest prediction head "
                         f"(sum |grad| = {leak:.3g}) through the coarse disparity fed to the finer decoder level")


def test_coord_channel_is_row_coordinate_unchanged_by_horizontal_flip():
    H, W = 50, 70  # odd: the padded rows must not shift the coordinate of the real ones
    net = DepthNet(base_channels=BASE, coord_channel=True).eval()
    first = next(m for m in net.modules() if isinstance(m, nn.Conv2d))
    assert first.in_channels == 4
    seen = []
    handle = first.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    try:
        img = rand_images(2, H, W)
        out = net(img)
        net(img.flip(-1))
    finally:
        handle.remove()
    assert tuple(out.disp_left[0].shape) == (2, 1, H, W)
    coord, coord_flipped = seen[0][:, 3, :H, :W], seen[1][:, 3, :H, :W]
    torch.testing.assert_close(coord, coord_flipped, rtol=0, atol=0)
    # A row coordinate: constant along each row, -1 on the top row, +1 on the bottom row, increasing.
    torch.testing.assert_close(coord, coord[..., :1].expand_as(coord))
    column = coord[0, :, 0]
    assert column[0].item() == pytest.approx(-1.0) and column[-1].item() == pytest.approx(1.0)
    assert (column[1:] > column[:-1]).all()
    # The image channels of the flipped input are the flipped image channels.
    torch.testing.assert_close(seen[1][:, :3, :H, :W], seen[0][:, :3, :H, :W].flip(-1))


# ================================================================================================
# DepthNet: gradients


@pytest.mark.parametrize("kwargs", [{}, {"residual": True}, {"coord_channel": True}])
def test_depthnet_gradient_reaches_every_parameter(kwargs):
    net = DepthNet(base_channels=BASE, **kwargs).train()
    out = net(rand_images(3, 64, 64))
    gen = torch.Generator().manual_seed(1)
    loss = sum((d * torch.randn(d.shape, generator=gen)).sum() for d in all_outputs(out))
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, f"no gradient reaches {name}"
        assert p.grad.abs().sum() > 0, f"zero gradient at {name}"


def test_decoder_activation_elu_replaces_the_decoders_relus_only():
    relu, elu = DepthNet(base_channels=BASE), DepthNet(base_channels=BASE, decoder_activation="elu")
    for seq in [*elu.up, *elu.iconv]:
        assert isinstance(seq[-1], nn.ELU), seq
    for stage in elu.enc:
        assert all(isinstance(block[-1], nn.ReLU) for block in stage), "the encoder keeps its ReLUs"
    n_decoder = len(elu.up) + len(elu.iconv)
    assert sum(isinstance(m, nn.ELU) for m in elu.modules()) == n_decoder
    assert sum(isinstance(m, nn.ReLU) for m in relu.modules()) == sum(isinstance(m, nn.ReLU) for m in elu.modules()) + n_decoder
    # the same weights either way (a checkpoint's shapes do not say which; model.decoder_activation does)
    assert relu.state_dict().keys() == elu.state_dict().keys()


@pytest.mark.parametrize("activation", ["relu", "elu"])
def test_decoder_floor_where_the_last_layer_is_off(activation):
    """With every feature of the last decoder layer below zero, a ReLU decoder predicts the head's bias
    alone (the untrained disparity, ``init_disp``) and passes no gradient below the head: the depth floor
    of docs/results.md. An ELU decoder still varies with the image and passes gradient back."""
    net = DepthNet(base_channels=BASE, init_disp=0.01, decoder_activation=activation).eval()
    last_bn = net.iconv[-1][1]
    with torch.no_grad():
        last_bn.bias.fill_(-3.0)   # pre-activations about -3 everywhere
        last_bn.weight.fill_(0.1)  # ... give or take a little of the features
        net.pred[-1].weight.normal_(0.0, 0.5)  # a head that reads them strongly
    x = rand_images(2, 64, 128).requires_grad_(True)
    disp = net(x).disp_left[0]
    disp.sum().backward()
    if activation == "relu":
        assert torch.allclose(disp, torch.full_like(disp, disp.flatten()[0].item()), rtol=0, atol=1e-9)
        assert disp.flatten()[0].item() == pytest.approx(0.3 * torch.sigmoid(net.pred[-1].bias[0]).item(), abs=1e-7)
        assert last_bn.weight.grad.abs().max() == 0 and x.grad.abs().max() == 0
    else:
        assert disp.std() > 1e-5
        assert last_bn.weight.grad.abs().max() > 1e-3 and x.grad.abs().max() > 0


def _encoder_feature_ranges(net: DepthNet, img: torch.Tensor) -> list[float]:
    """Per encoder map, the largest (max - min over the pixels) of any channel."""
    with torch.no_grad():
        if net.encoder_name == "dispnet":
            x, feats = img - 0.45, []
            for stage in net.enc:
                x = stage(x)
                feats.append(x)
        else:
            feats = net.encoder((img - net.input_mean) / net.input_std)
    return [float((f.amax(dim=(-2, -1)) - f.amin(dim=(-2, -1))).max()) for f in feats]


@pytest.mark.parametrize("encoder", ["dispnet", "resnet18"])
def test_reflect_padding_hides_the_border_from_the_encoder(encoder):
    """On an image of one colour, every feature map of a zero-padded encoder varies from the border inwards
    (each feature can tell where it is); with reflection padding every map is as flat as its input."""
    flat = torch.full((1, 3, 64, 192), 0.6)
    zeros = DepthNet(base_channels=BASE, n_levels=5, encoder=encoder).eval()
    reflect = DepthNet(base_channels=BASE, n_levels=5, encoder=encoder, padding="reflect").eval()
    reflect.load_state_dict(zeros.state_dict())  # the same weights: only the border differs
    assert min(_encoder_feature_ranges(zeros, flat)) > 1e-3
    assert max(_encoder_feature_ranges(reflect, flat)) < 1e-5
    assert zeros.state_dict().keys() == reflect.state_dict().keys()


def test_border_padded_upconv_has_no_border_and_the_plain_interior():
    torch.manual_seed(0)
    padded = BorderPaddedConvTranspose2d(4, 3)
    plain = nn.ConvTranspose2d(4, 3, 4, stride=2, padding=1, bias=False)
    plain.weight.data.copy_(padded.weight.data)
    x = torch.randn(2, 4, 6, 8)
    assert padded(x).shape == plain(x).shape == (2, 3, 12, 16)
    assert torch.allclose(padded(x)[..., 2:-2, 2:-2], plain(x)[..., 2:-2, 2:-2], rtol=0, atol=1e-6)
    assert not torch.allclose(padded(x), plain(x), atol=1e-3)  # the borders do differ
    flat = torch.ones(1, 4, 6, 8)  # a x2 up-convolution of a flat map repeats with period 2: at the border too
    for up, border in ((padded, False), (plain, True)):
        y = up(flat)
        periodic = torch.allclose(y[..., :-2, :], y[..., 2:, :], atol=1e-6) and torch.allclose(y[..., :-2], y[..., 2:], atol=1e-6)
        assert periodic != border


def test_reflect_padding_needs_a_deepest_map_of_two_pixels():
    net = DepthNet(base_channels=BASE, n_levels=5, padding="reflect")
    assert net(rand_images(1, 64, 64)).disp_left[0].shape == (1, 1, 64, 64)
    with pytest.raises(ValueError, match=r"padding='reflect' with n_levels=5 needs inputs of at least 64 pixels.*32x64"):
        net(rand_images(1, 32, 64))


def test_standardise_images_per_image_over_channels_and_pixels():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 3, 8, 10, generator=g) * torch.tensor([0.2, 1.0, 3.0]).view(3, 1, 1, 1)
    out = standardise_images(img)
    for i in range(3):  # each image on its own, all channels together (colour ratios kept)
        assert out[i].mean().item() == pytest.approx(0.0, abs=1e-6)
        assert out[i].std().item() == pytest.approx(1.0, abs=1e-5)
        torch.testing.assert_close(out[i], (img[i] - img[i].mean()) / img[i].std())
    flat = standardise_images(torch.full((1, 3, 4, 4), 0.7))
    assert torch.isfinite(flat).all() and flat.abs().max() < 1e-3  # a flat image: zeros (its rounding), not a division by 0


@pytest.mark.parametrize("encoder", ["dispnet", "resnet18"])
def test_input_norm_image_makes_the_depth_indifferent_to_a_global_gain(encoder):
    """input_norm="image": the same disparities for an image and a darker or brighter copy (no clipping);
    the fixed normalisation (the default) answers the exposure."""
    torch.manual_seed(0)
    img = torch.rand(2, 3, 64, 128) * 0.5
    for norm, indifferent in (("image", True), ("fixed", False)):
        net = DepthNet(base_channels=BASE, n_levels=5, encoder=encoder, input_norm=norm).eval()
        with torch.no_grad():
            for p in net.pred:  # heads away from their near-constant initial output, so the input shows
                nn.init.normal_(p.weight, 0.0, 0.3)
            ref = net(img).disp_left[0]
            for gain in (0.5, 1.7):
                close = torch.allclose(net(img * gain).disp_left[0], ref, rtol=1e-4, atol=1e-6)
                assert close == indifferent, (norm, gain)


def test_group_norm_replaces_every_batch_norm_and_each_image_stands_alone():
    """norm="group": no batch norm left in either network; training and test mode give the same output, and an
    image's disparity does not depend on the other images of its batch (with batch norm it does, in training)."""
    torch.manual_seed(0)
    depth, pose = DepthNet(base_channels=BASE, n_levels=5, norm="group"), PoseMaskNet(n_frames=3, norm="group")
    for net in (depth, pose):
        assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules())
        assert sum(isinstance(m, nn.GroupNorm) for m in net.modules()) > 5
    img = torch.rand(3, 3, 64, 128)
    with torch.no_grad():
        for p in depth.pred:
            nn.init.normal_(p.weight, 0.0, 0.3)
        train_out = depth.train()(img).disp_left[0]
        torch.testing.assert_close(depth.eval()(img).disp_left[0], train_out)
        torch.testing.assert_close(depth.train()(img[:1]).disp_left[0], train_out[:1], rtol=1e-4, atol=1e-6)
        batch_norm = DepthNet(base_channels=BASE, n_levels=5).train()
        assert not torch.allclose(batch_norm(img[:1]).disp_left[0], batch_norm(img).disp_left[0][:1])
        srcs = torch.rand(3, 2, 3, 64, 128)
        torch.testing.assert_close(pose.train()(img, srcs).pose[:1], pose.train()(img[:1], srcs[:1]).pose,
                                   rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="norm"):
        PoseMaskNet(norm="layer")


# ================================================================================================
# DepthNet: exceptions


@pytest.mark.parametrize("kwargs,field", [
    ({"max_disp": 0.3, "init_disp": 0.3}, "init_disp"),
    ({"max_disp": 0.3, "init_disp": 0.5}, "init_disp"),
    ({"init_disp": 0.0}, "init_disp"),
    ({"n_levels": 3}, "n_levels"),
    ({"residual": "x"}, "residual"),
    ({"decoder_activation": "tanh"}, "decoder_activation"),
    ({"input_norm": "batch"}, "input_norm"),
    ({"norm": "instance"}, "norm"),
    ({"padding": "replicate"}, "padding"),
])
def test_depthnet_rejects_bad_arguments(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DepthNet(base_channels=BASE, **kwargs)


@pytest.mark.parametrize("shape", [(2, 4, 64, 64), (3, 64, 64), (2, 1, 64, 64)])
def test_depthnet_shape_error_names_img(shape):
    with pytest.raises(ValueError, match="img"):
        DepthNet(base_channels=BASE)(torch.rand(*shape))


# ================================================================================================
# PoseMaskNet

PH, PW = 32, 64  # pose tests: small images (the pose encoder has fixed widths up to 256)


def pose_inputs(batch, n_frames, H=PH, W=PW, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    tgt = torch.rand(batch, 3, H, W, generator=gen, dtype=torch.float64).to(dtype)
    srcs = torch.rand(batch, n_frames - 1, 3, H, W, generator=gen, dtype=torch.float64).to(dtype)
    return tgt, srcs


def test_pose_encoder_has_seven_stride2_convs_and_a_1x1_head():
    for n_frames in (3, 5):
        net = PoseMaskNet(n_frames=n_frames, with_mask=False).eval()
        out, calls = run_with_hooks(net, *pose_inputs(2, n_frames))
        convs = [(m, inp, o) for m, inp, o in calls if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
        stride2 = [c for c in convs if c[0].stride == (2, 2)]
        assert len(stride2) == 7, f"expected 7 stride-2 convolutions, ran {len(stride2)}"
        assert stride2[0][0].in_channels == 3 * n_frames  # target and sources on channels
        others = [c for c in convs if c[0].stride != (2, 2)]
        assert len(others) == 1, "the pose branch is 7 stride-2 convolutions and the 1x1 head"
        head, head_in, head_out = others[0]
        assert head.kernel_size == (1, 1) and head.out_channels == 6 * (n_frames - 1)
        assert head_in.shape[1] == stride2[-1][0].out_channels  # fed by the 7th layer
        # Global average pooling, scaled by pose_scale.
        expected = net.pose_scale * head_out.mean(dim=(2, 3)).view(2, n_frames - 1, 6)
        torch.testing.assert_close(out.pose, expected)
        assert out.masks is None


@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("n_frames", [3, 5])
@pytest.mark.parametrize("size", [(PH, PW), (37, 50)])
def test_posemasknet_shapes(size, n_frames, mode):
    H, W = size
    net = PoseMaskNet(n_frames=n_frames)
    getattr(net, mode)()
    out = net(*pose_inputs(2, n_frames, H, W))
    assert type(out) is PoseMaskOutput
    assert tuple(out.pose.shape) == (2, n_frames - 1, 6)
    assert isinstance(out.masks, list) and len(out.masks) == 4
    for (h, w), m in zip(scale_sizes(H, W), out.masks):
        assert tuple(m.shape) == (2, n_frames - 1, h, w)
        assert m.min() > 0 and m.max() < 1


def test_posemasknet_float64():
    net = PoseMaskNet().double().eval()
    out = net(*pose_inputs(1, 3, dtype=torch.float64))
    assert out.pose.dtype == torch.float64 and all(m.dtype == torch.float64 for m in out.masks)


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_pose_near_zero_at_init_and_scaled_by_pose_scale(mode):
    net = PoseMaskNet()
    getattr(net, mode)()
    inputs = pose_inputs(2, 3)
    pose = net(*inputs).pose
    assert pose.abs().max() < 1e-2, "the untrained pose network should predict near-identity motion"
    big = PoseMaskNet(pose_scale=1.0)
    big.load_state_dict(net.state_dict())
    getattr(big, mode)()
    torch.testing.assert_close(big(*inputs).pose, pose / net.pose_scale, rtol=1e-4, atol=1e-7)


def test_mask_decoder_five_transposed_convs_softmax_pairs_and_shared_first_five_layers():
    n_frames, B = 3, 2
    net = PoseMaskNet(n_frames=n_frames).train()
    out, calls = run_with_hooks(net, *pose_inputs(B, n_frames))
    assert sum(isinstance(m, nn.ConvTranspose2d) for m, _, _ in calls) == 5
    assert sum(isinstance(m, nn.ConvTranspose2d) for m in net.modules()) == 5
    assert sum(isinstance(m, nn.ConvTranspose2d) for m in PoseMaskNet(with_mask=False).modules()) == 0
    # Mask heads: the convolutions without batch norm other than the 1x1 pose head, 2 (N-1) channels,
    # a softmax over each pair whose second channel is the mask.
    _, no_bn = split_convs_by_batch_norm(calls)
    mask_heads = [(m, o) for m, _, o in no_bn if m.kernel_size != (1, 1)]
    assert len(mask_heads) == 4
    for m, logits in mask_heads:
        assert m.out_channels == 2 * (n_frames - 1) and m.bias is not None
        h, w = logits.shape[-2:]
        expected = torch.softmax(logits.view(B, n_frames - 1, 2, h, w), dim=2)[:, :, 1]
        scale = scale_sizes(PH, PW).index((h, w))
        torch.testing.assert_close(out.masks[scale], expected)
    # The mask decoder shares the first 5 encoder layers only.
    stride2 = [m for m, _, _ in calls if isinstance(m, nn.Conv2d) and m.stride == (2, 2)]
    assert len(stride2) == 7
    grads = torch.autograd.grad(sum(m.sum() for m in out.masks), [m.weight for m in stride2], allow_unused=True)
    for i, g in enumerate(grads):
        reaches = g is not None and g.abs().sum().item() > 0
        assert reaches == (i < 5), f"encoder layer {i + 1}: mask gradient {'reaches' if reaches else 'misses'} it"


def test_masks_start_mostly_explainable():
    out = PoseMaskNet().eval()(*pose_inputs(2, 3))
    for m in out.masks:
        assert m.min() > 0.5


def test_with_mask_false_gives_none():
    out = PoseMaskNet(with_mask=False).train()(*pose_inputs(2, 3))
    assert out.masks is None and tuple(out.pose.shape) == (2, 2, 6)


def test_posemasknet_gradient_reaches_every_parameter():
    net = PoseMaskNet(n_frames=3).train()
    out = net(*pose_inputs(2, 3))
    gen = torch.Generator().manual_seed(2)
    loss = (out.pose * torch.randn(out.pose.shape, generator=gen)).sum() * 100
    loss = loss + sum((m * torch.randn(m.shape, generator=gen)).sum() for m in out.masks)
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"


@pytest.mark.parametrize("tgt_shape,srcs_shape,name", [
    ((2, 3, PH, PW), (2, 3, 3, PH, PW), "srcs"),       # 3 sources for n_frames=3
    ((2, 3, PH, PW), (2, 2, 3, PH, PW + 2), "srcs"),   # size mismatch
    ((2, 3, PH, PW), (1, 2, 3, PH, PW), "srcs"),       # batch mismatch
    ((2, 3, PH, PW), (2, 2, 1, PH, PW), "srcs"),       # grey sources
    ((2, 4, PH, PW), (2, 2, 3, PH, PW), "tgt"),
    ((3, PH, PW), (2, 2, 3, PH, PW), "tgt"),
])
def test_posemasknet_shape_errors_name_the_argument(tgt_shape, srcs_shape, name):
    with pytest.raises(ValueError, match=name):
        PoseMaskNet(n_frames=3)(torch.rand(*tgt_shape), torch.rand(*srcs_shape))


def test_posemasknet_rejects_too_few_frames():
    with pytest.raises(ValueError, match="n_frames"):
        PoseMaskNet(n_frames=1)


# ================================================================================================
# disparity_to_depth_m (eq. 1 for network outputs)


def test_disparity_to_depth_closed_form_scalar():
    disp = torch.tensor([0.01, 0.05, 0.2], dtype=torch.float64).view(1, 1, 1, 3).expand(2, 1, 4, 3).contiguous()
    W = disp.shape[-1]
    depth = disparity_to_depth_m(disp, 700.0, 0.54)
    torch.testing.assert_close(depth, 700.0 * 0.54 / (disp * W))


def test_disparity_to_depth_per_batch_focal_and_baseline():
    B, H, W = 3, 4, 10
    disp = 0.01 + 0.2 * torch.rand(B, 1, H, W, dtype=torch.float64)
    focal = torch.tensor([500.0, 600.0, 720.0], dtype=torch.float64)
    baseline = torch.tensor([0.54, 0.3, 1.0], dtype=torch.float64)
    depth = disparity_to_depth_m(disp, focal, baseline)
    for b in range(B):
        torch.testing.assert_close(depth[b], focal[b] * baseline[b] / (disp[b] * W))
    assert depth.dtype == torch.float64


def test_disparity_fraction_gives_the_same_depth_at_every_scale():
    """f and W scale together: the same fraction at half resolution with half the focal is the same depth."""
    disp = 0.02 + 0.1 * torch.rand(2, 1, 8, 16, dtype=torch.float64)
    half = disp[..., ::2, ::2]
    torch.testing.assert_close(disparity_to_depth_m(half, 350.0, 0.54),
                               disparity_to_depth_m(disp, 700.0, 0.54)[..., ::2, ::2])


def test_disparity_to_depth_zero_disparity_stays_finite():
    depth = disparity_to_depth_m(torch.zeros(1, 1, 2, 2), 700.0, 0.54)
    assert torch.isfinite(depth).all() and (depth > 0).all()


def test_translation_scale_scales_the_translation_alone():
    net = PoseMaskNet().eval()
    inputs = pose_inputs(2, 3)
    pose = net(*inputs).pose
    metric = PoseMaskNet(translation_scale=0.5).eval()
    metric.load_state_dict(net.state_dict())  # no new parameters or buffers: old checkpoints load
    out = metric(*inputs).pose
    torch.testing.assert_close(out[..., :3], pose[..., :3] * (0.5 / net.pose_scale), rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(out[..., 3:], pose[..., 3:])
