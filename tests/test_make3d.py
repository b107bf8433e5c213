"""Tests for the Make3D cross-dataset test: vdepth.data.mat5 (MAT-5 reader), vdepth.data.make3d (pairs,
depth), vdepth.make3d_eval (central band, metrics, evaluation, CLI) and vdepth.viz.plot_make3d.

MAT-5 fixtures are written byte by byte by :func:`mat5_bytes` below, following MathWorks' "MAT-File
Format" document (independently of the reader): a 128-byte header (116 bytes of text, 8 bytes of
subsystem offset, version 0x0100, endian mark "IM"/"MI"), then per variable an ``miMATRIX`` element
(tag: type 14 and byte count) holding array flags (``miUINT32`` x 2), dimensions (``miINT32``), the
name (``miINT8``, as a 4-byte "small element" when it fits) and the column-major real / imaginary
parts, every sub-element padded to 8 bytes; ``compress=True`` wraps it in ``miCOMPRESSED`` (type 15,
zlib, unpadded). With scipy installed, scipy.io.savemat files are read too and the real folder is
cross-checked against scipy.io.loadmat. The real Make3D pairs are used when ``VDEPTH_MAKE3D_DIR`` is set.
"""
from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn as nn

from vdepth import cli
from vdepth.data.make3d import find_make3d_pairs, read_make3d_depth
from vdepth.data.mat5 import Mat5Error, read_mat5
from vdepth.make3d_eval import central_band, evaluate_make3d, make3d_metrics
from vdepth.nets import DepthOutput

MAKE3D_DIR = os.environ.get("VDEPTH_MAKE3D_DIR")
needs_make3d = pytest.mark.skipif(not MAKE3D_DIR, reason="needs the Make3D pairs (VDEPTH_MAKE3D_DIR)")

# MAT-5 data types and array classes
MI = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 9, "i8": 12, "u8": 13}
MX = {"cell": 1, "f8": 6, "f4": 7, "i1": 8, "u1": 9, "i4": 12}


def _element(e: str, mi: int, payload: bytes, small_ok: bool = True) -> bytes:
    if small_ok and len(payload) <= 4:  # small data element: count << 16 | type, data in 4 bytes
        return struct.pack(e + "I", (len(payload) << 16) | mi) + payload.ljust(4, b"\0")
    return struct.pack(e + "II", mi, len(payload)) + payload + b"\0" * ((-len(payload)) % 8)


def _matrix(e: str, name: str, array, storage: str | None = None, cls: str | None = None,
            logical: bool = False) -> bytes:
    a = np.asarray(array)
    native = a.dtype.str[1:].replace("c16", "f8")
    cls, storage = cls or native, storage or native
    flags = MX[cls] | (0x0800 if np.iscomplexobj(a) else 0) | (0x0200 if logical else 0)
    body = _element(e, MI["u4"], struct.pack(e + "II", flags, 0), small_ok=False)
    body += _element(e, MI["i4"], struct.pack(e + f"{a.ndim}i", *a.shape), small_ok=False)
    body += _element(e, MI["i1"], name.encode("ascii"))
    parts = [a.real, a.imag] if np.iscomplexobj(a) else [a]
    for part in parts:
        body += _element(e, MI[storage], np.asarray(part).astype(e + storage).tobytes(order="F"), small_ok=False)
    return struct.pack(e + "II", 14, len(body)) + body


def mat5_bytes(variables, endian: str = "<", compress: bool = False) -> bytes:
    """A MAT-5 file of ``variables``: ``(name, array, options for _matrix)`` triples (module docstring)."""
    text = b"MATLAB 5.0 MAT-file, written by tests/test_make3d.py".ljust(116, b" ")
    head = text + b"\0" * 8 + struct.pack(endian + "H", 0x0100) + (b"IM" if endian == "<" else b"MI")
    out = head
    for name, array, opts in variables:
        element = _matrix(endian, name, array, **opts)
        if compress:
            z = zlib.compress(element)
            element = struct.pack(endian + "II", 15, len(z)) + z
        out += element
    return out


