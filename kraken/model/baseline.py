"""A constant-velocity predictor with the model's output interface, for comparison."""

from __future__ import annotations

import math

import torch
from torch import nn

from kraken.model.covariance import axis_variance_factor
from kraken.model.inputs import select_agents
from kraken.model.kraken import KrakenOutput
from kraken.scene.timeline import FUTURE_STEPS, STEP_SECONDS

__all__ = ["ConstantVelocity"]


class ConstantVelocity(nn.Module):
    """Each agent keeps its current velocity (in its own frame); modes scale its speed.

    Args:
      speed_factors: one speed multiplier per mode, most likely first (the logits fall
        along the list). All 1.0 gives identical modes.
      future_steps: predicted steps at 10 Hz.
      decode_agents: which agents get predictions ("predict", "interest", "all").
      std0, std_rate: isotropic standard deviation std0 + std_rate * t (m, t in s) expressed as
        (a, b, c) for displacement power `power`, so the loss can score the baseline.
      power: the displacement power r that (a, b, c) assume.
    """

    def __init__(
        self,
        speed_factors: tuple[float, ...] = (1.0, 0.8, 1.2, 0.6, 1.4, 0.0),
        future_steps: int = FUTURE_STEPS,
        decode_agents: str = "predict",
        std0: float = 0.5,
        std_rate: float = 0.5,
        power: float = 1.5,
    ):
        super().__init__()
        if not speed_factors:
            raise ValueError(f"speed_factors should be a non-empty tuple, got {speed_factors!r}")
        self.register_buffer("factors", torch.tensor(speed_factors, dtype=torch.float32), persistent=False)
        self.future_steps, self.decode_agents = future_steps, decode_agents
        self.std0, self.std_rate, self.power = std0, std_rate, power

    def forward(self, batch) -> KrakenOutput:
        """Predictions for a Batch (uses current, agent_mask, is_predict, is_interest, target)."""
        decoded = select_agents(batch, self.decode_agents)
        current = torch.where(decoded[..., None], batch.current, 0.0).float()
        h = current[..., 2]
        c, s = torch.cos(h), torch.sin(h)
        vx, vy = current[..., 3], current[..., 4]
        v_local = torch.stack([c * vx + s * vy, -s * vx + c * vy], dim=-1)  # (B, A, 2)
        t = (torch.arange(self.future_steps, device=current.device, dtype=current.dtype) + 1) * STEP_SECONDS
        xy = v_local[:, :, None, None, :] * self.factors[:, None, None] * t[:, None]  # (B, A, K, T, 2)
        b_, a_ = xy.shape[:2]
        k = self.factors.shape[0]
        std = self.std0 + self.std_rate * t
        c_step = (math.log(axis_variance_factor(self.power)) - 2 * torch.log(std)).expand(b_, a_, k, -1)
        zeros = torch.zeros_like(c_step)
        logits = -torch.arange(k, device=current.device, dtype=current.dtype).expand(b_, a_, k)
        keep = decoded[..., None]
        return KrakenOutput(
            modes_xy=torch.where(keep[..., None, None], xy, 0.0),
            a=zeros,
            b=zeros.clone(),
            c=torch.where(keep[..., None], c_step, 0.0),
            logits=torch.where(keep, logits, 0.0),
            decoded=decoded,
        )
