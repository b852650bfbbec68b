"""The Kraken model: UNet + rotated patches + Inception-ResNet, LSTM history, Actor Transformer,
mode embeddings + Mode Transformer, per-type trajectory decoders (paper, Fig. "Architecture").

    model = kraken_small()
    out = model(batch)                           # a kraken.data Batch, or any object with its fields
    out.modes_xy                                 # (B, A, 6, 80, 2) agent frame
    xy = out.to_global(batch.current, batch.origin)  # float64 (B, A, 6, 80, 2), global frame
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from kraken.model.blocks import InceptionResNet, UNet, mlp
from kraken.model.config import PAPER, SMALL, TINY, ModelConfig
from kraken.model.covariance import floor_std, type_slot
from kraken.model.crop import crop_patches, patch_scene_xy
from kraken.model.inputs import NUM_RASTER_FEATURES, batch_raster_features, encoded_agents, select_agents
from kraken.scene.codes import ObjectType
from kraken.scene.timeline import STEP_SECONDS

__all__ = [
    "KrakenOutput",
    "modes_to_scene",
    "modes_to_global",
    "constant_velocity_offsets",
    "HistoryEncoder",
    "TrajectoryDecoder",
    "first_hit_log_probs",
    "Kraken",
    "kraken_tiny",
    "kraken_small",
    "kraken_paper",
    "BUILDERS",
]

HISTORY_FEATURES = 7  # x/10, y/10, cos h, sin h, vx/10, vy/10, valid
ATTRIBUTE_FEATURES = 7  # type one-hot (vehicle, pedestrian, cyclist, other), length/5, width/5, speed/10


@dataclasses.dataclass
class KrakenOutput:
    """Per-agent mixtures of trajectories.

    Shapes: B scenes, A agent slots, K modes, T future steps. Agents not decoded (see
    `decoded`) hold zeros everywhere.

    Attributes:
      modes_xy: float (B, A, K, T, 2) mode means, agent frame (m).
      a, b, c: float (B, A, K, T) inverse-covariance parameters (`kraken.model.covariance`);
        zeros when the covariance is not predicted (the fixed modes need the ground truth and
        are built by the loss).
      logits: float (B, A, K) mode logits (p = softmax).
      decoded: bool (B, A) agents that were decoded.
      hit_logits: float (B, A, K) with `hit_scores` (else None): logit of P(mode k hits | no
        lower-index mode hits); see `first_hit_log_probs`.
    """

    modes_xy: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor
    logits: torch.Tensor
    decoded: torch.Tensor
    hit_logits: torch.Tensor | None = None

    def probabilities(self) -> torch.Tensor:
        """float (B, A, K) mode probabilities (the mixture weights)."""
        return torch.softmax(self.logits, dim=-1)

    def scores(self) -> torch.Tensor:
        """float (B, A, K) the confidence of each mode that predictions carry: the probability that
        it is the first hit where the model has a hit-score head, else the mixture weight."""
        if self.hit_logits is None:
            return self.probabilities()
        return first_hit_log_probs(self.hit_logits)[..., :-1].exp()

    def to_scene(self, current: torch.Tensor) -> torch.Tensor:
        """Mode means in the scene frame; see `modes_to_scene`."""
        return modes_to_scene(self.modes_xy, current)

    def to_global(self, current: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        """Mode means in the global frame; see `modes_to_global`."""
        return modes_to_global(self.modes_xy, current, origin)


def first_hit_log_probs(hit_logits: torch.Tensor) -> torch.Tensor:
    """log P(the first hit is mode k), k < K, and log P(no mode hits) (index K), by stick-breaking.

    With q_k = sigmoid(hit_logits[..., k]) = P(mode k hits | no lower-index mode hits),
    P(first = k) = q_k prod_{j<k} (1 - q_j) and P(none) = prod_j (1 - q_j). Near-duplicate modes
    have nearly equal logits; if they are sure hits the first takes the score and the others
    get (1 - q) of it, with no separation to learn.

    Args:
      hit_logits: float (..., K).

    Returns:
      float (..., K + 1).
    """
    miss = F.logsigmoid(-hit_logits)
    before = torch.cumsum(miss, dim=-1) - miss  # sum over j < k of log(1 - q_j)
    return torch.cat([F.logsigmoid(hit_logits) + before, miss.sum(-1, keepdim=True)], dim=-1)


def modes_to_scene(modes_xy: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """Agent-frame points to the scene frame.

    Args:
      modes_xy: float (B, A, ..., 2) agent frame.
      current: float (B, A, 8) scene-frame x, y, heading, ... of each agent.

    Returns:
      float (B, A, ..., 2) scene frame.
    """
    extra = modes_xy.dim() - 3
    shape = current.shape[:2] + (1,) * extra
    x0, y0, h = (current[..., i].reshape(shape).to(modes_xy.dtype) for i in range(3))
    c, s = torch.cos(h), torch.sin(h)
    x, y = modes_xy[..., 0], modes_xy[..., 1]
    return torch.stack([x0 + c * x - s * y, y0 + s * x + c * y], dim=-1)


def modes_to_global(modes_xy: torch.Tensor, current: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """Agent-frame points to the global frame, in float64 (global coordinates are large).

    Args:
      modes_xy: float (B, A, ..., 2) agent frame.
      current: float (B, A, 8) scene frame.
      origin: float64 (B, 2) each scene's origin in the global frame.

    Returns:
      float64 (B, A, ..., 2) global frame.
    """
    scene = modes_to_scene(modes_xy.double(), current.double())
    shape = (origin.shape[0],) + (1,) * (scene.dim() - 2) + (2,)
    return scene + torch.as_tensor(origin, dtype=torch.float64, device=scene.device).reshape(shape)


class HistoryEncoder(nn.Module):
    """LSTM over an agent's local-frame history, validity as an input feature."""

    def __init__(self, hidden: int, layers: int = 1):
        super().__init__()
        self.lstm = nn.LSTM(HISTORY_FEATURES, hidden, num_layers=layers, batch_first=True)

    def forward(self, history: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(N, H, 5) x, y, heading, vx, vy and (N, H) bool -> (N, hidden) last hidden state."""
        x, y, h, vx, vy = history.unbind(-1)
        feats = torch.stack([x / 10, y / 10, torch.cos(h), torch.sin(h), vx / 10, vy / 10], dim=-1)
        v = valid[..., None].to(feats.dtype)
        # Zero the invalid steps: they may hold anything, and the flag tells the LSTM they are gaps.
        feats = torch.cat([torch.where(valid[..., None], feats, 0.0), v], dim=-1)
        _, (h_n, _) = self.lstm(feats)
        return h_n[-1]


class TrajectoryDecoder(nn.Module):
    """Dense decoder of one mode embedding: T x params_per_step trajectory parameters + a logit
    (+ a hit-score logit with `hit_scores`)."""

    def __init__(
        self, d_model: int, hidden: tuple[int, ...], future_steps: int, params_per_step: int, hit_scores: bool = False
    ):
        super().__init__()
        self.future_steps, self.params_per_step = future_steps, params_per_step
        self.logits = 2 if hit_scores else 1
        self.net = mlp(d_model, hidden, future_steps * params_per_step + self.logits)

    def forward(self, modes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, K, d) -> ((N, K, T, params_per_step), (N, K, logits)): the mixture logit, then the
        hit logit (`first_hit_log_probs`)."""
        out = self.net(modes)
        traj = out[..., : -self.logits].unflatten(-1, (self.future_steps, self.params_per_step))
        return traj, out[..., -self.logits :]


def _transformer(d_model: int, heads: int, layers: int, ff_mult: int, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        d_model, heads, d_model * ff_mult, dropout, activation="relu", batch_first=True, norm_first=True
    )
    # No nested tensors: they would drop padded slots and change shapes between train and eval.
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class Kraken(nn.Module):
    """The Kraken trajectory-prediction model.

    Args:
      config: the architecture (`kraken.model.config`).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = cfg = config
        # Encoder: feature maps.
        self.unet = UNet(NUM_RASTER_FEATURES, cfg.unet_channels, cfg.unet_out_channels)
        self.patch_encoder = InceptionResNet(
            cfg.patch_channels, cfg.encoder_channels, cfg.encoder_blocks, cfg.raster_embed_dim
        )
        # Encoder: history.
        self.history_encoder = HistoryEncoder(cfg.lstm_hidden, cfg.lstm_layers)
        embed_in = cfg.raster_embed_dim + cfg.lstm_hidden + (ATTRIBUTE_FEATURES if cfg.agent_attributes else 0)
        self.actor_in = nn.Linear(embed_in, cfg.d_model)
        # Encoder: social interactions.
        self.actor_transformer = (
            _transformer(cfg.d_model, cfg.actor_heads, cfg.actor_layers, cfg.ff_mult, cfg.dropout)
            if cfg.use_actor_transformer
            else None
        )
        self.actor_dense = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_model), nn.ReLU(inplace=True))
        # Decoder: modes. The paper's "Dense layer to create learned mode embeddings" applied to a
        # one-hot mode index is exactly an embedding table.
        self.mode_embeddings = nn.Embedding(cfg.num_modes, cfg.mode_embed_dim)
        self.mode_in = nn.Linear(cfg.d_model + cfg.mode_embed_dim, cfg.d_model)
        self.mode_transformer = (
            _transformer(cfg.d_model, cfg.mode_heads, cfg.mode_layers, cfg.ff_mult, cfg.dropout)
            if cfg.use_mode_transformer
            else None
        )
        self.mode_dense = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_model), nn.ReLU(inplace=True))
        # Decoder: trajectories, one decoder per type slot (vehicle, pedestrian, cyclist).
        self.decoders = nn.ModuleList(
            TrajectoryDecoder(cfg.d_model, cfg.decoder_hidden, cfg.future_steps, cfg.params_per_step, cfg.hit_scores)
            for _ in range(3 if cfg.per_type_decoders else 1)
        )
        if cfg.zero_init_decoders:
            for dec in self.decoders:
                nn.init.zeros_(dec.net[-1].weight)
                nn.init.zeros_(dec.net[-1].bias)
        speeds = cfg.anchor_speeds or (1.0,) * cfg.num_modes
        self.register_buffer("anchor_speeds", torch.tensor(speeds, dtype=torch.float32), persistent=False)
        # cv_mode's mode 0: on the constant-velocity anchor, outside the mixture.
        fixed = torch.zeros(cfg.num_modes, dtype=torch.bool)
        fixed[0] = cfg.cv_mode
        self.register_buffer("fixed_modes", fixed, persistent=False)

    def encode(self, batch) -> torch.Tensor:
        """Actor embeddings of the agents of `config.encode_agents`.

        Args:
          batch: the Batch (raster_map, raster_velocity, agent_mask, is_predict, is_interest,
            is_sdc, type, current, history, history_valid, geometry (the raster's metres per
            pixel); optional raster_angle float (B,), 0 when absent).

        Returns:
          float (B, A, d_model), zeros at slots not encoded.
        """
        cfg = self.config
        mask = encoded_agents(batch, cfg.encode_agents)
        feats = batch_raster_features(batch, dtype=self.actor_in.weight.dtype)
        scene = self.unet(feats)
        # The feature map covers the raster's field of view (the data's geometry) whatever
        # pooling the UNet did, so its metres per pixel follow from the sizes.
        resolution = batch.geometry.resolution * feats.shape[-1] / scene.shape[-1]
        # Slots not encoded get a finite dummy pose: their patches are cut (one grid_sample for
        # the whole batch, cheap next to the encoder) and then dropped, so nothing they hold
        # reaches the model.
        current = torch.where(mask[..., None], batch.current, 0.0).to(scene.dtype)
        pose = current[..., :3]
        raster_angle = getattr(batch, "raster_angle", None)
        patches = crop_patches(
            scene,
            pose,
            resolution=resolution,
            patch_size=cfg.patch_size,
            patch_resolution=cfg.patch_resolution,
            forward_m=cfg.patch_forward_m,
            raster_angle=0.0 if raster_angle is None else raster_angle,
        )[mask]
        if cfg.position_channels:
            xy = patch_scene_xy(pose[mask], cfg.patch_size, cfg.patch_resolution, cfg.patch_forward_m)
            patches = torch.cat([patches, xy / cfg.position_scale_m], dim=1)
        parts = [
            self.patch_encoder(patches),
            self.history_encoder(batch.history[mask].to(scene.dtype), batch.history_valid[mask].bool()),
        ]
        if cfg.agent_attributes:
            parts.append(self._attributes(batch.type[mask], current[mask]))
        embedded = self.actor_in(torch.cat(parts, dim=-1))
        actors = embedded.new_zeros(mask.shape + (cfg.d_model,))
        actors = actors.masked_scatter(mask[..., None], embedded)
        if self.actor_transformer is not None:
            padding = ~mask
            # A scene with no encoded agent would attend to nothing (NaN); let it attend to its
            # zero slots instead, whose outputs are never read.
            padding = padding & ~padding.all(-1, keepdim=True)
            actors = self.actor_transformer(actors, src_key_padding_mask=padding)
        actors = self.actor_dense(actors)
        return torch.where(mask[..., None], actors, 0.0)

    @staticmethod
    def _attributes(object_type: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        t = object_type.long()
        v, p, c = ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST
        one_hot = torch.stack([t == v, t == p, t == c, (t != v) & (t != p) & (t != c)], dim=-1).to(current.dtype)
        speed = torch.linalg.vector_norm(current[:, 3:5], dim=-1, keepdim=True)
        return torch.cat([one_hot, current[:, 5:7] / 5, speed / 10], dim=-1)

    def forward(self, batch) -> KrakenOutput:
        """Encodes the agents of `config.encode_agents`, decodes those of `config.decode_agents`.

        Args:
          batch: the Batch (see `encode`; also is_predict, is_interest, target).

        Returns:
          A KrakenOutput; agents not decoded hold zeros.
        """
        cfg = self.config
        actors = self.encode(batch)
        decoded = select_agents(batch, cfg.decode_agents)
        emb = actors[decoded]  # (N, d)
        n, k = emb.shape[0], cfg.num_modes
        modes = torch.cat(
            [emb[:, None].expand(n, k, cfg.d_model), self.mode_embeddings.weight[None].expand(n, k, -1)], dim=-1
        )
        modes = self.mode_in(modes)
        if self.mode_transformer is not None:
            modes = self.mode_transformer(modes)
        modes = self.mode_dense(modes)
        # Every decoder runs on every agent and the agent's own type picks the result: the
        # decoders are small MLPs, and this avoids per-type gathers and host syncs.
        outs = [dec(modes) for dec in self.decoders]
        slot = type_slot(batch.type[decoded]) if len(outs) > 1 else torch.zeros(n, dtype=torch.long, device=emb.device)
        traj = torch.stack([o[0] for o in outs])[slot, torch.arange(n, device=emb.device)]
        heads = torch.stack([o[1] for o in outs])[slot, torch.arange(n, device=emb.device)]  # (N, K, 1 or 2)
        logits = heads[..., 0]
        # A fixed mode inside the mixture would start closer than every untrained one, take all
        # of the NLL's responsibility and starve the learned modes of gradient.
        logits = logits.masked_fill(self.fixed_modes, OUTSIDE_MIXTURE_LOGIT)
        xy = traj[..., :2] * cfg.output_scale_m
        if cfg.cv_anchor:
            cv = constant_velocity_offsets(batch.current[decoded].to(xy.dtype), cfg.future_steps)
            xy = xy.masked_fill(self.fixed_modes[:, None, None], 0.0)
            xy = xy + cv[:, None] * self.anchor_speeds.to(xy.dtype)[None, :, None, None]
        if cfg.loss.covariance.predicted:
            a, b, c = traj[..., 2], traj[..., 3], traj[..., 4]
            if cfg.loss.covariance.mode == "trainable_min":
                a, b, c = floor_std(a, b, c, cfg.loss.covariance.min_std, cfg.loss.power)
        else:
            a = b = c = traj.new_zeros(traj.shape[:-1])
        hit_logits = _scatter(decoded, heads[..., 1]) if cfg.hit_scores else None
        return KrakenOutput(
            modes_xy=_scatter(decoded, xy),
            a=_scatter(decoded, a),
            b=_scatter(decoded, b),
            c=_scatter(decoded, c),
            logits=_scatter(decoded, logits),
            decoded=decoded,
            hit_logits=hit_logits,
        )


# The mixture logit of a mode that is not a mixture component (cv_mode's mode 0): finite, so no
# 0 * inf reaches a gradient, and e^-1e4 is 0 in every float type.
OUTSIDE_MIXTURE_LOGIT = -1.0e4


def constant_velocity_offsets(current: torch.Tensor, future_steps: int) -> torch.Tensor:
    """Where constant velocity puts each agent, in its own frame: (N, 8) current -> (N, T, 2).

    current holds the scene-frame x, y, heading, vx, vy, ...; step k (0-based) is (k + 1) * 0.1 s ahead.
    """
    h, vx, vy = current[:, 2], current[:, 3], current[:, 4]
    c, s = torch.cos(h), torch.sin(h)
    v_local = torch.stack([c * vx + s * vy, -s * vx + c * vy], dim=-1)  # (N, 2)
    t = (torch.arange(future_steps, device=current.device, dtype=current.dtype) + 1) * STEP_SECONDS
    return v_local[:, None, :] * t[None, :, None]


def _scatter(mask: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """(N, ...) values of the True slots of mask (B, A) -> (B, A, ...), zeros elsewhere."""
    out = values.new_zeros(mask.shape + values.shape[1:])
    out[mask] = values
    return out


def kraken_tiny(**overrides) -> Kraken:
    """The TINY preset (tests). Keyword arguments override config fields."""
    return Kraken(TINY.replace(**overrides))


def kraken_small(**overrides) -> Kraken:
    """The SMALL preset (narrow layers)."""
    return Kraken(SMALL.replace(**overrides))


def kraken_paper(**overrides) -> Kraken:
    """The PAPER preset (the paper's sizes where it gives them)."""
    return Kraken(PAPER.replace(**overrides))


BUILDERS = {"tiny": kraken_tiny, "small": kraken_small, "paper": kraken_paper}
