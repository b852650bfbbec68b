"""The trained module (Kraken, optionally behind a raster pooling), its name, size and evaluation."""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from kraken.format import RasterGeometry
from kraken.model import Kraken, ModelConfig, kraken_nll, select_agents

__all__ = ["PooledUNet", "build_model", "check_geometry", "num_parameters", "min_ade", "float_output", "evaluate"]


class PooledUNet(nn.Module):
    """Average-pools the float raster features by `factor`, then runs the UNet.

    Kraken derives the output's metres per pixel from the data's geometry (Batch.geometry) and
    the output's size, so pooling needs no other setting.
    """

    def __init__(self, unet: nn.Module, factor: int):
        super().__init__()
        self.factor, self.unet = int(factor), unet

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % self.factor or x.shape[-2] % self.factor:
            raise ValueError(f"raster size should be divisible by data.raster_pool ({self.factor}), "
                             f"got {tuple(x.shape[-2:])}")
        return self.unet(F.avg_pool2d(x, self.factor))


def build_model(config: ModelConfig, raster_pool: int = 1) -> Kraken:
    """Kraken(config), with its UNet behind PooledUNet when raster_pool > 1."""
    model = Kraken(config)
    if raster_pool > 1:
        model.unet = PooledUNet(model.unet, raster_pool)
    return model


def check_geometry(trained: RasterGeometry, data: RasterGeometry, where: str) -> None:
    """Refuses data whose raster geometry is not the one a model was trained on.

    A model's convolutions and patch crops are learnt at one size, resolution and rotation; on
    another raster they run but predict nonsense, so the mismatch is an error.

    Raises:
      ValueError: naming `where` and both geometries.
    """
    if data != trained:
        raise ValueError(f"{where}: the data's raster is {data}, but the model was trained on {trained}; "
                         "featurize the data as the model's training data was (kraken preprocess --config), "
                         "or train a model on this data")


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def float_output(output):
    """The KrakenOutput with float tensors in float32 (the loss runs outside autocast)."""
    return dataclasses.replace(output, **{f.name: getattr(output, f.name).float() for f in dataclasses.fields(output)
                                          if getattr(output, f.name).is_floating_point()})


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
def evaluate(model: nn.Module, batches, loss_config, device, autocast=None, max_batches: int = 0) -> dict:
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
        result = kraken_nll(out, batch, loss_config)
        count = int(result.mask.sum())
        loss_sum += float(result.loss) * count
        s, k = min_ade(out, batch, select_agents(batch, loss_config.agents) & out.decoded)
        ade_sum += float(s)
        agents += count
    model.train(was_training)
    return {"loss_sum": loss_sum, "ade_sum": ade_sum, "agents": agents}
