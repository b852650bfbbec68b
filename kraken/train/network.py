"""The trained module: Kraken, optionally behind a raster pooling, its size, its float32 output and
the raster geometry check."""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from kraken.errors import UserError
from kraken.format import RasterGeometry
from kraken.model import Kraken, ModelConfig

__all__ = ["PooledUNet", "build_model", "check_geometry", "num_parameters", "float_output"]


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
            raise ValueError(
                f"raster size should be divisible by data.raster_pool ({self.factor}), got {tuple(x.shape[-2:])}"
            )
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
      UserError: naming `where` and both geometries.
    """
    if data != trained:
        raise UserError(
            f"{where}: the data's raster is {data}, but the model was trained on {trained}; "
            "featurize the data as the model's training data was (kraken preprocess --config), "
            "or train a model on this data"
        )


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def float_output(output):
    """The KrakenOutput with float tensors in float32 (the loss runs outside autocast)."""
    fields = {f.name: getattr(output, f.name) for f in dataclasses.fields(output)}
    return dataclasses.replace(
        output,
        **{name: value.float() for name, value in fields.items() if value is not None and value.is_floating_point()},
    )
