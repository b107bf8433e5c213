"""vdepth.data.snippets: the training snippet dataset (sec. IV-A) on tiny generated trees and the real subset."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from tiny_kitti import DATE, make_drive, make_tiny_kitti, texture, write_calib, write_image
from vdepth.data.augment import Augment
from vdepth.data.kitti import drive_camera, read_calib
from vdepth.data.snippets import (SnippetDataset, SnippetError, collate_snippets, flow_magnitude, read_static_frames,
                                  resize_image, snippet_motion)
from vdepth.geometry import scale_intrinsics

KITTI_ROOT = os.environ.get("VDEPTH_KITTI_ROOT")
SPLITS_DIR = os.environ.get("VDEPTH_SPLITS_DIR")
needs_kitti = pytest.mark.skipif(not KITTI_ROOT, reason="VDEPTH_KITTI_ROOT not set (real KITTI subset)")
DRIVE = f"{DATE}_drive_0001_sync"


def frame_image(root: Path, cam: int, i: int, drive: str = DRIVE) -> torch.Tensor:
    """A frame as the dataset would produce it at the tiny tree's own size (no resize)."""
    path = root / DATE / drive / f"image_0{cam}" / "data" / f"{i:010d}.png"
    return torch.from_numpy(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255


@pytest.fixture
def tiny(tmp_path):
    return make_tiny_kitti(tmp_path, drives=("0001",), n_frames=8)


def test_items_shapes_order_and_intrinsics(tiny):
    ds = SnippetDataset(tiny, 24, 40)
    assert len(ds) == 6  # 8 frames, 3-frame snippets
    item = ds[0]
    assert set(item) == {"tgt", "srcs", "right", "K", "baseline", "focal"}
    assert item["tgt"].shape == (3, 24, 40) and item["srcs"].shape == (2, 3, 24, 40)
    assert item["tgt"].dtype == torch.float32
    assert torch.allclose(item["tgt"], frame_image(tiny, 2, 1))
    assert torch.allclose(item["srcs"][0], frame_image(tiny, 2, 0)) and torch.allclose(item["srcs"][1], frame_image(tiny, 2, 2))
    assert torch.allclose(item["right"], frame_image(tiny, 3, 1))
    assert item["baseline"].shape == () and float(item["baseline"]) == pytest.approx(0.54, rel=1e-5)
    assert ds.snippet_info(0) == (f"{DATE}/{DRIVE}", ["0000000000", "0000000001", "0000000002"])


def test_resized_intrinsics_and_images(tiny):
    ds = SnippetDataset(tiny, 12, 20)
    item = ds[2]
    K0 = torch.from_numpy(read_calib(tiny / DATE).K_02)
    assert torch.allclose(item["K"], scale_intrinsics(K0, 0.5, 0.5).float())
    assert float(item["focal"]) == pytest.approx(float(item["K"][0, 0]))
    full = frame_image(tiny, 2, 3).permute(1, 2, 0).numpy()
    ref = cv2.resize(full, (20, 12), interpolation=cv2.INTER_AREA)
    assert item["tgt"].shape == (3, 12, 20)
    assert np.abs(item["tgt"].permute(1, 2, 0).numpy() - ref).max() < 3 / 255  # uint8 cache rounding


def test_default_collate_batches(tiny):
    batch = next(iter(DataLoader(SnippetDataset(tiny, 12, 20), batch_size=4)))
    assert batch["tgt"].shape == (4, 3, 12, 20) and batch["srcs"].shape == (4, 2, 3, 12, 20)
    assert batch["K"].shape == (4, 3, 3) and batch["baseline"].shape == (4,) and batch["focal"].shape == (4,)


def test_snippet_length_five(tiny):
    ds = SnippetDataset(tiny, 24, 40, snippet_length=5)
    assert len(ds) == 4
    item = ds[0]
    assert item["srcs"].shape[0] == 4
    assert torch.allclose(item["tgt"], frame_image(tiny, 2, 2))
    for j, i in enumerate([0, 1, 3, 4]):
        assert torch.allclose(item["srcs"][j], frame_image(tiny, 2, i))
    with pytest.raises(ValueError, match="odd"):
        SnippetDataset(tiny, 24, 40, snippet_length=4)


def test_frame_strides_add_snippets_of_frames_two_apart(tiny):
    ds = SnippetDataset(tiny, 24, 40, frame_strides=(1, 2))
    infos = [ds.snippet_info(i)[1] for i in range(len(ds))]
    assert len(ds) == 6 + 4  # 8 frames: 6 consecutive triples, 4 of frames two apart
    plain = SnippetDataset(tiny, 24, 40)
    assert infos[:6] == [plain.snippet_info(i)[1] for i in range(len(plain))]
    assert infos[6:] == [[f"{t - 2:010d}", f"{t:010d}", f"{t + 2:010d}"] for t in range(2, 6)]
    item = ds[6]
    assert torch.allclose(item["tgt"], frame_image(tiny, 2, 2)) and torch.allclose(item["right"], frame_image(tiny, 3, 2))
    assert torch.allclose(item["srcs"][0], frame_image(tiny, 2, 0)) and torch.allclose(item["srcs"][1], frame_image(tiny, 2, 4))
    assert [ids for ids in (SnippetDataset(tiny, 24, 40, frame_strides=(2,)).snippet_info(i)[1] for i in range(4))] == infos[6:]
    for bad in ((), (0,), (1, 1), (-2,)):
        with pytest.raises(ValueError, match="frame_strides"):
            SnippetDataset(tiny, 24, 40, frame_strides=bad)


def test_gaps_in_frame_ids_break_snippets(tiny):
    (tiny / DATE / DRIVE / "image_02" / "data" / "0000000004.png").unlink()
    ds = SnippetDataset(tiny, 24, 40)
    targets = [ds.snippet_info(i)[1][1] for i in range(len(ds))]
    assert targets == ["0000000001", "0000000002", "0000000006"]


def test_static_frames_list(tiny, tmp_path):
    static = tmp_path / "static.txt"
    static.write_text(f"{DATE} {DRIVE} 0000000002\n{DATE} {DRIVE} 5\n{DATE} other_drive 3\n")
    assert read_static_frames(static) == {(DRIVE, "0000000002"), (DRIVE, "0000000005"), ("other_drive", "0000000003")}
    ds = SnippetDataset(tiny, 24, 40, static_frames=static)
    assert len(ds) == 4 and ds.stats["static_removed"] == 2
    assert "0000000002" not in [ds.snippet_info(i)[1][1] for i in range(len(ds))]
    (tmp_path / "bad.txt").write_text("2011_09_26 drive\n")
    with pytest.raises(ValueError, match=r"bad\.txt, line 1"):
        read_static_frames(tmp_path / "bad.txt")


def test_motion_measure_and_threshold(tmp_path):
    tex = texture(48, 96, 3)
    assert flow_magnitude(tex[:, 10:74], tex[:, 10:74]) < 0.05
    assert flow_magnitude(tex[:, 10:74], tex[:, 13:77]) == pytest.approx(3.0, abs=0.4)
    assert snippet_motion(tex[:, 10:74], [tex[:, 8:72], tex[:, 12:76]]) == pytest.approx(2.0, abs=0.4)
    make_tiny_kitti(tmp_path, drives=("move",), n_frames=6, height=32, width=64, shift_px=3)
    write_calib(tmp_path / DATE, 32, 64)
    still = make_drive(tmp_path, "stil", n_frames=6, height=32, width=64, shift_px=0, seed=5)
    assert still.is_dir()
    ds = SnippetDataset(tmp_path, 32, 64, min_motion=1.0)
    assert {ds.snippet_info(i)[0].split("_drive_")[1] for i in range(len(ds))} == {"move_sync"}
    assert ds.stats["low_motion_removed"] == 4 and len(ds) == 4


def test_train_fraction_seeded(tmp_path):
    make_tiny_kitti(tmp_path, drives=("0001", "0002"), n_frames=12)
    full = [SnippetDataset(tmp_path, 24, 40).snippet_info(i) for i in range(20)]
    a = SnippetDataset(tmp_path, 24, 40, train_fraction=0.6, seed=1)
    b = SnippetDataset(tmp_path, 24, 40, train_fraction=0.6, seed=1)
    c = SnippetDataset(tmp_path, 24, 40, train_fraction=0.6, seed=2)
    infos = [a.snippet_info(i) for i in range(len(a))]
    assert len(a) == 12 and infos == [b.snippet_info(i) for i in range(len(b))]
    assert infos != [c.snippet_info(i) for i in range(len(c))]
    assert all(x in full for x in infos)
    with pytest.raises(ValueError, match="train_fraction"):
        SnippetDataset(tmp_path, 24, 40, train_fraction=0.0)


def test_drive_selection(tmp_path):
    make_tiny_kitti(tmp_path, drives=("0001",), n_frames=5)
    make_drive(tmp_path, "sfnd", n_frames=5, right=False, seed=9)
    ds = SnippetDataset(tmp_path, 24, 40)
    assert [d.drive_id for d in ds.drives] == ["0001"]  # drives=None: only those with a right camera
    with pytest.raises(SnippetError, match=r"without a right camera.*\n.*drive_sfnd_sync"):
        SnippetDataset(tmp_path, 24, 40, drives=[f"{DATE}_drive_sfnd_sync"])
    with pytest.warns(UserWarning, match="skipped 3 snippets"):
        ds = SnippetDataset(tmp_path, 24, 40, drives=[f"{DATE}_drive_0001_sync", f"{DATE}_drive_sfnd_sync"],
                            on_error="skip")
    assert len(ds) == 3 and {s.split()[0] for s, _ in ds.skipped} == {f"{DATE}/{DATE}_drive_sfnd_sync"}
    with pytest.raises(KeyError, match="0077"):
        SnippetDataset(tmp_path, 24, 40, drives=["2011_09_26_drive_0077_sync"])


def test_missing_right_frames_raise_all_or_skip(tiny):
    for i in (2, 5):
        (tiny / DATE / DRIVE / "image_03" / "data" / f"{i:010d}.png").unlink()
    with pytest.raises(SnippetError) as err:
        SnippetDataset(tiny, 24, 40)
    assert "2 right-camera frames are missing" in str(err.value)
    assert "image_03/data/0000000002.png" in str(err.value) and "0000000005.png" in str(err.value)
    with pytest.warns(UserWarning, match="skipped 2 snippets"):
        ds = SnippetDataset(tiny, 24, 40, on_error="skip")
    assert len(ds) == 4 and len(ds.skipped) == 2 and ds.stats["skipped"] == 2


def test_flip_augmentation_needs_right_neighbours(tiny):
    (tiny / DATE / DRIVE / "image_03" / "data" / "0000000005.png").unlink()
    with pytest.warns(UserWarning, match="skipped 1 snippets"):
        assert len(SnippetDataset(tiny, 24, 40, on_error="skip")) == 5
    with pytest.warns(UserWarning, match="skipped 3 snippets"):  # targets 4, 5, 6 need right frame 5
        assert len(SnippetDataset(tiny, 24, 40, on_error="skip", augment=Augment())) == 3
    with pytest.warns(UserWarning, match="skipped 1 snippets"):
        assert len(SnippetDataset(tiny, 24, 40, on_error="skip", augment=Augment(flip_prob=0.0))) == 5


def test_unreadable_image_raises_naming_it_or_is_skipped(tiny):
    bad = tiny / DATE / DRIVE / "image_02" / "data" / "0000000003.png"
    bad.write_bytes(b"garbage")
    ds = SnippetDataset(tiny, 24, 40)
    ds[0]  # frames 0-2 fine
    with pytest.raises(SnippetError, match="0000000003.png: cannot decode"):
        ds[1]
    with pytest.warns(UserWarning, match="cannot decode"):
        ds = SnippetDataset(tiny, 24, 40, on_error="skip")
    assert len(ds) == 3 and len(ds.skipped) == 3  # snippets centred on 2, 3, 4 use frame 3


def test_mismatched_camera_size_is_an_error(tiny):
    path = tiny / DATE / DRIVE / "image_03" / "data" / "0000000004.png"
    write_image(path, texture(24, 44, 1))
    ds = SnippetDataset(tiny, 12, 20)
    with pytest.raises(SnippetError, match=r"0000000004\.png: image is 44x24 but S_rect_03 .* says 40x24"):
        ds[3]
    with pytest.warns(UserWarning):
        assert len(SnippetDataset(tiny, 12, 20, on_error="skip")) == 5


def test_ground_truth_at_original_resolution(tiny):
    depth_dir = tiny / DATE / DRIVE / "depth_02" / "data"
    depth_dir.mkdir(parents=True)
    exact = np.random.default_rng(0).uniform(2, 50, (24, 40)).astype(np.float32)
    np.save(depth_dir / "0000000003.npy", exact)
    ds = SnippetDataset(tiny, 12, 20)
    assert ds.has_gt
    batch = next(iter(DataLoader(ds, batch_size=6)))
    assert batch["gt_depth"].shape == (6, 1, 24, 40)
    assert torch.equal(batch["gt_depth"][2, 0], torch.from_numpy(exact))
    assert batch["gt_depth"][0].abs().sum() == 0  # frames without ground truth: zeros


def test_collate_snippets_batches_ground_truth_of_two_image_sizes(tmp_path):
    root = make_tiny_kitti(tmp_path, drives=("0001",), n_frames=3, height=24, width=40)
    other = "2011_09_30"
    write_calib(root / other, 20, 36)
    make_drive(root, "0016", n_frames=3, height=20, width=36, date=other)
    exact = {}
    for date, drive, hw in ((DATE, DRIVE, (24, 40)), (other, f"{other}_drive_0016_sync", (20, 36))):
        (root / date / drive / "depth_02" / "data").mkdir(parents=True)
        exact[date] = np.random.default_rng(len(date)).uniform(2, 50, hw).astype(np.float32)
        np.save(root / date / drive / "depth_02" / "data" / "0000000001.npy", exact[date])
    ds = SnippetDataset(root, 12, 20)
    assert [ds.snippet_info(i)[0].split("/")[0] for i in range(len(ds))] == [DATE, other]
    with pytest.raises(RuntimeError, match="stack expects each tensor to be equal size"):
        next(iter(DataLoader(ds, batch_size=2)))  # torch's default collate cannot batch two native sizes
    batch = next(iter(DataLoader(ds, batch_size=2, collate_fn=collate_snippets)))
    assert batch["gt_depth"].shape == (2, 1, 24, 40) and batch["gt_hw"].tolist() == [[24, 40], [20, 36]]
    assert torch.equal(batch["gt_depth"][0, 0], torch.from_numpy(exact[DATE]))
    assert torch.equal(batch["gt_depth"][1, 0, :20, :36], torch.from_numpy(exact[other]))
    assert batch["gt_depth"][1, 0, 20:].abs().sum() == 0 and batch["gt_depth"][1, 0, :, 36:].abs().sum() == 0
    assert batch["tgt"].shape == (2, 3, 12, 20) and batch["focal"].shape == (2,)
    for i, d in enumerate(ds.drives):  # each drive's own camera
        assert torch.allclose(batch["K"][i], torch.from_numpy(drive_camera(d, 12, 20).K).float())
    same = next(iter(DataLoader(SnippetDataset(root, 12, 20, drives=[DRIVE]), batch_size=1, collate_fn=collate_snippets)))
    plain = next(iter(DataLoader(SnippetDataset(root, 12, 20, drives=[DRIVE]), batch_size=1)))
    assert set(same) == set(plain) | {"gt_hw"} and all(torch.equal(same[k], plain[k]) for k in plain)


@needs_kitti
def test_real_drives_of_two_dates_batch_together():
    ds = SnippetDataset(KITTI_ROOT, 64, 208, drives=["2011_09_30_drive_0016_sync", "2011_09_26_drive_0009_sync"],
                        cache=False)
    batch = next(iter(DataLoader(ds, batch_size=2, sampler=[0, len(ds) - 1], collate_fn=collate_snippets)))
    assert [ds.snippet_info(i)[0] for i in (0, len(ds) - 1)] == ["2011_09_30/2011_09_30_drive_0016_sync",
                                                                 "2011_09_26/2011_09_26_drive_0009_sync"]
    assert batch["gt_hw"].tolist() == [[370, 1226], [375, 1242]] and batch["gt_depth"].shape == (2, 1, 375, 1242)
    assert batch["baseline"][0] == pytest.approx(0.5379, abs=1e-3) and batch["baseline"][1] == pytest.approx(0.5327, abs=1e-3)
    assert (batch["gt_depth"][0, 0, :370, :1226] > 0).sum() > 10_000 and batch["gt_depth"][0, 0, 370:].sum() == 0


def test_augmented_items_reproducible_per_epoch(tiny):
    ds = SnippetDataset(tiny, 12, 20, augment=Augment(), seed=4)
    ds2 = SnippetDataset(tiny, 12, 20, augment=Augment(), seed=4)
    plain = SnippetDataset(tiny, 12, 20)
    items = [ds[i] for i in range(len(ds))]
    assert all(torch.equal(a["tgt"], b["tgt"]) and torch.equal(a["K"], b["K"]) for a, b in zip(items, [ds2[i] for i in range(len(ds2))]))
    assert set(items[0]) == set(plain[0])  # srcs_right is consumed by the augmentation
    changed = sum(not torch.equal(a["tgt"], p["tgt"]) for a, p in zip(items, [plain[i] for i in range(len(plain))]))
    assert changed > 0
    ds.set_epoch(1)
    other = [ds[i] for i in range(len(ds))]
    assert any(not torch.equal(a["tgt"], b["tgt"]) for a, b in zip(items, other))


def test_always_flip_uses_mirrored_right_neighbours(tiny):
    ds = SnippetDataset(tiny, 12, 20, augment=Augment(flip_prob=1.0, color_prob=0.0))
    item = ds[2]  # target frame 3
    def small(cam, i):
        return torch.from_numpy(resize_image((frame_image(tiny, cam, i).permute(1, 2, 0).numpy() * 255).round()
                                             .astype(np.uint8), 12, 20)).permute(2, 0, 1).float() / 255
    assert torch.allclose(item["tgt"], small(3, 3).flip(-1))
    assert torch.allclose(item["right"], small(2, 3).flip(-1))
    assert torch.allclose(item["srcs"][0], small(3, 2).flip(-1)) and torch.allclose(item["srcs"][1], small(3, 4).flip(-1))
    assert float(item["K"][0, 2]) == pytest.approx(19 - float(SnippetDataset(tiny, 12, 20)[2]["K"][0, 2]))


def test_cache_switch(tiny):
    ds = SnippetDataset(tiny, 12, 20)
    ds[0]
    assert len(ds._frames) == 4
    nc = SnippetDataset(tiny, 12, 20, cache=False)
    assert torch.equal(nc[0]["tgt"], ds[0]["tgt"]) and len(nc._frames) == 0


@needs_kitti
def test_real_subset_snippets():
    ds = SnippetDataset(KITTI_ROOT, 128, 416, drives=["2011_09_26_drive_0001_sync"])
    assert len(ds) == 106 and [d.drive_id for d in ds.drives] == ["0001"]
    item = ds[50]
    K0 = torch.from_numpy(read_calib(Path(KITTI_ROOT) / "2011_09_26").K_02)
    assert torch.allclose(item["K"], scale_intrinsics(K0, 416 / 1242, 128 / 375).float())
    assert 0.52 < float(item["baseline"]) < 0.56
    # the car drives: every measured snippet moves by more than a pixel at 416x128
    motions = [ds._motion_of(*ds.snippets[i]) for i in (0, 50, 100)]
    assert min(motions) > 1.0
    # left and right of a rectified pair: the right view matches the left one shifted by a positive disparity
    left, right = item["tgt"].mean(0), item["right"].mean(0)
    errs = [float((left[:, 40:-40] - right[:, 40 - d:-40 - d]).abs().mean()) for d in range(0, 30)]
    assert int(np.argmin(errs)) > 0


def test_synthetic_world_items_carry_exact_depth(tmp_path):
    synthetic = pytest.importorskip("vdepth.synthetic")
    synthetic.make_world(tmp_path, n_drives=1, n_frames=3, height=16, width=48)
    ds = SnippetDataset(tmp_path, 16, 48, augment=Augment(flip_prob=1.0, color_prob=0.0))
    (drive,) = ds.drives
    item = ds[0]
    depth_03 = np.load(Path(drive.path) / "depth_03" / "data" / "0000000001.npy")
    # flipped: the right camera is the target, so its exact depth, mirrored, is the ground truth
    assert torch.equal(item["gt_depth"][0], torch.from_numpy(depth_03).flip(-1))
    plain = SnippetDataset(tmp_path, 16, 48)[0]
    depth_02 = np.load(Path(drive.path) / "depth_02" / "data" / "0000000001.npy")
    assert torch.equal(plain["gt_depth"][0], torch.from_numpy(depth_02))
