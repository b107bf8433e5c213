"""The networks a config describes (sec. III-C): :class:`~vdepth.nets.DepthNet` and, when the
temporal term is on, :class:`~vdepth.nets.PoseMaskNet`, built from ``[model]`` (and the
``[loss]`` switches that decide whether the pose and mask heads exist)."""
from __future__ import annotations

from .config import Config, ConfigError
from .nets import DepthNet, PoseMaskNet

__all__ = ["ARCHITECTURE_FIELDS", "build_depth_net", "build_models"]

# what the weights mean: the layers (base_channels, n_levels, residual, coord_channel, encoder, decoder_activation,
# padding) and the output's scale (max_disp)
ARCHITECTURE_FIELDS = ("base_channels", "n_levels", "residual", "coord_channel", "max_disp", "encoder",
                       "decoder_activation", "padding")


def build_depth_net(cfg: Config) -> DepthNet:
    """The depth network of ``cfg.model`` (random init)."""
    m = cfg.model
    residual = {"none": False, "full": True, "detach": "detach"}.get(m.residual)
    if residual is None:
        raise ConfigError(f"model.residual: expected 'none', 'full' or 'detach', got {m.residual!r}")
    return DepthNet(max_disp=m.max_disp, init_disp=m.init_disp, base_channels=m.base_channels, n_levels=m.n_levels,
                    residual=residual, coord_channel=m.coord_channel, encoder=m.encoder,
                    imagenet_input=bool(m.encoder_weights), decoder_activation=m.decoder_activation,
                    input_norm=m.input_norm, norm=m.norm, padding=m.padding)


def build_models(cfg: Config) -> tuple[DepthNet, PoseMaskNet | None]:
    """The depth network and (when the temporal term is on) the pose + mask network of ``cfg.model``."""
    m = cfg.model
    depth_net = build_depth_net(cfg)
    pose_net = None
    if cfg.loss.use_temporal:
        pose_net = PoseMaskNet(n_frames=cfg.data.snippet_length, with_mask=m.with_mask and cfg.loss.use_mask,
                               pose_scale=m.pose_scale, translation_scale=m.translation_scale or None, norm=m.norm)
    return depth_net, pose_net
