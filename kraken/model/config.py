"""Frozen configuration of the Kraken model and its loss, with the named presets."""

from __future__ import annotations

import dataclasses
import math

from kraken.metrics.config import SPEED_LOWER_BOUND, SPEED_SCALE_LOWER, SPEED_SCALE_UPPER, SPEED_UPPER_BOUND
from kraken.scene.timeline import FUTURE_STEPS

__all__ = [
    "AGENT_SETS",
    "ENCODED_AGENT_SETS",
    "COVARIANCE_MODES",
    "CovarianceConfig",
    "LossConfig",
    "ModelConfig",
    "TINY",
    "SMALL",
    "PAPER",
    "PRESETS",
]

# Which agents are decoded and scored (see `kraken.model.kraken.select_agents`):
#   "predict":  is_predict, WOMD's tracks_to_predict, which WOMD selects for "interesting
#               behaviour": the paper's "interesting" objects, and the challenge's targets.
#   "interest": is_interest, WOMD's objects_of_interest (the interacting pair).
#   "all":      every real agent (agent_mask).
AGENT_SETS = ("predict", "interest", "all")

# Which agents are cropped, patch-encoded and attended by the Actor Transformer
# (`kraken.model.inputs.encoded_agents`):
#   "interesting": tracks_to_predict + objects_of_interest + the SDC, the paper's "we use
#                  information on all actors in the scene [through the raster], but evaluate
#                  embeddings only for the selected interesting objects". At most ~10 a WOMD scene.
#   "all":         every real agent (WOMD scenes hold up to 128 valid at the current step).
# Each encoded agent costs one patch crop + Inception-ResNet pass (~0.46 GFLOP at the paper's
# sizes: a 64-agent scene ~77 GFLOP against ~51 GFLOP with 8) plus attention quadratic in the
# count; the other agents still reach the model through the raster's occupancy and velocity channels.
ENCODED_AGENT_SETS = ("interesting", "all")

# The paper's four covariance strategies ("Increasing diversity of predictions", Table of
# ablations): "waymo" = fixed and tuned to the Waymo hit windows (the paper's baseline),
# "constant" = fixed per type ("Constant Cov"), "trainable" = predicted ("Trainable Cov"),
# "trainable_min" = predicted with a floor on the standard deviation ("Tr. Cov w Min").
COVARIANCE_MODES = ("waymo", "constant", "trainable", "trainable_min")


def _positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} should be a finite number > 0, got {value!r}")


def _positive_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} should be an int > 0, got {value!r}")


def _triple(name: str, value: tuple[float, float, float]) -> None:
    if not isinstance(value, tuple) or len(value) != 3:
        raise ValueError(f"{name} should be a 3-tuple (vehicle, pedestrian, cyclist), got {value!r}")
    for v in value:
        _positive(name, v)