def write_mat(path: Path, variables, **kw) -> Path:
    path.write_bytes(mat5_bytes(variables, **kw))
    return path


GRID = np.arange(2 * 3 * 4, dtype=np.float64).reshape(2, 3, 4) * 1.5 - 3.0  # a 3-D array, all entries distinct


# ================================================================================================
# MAT-5 reader


@pytest.mark.parametrize("endian", ["<", ">"])
@pytest.mark.parametrize("compress", [False, True])
def test_mat5_reads_numeric_arrays(tmp_path, endian, compress):
    variables = [("Position3DGrid", GRID, {}), ("k", np.array([[1, -2, 3]], dtype=np.int32), {}),
                 ("f", np.array([[0.5], [1.25]], dtype=np.float32), {})]
    got = read_mat5(write_mat(tmp_path / "a.mat", variables, endian=endian, compress=compress))
    assert sorted(got) == ["Position3DGrid", "f", "k"]
    assert got["Position3DGrid"].shape == (2, 3, 4) and got["Position3DGrid"].dtype == np.float64
    np.testing.assert_array_equal(got["Position3DGrid"], GRID)
    np.testing.assert_array_equal(got["k"], [[1, -2, 3]])
    assert got["k"].dtype == np.int32 and got["f"].dtype == np.float32
    np.testing.assert_array_equal(got["f"], [[0.5], [1.25]])


def test_mat5_storage_type_narrower_than_the_class(tmp_path):
    """MATLAB stores a double array of small integers as miUINT8; it reads back as doubles."""
    a = np.array([[0.0, 7.0, 255.0], [3.0, 1.0, 2.0]])
    got = read_mat5(write_mat(tmp_path / "u8.mat", [("a", a, {"storage": "u1", "cls": "f8"})]))["a"]
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, a)


def test_mat5_logical_and_complex(tmp_path):
    mask = np.array([[1, 0], [0, 1]], dtype=np.uint8)
    z = np.array([[1 + 2j, -3.5j]])
    got = read_mat5(write_mat(tmp_path / "lz.mat", [("m", mask, {"logical": True}), ("z", z, {})], compress=True))
    assert got["m"].dtype == bool and got["m"].tolist() == [[True, False], [False, True]]
    np.testing.assert_array_equal(got["z"], z)


def test_mat5_names_select_and_skip(tmp_path):
    cell = np.zeros((1, 1))  # flagged as a cell array: unsupported, but skipped when not asked for
    path = write_mat(tmp_path / "c.mat", [("stuff", cell, {"cls": "cell"}), ("Position3DGrid", GRID, {})])
    assert list(read_mat5(path, names="Position3DGrid")) == ["Position3DGrid"]
    with pytest.raises(Mat5Error, match=r"'stuff' is a cell array"):
        read_mat5(path)
    with pytest.raises(Mat5Error, match=r"no variable \['depth'\]; the file holds \['stuff', 'Position3DGrid'\]"):
        read_mat5(path, names=["depth"])


