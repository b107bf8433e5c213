"""Tests for vdepth.resnet and DepthNet's ResNet encoders (the paper's "Resnet 18 and Resnet 50").

The torchvision oracle: ``torchvision_keys`` below writes torchvision's ResNet parameter names and
shapes from the architecture table of He et al. 2016 (independently of vdepth.resnet), and the
parameter counts are torchvision's published ones minus the 1000-class ``fc`` layer. Grouped: the
encoder against that oracle / loading weights and its errors / DepthNet shapes, gradients,
normalisation / "dispnet" unchanged / config and a short fit.
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from vdepth import train
from vdepth.nets import DepthNet, DepthOutput
from vdepth.resnet import IMAGENET_MEAN, IMAGENET_STD, ResNetEncoder, load_resnet_weights

REPO = Path(__file__).resolve().parents[1]
BASE = 8  # decoder width of the DepthNets built here: small and fast


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _bn(prefix: str, c: int) -> dict:
    return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
            f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}


def torchvision_keys(name: str, with_fc: bool = True) -> dict[str, tuple[int, ...]]:
    """torchvision's ``resnet18()/resnet50().state_dict()`` names and shapes, from the architecture table."""
    bottleneck = name == "resnet50"
    counts = (3, 4, 6, 3) if bottleneck else (2, 2, 2, 2)
    keys = {"conv1.weight": (64, 3, 7, 7), **_bn("bn1", 64)}
    c_in = 64
    for stage, (planes, n) in enumerate(zip((64, 128, 256, 512), counts), start=1):
        for b in range(n):
            p = f"layer{stage}.{b}"
            if bottleneck:
                c_out = 4 * planes
                keys[f"{p}.conv1.weight"] = (planes, c_in, 1, 1)
                keys.update(_bn(f"{p}.bn1", planes))
                keys[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                keys.update(_bn(f"{p}.bn2", planes))
                keys[f"{p}.conv3.weight"] = (c_out, planes, 1, 1)
                keys.update(_bn(f"{p}.bn3", c_out))
            else:
                c_out = planes
                keys[f"{p}.conv1.weight"] = (planes, c_in, 3, 3)
                keys.update(_bn(f"{p}.bn1", planes))
                keys[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                keys.update(_bn(f"{p}.bn2", planes))
            if b == 0 and (stage > 1 or c_in != c_out):
                keys[f"{p}.downsample.0.weight"] = (c_out, c_in, 1, 1)
                keys.update(_bn(f"{p}.downsample.1", c_out))
            c_in = c_out
    if with_fc:
        keys["fc.weight"], keys["fc.bias"] = (1000, c_in), (1000,)
    return keys


def fake_imagenet_file(path: Path, name: str, seed: int = 0, drop=(), **replace) -> dict:
    """A torchvision-format state dict of random values (``fc`` included) written to ``path``."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, shape in torchvision_keys(name).items():
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(7, dtype=torch.long)
        elif k.endswith("running_var"):
            state[k] = 0.5 + torch.rand(shape, generator=g)
        else:
            state[k] = torch.randn(shape, generator=g)
    for k in drop:
        state.pop(k)
    state.update(replace)
    torch.save(state, path)
    return state


# ================================================================================================
# the encoder against torchvision's names, shapes and parameter counts

@pytest.mark.parametrize("name,n_params", [("resnet18", 11_689_512 - 513_000), ("resnet50", 25_557_032 - 2_049_000)])
def test_encoder_names_shapes_and_counts_are_torchvisions(name, n_params):
    enc = ResNetEncoder(name)
    ours = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert ours == torchvision_keys(name, with_fc=False)
    assert sum(p.numel() for p in enc.parameters()) == n_params


@pytest.mark.parametrize("name,channels", [("resnet18", (64, 64, 128, 256, 512)), ("resnet50", (64, 256, 512, 1024, 2048))])
def test_encoder_features_halve_five_times(name, channels):
    enc = ResNetEncoder(name).eval()
    feats = enc(torch.rand(2, 3, 64, 96))
    assert enc.channels == channels
    assert [tuple(f.shape) for f in feats] == [(2, c, 64 // 2 ** (i + 1), 96 // 2 ** (i + 1)) for i, c in enumerate(channels)]


def test_basic_block_is_residual():
    """With the second batch norm's scale and shift at 0, a block without projection is relu(identity)."""
    enc = ResNetEncoder("resnet18").eval()
    block = enc.layer1[0]
    torch.nn.init.zeros_(block.bn2.weight)
    torch.nn.init.zeros_(block.bn2.bias)
    x = torch.randn(1, 64, 8, 8)
    torch.testing.assert_close(block(x), F.relu(x))


# ================================================================================================
# loading torchvision-format weights

@pytest.mark.parametrize("name", ["resnet18", "resnet50"])
def test_torchvision_state_dict_loads_as_it_is(tmp_path, name):
    path = tmp_path / f"{name}.pth"
    state = fake_imagenet_file(path, name)
    enc = ResNetEncoder(name)
    info = load_resnet_weights(enc, path)
    loaded = enc.state_dict()
    assert info["n_tensors"] == len(state) - 2  # fc.weight, fc.bias ignored
    for k, v in state.items():
        if not k.startswith("fc."):
            assert torch.equal(loaded[k], v), k


def test_old_files_without_num_batches_tracked_load(tmp_path):
    keys = [k for k in torchvision_keys("resnet18") if k.endswith("num_batches_tracked")]
    state = fake_imagenet_file(tmp_path / "old.pth", "resnet18", drop=keys)
    enc = ResNetEncoder("resnet18")
    load_resnet_weights(enc, tmp_path / "old.pth")
    assert torch.equal(enc.state_dict()["layer4.1.bn2.running_var"], state["layer4.1.bn2.running_var"])


def test_bad_weight_files_name_the_file_and_the_key(tmp_path):
    enc = ResNetEncoder("resnet18")
    bad = tmp_path / "wrong_shape.pth"
    fake_imagenet_file(bad, "resnet18", **{"layer1.0.conv1.weight": torch.zeros(64, 32, 3, 3)})
    with pytest.raises(ValueError, match=r"wrong_shape\.pth.*'layer1\.0\.conv1\.weight'.*64 x 32 x 3 x 3.*64 x 64 x 3 x 3"):
        load_resnet_weights(enc, bad)
    extra = tmp_path / "extra.pth"
    fake_imagenet_file(extra, "resnet18", **{"layer5.0.conv1.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"extra\.pth.*unknown key 'layer5\.0\.conv1\.weight'"):
        load_resnet_weights(enc, extra)
    missing = tmp_path / "missing_key.pth"
    fake_imagenet_file(missing, "resnet18", drop=["layer2.0.downsample.0.weight"])
    with pytest.raises(ValueError, match=r"missing_key\.pth.*missing key 'layer2\.0\.downsample\.0\.weight'"):
        load_resnet_weights(enc, missing)
    other = tmp_path / "resnet50.pth"  # the other depth: keys of resnet50 in a resnet18
    fake_imagenet_file(other, "resnet50")
    with pytest.raises(ValueError, match=r"resnet50\.pth: not a torchvision resnet18 state dict"):
        load_resnet_weights(enc, other)
    not_dict = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], not_dict)
    with pytest.raises(ValueError, match=r"list\.pth: expected a state dict"):
        load_resnet_weights(enc, not_dict)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"junk\.pth: not a readable"):
        load_resnet_weights(enc, junk)
    with pytest.raises(FileNotFoundError, match=r"nowhere\.pth"):
        load_resnet_weights(enc, tmp_path / "nowhere.pth")


# ================================================================================================
# DepthNet with a ResNet encoder

@pytest.mark.parametrize("encoder", ["resnet18", "resnet50"])
@pytest.mark.parametrize("size", [(64, 192), (96, 320), (128, 416), (37, 50)])
def test_resnet_depthnet_four_scales_at_odd_sizes(encoder, size):
    H, W = size
    net = DepthNet(base_channels=BASE, encoder=encoder).eval()
    with torch.no_grad():
        out = net(torch.rand(2, 3, H, W))
    assert isinstance(out, DepthOutput) and net.n_levels == 5
    for i, (dl, dr) in enumerate(zip(out.disp_left, out.disp_right)):
        shape = (2, 1, math.ceil(H / 2 ** i), math.ceil(W / 2 ** i))
        assert tuple(dl.shape) == shape and tuple(dr.shape) == shape
        assert torch.all((dl > 0) & (dl < net.max_disp)) and torch.isfinite(dr).all()
    # the untrained heads predict init_disp (0.01) nearly everywhere, as DispNetS's do
    assert abs(float(out.disp_left[0].median()) - 0.01) < 2e-3


def test_resnet_odd_size_is_padded_to_32_and_cropped_back():
    net = DepthNet(base_channels=BASE, encoder="resnet18").double().eval()
    img = torch.rand(1, 3, 40, 70, dtype=torch.float64)
    padded = F.pad(img, (0, 96 - 70, 0, 64 - 40), mode="replicate")
    out, out_padded = net(img), net(padded)
    for i in range(4):
        h, w = math.ceil(40 / 2 ** i), math.ceil(70 / 2 ** i)
        torch.testing.assert_close(out.disp_left[i], out_padded.disp_left[i][..., :h, :w])


@pytest.mark.parametrize("encoder", ["resnet18", "resnet50"])
def test_resnet_depthnet_gradient_reaches_every_parameter(encoder):
    torch.manual_seed(0)
    net = DepthNet(base_channels=BASE, encoder=encoder).train()
    out = net(torch.rand(2, 3, 64, 64))
    g = torch.Generator().manual_seed(1)
    sum((d * torch.randn(d.shape, generator=g)).sum() for d in out.disp_left + out.disp_right).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_encoder_parameter_names_inside_depthnet_are_torchvisions():
    net = DepthNet(base_channels=BASE, encoder="resnet18")
    inside = {k[len("encoder."):] for k in net.state_dict() if k.startswith("encoder.")}
    assert inside == set(torchvision_keys("resnet18", with_fc=False))
    assert {"input_mean", "input_std"} <= set(net.state_dict())


def test_imagenet_input_normalises_with_imagenet_statistics():
    """imagenet_input feeds the encoder (x - mean) / std; without it, x - 0.45 (as DispNetS)."""
    torch.manual_seed(0)
    plain = DepthNet(base_channels=BASE, encoder="resnet18").eval()
    imnet = DepthNet(base_channels=BASE, encoder="resnet18", imagenet_input=True).eval()
    imnet.load_state_dict({k: v for k, v in plain.state_dict().items() if not k.startswith("input_")}, strict=False)
    x = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(1, 3, 1, 1)
    plain, imnet = plain.double(), imnet.double()
    torch.testing.assert_close(imnet(x).disp_left[0], plain((x - mean) / std + 0.45).disp_left[0])
    # the normalisation travels with the weights: a plain net given imnet's state dict computes as imnet
    other = DepthNet(base_channels=BASE, encoder="resnet18").double().eval()
    other.load_state_dict(imnet.state_dict())
    torch.testing.assert_close(other(x).disp_left[0], imnet(x).disp_left[0])


@pytest.mark.parametrize("kwargs,field", [({"encoder": "vgg"}, "encoder"),
                                          ({"encoder": "resnet18", "coord_channel": True}, "coord_channel"),
                                          ({"imagenet_input": True}, "imagenet_input")])
def test_depthnet_rejects_bad_encoder_arguments(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DepthNet(base_channels=BASE, **kwargs)


# ================================================================================================
# "dispnet" is today's DepthNet, bit for bit

BEFORE_ENCODERS = "ecc94b9"  # the last commit before DepthNet took an encoder choice


def _old_nets_module():
    try:
        src = subprocess.run(["git", "show", f"{BEFORE_ENCODERS}:vdepth/nets.py"], cwd=REPO, capture_output=True,
                             text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"git history with commit {BEFORE_ENCODERS} not available")
    import types

    module = types.ModuleType("vdepth._nets_before_encoders")
    module.__package__ = "vdepth"
    sys.modules[module.__name__] = module
    try:
        exec(compile(src, f"{BEFORE_ENCODERS}:vdepth/nets.py", "exec"), module.__dict__)
    finally:
        del sys.modules[module.__name__]
    return module


@pytest.mark.parametrize("kwargs", [{}, {"residual": True, "coord_channel": True}])
def test_dispnet_is_bit_identical_to_the_depthnet_before_encoders(kwargs):
    old = _old_nets_module()
    torch.manual_seed(3)
    before = old.DepthNet(base_channels=BASE, **kwargs)
    torch.manual_seed(3)
    now = DepthNet(base_channels=BASE, encoder="dispnet", **kwargs)
    a, b = before.state_dict(), now.state_dict()
    assert list(a) == list(b)
    assert all(torch.equal(a[k], b[k]) for k in a)
    x = torch.rand(2, 3, 70, 130)
    oa, ob = before(x), now(x)
    for p, q in zip(oa.disp_left + oa.disp_right, ob.disp_left + ob.disp_right):
        assert torch.equal(p, q)


# ================================================================================================
# config and training

def _config(tmp_path, *sets):
    base = [f"runtime.out_dir={tmp_path / 'run'}", "data.height=64", "data.width=128", "model.base_channels=4",
            "runtime.num_threads=1", "runtime.progress=false", "runtime.log_every=1", "optim.batch_size=2",
            "optim.lr=1e-3", "optim.epochs=1", "runtime.val_at_start=false", "runtime.val_every_epochs=0"]
    return train.load_config(None, base + list(sets))


def test_config_encoder_choices_and_errors(tmp_path):
    cfg = _config(tmp_path, "model.encoder=resnet50")
    depth_net, _ = train.build_models(cfg)
    assert depth_net.encoder.name == "resnet50"
    with pytest.raises(train.ConfigError, match=r"model\.encoder.*'dispnet', 'resnet18', 'resnet50'.*'resnet34'"):
        _config(tmp_path, "model.encoder=resnet34")
    with pytest.raises(train.ConfigError, match=r"model\.encoder_weights.*ResNet"):
        _config(tmp_path, "model.encoder_weights=x.pth")
    with pytest.raises(train.ConfigError, match=r"model\.coord_channel"):
        _config(tmp_path, "model.encoder=resnet18", "model.coord_channel=true")


def test_config_decoder_activation_builds_it_under_every_encoder(tmp_path):
    for encoder in ("dispnet", "resnet18"):
        depth_net, _ = train.build_models(_config(tmp_path, f"model.encoder={encoder}", "model.decoder_activation=elu"))
        assert all(isinstance(seq[-1], nn.ELU) for seq in [*depth_net.up, *depth_net.iconv])
    with pytest.raises(train.ConfigError, match=r"model\.decoder_activation.*'relu', 'elu'.*'gelu'"):
        _config(tmp_path, "model.decoder_activation=gelu")


def test_config_padding_builds_it_under_every_encoder(tmp_path):
    for encoder in ("dispnet", "resnet18"):
        depth_net, _ = train.build_models(_config(tmp_path, f"model.encoder={encoder}", "model.padding=reflect"))
        padded = [m for m in depth_net.modules() if isinstance(m, nn.Conv2d) and any(m.padding)]
        assert padded and all(m.padding_mode == "reflect" for m in padded)
        assert all(type(seq[0]).__name__ == "BorderPaddedConvTranspose2d" for seq in depth_net.up)
    with pytest.raises(train.ConfigError, match=r"model\.padding.*'zeros', 'reflect'.*'circular'"):
        _config(tmp_path, "model.padding=circular")


def test_fit_trains_a_resnet18_from_imagenet_format_weights(tmp_path):
    """A few steps of fit on the synthetic world: the encoder starts from the file, then moves."""
    from vdepth.synthetic import make_world

    world = tmp_path / "world"
    make_world(world, n_drives=1, n_frames=6, height=64, width=128, seed=0)
    weights = tmp_path / "imagenet_resnet18.pth"
    state = fake_imagenet_file(weights, "resnet18")
    cfg = _config(tmp_path, "data.root=synthetic", f"data.synthetic_dir={world}", "data.synthetic_drives=1",
                  "data.synthetic_frames=6", "data.synthetic_height=64", "data.synthetic_width=128",
                  "data.val_fraction=0", "model.encoder=resnet18", f"model.encoder_weights={weights}",
                  "optim.max_steps=2")
    result = train.fit(cfg)
    assert result["status"] == "max_steps" and result["step"] == 2
    net, loaded_cfg = train.load_depth_net(result["checkpoints"]["last"])
    assert loaded_cfg.model.encoder == "resnet18" and net.encoder_name == "resnet18"
    torch.testing.assert_close(net.input_std.flatten(), torch.tensor(IMAGENET_STD))
    trained = net.encoder.state_dict()["layer4.1.conv2.weight"]
    start = state["layer4.1.conv2.weight"]
    assert not torch.equal(trained, start)  # trained ...
    assert torch.corrcoef(torch.stack([trained.flatten(), start.flatten()]))[0, 1] > 0.99  # ... from the file


def test_fit_names_a_missing_encoder_weights_file(tmp_path):
    from vdepth.synthetic import make_world

    world = tmp_path / "world"
    make_world(world, n_drives=1, n_frames=5, height=64, width=128, seed=0)
    cfg = _config(tmp_path, "data.root=synthetic", f"data.synthetic_dir={world}", "data.synthetic_drives=1",
                  "data.synthetic_frames=5", "data.synthetic_height=64", "data.synthetic_width=128",
                  "data.val_fraction=0", "model.encoder=resnet18",
                  f"model.encoder_weights={tmp_path / 'no_such_weights.pth'}", "optim.max_steps=1")
    with pytest.raises(FileNotFoundError, match=r"no_such_weights\.pth"):
        train.fit(cfg)