@dataclasses.dataclass(frozen=True)
class CovarianceConfig:
    """How the inverse covariance Sigma of each step's distribution is chosen.

    Per-type tuples are (vehicle, pedestrian, cyclist); type "other" (and unset) uses the
    vehicle entry, as it uses the vehicle decoder.

    Attributes:
      mode: one of COVARIANCE_MODES.
      sigma: "waymo" mode: the per-type overall scale: the standard deviation is sigma times
        the Waymo miss threshold at that time, times the metric's speed scale. The paper's
        sigma scales the inverse covariance Sigma instead ("the overall proportionality
        coefficient sigma scaling the matrix Sigma"); the two are the same one-parameter
        family (Sigma scaled by s is the standard deviation scaled by s^(-1/2)), so the tuned
        optimum is the same model. We scale the standard deviation because it is then in
        units of the hit window (sigma = 1: one standard deviation is the miss threshold),
        which makes a value readable and a sweep grid even. Tune it per type on validation
        mAP (`kraken sweep-sigma`, the paper's sigma figure); the defaults are starting points.
      lateral_slope, lateral_intercept: "waymo" mode: the lateral miss threshold as a line in
        time (s), lat(t) = slope * t + intercept. The challenge's windows (1.0, 1.8, 3.0 m at
        3, 5, 8 s) lie exactly on 0.4 t - 0.2.
      longitudinal_ratio: "waymo" mode: longitudinal / lateral threshold (2.0 in the challenge).
      min_threshold: "waymo" mode: floor (m) on lat(t), where the line goes to or below 0
        (t <= 0.5 s) and the distribution would collapse.
      speed_lower, speed_upper, scale_lower, scale_upper: the metric's speed scaling from the
        initial speed (docs/METRICS.md): scale_lower below speed_lower m/s,
        scale_upper above speed_upper, linear between.
      constant_std: "constant" mode: per-type isotropic standard deviation (m), time- and
        speed-independent (the paper's "Constant Cov", also tuned per type).
      min_std: "trainable_min" mode: floor (m) on the standard deviation along any axis
        (the paper's 3 cm).
    """

    mode: str = "waymo"
    sigma: tuple[float, float, float] = (0.5, 0.5, 0.5)
    lateral_slope: float = 0.4
    lateral_intercept: float = -0.2
    longitudinal_ratio: float = 2.0
    min_threshold: float = 0.1
    speed_lower: float = SPEED_LOWER_BOUND
    speed_upper: float = SPEED_UPPER_BOUND
    scale_lower: float = SPEED_SCALE_LOWER
    scale_upper: float = SPEED_SCALE_UPPER
    constant_std: tuple[float, float, float] = (1.0, 0.5, 0.7)
    min_std: float = 0.03

    def __post_init__(self):
        if self.mode not in COVARIANCE_MODES:
            raise ValueError(f"mode should be one of {COVARIANCE_MODES}, got {self.mode!r}")
        _triple("sigma", self.sigma)
        _triple("constant_std", self.constant_std)
        for name in (
            "lateral_slope",
            "longitudinal_ratio",
            "min_threshold",
            "scale_lower",
            "scale_upper",
            "min_std",
            "speed_upper",
        ):
            _positive(name, getattr(self, name))
        if not math.isfinite(self.lateral_intercept):
            raise ValueError(f"lateral_intercept should be finite, got {self.lateral_intercept!r}")
        if not 0 <= self.speed_lower < self.speed_upper:
            raise ValueError(
                f"speed_lower and speed_upper should satisfy 0 <= lower < upper, got "
                f"{self.speed_lower!r} and {self.speed_upper!r}"
            )

    @property
    def predicted(self) -> bool:
        """Whether the decoders predict (a, b, c)."""
        return self.mode in ("trainable", "trainable_min")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """The mixture negative log-likelihood (paper, "Loss function and optimization").

    Attributes:
      power: the displacement power r of exp(-[X^T Sigma X]^(r/2) / 2); the paper uses 1.5
        (higher is better but unstable above 1.5).
      agents: which agents the loss averages over, one of AGENT_SETS. The paper found the
        "interesting" subset ("predict") much better than all agents.
      covariance: how Sigma is chosen.
      eps: added to X^T Sigma X before the power, so the gradient of u^(r/2) stays finite at
        u = 0 (it is infinite there for r < 2).
      hit_weight: with ModelConfig.hit_scores, the weight of the hit-score cross-entropy added
        to the NLL (`kraken.model.loss.hit_score_loss`).
      hit_target: what the hit scores learn: "each_step" (the first hit at 3, 5 and 8 s
        separately, the three targets averaged) or "every_step" (the first mode that hits at all
        three: one confidence serves every horizon of the metric).
    """

    power: float = 1.5
    agents: str = "predict"
    covariance: CovarianceConfig = CovarianceConfig()
    eps: float = 1e-6
    hit_weight: float = 1.0
    hit_target: str = "each_step"

    def __post_init__(self):
        _positive("power", self.power)
        if self.agents not in AGENT_SETS:
            raise ValueError(f"agents should be one of {AGENT_SETS}, got {self.agents!r}")
        if not isinstance(self.covariance, CovarianceConfig):
            raise ValueError(f"covariance should be a CovarianceConfig, got {type(self.covariance).__name__}")
        if not (0 <= self.eps < 1e-2):
            raise ValueError(f"eps should be in [0, 0.01), got {self.eps!r}")
        if (
            isinstance(self.hit_weight, bool)
            or not isinstance(self.hit_weight, (int, float))
            or not (0 <= self.hit_weight < math.inf)
        ):
            raise ValueError(f"hit_weight should be a finite number >= 0, got {self.hit_weight!r}")
        if self.hit_target not in ("each_step", "every_step"):
            raise ValueError(f"hit_target should be 'each_step' or 'every_step', got {self.hit_target!r}")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """One Kraken architecture; every ablation of the paper is a switch here.

    The raster's geometry (size, metres per pixel) is not a field: it is the data's, read from
    each Batch (Batch.geometry, from the samples' meta), so a model cannot be configured for a
    raster other than the one it is fed. A trained model records the geometry it saw in its
    checkpoint and refuses data of another (kraken.train).

    Attributes:
      unet_channels: channels of the UNet levels, finest first (one 2x down-sampling per
        extra level).
      unet_out_channels: channels of the UNet's output feature map (what patches are cut from).
      patch_size: side of each agent's patch in pixels.
      patch_resolution: metres per patch pixel.
      patch_forward_m: how far ahead of the agent (along its heading) the patch centre lies,
        so the patch sees more of the road ahead than behind.
      position_channels: concatenate the patch pixels' scene-frame (x, y) / position_scale_m
        to the patch (the paper's "global position" channels).
      position_scale_m: the scale of those channels.
      encoder_channels: channels of the Inception-ResNet stages (each stage starts with a 2x
        reduction).
      encoder_blocks: Inception-ResNet blocks per stage.
      raster_embed_dim: size of the patch part of the actor embedding.
      lstm_hidden: size of the history part of the actor embedding (LSTM hidden size).
      lstm_layers: LSTM layers.
      agent_attributes: append type one-hot, length, width and speed to the actor embedding
        (an extra: the paper gets the type only from the raster; off in PAPER).
      encode_agents: which agents are encoded and attended, one of ENCODED_AGENT_SETS
        ("interesting" in the paper; see ENCODED_AGENT_SETS for what each costs).
      d_model: attention dimension of both transformers (the paper's 256).
      actor_layers, actor_heads: the Actor Transformer.
      use_actor_transformer: False replaces it by a dense layer (no social interaction).
      num_modes: mixture components (6).
      mode_embed_dim: size of the learned mode embeddings concatenated to the actor embedding.
      use_mode_transformer: False replaces the Mode Transformer by a dense layer (the paper's
        "No MT" ablation).
      mode_layers, mode_heads: the Mode Transformer.
      ff_mult: transformer feed-forward width / d_model.
      dropout: transformer dropout.
      future_steps: predicted steps (80 at 10 Hz).
      decoder_hidden: hidden widths of each trajectory decoder MLP.
      per_type_decoders: three decoders (vehicle, pedestrian, cyclist; "other" uses the
        vehicle one); False: one shared decoder.
      decode_agents: which agents get decoded, one of AGENT_SETS; they must be encoded
        ("all" needs encode_agents = "all").
      output_scale_m: decoder position outputs are multiplied by this, so the last layer
        works at unit scale for displacements of tens of metres.
      cv_anchor: decoder positions are offsets from the agent's constant-velocity
        extrapolation (current velocity x time, agent frame) instead of from its current
        position (an extra, not in the paper; off in PAPER). The decoders then learn the
        deviation from constant velocity, which a small network trained briefly does not
        otherwise reproduce to the centimetre (docs/MODEL.md).
      anchor_speeds: with cv_anchor, mode k's anchor is the constant-velocity extrapolation
        at anchor_speeds[k] times the current speed (one factor per mode); () anchors every
        mode at 1.0. The constant-velocity baseline's factors (1.0, 0.8, 1.2, 0.6, 1.4, 0.0)
        give an untrained model the baseline's six modes, a standing one among them.
      zero_init_decoders: the decoders' output layers start at zero, so an untrained model
        predicts its anchors (with cv_anchor) with uniform mode probabilities.
      cv_mode: with cv_anchor, mode 0 is the constant-velocity extrapolation itself (its
        decoder offset is dropped) and is not a component of the NLL's mixture (its
        probability is 0): the NLL trains modes 1..K-1 to cover what constant velocity misses,
        and only the hit scores (hit_scores) rank mode 0 against them. A standing or steadily
        moving agent then always has one mode on its constant-velocity path, which the small
        network otherwise bends by the turns it learned from moving agents (docs/MODEL.md).
      hit_scores: each decoder also scores its modes by the probability that the mode is the
        agent's first hit under the challenge's miss rule (the lowest-index mode inside the
        speed-scaled hit window at 3, 5 and 8 s), as a stick-breaking distribution over the K
        modes and "none" (`kraken.model.kraken.first_hit_log_probs`), trained by cross-entropy
        beside the NLL (`LossConfig.hit_weight`); predictions carry these scores instead of the
        mixture weights (an extra, not in the paper; docs/MODEL.md). mAP ranks modes across
        agents by exactly this: whether the top-scored mode hits.
      loss: the loss (with the covariance mode, which decides whether (a, b, c) are predicted).
    """

    unet_channels: tuple[int, ...] = (32, 64, 128, 256)
    unet_out_channels: int = 64
    patch_size: int = 64
    patch_resolution: float = 0.75
    patch_forward_m: float = 16.0
    position_channels: bool = True
    position_scale_m: float = 100.0
    encoder_channels: tuple[int, ...] = (64, 128, 256)
    encoder_blocks: tuple[int, ...] = (2, 2, 2)
    raster_embed_dim: int = 256
    lstm_hidden: int = 128
    lstm_layers: int = 1
    agent_attributes: bool = False
    encode_agents: str = "interesting"
    d_model: int = 256
    actor_layers: int = 2
    actor_heads: int = 8
    use_actor_transformer: bool = True
    num_modes: int = 6
    mode_embed_dim: int = 64
    use_mode_transformer: bool = True
    mode_layers: int = 2
    mode_heads: int = 8
    ff_mult: int = 4
    dropout: float = 0.0
    future_steps: int = FUTURE_STEPS
    decoder_hidden: tuple[int, ...] = (512, 512)
    per_type_decoders: bool = True
    decode_agents: str = "predict"
    output_scale_m: float = 10.0
    cv_anchor: bool = False
    anchor_speeds: tuple[float, ...] = ()
    zero_init_decoders: bool = False
    cv_mode: bool = False
    hit_scores: bool = False
    loss: LossConfig = LossConfig()

    def __post_init__(self):
        for name in (
            "unet_out_channels",
            "patch_size",
            "raster_embed_dim",
            "lstm_hidden",
            "lstm_layers",
            "d_model",
            "actor_layers",
            "actor_heads",
            "num_modes",
            "mode_embed_dim",
            "mode_layers",
            "mode_heads",
            "ff_mult",
            "future_steps",
        ):
            _positive_int(name, getattr(self, name))
        for name in ("patch_resolution", "position_scale_m", "output_scale_m"):
            _positive(name, getattr(self, name))
        if not math.isfinite(self.patch_forward_m):
            raise ValueError(f"patch_forward_m should be finite, got {self.patch_forward_m!r}")
        for name in ("unet_channels", "encoder_channels", "encoder_blocks", "decoder_hidden"):
            value = getattr(self, name)
            if (
                not isinstance(value, tuple)
                or not value
                or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0 for v in value)
            ):
                raise ValueError(f"{name} should be a non-empty tuple of ints > 0, got {value!r}")
        if len(self.encoder_blocks) != len(self.encoder_channels):
            raise ValueError(
                f"encoder_blocks should have one entry per encoder stage ({len(self.encoder_channels)}), "
                f"got {self.encoder_blocks!r}"
            )
        for d, h, what in (
            (self.d_model, self.actor_heads, "actor_heads"),
            (self.d_model, self.mode_heads, "mode_heads"),
        ):
            if d % h:
                raise ValueError(f"d_model ({d}) should be divisible by {what}, got {h!r}")
        if not isinstance(self.anchor_speeds, tuple) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in self.anchor_speeds
        ):
            raise ValueError(f"anchor_speeds should be a tuple of finite numbers, got {self.anchor_speeds!r}")
        if self.anchor_speeds and (len(self.anchor_speeds) != self.num_modes or not self.cv_anchor):
            raise ValueError(
                f"anchor_speeds should hold one factor per mode ({self.num_modes}) and needs cv_anchor, "
                f"got {self.anchor_speeds!r} with cv_anchor={self.cv_anchor}"
            )
        if self.cv_mode and not self.cv_anchor:
            raise ValueError("cv_mode needs cv_anchor (mode 0 is the constant-velocity anchor with no offset)")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout should be in [0, 1), got {self.dropout!r}")
        if self.decode_agents not in AGENT_SETS:
            raise ValueError(f"decode_agents should be one of {AGENT_SETS}, got {self.decode_agents!r}")
        if self.encode_agents not in ENCODED_AGENT_SETS:
            raise ValueError(f"encode_agents should be one of {ENCODED_AGENT_SETS}, got {self.encode_agents!r}")
        if self.decode_agents == "all" and self.encode_agents != "all":
            raise ValueError(
                f"encode_agents should be 'all' when decode_agents is 'all' (only encoded agents can be "
                f"decoded), got {self.encode_agents!r}"
            )
        if not isinstance(self.loss, LossConfig):
            raise ValueError(f"loss should be a LossConfig, got {type(self.loss).__name__}")
        # The loss can only score agents that were decoded.
        if self.decode_agents != "all" and self.loss.agents != self.decode_agents:
            raise ValueError(
                f"loss.agents should equal decode_agents ({self.decode_agents!r}) unless decode_agents is "
                f"'all', got {self.loss.agents!r}"
            )

    @property
    def params_per_step(self) -> int:
        """Decoder outputs per mode and step: (x, y) and, when predicted, (a, b, c)."""
        return 5 if self.loss.covariance.predicted else 2

    def check_raster_size(self, size: int) -> None:
        """Checks that the UNet can take a raster of `size` px (after any pooling).

        Raises:
          ValueError: naming the size, the UNet levels and the smallest size they take.
        """
        smallest = 2 ** (len(self.unet_channels) - 1)
        if size < smallest:
            raise ValueError(
                f"the raster the UNet sees should be at least 2**(levels - 1) = {smallest} px for "
                f"unet_channels {self.unet_channels!r}, got {size} px"
            )

    @property
    def patch_channels(self) -> int:
        """Channels of the patch fed to the Inception-ResNet encoder."""
        return self.unet_out_channels + (2 if self.position_channels else 0)

    def replace(self, **changes) -> ModelConfig:
        """A copy with `changes` applied (and checked again)."""
        return dataclasses.replace(self, **changes)


