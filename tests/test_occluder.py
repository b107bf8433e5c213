"""vdepth.data.occluder: a plate on the road pasted into both views with the disparity its contact row implies."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from vdepth.data.augment import Augment, AugmentParams
from vdepth.data.occluder import N_OCCLUDER_DRAWS, OccluderParams, occluder_box, paste_occluder, paste_occluders
from vdepth.losses import LossConfig, total
from vdepth.nets import DepthOutput, PoseMaskOutput
from vdepth.synthetic import BASELINE_M, CAMERA_HEIGHT_M, build_drive, intrinsics_for_size, render_view

H, W = 64, 208
K = torch.from_numpy(intrinsics_for_size(H, W)).float()


def params(contact=0.5, x=0.5, height=0.5, width=0.5, source=0.0, src_x=0.3, src_y=0.2, mirror=0.0):
    return OccluderParams(contact, x, height, width, source, src_x, src_y, mirror)


def make_item(seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"tgt": torch.rand(3, H, W, generator=g), "srcs": torch.rand(2, 3, H, W, generator=g),
            "right": torch.rand(3, H, W, generator=g), "K": K.clone(), "baseline": torch.tensor(BASELINE_M)}


def test_contact_row_lies_on_the_rendered_road_at_the_plates_depth():
    """The synthetic world's exact road depth at the plate's bottom row is the plate's depth (to half a row)."""
    view = render_view(build_drive(seed=0, drive_index=0, n_frames=5), 0, 2, H, W)
    for contact in (0.2, 0.4, 0.6):  # rows 42-63: the road, in the middle column of frame 0
        box = occluder_box(K, BASELINE_M, CAMERA_HEIGHT_M, H, W, params(contact=contact))
        row = box["y1"] - 1
        inv = 1.0 / view.depth[row - 1:row + 1, W // 2].astype(np.float64)  # linear in the row on the road
        half_row = abs(inv[1] - inv[0]) / 2
        assert half_row > 0 and abs(1.0 / box["depth_m"] - inv[1]) <= half_row * 1.001
        assert box["disp_px"] == pytest.approx(float(K[0, 0]) * BASELINE_M / box["depth_m"])
    near = occluder_box(K, BASELINE_M, CAMERA_HEIGHT_M, H, W, params(contact=0.6))
    far = occluder_box(K, BASELINE_M, CAMERA_HEIGHT_M, H, W, params(contact=0.0))
    assert near["depth_m"] < far["depth_m"] and near["y1"] > far["y1"]
    assert near["y1"] - near["y0"] > far["y1"] - far["y0"]  # the same metres look larger near
    # the nearest plates stand below the image: cut off by its bottom, nearer than the bottom row's road
    cut = occluder_box(K, BASELINE_M, CAMERA_HEIGHT_M, H, W, params(contact=1.0))
    road_bottom_m = float(view.depth[H - 1, W // 2])
    assert cut["y1"] == H and cut["depth_m"] < road_bottom_m / 1.4


def test_paste_is_an_exact_stereo_pair_and_leaves_the_rest_untouched():
    item = make_item()
    p = params(x=0.6)
    box = occluder_box(item["K"], float(item["baseline"]), CAMERA_HEIGHT_M, H, W, p)
    out = paste_occluder(item, p, CAMERA_HEIGHT_M)
    y0, y1, x0, x1, d = box["y0"], box["y1"], box["x0"], box["x1"], box["disp_px"]
    assert d >= 1 and x1 - x0 >= 2
    assert torch.equal(out["tgt"][:, y0:y1, x0:x1], out["right"][:, y0:y1, x0 - d:x1 - d])  # left(x) = right(x - d)
    sy, sx = int(round(p.src_y * (H - (y1 - y0)))), int(round(p.src_x * (W - (x1 - x0))))
    assert torch.equal(out["tgt"][:, y0:y1, x0:x1], item["tgt"][:, sy:sy + y1 - y0, sx:sx + x1 - x0])  # source 0: tgt
    on_left = torch.zeros(H, W, dtype=torch.bool)
    on_left[y0:y1, x0:x1] = True
    on_right = torch.zeros(H, W, dtype=torch.bool)
    on_right[y0:y1, x0 - d:x1 - d] = True
    assert torch.equal(out["tgt"][:, ~on_left], item["tgt"][:, ~on_left])
    assert torch.equal(out["right"][:, ~on_right], item["right"][:, ~on_right])
    assert torch.equal(out["temporal_weight"][0] == 0, on_left)
    assert torch.equal(out["srcs"], item["srcs"])
    assert not torch.equal(item["tgt"], out["tgt"])  # a new tensor; the input is kept


def test_ground_truth_gets_the_plate_depth_and_mirror_flips_the_texture():
    item = {**make_item(), "gt_depth": torch.full((1, 2 * H, 2 * W), 50.0)}
    p = params()
    box = occluder_box(item["K"], float(item["baseline"]), CAMERA_HEIGHT_M, H, W, p)
    out = paste_occluder(item, p, CAMERA_HEIGHT_M)
    gt, z = out["gt_depth"][0], torch.tensor(box["depth_m"], dtype=torch.float32)
    assert gt[2 * box["y0"]:2 * box["y1"], 2 * box["x0"]:2 * box["x1"]].eq(z).all()
    assert (gt == z).sum() == 4 * (box["y1"] - box["y0"]) * (box["x1"] - box["x0"])
    mirrored = paste_occluder(item, params(mirror=1.0), CAMERA_HEIGHT_M)
    sl = (slice(None), slice(box["y0"], box["y1"]), slice(box["x0"], box["x1"]))
    assert torch.equal(mirrored["tgt"][sl], out["tgt"][sl].flip(-1))


def test_plain_plates_are_untextured_still_an_exact_stereo_pair():
    item = make_item()
    box = occluder_box(item["K"], float(item["baseline"]), CAMERA_HEIGHT_M, H, W, params())
    y0, y1, x0, x1, d = box["y0"], box["y1"], box["x0"], box["x1"], box["disp_px"]
    textured = paste_occluder(item, params(), CAMERA_HEIGHT_M, plain_prob=0.5)  # plain 1.0 by default: textured
    p = OccluderParams(*params().__dict__.values())
    plate = paste_occluder(item, OccluderParams(**{**p.__dict__, "plain": 0.2, "shade": 0.6}), CAMERA_HEIGHT_M,
                           plain_prob=0.5)
    win, window = plate["tgt"][:, y0:y1, x0:x1], textured["tgt"][:, y0:y1, x0:x1]  # the same source window
    assert torch.equal(win, plate["right"][:, y0:y1, x0 - d:x1 - d])  # left(x) = right(x - d)
    assert win.std(dim=2).max() == 0  # constant along each row: nothing to match inside
    mean = window.mean(dim=(1, 2))
    assert torch.allclose(win[:, 0, 0], mean + 0.6 * (1 - mean))  # lightened towards white by the shade
    assert torch.allclose(win[:, -1, 0], 0.75 * win[:, 0, 0])  # a quarter darker at the bottom
    assert torch.equal(plate["occluder_disp"], textured["occluder_disp"])


def test_several_plates_the_nearer_one_covers_the_farther_in_both_views():
    item = make_item()
    far, near = params(contact=0.2, x=0.5, width=1.0), params(contact=0.7, x=0.5, width=0.2, source=0.6)
    b_far = occluder_box(item["K"], float(item["baseline"]), CAMERA_HEIGHT_M, H, W, far)
    b_near = occluder_box(item["K"], float(item["baseline"]), CAMERA_HEIGHT_M, H, W, near)
    assert b_near["depth_m"] < b_far["depth_m"]
    for order in ((far, near), (near, far)):  # the order of the draws does not matter
        out = paste_occluders(item, order, CAMERA_HEIGHT_M)
        alone = paste_occluder(item, near, CAMERA_HEIGHT_M)
        y0, y1, x0, x1, d = b_near["y0"], b_near["y1"], b_near["x0"], b_near["x1"], b_near["disp_px"]
        assert torch.equal(out["tgt"][:, y0:y1, x0:x1], alone["tgt"][:, y0:y1, x0:x1])
        assert torch.equal(out["right"][:, y0:y1, x0 - d:x1 - d], alone["right"][:, y0:y1, x0 - d:x1 - d])
        assert torch.allclose(out["occluder_disp"][0, y0:y1, x0:x1], torch.tensor(d / W))
        fy0, fy1, fx0, fx1 = b_far["y0"], b_far["y1"], b_far["x0"], b_far["x1"]
        far_only = torch.zeros(H, W, dtype=torch.bool)
        far_only[fy0:fy1, fx0:fx1] = True
        far_only[y0:y1, x0:x1] = False
        assert far_only.any() and torch.allclose(out["occluder_disp"][0][far_only], torch.tensor(b_far["disp_px"] / W))
        assert torch.equal(out["temporal_weight"][0] == 0, out["occluder_disp"][0] > 0)
    empty = paste_occluders(item, (), CAMERA_HEIGHT_M)
    assert torch.equal(empty["tgt"], item["tgt"]) and empty["temporal_weight"].all()
    assert not empty["occluder_disp"].any()


def test_no_plate_when_the_horizon_is_below_the_image():
    K_low = K.clone()
    K_low[1, 2] = H + 5
    assert occluder_box(K_low, BASELINE_M, CAMERA_HEIGHT_M, H, W, params()) is None
    out = paste_occluder({**make_item(), "K": K_low}, params(), CAMERA_HEIGHT_M)
    assert torch.equal(out["temporal_weight"], torch.ones(1, H, W))


def test_augment_draws_a_fixed_count_and_every_item_gets_a_weight():
    plain = Augment().draw(torch.Generator().manual_seed(3))
    occ = Augment(occluder_prob=1.0).draw(torch.Generator().manual_seed(3))
    assert (plain.flip, plain.gamma, plain.channel_gains) == (occ.flip, occ.gamma, occ.channel_gains)
    assert plain.occluders == () and len(occ.occluders) == 1 and isinstance(occ.occluders[0], OccluderParams)
    g = torch.Generator().manual_seed(3)
    Augment(occluder_prob=1.0).draw(g)
    g2 = torch.Generator().manual_seed(3)
    torch.rand(7 + 1 + N_OCCLUDER_DRAWS, generator=g2, dtype=torch.float64)
    assert torch.equal(torch.rand(2, generator=g), torch.rand(2, generator=g2))  # exactly that many consumed
    g, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    three = Augment(occluder_prob=1.0, occluders_max=3).draw(g)
    torch.rand(7 + 3 * (1 + N_OCCLUDER_DRAWS), generator=g2, dtype=torch.float64)
    assert len(three.occluders) == 3 and torch.equal(torch.rand(2, generator=g), torch.rand(2, generator=g2))
    with pytest.raises(ValueError, match="occluders_max"):
        Augment(occluder_prob=0.5, occluders_max=0)
    none = AugmentParams(flip=False, color=False, gamma=1.0, brightness=1.0, channel_gains=(1.0, 1.0, 1.0))
    out = Augment(occluder_prob=0.3).apply(make_item(), none)
    assert torch.equal(out["temporal_weight"], torch.ones(1, H, W))
    assert "temporal_weight" not in Augment().apply(make_item(), none)
    with pytest.raises(ValueError, match="occluder_prob"):
        Augment(occluder_prob=1.5)
    with pytest.raises(ValueError, match="camera_height_m"):
        Augment(camera_height_m=0.0)


def test_temporal_weight_removes_pixels_from_the_temporal_loss_only():
    item = make_item()
    batch = {k: v[None] for k, v in item.items()}
    batch["baseline"] = batch["baseline"].reshape(1)
    disp = [torch.full((1, 1, H // 2 ** r, W // 2 ** r), 0.02) for r in range(2)]
    depth = DepthOutput(disp_left=disp, disp_right=disp)
    pose = PoseMaskOutput(pose=torch.zeros(1, 2, 6), masks=None)
    cfg = LossConfig(use_mask=False, scale_mode="downscale")
    plain = total(batch, depth, pose, cfg)
    ones = total({**batch, "temporal_weight": torch.ones(1, 1, H, W)}, depth, pose, cfg)
    zeros = total({**batch, "temporal_weight": torch.zeros(1, 1, H, W)}, depth, pose, cfg)
    assert float(plain["vs"]) > 0 and torch.allclose(ones["vs"], plain["vs"])
    assert float(zeros["vs"]) == 0.0
    assert torch.allclose(zeros["ap"], plain["ap"]) and torch.allclose(zeros["lr"], plain["lr"])


def test_occluders_need_the_stereo_branch(tmp_path):
    from vdepth.train import build_datasets, load_config

    from tiny_kitti import make_tiny_kitti

    root = make_tiny_kitti(tmp_path)
    base = [f"data.root={root}", "data.height=32", "data.width=96", "data.occluder_prob=0.5", "data.val_fraction=0"]
    train, _ = build_datasets(load_config(None, base))
    assert train.augment.occluder_prob == 0.5
    train, _ = build_datasets(load_config(None, base + ["loss.use_stereo=false"]))
    assert train.augment.occluder_prob == 0.0
