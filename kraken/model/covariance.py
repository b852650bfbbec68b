"""The inverse covariance Sigma = e^c [[e^a cosh b, sinh b], [sinh b, e^-a cosh b]] of each step.

Four modes (`CovarianceConfig.mode`), the paper's ablations:
- "waymo": fixed, tuned to the Waymo hit windows. Principal axes along and across the
  ground-truth heading at that step (the metric measures longitudinal/lateral error in that
  frame); standard deviations sigma_type * speed_scale(v0) * threshold(t), with the lateral
  threshold linear in time (0.4 t - 0.2 m fits the 3/5/8 s windows 1.0/1.8/3.0 m exactly,
  floored near t = 0) and the longitudinal one twice that; speed_scale is the metric's.
- "constant": fixed, isotropic, one standard deviation per type.
- "trainable": the decoders' (a, b, c).
- "trainable_min": the same with the standard deviation floored (3 cm in the paper).

"Standard deviation" is meant for the actual density exp(-(X^T Sigma X)^(r/2) / 2): along a
principal axis of Sigma with eigenvalue lam it is sqrt(kappa_r / lam), kappa_r =
2^(2/r) Gamma(4/r) / (2 Gamma(2/r)) (`axis_variance_factor`; kappa_2 = 1, the Gaussian).

Eigen-structure used throughout: M = Sigma e^-c has det 1 and trace 2 cosh a cosh b, so its
eigenvalues are e^(+-s) with cosh s = cosh a cosh b, and Sigma's are e^(c +- s).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from kraken.model.config import CovarianceConfig, LossConfig
from kraken.scene.codes import ObjectType
from kraken.scene.timeline import STEP_SECONDS

__all__ = [
    "axis_variance_factor",
    "abc_from_axes",
    "axes_from_abc",
    "type_slot",
    "speed_scale",
    "waymo_covariance",
    "constant_covariance",
    "floor_std",
    "inverse_covariance",
]


def axis_variance_factor(power: float) -> float:
    """kappa_r: variance along a unit-eigenvalue axis of exp(-|z|^r / 2) in 2D.

    E|z|^2 = int rho^3 e^(-rho^r/2) / int rho e^(-rho^r/2) = 2^(2/r) Gamma(4/r) / Gamma(2/r),
    split evenly between the two axes.
    """
    r = float(power)
    return 2.0 ** (2.0 / r) * math.exp(math.lgamma(4.0 / r) - math.lgamma(2.0 / r)) / 2.0


def abc_from_axes(
    log_lam_along: torch.Tensor, log_lam_across: torch.Tensor, angle: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(a, b, c) of the Sigma with eigenvalue lam_along on the axis at `angle`, lam_across across it.

    Args:
      log_lam_along, log_lam_across, angle: float (...) broadcastable tensors.

    Returns:
      (a, b, c), each float (...).
    """
    c = (log_lam_along + log_lam_across) / 2
    s = (log_lam_along - log_lam_across) / 2
    # M = R diag(e^s, e^-s) R^T = [[cosh s + sinh s cos 2t, sinh s sin 2t], [.., cosh s - sinh s cos 2t]].
    b = torch.asinh(torch.sinh(s) * torch.sin(2 * angle))
    a = torch.log(torch.cosh(s) + torch.sinh(s) * torch.cos(2 * angle)) - torch.log(torch.cosh(b))
    return a, b, c


