"""Scoring the model on validation batches during training: mean loss and plain minADE."""

from __future__ import annotations

import torch
from torch import nn

from kraken.model import select_agents, training_loss
from kraken.train.network import float_output

__all__ = ["min_ade", "validation_scores"]


def min_ade(output, batch, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plain minADE over the future steps: per agent of `mask`, the smallest over modes of the mean
    distance (m) between mode and ground truth over the valid future steps (all 80 of WOMD).

    The agent frame is a rotation and a translation of the scene frame, so distances are the same.

    Returns:
      (sum of per-agent minADE over the mask, number of agents) as float64 and int64 scalars.
    """
    valid = batch.future_valid.bool()
    mask = mask & valid.any(-1)
    gt = batch.future_local[..., :2].double()
    dist = torch.linalg.vector_norm(output.modes_xy.double() - gt[:, :, None], dim=-1)  # (B, A, K, T)
    dist = torch.where(valid[:, :, None], dist, 0.0).sum(-1) / valid.sum(-1).clamp(min=1)[..., None]
    best = dist.min(-1).values
    return torch.where(mask, best, 0.0).sum(), mask.sum()


@torch.no_grad()
def validation_scores(model: nn.Module, batches, loss_config, device, autocast=None, max_batches: int = 0) -> dict:
    """Mean loss and minADE over the scored agents of `batches` (this process's share).

    Args:
      model: Kraken, or any module with its output (ConstantVelocity).
      batches: an iterable of Batch.
      loss_config: the LossConfig scoring the outputs.
      device: where to run.
      autocast: a context-manager factory (mixed precision) or None.
      max_batches: stop after this many (0: all).

    Returns:
      {"loss_sum", "ade_sum" (float), "agents" (int)}: sums, so ranks can add them up.
    """
    was_training = model.training
    model.eval()
    loss_sum = ade_sum = 0.0
    agents = 0
    for n, batch in enumerate(batches):
        if max_batches and n >= max_batches:
            break
        batch = batch.to(device, non_blocking=True)
        if autocast is not None:
            with autocast():
                out = model(batch)
        else:
            out = model(batch)
        out = float_output(out)
        loss, result = training_loss(out, batch, loss_config)
        count = int(result.mask.sum())
        loss_sum += float(loss) * count
        s, k = min_ade(out, batch, select_agents(batch, loss_config.agents) & out.decoded)
        ade_sum += float(s)
        agents += count
    model.train(was_training)
    return {"loss_sum": loss_sum, "ade_sum": ade_sum, "agents": agents}
