"""The mixture negative log-likelihood of the paper (section "Loss function and optimization").

Per mode alpha and step t the density of the displacement X = x_gt - x_alpha is

    P(X) = exp(-u^(r/2) / 2) / Z,   u = X^T Sigma X,
    Sigma = e^c [[e^a cosh b, sinh b], [sinh b, e^-a cosh b]]   (inverse covariance, det e^(2c)).

The normaliser: whiten with z = Sigma^(1/2) X (dX = dz / sqrt(det Sigma) = e^-c dz, u = |z|^2),
then polar coordinates:

    Z = e^-c * 2 pi * int_0^inf rho exp(-rho^r / 2) d rho.

Substituting w = rho^r / 2 (rho = (2w)^(1/r), d rho = (2/r) (2w)^(1/r - 1) dw):

    int_0^inf rho exp(-rho^r / 2) d rho = (2/r) 2^(2/r - 1) int w^(2/r - 1) e^-w dw
                                        = (1/r) 2^(2/r) Gamma(2/r),

so Z = (2 pi / r) 2^(2/r) Gamma(2/r) / sqrt(det Sigma). At r = 2 this is 2 pi / sqrt(det Sigma),
the Gaussian's. log P = -u^(r/2)/2 + c - log((2 pi / r) 2^(2/r) Gamma(2/r)).

The loss of one agent is -log sum_alpha p_alpha prod_t P_alpha,t over its valid future steps
(log-sum-exp over modes), averaged over the selected agents that have a valid step.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

from kraken.metrics.config import CHALLENGE_CONFIG
from kraken.model.config import LossConfig
from kraken.model.covariance import inverse_covariance
from kraken.model.inputs import select_agents
from kraken.model.kraken import first_hit_log_probs

__all__ = [
    "log_normalizer",
    "step_log_density",
    "LossResult",
    "kraken_nll",
    "first_hits",
    "hit_score_loss",
    "training_loss",
]


def log_normalizer(power: float) -> float:
    """log of int exp(-(X^T X)^(r/2) / 2) dX over the plane: log((2 pi / r) 2^(2/r) Gamma(2/r))."""
    r = float(power)
    return math.log(2 * math.pi / r) + (2 / r) * math.log(2) + math.lgamma(2 / r)


def step_log_density(
    dx: torch.Tensor,
    dy: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    c: torch.Tensor,
    power: float,
    eps: float = 0.0,
) -> torch.Tensor:
    """log P(X) for displacements X = (dx, dy) (broadcasting).

    Args:
      dx, dy: float (...) displacement components (m).
      a, b, c: float (...) inverse-covariance parameters.
      power: the displacement power r.
      eps: added to u before the power (keeps d u^(r/2) / du finite at u = 0 for r < 2).

    Returns:
      float (...) log density (1/m^2).
    """
    cb = torch.cosh(b)
    u = torch.exp(c) * (torch.exp(a) * cb * dx * dx + 2 * torch.sinh(b) * dx * dy + torch.exp(-a) * cb * dy * dy)
    u = u.clamp(min=0)  # rounding can make a tiny quadratic form negative
    return -0.5 * (u + eps) ** (power / 2) + c - log_normalizer(power)


@dataclasses.dataclass(frozen=True)
class LossResult:
    """The loss and its per-agent parts.

    Attributes:
      loss: float () mean of per_agent over mask (0 when the mask is empty).
      per_agent: float (B, A) -log-likelihood of each agent's future, 0 where not in mask.
      mask: bool (B, A) agents that count: selected, decoded, with at least one valid step.
      log_likelihood: float (B, A, K) log p_alpha + sum_t log P_alpha,t per mode (the mode
        posterior up to normalisation), 0 where not in mask.
    """

    loss: torch.Tensor
    per_agent: torch.Tensor
    mask: torch.Tensor
    log_likelihood: torch.Tensor


def kraken_nll(output, batch, config: LossConfig) -> LossResult:
    """The mixture NLL of a batch.

    Args:
      output: a `KrakenOutput` (modes in the agent frame).
      batch: the Batch (future_local, future_valid, and the fields `select_agents` and the
        covariance read).
      config: the loss settings.

    Returns:
      A LossResult.
    """
    valid = batch.future_valid.bool()
    gt = batch.future_local[..., :2].to(output.modes_xy.dtype)
    # Zero invalid targets: where() alone would still back-propagate NaN from garbage there.
    gt = torch.where(valid[..., None], gt, 0.0)
    a, b, c = inverse_covariance(config, output, batch)
    d = gt[:, :, None] - output.modes_xy  # (B, A, K, T, 2)
    log_p = step_log_density(d[..., 0], d[..., 1], a, b, c, config.power, config.eps)
    log_p = torch.where(valid[:, :, None], log_p, 0.0).sum(-1)  # (B, A, K)
    mask = select_agents(batch, config.agents) & output.decoded & valid.any(-1)
    joint = torch.log_softmax(output.logits, dim=-1) + log_p
    joint = torch.where(mask[..., None], joint, 0.0)
    per_agent = torch.where(mask, -torch.logsumexp(joint, dim=-1), 0.0)
    loss = per_agent.sum() / mask.sum().clamp(min=1)
    return LossResult(loss=loss, per_agent=per_agent, mask=mask, log_likelihood=joint)


def first_hits(
    modes_xy: torch.Tensor, batch, metrics_config=CHALLENGE_CONFIG, every_step: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which mode is each agent's first hit at each measurement step, by the challenge's miss rule.

    The rule is the metric's (docs/METRICS.md): the error at the measurement time, rotated
    into the ground-truth heading there, inside the lateral and longitudinal thresholds scaled by
    the initial speed. "First" is by mode index, so near-duplicate modes that all hit give one
    target, as the metric counts one true positive per agent.

    Args:
      modes_xy: float (B, A, K, T, 2) modes in the agent frame.
      batch: the Batch (future_local, future_valid, current).
      metrics_config: the measurement steps and thresholds.
      every_step: one target per agent instead, the first mode that hits at every measurement
        step whose ground truth is valid (S = 1 below).

    Returns:
      (first, measured): int64 (B, A, S) the first hitting mode per measurement step (K where
      none hits) and bool (B, A, S) where the ground truth at that step is valid.
    """
    k = modes_xy.shape[2]
    steps = [
        metrics_config.track_step(s.measurement_step) - metrics_config.current_step - 1
        for s in metrics_config.step_configurations
    ]
    gt = batch.future_local[:, :, steps].to(modes_xy.dtype)  # (B, A, S, 3): x, y, heading
    err = modes_xy[:, :, :, steps].detach() - gt[:, :, None, :, :2]  # (B, A, K, S, 2)
    cos, sin = torch.cos(gt[..., 2])[:, :, None], torch.sin(gt[..., 2])[:, :, None]
    lon = cos * err[..., 0] + sin * err[..., 1]
    lat = -sin * err[..., 0] + cos * err[..., 1]
    speed = torch.linalg.vector_norm(batch.current[..., 3:5].to(modes_xy.dtype), dim=-1)
    c = metrics_config
    scale = c.speed_scale(speed)[:, :, None, None]
    lat_thr = torch.tensor(
        [s.lateral_miss_threshold for s in c.step_configurations], dtype=modes_xy.dtype, device=modes_xy.device
    )
    lon_thr = torch.tensor(
        [s.longitudinal_miss_threshold for s in c.step_configurations], dtype=modes_xy.dtype, device=modes_xy.device
    )
    hit = (lat.abs() <= lat_thr * scale) & (lon.abs() <= lon_thr * scale)  # (B, A, K, S)
    measured = batch.future_valid[:, :, steps].bool()
    if every_step:
        # One target per agent: the first mode that hits at every measured step.
        hit = (hit | ~measured[:, :, None]).all(-1, keepdim=True) & measured.any(-1)[:, :, None, None]
        measured = measured.any(-1, keepdim=True)
    # argmax returns the first maximal index: the lowest-index hitting mode.
    first = torch.where(hit.any(2), hit.to(torch.uint8).argmax(2), k)
    return first, measured


def hit_score_loss(output, batch, config: LossConfig) -> torch.Tensor:
    """Cross-entropy of the hit-score head's first-hit distribution (`first_hit_log_probs`) against
    each agent's first hit, averaged over the measurement steps with valid ground truth of the
    loss's agents (0 when there are none)."""
    first, measured = first_hits(output.modes_xy, batch, every_step=config.hit_target == "every_step")
    mask = (select_agents(batch, config.agents) & output.decoded)[..., None] & measured  # (B, A, S)
    log_p = first_hit_log_probs(output.hit_logits)[:, :, None].expand(-1, -1, first.shape[-1], -1)
    if not mask.any():
        return log_p.sum() * 0.0
    return F.nll_loss(log_p[mask], first[mask])


def training_loss(output, batch, config: LossConfig) -> tuple[torch.Tensor, LossResult]:
    """What training minimises: the NLL, plus `hit_weight` times the hit-score cross-entropy when
    the model has a hit-score head. Returns (total, the NLL's LossResult)."""
    nll = kraken_nll(output, batch, config)
    if output.hit_logits is None:
        return nll.loss, nll
    return nll.loss + config.hit_weight * hit_score_loss(output, batch, config), nll