def test_mat5_errors_name_the_file(tmp_path):
    good = mat5_bytes([("Position3DGrid", GRID, {})])
    cut = tmp_path / "cut.mat"
    cut.write_bytes(good[:-40])
    with pytest.raises(Mat5Error, match=r"cut\.mat: element at byte 128 claims \d+ bytes.*truncated"):
        read_mat5(cut)
    short = tmp_path / "short.mat"
    short.write_bytes(b"MATLAB")
    with pytest.raises(Mat5Error, match=r"short\.mat: 6 bytes"):
        read_mat5(short)
    v4 = tmp_path / "v4.mat"
    v4.write_bytes(b"\0" * 200)
    with pytest.raises(Mat5Error, match=r"v4\.mat: no MATLAB 5 header"):
        read_mat5(v4)
    hdf = tmp_path / "v73.mat"
    hdf.write_bytes(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00".ljust(128, b" "))
    with pytest.raises(Mat5Error, match=r"v73\.mat: a MAT 7\.3 \(HDF5\) file"):
        read_mat5(hdf)
    badz = tmp_path / "badz.mat"
    badz.write_bytes(good[:128] + struct.pack("<II", 15, 8) + b"notzlib!")
    with pytest.raises(Mat5Error, match=r"badz\.mat: compressed element at byte 128 does not decompress"):
        read_mat5(badz)
    with pytest.raises(FileNotFoundError, match=r"nope\.mat"):
        read_mat5(tmp_path / "nope.mat")


@pytest.mark.filterwarnings("ignore::numpy.exceptions.ComplexWarning")  # scipy's mat_dtype=True on complex arrays
def test_mat5_agrees_with_scipy_savemat(tmp_path):
    sio = pytest.importorskip("scipy.io")
    arrays = {"Position3DGrid": GRID, "ints": np.arange(6, dtype=np.int16).reshape(2, 3),
              "small": np.array([[1.0, 2.0, 250.0]]), "z": np.array([[1 + 1j, 2 - 3j]])}
    for compress in (False, True):
        path = tmp_path / f"scipy_{compress}.mat"
        sio.savemat(path, arrays, do_compression=compress)
        check_against_scipy(sio, path, read_mat5(path))
    # and scipy reads the files written byte by byte here as this reader does
    for endian in "<>":
        path = write_mat(tmp_path / f"ours{endian == '<'}.mat", [
            ("Position3DGrid", GRID, {}), ("k", np.array([[1, -2, 3]], dtype=np.int32), {}),
            ("z", np.array([[1 + 2j, -3.5j]]), {}), ("a", np.array([[0.0, 7.0, 255.0]]), {"storage": "u1", "cls": "f8"})],
            endian=endian, compress=endian == ">")
        check_against_scipy(sio, path, read_mat5(path))


def check_against_scipy(sio, path, ours: dict) -> None:
    """Values and shapes as ``loadmat`` reads them; types as ``loadmat(mat_dtype=True)`` (MATLAB's class),
    which for complex arrays drops the imaginary part, so their type is checked as complex."""
    theirs, classes = sio.loadmat(path), sio.loadmat(path, mat_dtype=True)
    assert set(ours) == {k for k in theirs if not k.startswith("__")}
    for k, v in ours.items():
        np.testing.assert_array_equal(v, theirs[k])
        assert v.shape == theirs[k].shape
        assert v.dtype == (np.complex128 if np.iscomplexobj(theirs[k]) else classes[k].dtype.newbyteorder("=")), k


# ================================================================================================
# Make3D pairs


def write_pair(folder: Path, name: str, depth_grid: np.ndarray, image: np.ndarray, compress: bool = True,
               depth_folder: Path | None = None) -> None:
    """``img-<name>.jpg`` (lossless PNG data would also do) and ``depth_sph_corr-<name>.mat`` with
    Position3DGrid rows x cols x 4, channel 3 the depth."""
    folder.mkdir(parents=True, exist_ok=True)
    depth_folder = depth_folder or folder
    depth_folder.mkdir(parents=True, exist_ok=True)
    grid = np.zeros(depth_grid.shape + (4,))
    grid[..., 3] = depth_grid
    grid[..., 0] = -1.0  # the other channels must not be read as depth
    write_mat(depth_folder / f"depth_sph_corr-{name}.mat", [("Position3DGrid", grid, {})], compress=compress)
    cv2.imwrite(str(folder / f"img-{name}.jpg"), image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])


def test_pairs_and_depth_channel(tmp_path):
    depth = np.linspace(2.0, 80.0, 12 * 8).reshape(12, 8)
    write_pair(tmp_path / "m3d", "b-001", depth, np.zeros((48, 36, 3), np.uint8))
    write_pair(tmp_path / "m3d", "a-002", depth, np.zeros((48, 36, 3), np.uint8))
    pairs = find_make3d_pairs(tmp_path / "m3d")
    assert [p.name for p in pairs] == ["a-002", "b-001"]
    got = read_make3d_depth(pairs[0].depth_path)
    assert got.dtype == np.float32 and got.shape == (12, 8)
    np.testing.assert_allclose(got, depth, rtol=1e-6)


