"""The trained module: raster pooling in front of the UNet (shapes, backprop)."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.train


@pytest.mark.parametrize("pool", [1, 2, 4])
def test_build_model_shapes_and_backprop(pool):
    import torch

    from kraken.model import TINY, kraken_nll
    from kraken.train import build_model, num_parameters
    from tests.kraken.model.conftest import make_batch

    config = TINY
    torch.manual_seed(0)
    model = build_model(config, pool)
    assert num_parameters(model) == num_parameters(build_model(TINY))  # pooling adds no parameters
    batch = make_batch(64)
    out = model(batch)
    b, a = batch.agent_mask.shape
    assert out.modes_xy.shape == (b, a, 6, 80, 2) and out.logits.shape == (b, a, 6)
    kraken_nll(out, batch, config.loss).loss.backward()
    first_conv = next(p for n, p in model.named_parameters() if n.startswith("unet"))
    assert first_conv.grad is not None and torch.isfinite(first_conv.grad).all() and first_conv.grad.abs().sum() > 0


def test_pooling_needs_a_divisible_raster():
    from kraken.model import TINY
    from kraken.train import build_model
    from tests.kraken.model.conftest import make_batch

    with pytest.raises(ValueError, match="divisible by data.raster_pool \\(3\\), got \\(64, 64\\)"):
        build_model(TINY, 3)(make_batch(64))
