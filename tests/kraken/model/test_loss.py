"""Tests for kraken.model.loss: the normaliser, the density and the masked mixture NLL."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kraken.model.config import CovarianceConfig, LossConfig  # noqa: E402
from kraken.model.kraken import KrakenOutput  # noqa: E402
from kraken.model.loss import kraken_nll, log_normalizer, step_log_density  # noqa: E402

pytestmark = pytest.mark.train


def _sigma(a, b, c):
    return math.exp(c) * np.array(
        [[math.exp(a) * math.cosh(b), math.sinh(b)], [math.sinh(b), math.exp(-a) * math.cosh(b)]]
    )


@pytest.mark.parametrize("power", [1.0, 1.5, 2.0, 3.0])
@pytest.mark.parametrize("abc", [(0.0, 0.0, 0.0), (0.5, -0.3, 0.2), (-1.0, 0.8, -1.0)])
def test_density_integrates_to_one(power, abc):
    # Brute force: a fine grid over a box that holds all but ~e^-30 of the mass.
    a, b, c = abc
    lam_min = np.linalg.eigvalsh(_sigma(a, b, c))[0]
    half = (60.0 ** (1 / power) * 2 ** (1 / power) + 1) / math.sqrt(lam_min)
    n = 1201
    g = torch.linspace(-half, half, n, dtype=torch.float64)
    x, y = torch.meshgrid(g, g, indexing="ij")
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    density = torch.exp(step_log_density(x, y, t(a), t(b), t(c), power))
    step = (2 * half / (n - 1)) ** 2
    assert density.sum().item() * step == pytest.approx(1.0, rel=1e-3)  # measured: within 4e-4 (r = 1), 1e-6 (r = 1.5)


def test_log_normalizer_closed_form():
    assert log_normalizer(2.0) == pytest.approx(math.log(2 * math.pi))
    # r = 1: (2 pi) * 4 * Gamma(2) = 8 pi.
    assert log_normalizer(1.0) == pytest.approx(math.log(8 * math.pi))


def test_power_two_is_the_gaussian_with_precision_sigma():
    a, b, c = 0.4, -0.7, 0.3
    sigma = torch.tensor(_sigma(a, b, c))
    dist = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64), precision_matrix=sigma)
    pts = torch.randn(50, 2, dtype=torch.float64) * 2
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    ours = step_log_density(pts[:, 0], pts[:, 1], t(a), t(b), t(c), 2.0)
    torch.testing.assert_close(ours, dist.log_prob(pts))


def _output(batch, modes_xy, logits, c_value=0.0):
    b, a = batch.agent_mask.shape
    k, steps = modes_xy.shape[2], modes_xy.shape[3]
    zeros = torch.zeros(b, a, k, steps, dtype=modes_xy.dtype)
    return KrakenOutput(
        modes_xy=modes_xy, a=zeros, b=zeros.clone(), c=zeros + c_value, logits=logits, decoded=batch.agent_mask.clone()
    )


def test_nll_matches_a_direct_computation(batch_factory):
    batch = batch_factory(steps=5)
    g = torch.Generator().manual_seed(1)
    modes = torch.randn(2, 6, 3, 5, 2, generator=g, dtype=torch.float64)
    logits = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    out = _output(batch, modes, logits, c_value=0.3)
    config = LossConfig(power=1.5, covariance=CovarianceConfig(mode="trainable"), agents="all", eps=0.0)
    result = kraken_nll(out, batch, config)
    gt, valid = batch.future_local.double(), batch.future_valid
    z = log_normalizer(1.5)
    total, count = 0.0, 0
    for i in range(2):
        for j in range(6):
            if not batch.agent_mask[i, j] or not valid[i, j].any():
                assert result.per_agent[i, j] == 0 and not result.mask[i, j]
                continue
            logp = torch.log_softmax(logits[i, j], -1)
            per_mode = []
            for m in range(3):
                s = 0.0
                for t in range(5):
                    if valid[i, j, t]:
                        d = gt[i, j, t, :2] - modes[i, j, m, t]
                        u = math.exp(0.3) * float(d @ d)
                        s += -0.5 * u**0.75 + 0.3 - z
                per_mode.append(float(logp[m]) + s)
            nll = -(max(per_mode) + math.log(sum(math.exp(p - max(per_mode)) for p in per_mode)))
            assert result.per_agent[i, j].item() == pytest.approx(nll, rel=1e-9)
            total, count = total + nll, count + 1
    assert result.loss.item() == pytest.approx(total / count, rel=1e-9)


def test_nll_ignores_invalid_steps_and_unselected_agents(batch_factory):
    batch = batch_factory()
    modes = torch.randn(2, 6, 6, 80, 2)
    out = _output(batch, modes, torch.zeros(2, 6, 6))
    config = LossConfig(covariance=CovarianceConfig(mode="constant"))
    before = kraken_nll(out, batch, config)
    assert torch.equal(before.mask, batch.is_predict & batch.agent_mask & batch.future_valid.any(-1))
    batch.future_local[~batch.future_valid] = float("nan")  # garbage where invalid
    batch.future_local[~batch.is_predict] = 1e6  # and on agents not scored
    modes = modes.clone().requires_grad_(True)
    out = _output(batch, modes, torch.zeros(2, 6, 6))
    after = kraken_nll(out, batch, config)
    torch.testing.assert_close(after.loss, before.loss)
    after.loss.backward()
    assert torch.isfinite(modes.grad).all()
    assert (modes.grad[~before.mask] == 0).all()


def test_nll_gradient_is_finite_at_zero_displacement(batch_factory):
    batch = batch_factory(steps=80)
    modes = batch.future_local[..., :2][:, :, None].repeat(1, 1, 6, 1, 1).clone().requires_grad_(True)
    out = _output(batch, modes, torch.zeros(2, 6, 6))
    result = kraken_nll(out, batch, LossConfig(covariance=CovarianceConfig(mode="trainable")))
    result.loss.backward()
    assert torch.isfinite(modes.grad).all()
