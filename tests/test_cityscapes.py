"""Tests for vdepth.data.cityscapes: snippets of a tiny Cityscapes tree the tests write (64 x 128 PNGs
in Cityscapes' file layout, camera json files), against KITTI's items; the bonnet crop, intrinsics,
baseline, frame step, errors; data.dataset = "cityscapes" in the training config, and pretraining on
it then fine-tuning on KITTI-layout data through model.init_checkpoint.

Each frame is grey above the bonnet (grey level = 20 + 4 x frame number + 60 x sequence index, the
right frame 2 levels brighter) and pure red on the bottom quarter (the bonnet rows), so an item tells
which files it was read from and whether any bonnet row survived.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vdepth import train
from vdepth.data.cityscapes import CityscapesSnippets, read_camera_json
from vdepth.data.snippets import SnippetDataset, SnippetError

REPO = Path(__file__).resolve().parents[1]
H0, W0 = 64, 128  # tiny frames; bonnet rows 48..63 (the bottom quarter)
CAMERA = {"extrinsic": {"baseline": 0.209313, "pitch": 0.038, "roll": 0.0, "x": 1.7, "y": 0.1, "yaw": -0.02, "z": 1.2},
          "intrinsic": {"fx": 113.0, "fy": 117.0, "u0": 61.5, "v0": 30.25}}


def grey(seq_index: int, frame: int, right: bool) -> int:
    return 20 + 4 * frame + 60 * seq_index + (2 if right else 0)


def write_frame(path: Path, level: int) -> None:
    img = np.full((H0, W0, 3), level, np.uint8)
    img[48:] = (255, 0, 0)  # the bonnet, RGB red
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[..., ::-1])


def make_cityscapes(root: Path, split: str = "train", city: str = "ulm", seqs=("000000", "000001"),
                    frames=range(17, 20), right: bool = True, camera: dict | None = CAMERA, skip_right=()) -> Path:
    for si, seq in enumerate(seqs):
        for f in frames:
            stem = f"{city}_{seq}_{f:06d}"
            write_frame(root / "leftImg8bit_sequence" / split / city / f"{stem}_leftImg8bit.png", grey(si, f, False))
            if right and f not in skip_right:
                write_frame(root / "rightImg8bit_sequence" / split / city / f"{stem}_rightImg8bit.png", grey(si, f, True))
        if camera is not None:
            path = root / "camera" / split / city / f"{city}_{seq}_000019_camera.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(camera))
    return root


def levels(img: torch.Tensor) -> set[int]:
    return set(torch.round(img * 255).to(torch.int64).unique().tolist())


# ------------------------------------------------------------------------------------ items


def test_items_are_kittis_with_the_bonnet_cut(tmp_path):
    root = make_cityscapes(tmp_path / "cs")
    ds = CityscapesSnippets(root, height=32, width=64, frame_step=1)
    assert len(ds) == 2  # one 3-frame snippet (17, 18, 19) per sequence
    assert [ds.snippet_info(i)[0] for i in range(2)] == ["train/ulm/ulm_000000", "train/ulm/ulm_000001"]
    item = ds[1]
    assert set(item) == {"tgt", "srcs", "right", "K", "baseline", "focal"}
    assert item["tgt"].shape == (3, 32, 64) and item["srcs"].shape == (2, 3, 32, 64) and item["right"].shape == (3, 32, 64)
    assert item["tgt"].dtype == torch.float32
    # no bonnet row survives the crop (red would show as R != G), and each image is the right file
    for img in [item["tgt"], item["right"], *item["srcs"]]:
        assert torch.equal(img[0], img[1]) and torch.equal(img[1], img[2])
    assert levels(item["tgt"]) == {grey(1, 18, False)} and levels(item["right"]) == {grey(1, 18, True)}
    assert [levels(s) for s in item["srcs"]] == [{grey(1, 17, False)}, {grey(1, 19, False)}]
    # K from the camera json: the bottom crop keeps fx, fy, u0, v0; then 48 x 128 kept rows -> 32 x 64
    sx, sy = 64 / 128, 32 / 48
    expected = torch.tensor([[113.0 * sx, 0.0, (61.5 + 0.5) * sx - 0.5],
                             [0.0, 117.0 * sy, (30.25 + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(item["K"], expected)
    assert item["baseline"].item() == pytest.approx(0.209313) and item["focal"].item() == pytest.approx(113.0 * sx)


def test_same_keys_shapes_and_types_as_a_kitti_snippet(tmp_path):
    from tiny_kitti import make_tiny_kitti

    make_tiny_kitti(tmp_path / "kitti", n_frames=4, height=24, width=40)
    kitti = SnippetDataset(tmp_path / "kitti", height=32, width=64)[0]
    city = CityscapesSnippets(make_cityscapes(tmp_path / "cs"), height=32, width=64, frame_step=1)[0]
    assert set(city) == set(kitti)
    for k in kitti:
        assert city[k].shape == kitti[k].shape and city[k].dtype == kitti[k].dtype, k


def test_frame_step_two_takes_every_other_frame(tmp_path):
    root = make_cityscapes(tmp_path / "cs", seqs=("000000",), frames=range(0, 7))
    ds = CityscapesSnippets(root, height=32, width=64)  # frame_step 2 (SfMLearner's)
    assert sorted(ds.snippet_info(i)[0] for i in range(len(ds))) == ["train/ulm/ulm_000000"] * 2 + ["train/ulm/ulm_000000+1"]
    found = set()
    for i in range(len(ds)):
        item = ds[i]
        tgt = next(iter(levels(item["tgt"])))
        srcs = [next(iter(levels(s))) for s in item["srcs"]]
        assert srcs == [tgt - 8, tgt + 8]  # frames f - 2 and f + 2 (4 grey levels a frame)
        found.add((tgt - 20) // 4)
    assert found == {2, 3, 4}  # targets 2 (0, 2, 4), 4 (2, 4, 6) and 3 (1, 3, 5)


def test_augmentation_and_the_shared_code_paths(tmp_path):
    from vdepth.data.augment import Augment

    root = make_cityscapes(tmp_path / "cs", frames=range(15, 20))
    ds = CityscapesSnippets(root, height=32, width=64, frame_step=1, augment=Augment(zoom_prob=0.5), seed=3,
                            train_fraction=0.5)
    assert ds.stats["candidates"] == 6 and len(ds) == 3
    a, b = ds[0], ds[0]
    assert torch.equal(a["tgt"], b["tgt"])  # seeded by (seed, epoch, index), as KITTI's
    assert a["tgt"].shape == (3, 32, 64)


# ------------------------------------------------------------------------------------ errors


def test_missing_right_frames_raise_or_are_skipped(tmp_path):
    root = make_cityscapes(tmp_path / "cs", skip_right=(18,))
    with pytest.raises(SnippetError, match=r"(?s)2 right-camera frames are missing.*ulm_000000_000018_rightImg8bit\.png"):
        CityscapesSnippets(root, height=32, width=64, frame_step=1)
    root2 = make_cityscapes(tmp_path / "cs2", frames=range(17, 21), skip_right=(18,))
    with pytest.warns(UserWarning, match="skipped 2 snippets"):
        ds = CityscapesSnippets(root2, height=32, width=64, frame_step=1, on_error="skip")
    assert len(ds) == 2 and all(ds.snippet_info(i)[1][1] == "0000000019" for i in range(2))


def test_camera_file_errors_name_the_file_and_field(tmp_path):
    root = make_cityscapes(tmp_path / "cs", camera=None)
    with pytest.raises(FileNotFoundError, match=r"(?s)2 Cityscapes sequences have no camera file.*ulm_000000_<frame>_camera\.json"):
        CityscapesSnippets(root, height=32, width=64, frame_step=1)
    bad = tmp_path / "bad_camera.json"
    bad.write_text(json.dumps({"intrinsic": {"fx": 1.0, "fy": 1.0, "u0": 0.0, "v0": 0.0}, "extrinsic": {"baseline": 0}}))
    with pytest.raises(ValueError, match=r"bad_camera\.json: extrinsic\.baseline is 0, expected a positive number \(metres\)"):
        read_camera_json(bad)
    bad.write_text(json.dumps({"intrinsic": {"fy": 1.0}}))
    with pytest.raises(ValueError, match=r"intrinsic\.fx is None"):
        read_camera_json(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"bad_camera\.json: not a readable JSON"):
        read_camera_json(bad)


def test_layout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"leftImg8bit_sequence/train folder not found"):
        CityscapesSnippets(tmp_path, height=32, width=64)
    root = make_cityscapes(tmp_path / "cs")
    with pytest.raises(KeyError, match=r"cities not found: \['bonn'\]"):
        CityscapesSnippets(root, height=32, width=64, cities=["bonn"])
    assert len(CityscapesSnippets(root, height=32, width=64, cities=["ulm"], frame_step=1)) == 2
    with pytest.raises(ValueError, match="keep_fraction"):
        CityscapesSnippets(root, height=32, width=64, keep_fraction=0.0)
    odd = root / "rightImg8bit_sequence" / "train" / "ulm" / "ulm_000000_000018_rightImg8bit.png"
    cv2.imwrite(str(odd), np.zeros((32, 128, 3), np.uint8))
    ds = CityscapesSnippets(root, height=32, width=64, frame_step=1)
    with pytest.raises(SnippetError, match=r"ulm_000000_000018_rightImg8bit\.png: image is 128x32 but"):
        ds[0]


# ------------------------------------------------------------------------------------ config and training


def cityscapes_config(tmp_path, root, *sets) -> train.Config:
    return train.load_config(None, [
        "data.dataset=cityscapes", f"data.root={root}", "data.height=64", "data.width=128", "model.base_channels=4",
        f"runtime.out_dir={tmp_path / 'run'}", "runtime.num_threads=1", "runtime.progress=false",
        "runtime.val_at_start=false", "optim.batch_size=2", "optim.lr=1e-3", "optim.epochs=1", *sets])


def test_build_datasets_reads_train_and_val_splits(tmp_path):
    root = make_cityscapes(tmp_path / "cs", frames=range(15, 20))
    make_cityscapes(root, split="val", city="lindau", seqs=("000000",), frames=range(15, 20))
    train_ds, val_ds = train.build_datasets(cityscapes_config(tmp_path, root, "data.val_max_snippets=2"))
    assert isinstance(train_ds, CityscapesSnippets) and train_ds.split == "train" and train_ds.augment is not None
    assert len(train_ds) == 2  # frames 15..19 at frame_step 2: one snippet (15, 17, 19) per sequence
    assert val_ds.split == "val" and val_ds.augment is None and len(val_ds) == 1
    with pytest.raises(ValueError, match=r"data\.holdout_frames apply to KITTI only"):
        train.build_datasets(cityscapes_config(tmp_path, root, "data.holdout_frames=4"))
    with pytest.raises(train.ConfigError, match=r"data\.dataset.*'kitti', 'cityscapes'"):
        cityscapes_config(tmp_path, root, "data.dataset=nuscenes")
    with pytest.raises(train.ConfigError, match=r"data\.dataset.*'synthetic'"):
        cityscapes_config(tmp_path, "synthetic")


def test_preset_loads_and_round_trips(tmp_path, monkeypatch):
    monkeypatch.setenv("VDEPTH_CITYSCAPES_ROOT", str(tmp_path))
    cfg = train.load_config(REPO / "configs" / "cityscapes_pretrain.toml")
    assert cfg.data.dataset == "cityscapes" and (cfg.data.width, cfg.data.height) == (512, 256)
    path = tmp_path / "again.toml"
    path.write_text(train.config_to_toml(cfg))
    assert train.load_config(path) == cfg


def test_pretrain_on_cityscapes_then_fine_tune_on_kitti_layout(tmp_path):
    from vdepth.synthetic import make_world

    root = make_cityscapes(tmp_path / "cs", frames=range(15, 20))
    pre = train.fit(cityscapes_config(tmp_path, root, "optim.epochs=3", "optim.max_steps=2", "runtime.val_every_epochs=0",
                                      f"runtime.out_dir={tmp_path / 'pre'}"))
    assert pre["status"] == "max_steps" and pre["step"] == 2
    world = tmp_path / "world"
    make_world(world, n_drives=1, n_frames=5, height=64, width=128, seed=0)
    fine = train.load_config(None, [
        "data.root=synthetic", f"data.synthetic_dir={world}", "data.synthetic_drives=1", "data.synthetic_frames=5",
        "data.synthetic_height=64", "data.synthetic_width=128", "data.height=64", "data.width=128",
        "data.val_fraction=0", "model.base_channels=4", f"model.init_checkpoint={pre['checkpoints']['last']}",
        f"runtime.out_dir={tmp_path / 'fine'}", "runtime.num_threads=1", "runtime.progress=false",
        "runtime.val_at_start=false", "runtime.val_every_epochs=0", "optim.batch_size=2", "optim.max_steps=1"])
    result = train.fit(fine)
    log = [json.loads(line) for line in Path(result["log_path"]).read_text().splitlines()]
    init = [r for r in log if r.get("kind") == "init"]
    assert init and init[0]["path"] == pre["checkpoints"]["last"] and init[0]["checkpoint_step"] == 2