def test_pairs_in_the_test_set_layout(tmp_path):
    """Test134/img-*.jpg with Gridlaserdata/depth_sph_corr-*.mat, as the test set is distributed."""
    write_pair(tmp_path / "Test134", "x", np.full((6, 4), 9.0), np.zeros((24, 18, 3), np.uint8),
               depth_folder=tmp_path / "Gridlaserdata")
    assert [p.name for p in find_make3d_pairs(tmp_path)] == ["x"]


def test_pair_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="Make3D folder not found"):
        find_make3d_pairs(tmp_path / "missing")
    (tmp_path / "lonely").mkdir()
    cv2.imwrite(str(tmp_path / "lonely" / "img-a.jpg"), np.zeros((8, 6, 3), np.uint8))
    with pytest.raises(ValueError, match="no Make3D pair.*1 photographs without depth and 0 depth files"):
        find_make3d_pairs(tmp_path / "lonely")
    bad = write_mat(tmp_path / "flat.mat", [("Position3DGrid", np.ones((5, 4)), {})])
    with pytest.raises(ValueError, match=r"flat\.mat: Position3DGrid has shape \(5, 4\)"):
        read_make3d_depth(bad)


# ================================================================================================
# central band and metrics


def test_central_band_is_the_protocols_2_to_1_crop():
    grid_rows, image_rows = central_band((55, 305), (2272, 1704))
    assert (grid_rows.start, grid_rows.stop) == (17, 38)  # 21 laser rows, as the field crops them
    assert (image_rows.start, image_rows.stop) == (702, 1570)  # the image rows those grid rows cover
    assert abs((image_rows.stop - image_rows.start) - 1704 / 2) < 2272 / 55  # a 2:1 band, to one grid row
    g3, i3 = central_band((55, 305), (2272, 1704), aspect=3.0)
    assert g3.start > grid_rows.start and g3.stop < grid_rows.stop
    with pytest.raises(ValueError, match="aspect"):
        central_band((55, 305), (2272, 1704), aspect=0)


def test_make3d_metrics_closed_form():
    gt = np.array([[2.0, 4.0], [8.0, 75.0]])  # 75 m is beyond the 70 m cap: not evaluated
    perfect = make3d_metrics(gt, 3.0 * gt)
    assert perfect["n_valid"] == 3 and perfect["ratio"] == pytest.approx(1 / 3)
    assert perfect["abs_rel"] == pytest.approx(0.0, abs=1e-12) and perfect["log10"] == pytest.approx(0.0, abs=1e-12)
    pred = np.array([[4.0, 4.0], [4.0, 1.0]])  # median-scaled: ratio = median(2, 4, 8) / 4 = 1
    m = make3d_metrics(gt, pred)
    err = np.array([2.0, 0.0, 4.0])
    g = np.array([2.0, 4.0, 8.0])
    assert m["ratio"] == pytest.approx(1.0)
    assert m["abs_rel"] == pytest.approx(np.mean(err / g))
    assert m["sq_rel"] == pytest.approx(np.mean(err ** 2 / g))
    assert m["rmse"] == pytest.approx(np.sqrt(np.mean(err ** 2)))
    assert m["log10"] == pytest.approx(np.mean(np.abs(np.log10(g) - np.log10(4.0))))
    unscaled = make3d_metrics(gt, 10 * pred, median_scaling=False)
    assert unscaled["ratio"] is None and unscaled["abs_rel"] > 1
    with pytest.raises(ValueError, match="no ground-truth pixel"):
        make3d_metrics(np.full((2, 2), 80.0), np.ones((2, 2)))
    with pytest.raises(ValueError, match="one shape"):
        make3d_metrics(gt, np.ones((3, 2)))