def axes_from_abc(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log of Sigma's eigenvalues (larger, smaller): c + s and c - s, cosh s = cosh a cosh b."""
    s = _spread(a, b)
    return c + s, c - s


def _spread(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # s = acosh(1 + y) with y = cosh a cosh b - 1 = 2 sinh^2(a/2) cosh b + 2 sinh^2(b/2), written
    # so nothing cancels near isotropy (acosh of a float32 just above 1 is off by 5e-4). The
    # 1e-12 keeps the gradient finite at a = b = 0, where sqrt' is infinite (s ~ |(a, b)| there).
    # Clamping a and b only avoids float32 overflow of cosh.
    a, b = a.clamp(-30, 30), b.clamp(-30, 30)
    y = 2 * torch.sinh(a / 2) ** 2 * torch.cosh(b) + 2 * torch.sinh(b / 2) ** 2
    return torch.log1p(y + torch.sqrt(y * (y + 2) + 1e-12))


def type_slot(object_type: torch.Tensor) -> torch.Tensor:
    """0 vehicle (also other and unset), 1 pedestrian, 2 cyclist: the decoder / per-type index."""
    t = object_type.long()
    return torch.where(t == ObjectType.PEDESTRIAN, 1, torch.where(t == ObjectType.CYCLIST, 2, 0))


def speed_scale(speed: torch.Tensor, config: CovarianceConfig) -> torch.Tensor:
    """The metric's threshold scale from the initial speed (docs/METRICS.md)."""
    frac = ((speed - config.speed_lower) / (config.speed_upper - config.speed_lower)).clamp(0, 1)
    return config.scale_lower + (config.scale_upper - config.scale_lower) * frac


def waymo_covariance(
    config: CovarianceConfig, power: float, gt_heading: torch.Tensor, speed: torch.Tensor, object_type: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fixed covariance tuned to the Waymo hit windows.

    Args:
      config: the covariance settings.
      power: the displacement power r.
      gt_heading: float (B, A, T) ground-truth heading at each future step, in the frame the
        displacements are measured in (the agent frame).
      speed: float (B, A) initial speed (m/s).
      object_type: int (B, A) ObjectType codes.

    Returns:
      (a, b, c), each float (B, A, 1, T): the same for every mode.
    """
    t = (torch.arange(gt_heading.shape[-1], device=gt_heading.device, dtype=gt_heading.dtype) + 1) * STEP_SECONDS
    lateral = (config.lateral_slope * t + config.lateral_intercept).clamp(min=config.min_threshold)
    sigma = torch.tensor(config.sigma, dtype=gt_heading.dtype, device=gt_heading.device)[type_slot(object_type)]
    scale = (sigma * speed_scale(speed, config))[..., None]  # (B, A, 1)
    std_across = scale * lateral
    std_along = std_across * config.longitudinal_ratio
    kappa = axis_variance_factor(power)
    a, b, c = abc_from_axes(
        math.log(kappa) - 2 * torch.log(std_along), math.log(kappa) - 2 * torch.log(std_across), gt_heading
    )
    return a[:, :, None], b[:, :, None], c[:, :, None]


def constant_covariance(
    config: CovarianceConfig, power: float, object_type: torch.Tensor, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A fixed isotropic covariance per type.

    Returns:
      (a, b, c), each float (B, A, 1, 1).
    """
    std = torch.tensor(config.constant_std, dtype=dtype, device=object_type.device)[type_slot(object_type)]
    c = math.log(axis_variance_factor(power)) - 2 * torch.log(std)
    zero = torch.zeros_like(c)
    return zero[..., None, None], zero[..., None, None], c[..., None, None]


def floor_std(
    a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, min_std: float, power: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Caps Sigma's larger eigenvalue so no axis has a standard deviation below `min_std`.

    The smallest standard deviation is sqrt(kappa_r) e^(-(c + s)/2), so the floor is
    c + s <= log(kappa_r / min_std^2). A softplus-smoothed min keeps a gradient on c even when
    the cap binds (a hard min would freeze c there).

    Returns:
      (a, b, c') with the same shapes.
    """
    c_max = math.log(axis_variance_factor(power) / min_std**2) - _spread(a, b)
    return a, b, c_max - F.softplus(c_max - c)


def inverse_covariance(config: LossConfig, output, batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(a, b, c) for the loss, broadcastable to (B, A, K, T).

    Args:
      config: the loss settings (covariance mode and power r).
      output: a `KrakenOutput` (its a, b, c are used in the trainable modes; the decoders have
        already applied the "trainable_min" floor).
      batch: the Batch (future_local, current and type are used in the fixed modes).

    Returns:
      (a, b, c).
    """
    cov = config.covariance
    if cov.predicted:
        return output.a, output.b, output.c
    if cov.mode == "constant":
        return constant_covariance(cov, config.power, batch.type, output.modes_xy.dtype)
    speed = torch.linalg.vector_norm(batch.current[..., 3:5], dim=-1)
    return waymo_covariance(
        cov,
        config.power,
        batch.future_local[..., 2].to(output.modes_xy.dtype),
        speed.to(output.modes_xy.dtype),
        batch.type,
    )
