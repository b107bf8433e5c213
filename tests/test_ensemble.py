"""Ensembles (vdepth.ensemble, vdepth.members): depths averaged exactly, never worse than the members'
mean on a convex metric, loaded from several checkpoints, evaluated by ``vdepth evaluate --checkpoint A B``,
and members trained side by side in processes of their own that resume like one run."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from tiny_kitti import DATE, add_velodyne, make_tiny_kitti
from vdepth import cli, train
from vdepth.checkpoint import checkpoint_label, load_depth_net, load_pose_net
from vdepth.ensemble import DepthEnsemble, PoseEnsemble, harmonic_mean
from vdepth.errors import CheckpointError
from vdepth.evaluate import evaluate_drives
from vdepth.members import member_configs, train_members
from vdepth.nets import DepthNet, disparity_to_depth_m

D09 = f"{DATE}_drive_0009_sync"


def test_harmonic_mean_of_disparities_is_the_disparity_of_the_mean_depth():
    g = torch.Generator().manual_seed(0)
    disps = [0.01 + 0.2 * torch.rand(2, 1, 5, 7, generator=g) for _ in range(3)]
    focal, baseline = 7.0, 0.54  # focal in pixels of a 7-pixel-wide image: z = f b / (d W)
    depths = [disparity_to_depth_m(d, focal, baseline) for d in disps]
    assert torch.allclose(disparity_to_depth_m(harmonic_mean(disps), focal, baseline),
                          sum(depths) / 3, rtol=1e-5)
    with pytest.raises(ValueError, match="no disparities"):
        harmonic_mean([])


def _net(seed: int) -> DepthNet:
    torch.manual_seed(seed)
    net = DepthNet(base_channels=4, n_levels=4)
    for p in net.parameters():  # heads strong enough that members differ visibly
        p.data.add_(0.05 * torch.randn_like(p))
    return net.eval()


def test_depth_ensemble_averages_every_scale_of_both_disparities():
    a, b = _net(1), _net(2)
    img = torch.rand(2, 3, 32, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        oa, ob, oe = a(img), b(img), DepthEnsemble([a, b])(img)
    assert len(oe.disp_left) == len(oa.disp_left) == 4
    for side in ("disp_left", "disp_right"):
        for da, db, de in zip(getattr(oa, side), getattr(ob, side), getattr(oe, side)):
            assert not torch.allclose(da, db, rtol=1e-2)  # the members disagree ...
            assert torch.allclose(1.0 / de, 0.5 * (1.0 / da + 1.0 / db), rtol=1e-5)  # ... and depth is their mean
    with pytest.raises(ValueError, match="at least 2 members"):
        DepthEnsemble([a])


def test_ensemble_abs_rel_is_at_most_the_members_mean_and_below_it_where_they_disagree():
    from vdepth.metrics import depth_metrics

    rng = np.random.default_rng(0)
    gt = rng.uniform(5, 40, size=(20, 30))
    near, far = gt * rng.uniform(0.6, 0.9, gt.shape), gt * rng.uniform(1.1, 1.5, gt.shape)  # errors of opposite sign
    def abs_rel(pred):
        return depth_metrics(gt, pred, crop=None)["abs_rel"]

    members = [abs_rel(p) for p in (near, far)]
    assert abs_rel(0.5 * (near + far)) < 0.5 * min(members)
    # both short everywhere: the mean's error is the mean of the errors, no gain beyond it
    assert abs_rel(0.5 * (near + 0.95 * near)) == pytest.approx(0.5 * (abs_rel(near) + abs_rel(0.95 * near)), rel=1e-9)


class _ConstPose(torch.nn.Module):
    def __init__(self, value: float, masks: bool = True):
        super().__init__()
        self.value, self.masks = value, masks

    def forward(self, tgt, srcs):
        from vdepth.nets import PoseMaskOutput

        b, n = tgt.shape[0], srcs.shape[1]
        pose = torch.full((b, n, 6), self.value)
        masks = [torch.full((b, n, 4 // 2 ** i, 6 // 2 ** i), self.value) for i in range(2)] if self.masks else None
        return PoseMaskOutput(pose, masks)


def test_pose_ensemble_means_poses_and_masks():
    tgt, srcs = torch.zeros(1, 3, 4, 6), torch.zeros(1, 2, 3, 4, 6)
    out = PoseEnsemble([_ConstPose(0.1), _ConstPose(0.3)])(tgt, srcs)
    assert torch.allclose(out.pose, torch.full((1, 2, 6), 0.2)) and len(out.masks) == 2
    assert all(torch.allclose(m, torch.full_like(m, 0.2)) for m in out.masks)
    assert PoseEnsemble([_ConstPose(0.1), _ConstPose(0.3, masks=False)])(tgt, srcs).masks is None


# ------------------------------------------------------------------------------ checkpoints and the CLI

@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = make_tiny_kitti(tmp_path_factory.mktemp("kitti") / "raw", drives=("0001", "0009"), n_frames=8,
                           height=48, width=128)
    add_velodyne(root / DATE / D09, range(8), seed=1)
    return root


def _save(tmp, root, seed: int, height: int = 32, width: int = 96):
    cfg = train.load_config(None, [f"data.root={root}", f"data.height={height}", f"data.width={width}",
                                   "model.base_channels=4", "model.n_levels=4", f"runtime.out_dir={tmp}/run{seed}"])
    torch.manual_seed(seed)
    net, pose = train.build_models(cfg)
    for p in net.parameters():
        p.data.add_(0.05 * torch.randn_like(p))
    path = tmp / f"m{seed}.pt"
    torch.save({"config": dataclasses.asdict(cfg), "depth_net": net.state_dict(), "pose_net": pose.state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def checkpoints(tree, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("members")
    return [_save(tmp, tree, 1), _save(tmp, tree, 2)], tmp


def test_loading_several_checkpoints_gives_their_ensemble(checkpoints, tree):
    (a, b), tmp = checkpoints
    ens, cfg = load_depth_net([a, b])
    assert isinstance(ens, DepthEnsemble) and cfg.data.height == 32
    img = torch.rand(1, 3, 32, 96)
    with torch.no_grad():
        da, db = load_depth_net(a)[0](img).disp_left[0], load_depth_net(b)[0](img).disp_left[0]
        assert torch.allclose(ens(img).disp_left[0], harmonic_mean([da, db]))
    assert isinstance(load_pose_net([a, b]), PoseEnsemble) and load_pose_net(a) is not None
    assert checkpoint_label([a, b]) == [str(a), str(b)] and checkpoint_label(a) == str(a)
    other = _save(tmp, tree, 3, height=48, width=128)
    with pytest.raises(CheckpointError, match="share one input size") as e:
        load_depth_net([a, other])
    assert str(a) in str(e.value) and str(other) in str(e.value) and "48x128" in str(e.value)
    with pytest.raises(CheckpointError, match="no checkpoint named"):
        load_depth_net([])


def test_evaluate_cli_scores_the_ensemble_of_its_checkpoints(checkpoints, tree, tmp_path, capsys):
    (a, b), _ = checkpoints
    out = tmp_path / "ens.json"
    assert cli.main(["evaluate", "--checkpoint", str(a), str(b), "--data", str(tree), "--drives", D09,
                     "--out", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert saved["settings"]["checkpoint"] == [str(a), str(b)]
    direct = evaluate_drives(load_depth_net([a, b])[0], tree, drives=[D09], height=32, width=96)
    single = evaluate_drives(load_depth_net(a)[0], tree, drives=[D09], height=32, width=96)
    assert saved["mean"]["metric"]["abs_rel"] == pytest.approx(direct["mean"]["metric"]["abs_rel"], rel=1e-6)
    assert saved["mean"]["metric"]["abs_rel"] != pytest.approx(single["mean"]["metric"]["abs_rel"], rel=1e-3)
    assert cli.main(["evaluate", "--checkpoint", str(a), str(tmp_path / "missing.pt"), "--data", str(tree)]) == 2
    assert "missing.pt" in capsys.readouterr().err


# ------------------------------------------------------------------------------ members side by side

def test_member_configs_split_seeds_folders_and_threads():
    cfg = train.load_config(None, ["runtime.members=3", "runtime.num_threads=4", "runtime.seed=5",
                                   "runtime.out_dir=runs/x/train"])
    cfgs = member_configs(cfg)
    assert [c.runtime.seed for c in cfgs] == [5, 6, 7]
    assert [c.runtime.out_dir for c in cfgs] == ["runs/x/train", "runs/x/train_member1", "runs/x/train_member2"]
    assert [c.runtime.num_threads for c in cfgs] == [1, 1, 1] and {c.runtime.members for c in cfgs} == {1}
    assert [c.runtime.progress for c in cfgs] == [True, False, False]
    one = train.load_config(None, ["runtime.num_threads=2", "runtime.out_dir=r"])
    assert member_configs(one) == [one]
    with pytest.raises(ValueError, match="runtime.members: expected an integer >= 1"):
        train.load_config(None, ["runtime.members=0"])


def test_members_train_side_by_side_and_a_rerun_skips_them(tree, tmp_path):
    cfg = train.load_config(None, [f"data.root={tree}", "data.height=32", "data.width=96", "model.base_channels=4",
                                   "model.n_levels=4", "optim.max_steps=2", "optim.batch_size=2", "optim.epochs=1",
                                   "runtime.members=2", "runtime.num_threads=2", "runtime.progress=false",
                                   "runtime.val_at_start=false", "runtime.val_every_epochs=0", "data.augment=false",
                                   f"runtime.out_dir={tmp_path}/train"])
    recs = train_members(cfg)
    assert [r["step"] for r in recs] == [2, 2] and not any(r["skipped"] for r in recs)
    assert [r["checkpoints"]["last"] for r in recs] == [f"{tmp_path}/train/last.pt", f"{tmp_path}/train_member1/last.pt"]
    assert all(r["peak_rss_mb"] > 50 for r in recs)  # each member's own process
    a, b = (load_depth_net(r["checkpoints"]["last"])[0] for r in recs)
    assert not torch.equal(next(a.parameters()), next(b.parameters()))  # seeds 0 and 1: two networks
    again = train_members(cfg)
    assert all(r["skipped"] for r in again) and [r["step"] for r in again] == [2, 2]


def test_sigterm_stops_every_member_and_a_rerun_resumes_them(tree, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    sets = [f"data.root={tree}", "data.height=32", "data.width=96", "model.base_channels=4", "model.n_levels=4",
            "optim.batch_size=2", "optim.epochs=1000", "optim.max_steps=60", "optim.time_budget_s=300", "runtime.members=2",
            "runtime.num_threads=2", "runtime.progress=false", "runtime.val_at_start=false",
            "runtime.val_every_epochs=0", "runtime.log_every=1", "data.augment=false", f"runtime.out_dir={tmp_path}/train"]
    script = ("import sys\nfrom vdepth import train\nfrom vdepth.members import train_members\nfrom vdepth.runs import Interrupted\n"
              f"cfg = train.load_config(None, {sets!r})\n"
              "try:\n    train_members(cfg)\nexcept Interrupted as e:\n    print('INTERRUPTED', e); sys.exit(3)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    logs = [tmp_path / "train" / "train_log.jsonl", tmp_path / "train_member1" / "train_log.jsonl"]
    deadline = time.time() + 90
    while time.time() < deadline and not all(p.is_file() and p.read_text().count("\n") >= 2 for p in logs):
        time.sleep(0.5)
    assert all(p.is_file() for p in logs), "the members did not start training"
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 3 and "INTERRUPTED" in text and "every member saved its last.pt" in text, text
    from vdepth.checkpoint import load_checkpoint

    steps = [int(load_checkpoint(tmp_path / d / "last.pt")["step"]) for d in ("train", "train_member1")]
    assert min(steps) >= 1
    assert max(steps) < 60  # stopped by the signal, not by the step cap
    recs = train_members(train.load_config(None, sets))  # the same command again: each member resumes
    assert [r["resumed_from_step"] for r in recs] == steps and [r["step"] for r in recs] == [60, 60]


def test_an_ensemble_is_evaluated_only_and_never_puts_its_members_in_training_mode():
    from vdepth.inference import predict_disparity

    a, b = _net(1), _net(2)
    ens = DepthEnsemble([a, b])
    assert not ens.training and not a.training and not b.training
    predict_disparity(ens, torch.rand(1, 3, 32, 64))  # saves and restores the wrapper's flag
    assert not a.training and not b.training
    with pytest.raises(RuntimeError, match="evaluated as one, not trained"):
        ens.train()
    with pytest.raises(RuntimeError, match="not trained"):
        PoseEnsemble([_ConstPose(0.1), _ConstPose(0.2)]).train(True)


def test_a_five_frame_pose_ensemble_runs_on_five_frame_snippets():
    """The ensemble carries its members' n_src, so a trajectory of 5 frames goes to the 5-frame networks at
    once (not as the triples of a 3-frame network, which a 5-frame one refuses); mixed members are refused."""
    from vdepth.inference import predict_snippet_trajectory
    from vdepth.nets import PoseMaskNet

    torch.manual_seed(0)
    members = [PoseMaskNet(n_frames=5, init_std=0.01).eval(), PoseMaskNet(n_frames=5, init_std=0.01).eval()]
    ensemble = PoseEnsemble(members)
    assert ensemble.n_src == 4
    frames = torch.rand(5, 3, 32, 64)
    with torch.no_grad():
        T = predict_snippet_trajectory(ensemble, frames)
    assert T.shape == (5, 4, 4) and torch.allclose(T[0], torch.eye(4, dtype=T.dtype))
    assert PoseEnsemble([PoseMaskNet(n_frames=3), PoseMaskNet(n_frames=3)]).n_src == 2
    with pytest.raises(ValueError, match="different numbers of source frames"):
        PoseEnsemble([PoseMaskNet(n_frames=3), PoseMaskNet(n_frames=5)])
