"""Validation scoring during training: plain minADE."""

from __future__ import annotations

import dataclasses

import pytest

pytestmark = pytest.mark.train


def test_min_ade_is_the_best_mode_mean_distance():
    import torch

    from kraken.model import KrakenOutput
    from kraken.train import min_ade
    from tests.kraken.model.conftest import make_batch

    batch = make_batch(64, steps=80)
    b, a = batch.agent_mask.shape
    gt = batch.future_local[..., :2]
    modes = torch.stack([gt + 3.0 * (k + 1) for k in range(6)], dim=2)  # mode k off by (3(k+1), 3(k+1))
    modes[:, :, 4] = gt + torch.tensor([0.6, 0.8])  # 1 m off everywhere: the best
    zeros = torch.zeros(b, a, 6, 80)
    out = KrakenOutput(modes, zeros, zeros, zeros, torch.zeros(b, a, 6), batch.agent_mask)
    batch = dataclasses.replace(batch, future_valid=batch.future_valid.clone())
    total, n = min_ade(out, batch, batch.agent_mask & batch.future_valid.any(-1))
    assert int(n) > 0
    assert float(total) / int(n) == pytest.approx(1.0, abs=1e-5)
