"""Tests of vdepth.inference_net (rewrites equal to the layers they replace), vdepth.export (ONNX: batch
norm folded, dynamic batch, opset) and the onnxruntime backend of ``vdepth predict`` (same outputs as torch).

The ONNX tests need the optional extra (``pip install -e '.[deploy]'``) and skip cleanly without it.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
import torch.nn as nn

from vdepth.inference_net import ChannelSplitConv2d, SubpixelConvTranspose2d, fold_batch_norm, inference_copy
from vdepth.nets import DepthNet


def _randomise(net: DepthNet, seed: int = 0) -> DepthNet:
    """Batch-norm statistics and affine terms away from identity, and disparity heads strong enough that
    the output depends on every layer (the init's 1e-3 head weights would hide a wrong layer)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(0.2 * torch.randn(m.num_features, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=g))
                m.weight.copy_(1 + 0.3 * torch.randn(m.num_features, generator=g))
                m.bias.copy_(0.2 * torch.randn(m.num_features, generator=g))
        for p in net.pred:  # logits near 0: the sigmoid passes their variation on
            p.weight.copy_(0.5 * torch.randn(p.weight.shape, generator=g))
            p.bias.zero_()
    return net.eval()


def _net(**kw) -> DepthNet:
    torch.manual_seed(0)
    return _randomise(DepthNet(**{"base_channels": 8, "n_levels": 4, **kw}))


def test_subpixel_equals_conv_transpose_exactly_in_float64():
    torch.manual_seed(1)
    for bias in (True, False):
        deconv = nn.ConvTranspose2d(5, 7, 4, stride=2, padding=1, bias=bias).double()
        x = torch.randn(2, 5, 6, 9, dtype=torch.float64)
        assert torch.allclose(SubpixelConvTranspose2d(deconv)(x), deconv(x), rtol=0, atol=1e-12)
    deconv = nn.ConvTranspose2d(16, 8, 4, stride=2, padding=1)
    x = torch.randn(1, 16, 5, 7)
    assert torch.allclose(SubpixelConvTranspose2d(deconv)(x), deconv(x), atol=1e-5)
    with pytest.raises(ValueError, match="kernel 4, stride 2, padding 1"):
        SubpixelConvTranspose2d(nn.ConvTranspose2d(4, 4, 3, stride=2, padding=1, output_padding=1))


def test_channel_split_equals_conv():
    torch.manual_seed(2)
    conv = nn.Conv2d(18, 8, 3, padding=1).double()
    x = torch.randn(2, 18, 7, 5, dtype=torch.float64)
    split = ChannelSplitConv2d(conv)
    assert split.k == 16 and split.rest.in_channels == 2
    assert torch.allclose(split(x), conv(x), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="more than 16"):
        ChannelSplitConv2d(nn.Conv2d(8, 4, 3))


def test_fold_batch_norm_equals_the_eval_network_and_leaves_it_alone():
    net = _net()
    x = torch.rand(2, 3, 32, 48)
    folded = fold_batch_norm(net)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert sum(isinstance(m, nn.BatchNorm2d) for m in net.modules()) > 0  # the original keeps its batch norms
    with torch.no_grad():
        ref, out = net(x), folded(x)
    for a, b in zip(ref.disp_left + ref.disp_right, out.disp_left + out.disp_right):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-7)
    n64 = _net().double()
    with torch.no_grad():
        assert torch.allclose(fold_batch_norm(n64)(x.double()).disp_left[0], n64(x.double()).disp_left[0], rtol=0, atol=1e-13)


@pytest.mark.parametrize("kw", [{}, {"residual": True, "coord_channel": True}, {"decoder_activation": "elu"},
                                {"padding": "reflect"}])