# Tests: a few channels; seconds on two CPU cores on the tests' 64 px rasters.
TINY = ModelConfig(
    unet_channels=(8, 16),
    unet_out_channels=8,
    patch_size=16,
    patch_resolution=1.5,
    patch_forward_m=6.0,
    encoder_channels=(16, 32),
    encoder_blocks=(1, 1),
    raster_embed_dim=32,
    lstm_hidden=16,
    d_model=32,
    actor_layers=1,
    actor_heads=4,
    mode_embed_dim=8,
    mode_layers=1,
    mode_heads=4,
    ff_mult=2,
    decoder_hidden=(64,),
)

# Development runs: narrow layers (for the pipeline's full 400 px raster).
SMALL = ModelConfig(
    unet_channels=(16, 32, 64, 128),
    unet_out_channels=32,
    patch_size=32,
    patch_resolution=1.5,
    patch_forward_m=16.0,
    encoder_channels=(32, 64, 128),
    encoder_blocks=(1, 1, 1),
    raster_embed_dim=128,
    lstm_hidden=64,
    d_model=128,
    actor_layers=2,
    actor_heads=4,
    mode_embed_dim=32,
    mode_layers=2,
    mode_heads=4,
    decoder_hidden=(256,),
)

# The paper's model: its sizes where it gives them (attention dimension 256, six modes, 80 steps;
# its 400 px at 0.75 m raster is the featurizer's default, configs/featurize/default.toml), its
# inputs only (raster, local-frame history, global position channels; no agent attributes), its interesting objects encoded, per-type decoders, r = 1.5, the loss on
# the interesting objects, Waymo-window covariance. Widths it does not give are our choices.
# Every extra (agent_attributes, encode_agents = "all", cv_anchor) is a switch, off here.
PAPER = ModelConfig()

PRESETS: dict[str, ModelConfig] = {"tiny": TINY, "small": SMALL, "paper": PAPER}
