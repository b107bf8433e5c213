"""Several depth networks as one (beyond the paper): their metric depths averaged.

Networks trained alike with different seeds agree on the road they trained on and disagree on
another day's drive: there the seed alone moves the error more than any setting does. Averaging
their depths lowers that variance, and since Abs Rel, Sq Rel and RMSE are convex in the predicted
depth, the average scores at most the mean of its members on every frame (Jensen; the 80 m cap of
the evaluation aside). With the disparity ``d`` a fraction of the width and ``z = f b / (d W)``
(eq. 1), one camera's depths average exactly when the disparities are combined by their harmonic
mean, so :class:`DepthEnsemble` returns the harmonic mean at every scale, for both disparities (at the
network's resolution; evaluation then resizes that disparity to the ground truth's as for one network),
and anything that runs a :class:`vdepth.nets.DepthNet` (flip post-processing, ``vdepth evaluate``,
``vdepth predict``) runs the ensemble unchanged. :class:`PoseEnsemble` does the same for the pose
networks (sec. III-C): the mean of the members' 6-DoF vectors (translations in metres, small rotation
angles) and of their explainability masks.

``vdepth demo`` trains ``runtime.members`` networks side by side (:func:`vdepth.runs.train_members`);
:func:`vdepth.checkpoint.load_depth_net` and :func:`vdepth.checkpoint.load_pose_net` given several
checkpoints return the ensembles; ``vdepth evaluate --checkpoint A.pt B.pt`` scores one.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .nets import DepthOutput, PoseMaskOutput

__all__ = ["DepthEnsemble", "PoseEnsemble", "harmonic_mean"]


def harmonic_mean(disparities: Sequence[torch.Tensor], min_disp: float = 1e-12) -> torch.Tensor:
    """``n / sum(1 / d_i)`` of same-shape disparities: the disparity whose depth is the mean depth
    (eq. 1, one camera). ``min_disp`` guards a zero disparity (infinite depth)."""
    if not disparities:
        raise ValueError("harmonic_mean: no disparities")
    inv_sum = sum(1.0 / d.clamp_min(min_disp) for d in disparities)
    return len(disparities) / inv_sum


class _Ensemble(nn.Module):
    """Members held as one module, in evaluation mode only: training mode is refused, so that restoring
    a wrapper's flag (as ``predict_disparity`` does) cannot put the members in training mode."""

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"{type(self).__name__}: expected at least 2 members, got {len(members)}")
        self.members = nn.ModuleList(members)
        self.eval()  # evaluated as one, never trained: its members are put in evaluation mode too

    def train(self, mode: bool = True):
        if mode:
            raise RuntimeError(f"{type(self).__name__}: an ensemble is evaluated as one, not trained; train its members")
        return super().train(False)


class DepthEnsemble(_Ensemble):
    """Depth networks whose depths are averaged (module docstring). Same call and output as
    :class:`vdepth.nets.DepthNet`: ``DepthOutput`` with, at each scale, the harmonic mean of the
    members' disparities. Members must give the same scales for the same input."""

    def forward(self, img: torch.Tensor) -> DepthOutput:
        outs = [m(img) for m in self.members]
        n_scales = {len(o.disp_left) for o in outs}
        if len(n_scales) != 1:
            raise ValueError(f"DepthEnsemble: members give different numbers of scales {sorted(n_scales)}")
        left = [harmonic_mean([o.disp_left[i] for o in outs]) for i in range(len(outs[0].disp_left))]
        right = [harmonic_mean([o.disp_right[i] for o in outs]) for i in range(len(outs[0].disp_right))]
        return DepthOutput(left, right)


class PoseEnsemble(_Ensemble):
    """Pose networks as one: the mean of the members' pose vectors ``B x (N-1) x 6`` and, when every
    member predicts them, of their masks at each scale. Same call and output as
    :class:`vdepth.nets.PoseMaskNet`, including ``n_src`` (the members must share it: a 5-frame ensemble
    is run on 5-frame snippets, not on the triples of a 3-frame one)."""

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__(members)
        n_src = {int(getattr(m, "n_src", 2)) for m in self.members}
        if len(n_src) != 1:
            raise ValueError(f"PoseEnsemble: members take different numbers of source frames {sorted(n_src)}")
        self.n_src = n_src.pop()

    def forward(self, tgt: torch.Tensor, srcs: torch.Tensor) -> PoseMaskOutput:
        outs = [m(tgt, srcs) for m in self.members]
        pose = torch.stack([o.pose for o in outs]).mean(dim=0)
        masks = None
        if all(o.masks is not None for o in outs):
            masks = [torch.stack(scale).mean(dim=0) for scale in zip(*(o.masks for o in outs))]
        return PoseMaskOutput(pose, masks)