def test_inference_copy_equals_depthnet(kw):
    net = _net(**kw).double()
    x = torch.rand(3, 3, 40, 70, dtype=torch.float64)  # not multiples of 16: the network pads and crops
    fast = inference_copy(net)
    kinds = {type(m).__name__ for m in fast.modules()}
    assert {"SubpixelConvTranspose2d", "ChannelSplitConv2d"} <= kinds and "BatchNorm2d" not in kinds
    with torch.no_grad():
        ref, out = net(x), fast(x)
    assert ref.disp_left[0].std() > 5e-3  # the output does depend on the features
    for a, b in zip(ref.disp_left + ref.disp_right, out.disp_left + out.disp_right):
        assert torch.allclose(a, b, rtol=0, atol=1e-12)
    # a wrong tap order would be caught: swap two phases' weights
    sub = next(m for m in fast.modules() if isinstance(m, SubpixelConvTranspose2d))
    with torch.no_grad():
        sub.phase_weights[0].copy_(sub.phase_weights[3].clone())
        assert not torch.allclose(fast(x).disp_left[0], ref.disp_left[0], atol=1e-6)


def test_backend_without_onnxruntime_says_how_to_install(monkeypatch):
    from vdepth import onnx_backend

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    with pytest.raises(ImportError, match=r"\.\[deploy\]"):
        onnx_backend.onnx_depth_net(_net(), 32, 48)


# ---------------------------------------------------------------- ONNX (optional extra)

@pytest.fixture()
def onnx_libs():
    return pytest.importorskip("onnxruntime"), pytest.importorskip("onnx")


@pytest.fixture()
def checkpoint(tmp_path):
    torch.manual_seed(0)
    net = _randomise(DepthNet(base_channels=8, n_levels=4))
    cfg = {"data": {"root": str(tmp_path / "none"), "height": 32, "width": 96},
           "model": {"base_channels": 8, "n_levels": 4}}
    path = tmp_path / "ckpt.pt"
    torch.save({"config": cfg, "depth_net": net.state_dict(), "pose_net": None}, path)
    return path