# ================================================================================================
# evaluation: an oracle network that reads the depth back from the photograph


class InverseBrightness(nn.Module):
    """A 'network' whose disparity is the image's brightness: exact when the photograph encodes 1/depth."""

    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, img):
        d = 0.01 + 0.2 * img.mean(dim=1, keepdim=True) + 0 * self.dummy
        return DepthOutput([d] * 4, [d] * 4)


def oracle_folder(tmp_path: Path, n: int = 2) -> Path:
    """Pairs whose photograph's brightness is proportional to 1/depth, depth rising by rows and columns."""
    root = tmp_path / "make3d"
    rows, cols = np.mgrid[0:55, 0:30]
    for i in range(n):
        depth = 60.0 / (1.0 + 0.08 * rows + 0.02 * cols * (i + 1))  # far at the top, up to 60 m
        inv = 1.0 / depth
        img = (255 * inv / inv.max()).astype(np.float32)
        photo = cv2.resize(img, (120, 160), interpolation=cv2.INTER_NEAREST)
        write_pair(root, f"p{i}", depth, np.repeat(np.round(photo)[..., None], 3, axis=2).astype(np.uint8))
    return root


def test_oracle_is_exact_only_when_the_band_is_aligned(tmp_path):
    root = oracle_folder(tmp_path)
    res = evaluate_make3d(InverseBrightness(), root, height=64, width=128)
    s = res["settings"]
    assert s["n_images"] == 2 and s["protocol_crop"] and s["grid_rows"] == [17, 38]
    net = res["mean"]["median_scaled"]
    const = res["mean"]["constant_gt_median"]
    assert net["abs_rel"] < 0.02, net  # only the image quantisation and resizing separate it from the truth
    assert const["abs_rel"] > 0.1 > 3 * net["abs_rel"], const
    ex = res["examples"][0]
    assert ex["gt_depth"].shape == (21, 30) and ex["pred_depth"].shape == (64, 128)
    # an oracle that reads a band shifted by 3 laser rows is much worse: the crop is what aligns them
    shifted = InverseBrightness()
    shifted.forward = lambda img: InverseBrightness.forward(shifted, torch.roll(img, 3 * 160 // 55 + 3, dims=2))
    worse = evaluate_make3d(shifted, root, height=64, width=128)["mean"]["median_scaled"]["abs_rel"]
    assert worse > 3 * net["abs_rel"]


def test_evaluate_names_and_other_aspect(tmp_path):
    root = oracle_folder(tmp_path)
    res = evaluate_make3d(InverseBrightness(), root, height=32, width=128, aspect=None, names=["p1"])
    assert res["settings"]["names"] == ["p1"] and res["settings"]["band_aspect"] == 4.0
    assert not res["settings"]["protocol_crop"]
    with pytest.raises(ValueError, match=r"\['p9'\] not found"):
        evaluate_make3d(InverseBrightness(), root, 64, 128, names=["p9"])


# ================================================================================================
# the CLI and the figure


def tiny_checkpoint(path: Path) -> Path:
    from dataclasses import asdict

    from vdepth import train

    cfg = train.load_config(None, ["model.base_channels=4", "data.height=64", "data.width=128"])
    depth_net, _ = train.build_models(cfg)
    torch.save({"config": asdict(cfg), "depth_net": depth_net.state_dict(), "step": 0}, path)
    return path


def test_cli_make3d_writes_table_json_and_figure(tmp_path, capsys):
    root = oracle_folder(tmp_path)
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    fig, out = tmp_path / "fig7.png", tmp_path / "make3d.json"
    rc = cli.main(["evaluate", "--make3d", str(root), "--checkpoint", str(ckpt), "--figure", str(fig), "--out", str(out),
                   "--device", "cpu"])
    text = capsys.readouterr().out
    assert rc == 0
    assert "laser rows 17..38" in text and "constant (GT median)" in text and "log10" in text
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = json.loads(out.read_text())
    assert set(result["mean"]) == {"median_scaled", "constant_gt_median"}
    assert result["settings"]["checkpoint"] == str(ckpt) and result["settings"]["width"] == 128
    assert result["settings"]["zoomed_views"] is None
    rc = cli.main(["evaluate", "--make3d", str(root), "--checkpoint", str(ckpt), "--out", str(out), "--device", "cpu",
                   "--zoomed-views", "1.25"])
    zoomed = json.loads(out.read_text())
    assert rc == 0 and zoomed["settings"]["zoomed_views"] == 1.25
    assert zoomed["mean"]["median_scaled"]["abs_rel"] != result["mean"]["median_scaled"]["abs_rel"]


def test_cli_make3d_rejects_kitti_flags_and_needs_data_or_make3d(tmp_path, capsys):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    assert cli.main(["evaluate", "--make3d", str(tmp_path), "--checkpoint", str(ckpt), "--data", "x"]) == 2
    assert "--data apply to KITTI evaluation only" in capsys.readouterr().err
    assert cli.main(["evaluate", "--checkpoint", str(ckpt)]) == 2
    assert "needs --data ROOT (or --make3d DIR)" in capsys.readouterr().err
    assert cli.main(["evaluate", "--make3d", str(tmp_path / "none"), "--checkpoint", str(ckpt)]) == 2
    assert "Make3D folder not found" in capsys.readouterr().err


def test_plot_make3d_layout():
    from vdepth.viz import plot_make3d

    ex = {"image": np.zeros((40, 80, 3), np.uint8), "pred_depth": np.full((16, 32), 10.0),
          "gt_depth": np.linspace(1, 80, 21 * 30).reshape(21, 30), "name": "x"}
    fig = plot_make3d([ex, ex])
    images = [ax for ax in fig.axes if ax.images]
    assert len(images) == 6 and len(fig.axes) == 6 + 2  # 3 panels per row, and one colour bar per row
    assert [ax.get_title() for ax in images[:3]] == ["x", "predicted (median-scaled)", "laser"]
    with pytest.raises(ValueError, match="no examples"):
        plot_make3d([])


# ================================================================================================
# the real pairs


@needs_make3d
def test_real_make3d_depth_grid_and_orientation():
    pairs = find_make3d_pairs(MAKE3D_DIR)
    assert len(pairs) >= 1
    for p in pairs:
        depth = read_make3d_depth(p.depth_path)
        assert depth.shape == (55, 305)
        assert 0 < depth.min() and depth.max() <= 80.0
        assert np.median(depth[:5]) > np.median(depth[-5:])  # sky and far trees at the top, the ground below
        img = cv2.imread(p.image_path)
        assert img.shape[:2] == (2272, 1704)


@needs_make3d
def test_real_make3d_agrees_with_scipy_loadmat():
    sio = pytest.importorskip("scipy.io")
    for p in find_make3d_pairs(MAKE3D_DIR):
        theirs = sio.loadmat(p.depth_path, mat_dtype=True)["Position3DGrid"]
        np.testing.assert_array_equal(read_mat5(p.depth_path)["Position3DGrid"], theirs)


@needs_make3d
def test_real_make3d_evaluation_runs_with_an_untrained_network():
    from vdepth.nets import DepthNet

    torch.manual_seed(0)
    res = evaluate_make3d(DepthNet(base_channels=4).eval(), MAKE3D_DIR, height=64, width=128)
    assert res["settings"]["grid_rows"] == [17, 38] and res["settings"]["image_rows"] == [702, 1570]
    assert res["settings"]["n_images"] == len(find_make3d_pairs(MAKE3D_DIR))
    for row in res["mean"].values():
        assert all(np.isfinite(row[k]) for k in ("abs_rel", "sq_rel", "rmse", "log10"))
    assert 0.1 < res["mean"]["constant_gt_median"]["abs_rel"] < 1.0