def test_export_cli_graph_and_outputs(tmp_path, checkpoint, onnx_libs, capsys):
    ort, onnx = onnx_libs
    from vdepth import cli
    from vdepth.export import OPSET
    from vdepth.onnx_backend import OnnxDepthNet
    from vdepth.train import load_depth_net

    out = tmp_path / "model.onnx"
    assert cli.main(["export", "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    assert f"opset {OPSET}" in capsys.readouterr().out
    model = onnx.load(str(out))
    ops = {n.op_type for n in model.graph.node}
    assert "BatchNormalization" not in ops and "ConvTranspose" not in ops and "Conv" in ops
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [OPSET]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param == "batch" and [d.dim_value for d in dims[1:]] == [3, 32, 96]

    net, _ = load_depth_net(checkpoint)
    net.eval()
    backend = OnnxDepthNet(out, threads=1)
    assert (backend.height, backend.width) == (32, 96)
    for b in (1, 3):
        x = torch.rand(b, 3, 32, 96, generator=torch.Generator().manual_seed(b))
        with torch.no_grad():
            ref = net(x)
        got = backend(x)
        assert got.disp_left[0].shape == (b, 1, 32, 96)
        assert ref.disp_left[0].std() > 5e-3
        assert torch.allclose(got.disp_left[0], ref.disp_left[0], atol=1e-4, rtol=0)
        assert torch.allclose(got.disp_right[0], ref.disp_right[0], atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="3 x 32 x 96"):
        backend(torch.rand(1, 3, 32, 64))
    assert cli.main(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(out)]) == 2
    assert "missing.pt" in capsys.readouterr().err



@pytest.mark.parametrize("field,value", [("decoder_activation", "elu"), ("padding", "reflect")])
def test_export_of_a_recorded_architecture_equals_torch(tmp_path, onnx_libs, field, value):
    """A checkpoint with ``model.decoder_activation = "elu"`` (or ``model.padding = "reflect"``) loads as that
    network (the field is part of the architecture it records) and exports to the same function."""
    from vdepth.export import export_onnx
    from vdepth.onnx_backend import OnnxDepthNet
    from vdepth.train import load_depth_net

    torch.manual_seed(0)
    net = _randomise(DepthNet(base_channels=8, n_levels=4, **{field: value}))
    path = tmp_path / "net.pt"
    torch.save({"config": {"data": {"root": str(tmp_path), "height": 32, "width": 96},
                           "model": {"base_channels": 8, "n_levels": 4, field: value}},
                "depth_net": net.state_dict(), "pose_net": None}, path)
    loaded, cfg = load_depth_net(path)
    assert getattr(cfg.model, field) == value
    if field == "decoder_activation":
        assert any(isinstance(m, nn.ELU) for m in loaded.modules())
    else:
        assert loaded.padding == "reflect" and all(m.padding_mode == "reflect" for m in loaded.modules()
                                                   if isinstance(m, nn.Conv2d) and any(m.padding))
    out = tmp_path / "net.onnx"
    export_onnx(loaded, out, 32, 96)
    x = torch.rand(2, 3, 32, 96, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ref = loaded(x)
    got = OnnxDepthNet(out, threads=1)(x)
    assert ref.disp_left[0].std() > 5e-3
    assert torch.allclose(got.disp_left[0], ref.disp_left[0], atol=1e-4, rtol=0)


@pytest.mark.parametrize("opset", [11, 13])
def test_every_accepted_opset_exports_the_same_network(tmp_path, checkpoint, onnx_libs, opset):
    """The oldest opsets ``--opset`` accepts compute what torch does, as the default one does (at 9
    and 10, ONNX's ``Upsample`` has no half-pixel coordinates and the disparity moved by 1e-3: refused)."""
    _, onnx = onnx_libs
    from vdepth import cli
    from vdepth.onnx_backend import OnnxDepthNet
    from vdepth.train import load_depth_net

    out = tmp_path / f"model_{opset}.onnx"
    assert cli.main(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--opset", str(opset)]) == 0
    model = onnx.load(str(out))
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [opset]
    net, _ = load_depth_net(checkpoint)
    x = torch.rand(2, 3, 32, 96, generator=torch.Generator().manual_seed(opset))
    with torch.no_grad():
        ref = net.eval()(x)
    got = OnnxDepthNet(out, threads=1)(x)
    assert ref.disp_left[0].std() > 5e-3
    assert torch.allclose(got.disp_left[0], ref.disp_left[0], atol=1e-4, rtol=0)
    assert torch.allclose(got.disp_right[0], ref.disp_right[0], atol=1e-4, rtol=0)


@pytest.mark.parametrize("opset", ["9", "10"])
def test_opsets_whose_upsampling_differs_from_torch_are_refused(tmp_path, checkpoint, capsys, opset):
    from vdepth import cli

    out = tmp_path / "model.onnx"
    assert cli.main(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--opset", opset]) == 2
    assert "--opset: expected an ONNX opset from 11 to" in capsys.readouterr().err
    assert not out.exists()

def test_predict_onnxruntime_backend_equals_torch(tmp_path, checkpoint, onnx_libs, monkeypatch):
    import tempfile

    import cv2

    from vdepth import cli, export

    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), np.random.default_rng(0).integers(0, 255, (40, 110, 3), dtype=np.uint8))
    common = ["predict", str(img), "--checkpoint", str(checkpoint), "--focal", "60", "--baseline", "0.5",
              "--post-process", "swapped", "--device", "cpu"]  # the flip pair: a batch of 2
    assert cli.main([*common, "--out", str(tmp_path / "torch")]) == 0
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    assert cli.main([*common, "--out", str(tmp_path / "ort"), "--backend", "onnxruntime"]) == 0
    assert not list((tmp_path / "tmp").iterdir())  # the export made for the run is not left behind
    ref, got = np.load(tmp_path / "torch" / "frame_depth.npy"), np.load(tmp_path / "ort" / "frame_depth.npy")
    assert got.shape == (40, 110) and np.allclose(got, ref, rtol=1e-4)
    # --onnx: a file from vdepth export; one of another size is refused with both sizes named
    from vdepth.train import load_depth_net
    net, _ = load_depth_net(checkpoint)
    export.export_onnx(net, tmp_path / "m.onnx", 32, 96)
    assert cli.main([*common, "--out", str(tmp_path / "ort2"), "--backend", "onnxruntime", "--onnx", str(tmp_path / "m.onnx")]) == 0
    assert np.allclose(np.load(tmp_path / "ort2" / "frame_depth.npy"), ref, rtol=1e-4)
    export.export_onnx(net, tmp_path / "small.onnx", 32, 64)
    assert cli.main([*common, "--out", str(tmp_path / "o3"), "--backend", "onnxruntime",
                     "--onnx", str(tmp_path / "small.onnx")]) == 2
