"""Tests for kraken.model.covariance: parametrisation, the Waymo-tuned and floored modes, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kraken.model.config import COVARIANCE_MODES, TINY, CovarianceConfig, LossConfig  # noqa: E402
from kraken.model.covariance import (  # noqa: E402
    abc_from_axes,
    axes_from_abc,
    axis_variance_factor,
    floor_std,
    speed_scale,
    waymo_covariance,
)
from kraken.model.kraken import Kraken  # noqa: E402
from kraken.model.loss import kraken_nll, step_log_density  # noqa: E402

pytestmark = pytest.mark.train


def _matrix(a, b, c):
    a, b, c = (float(v) for v in (a, b, c))
    return math.exp(c) * np.array(
        [[math.exp(a) * math.cosh(b), math.sinh(b)], [math.sinh(b), math.exp(-a) * math.cosh(b)]]
    )


@pytest.mark.parametrize("along, across, angle", [(2.0, -1.0, 0.3), (-0.5, 0.7, -2.0), (1.0, 1.0, 1.1)])
def test_abc_from_axes_builds_that_matrix(along, across, angle):
    a, b, c = abc_from_axes(torch.tensor(along), torch.tensor(across), torch.tensor(angle))
    m = _matrix(a, b, c)
    e = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-math.sin(angle), math.cos(angle)])
    assert e @ m @ e == pytest.approx(math.exp(along), rel=1e-5)
    assert n @ m @ n == pytest.approx(math.exp(across), rel=1e-5)
    assert e @ m @ n == pytest.approx(0.0, abs=1e-5)
    hi, lo = axes_from_abc(a, b, c)
    assert (hi.item(), lo.item()) == pytest.approx((max(along, across), min(along, across)), abs=1e-4)


@pytest.mark.parametrize("power", [1.0, 1.5, 2.0])
def test_axis_variance_factor_is_the_variance(power):
    # Monte-Carlo-free check: integrate z1^2 exp(-|z|^r/2) over a grid, divided by the mass.
    g = torch.linspace(-80, 80, 1601, dtype=torch.float64)
    x, y = torch.meshgrid(g, g, indexing="ij")
    w = torch.exp(-0.5 * (x * x + y * y) ** (power / 2))
    assert ((x * x * w).sum() / w.sum()).item() == pytest.approx(axis_variance_factor(power), rel=1e-3)
    assert axis_variance_factor(2.0) == pytest.approx(1.0)


def test_speed_scale_is_the_metrics():
    cfg = CovarianceConfig()
    got = speed_scale(torch.tensor([0.0, 1.4, 6.2, 11.0, 30.0]), cfg)
    torch.testing.assert_close(got, torch.tensor([0.5, 0.5, 0.75, 1.0, 1.0]))


def test_speed_scale_follows_the_challenge_config():
    # One definition of the scaling: the model's default is the metric's (to float32).
    from kraken.metrics.config import CHALLENGE_CONFIG

    speed = np.linspace(-1.0, 20.0, 211)
    got = speed_scale(torch.tensor(speed, dtype=torch.float32), CovarianceConfig())
    np.testing.assert_allclose(got.numpy(), CHALLENGE_CONFIG.speed_scale(speed), rtol=1e-6, atol=1e-7)


def test_waymo_covariance_follows_the_hit_windows():
    cfg = CovarianceConfig(sigma=(1.0, 0.5, 0.25))
    power = 1.5
    heading = torch.full((1, 3, 80), 0.4)
    a, b, c = waymo_covariance(cfg, power, heading, torch.tensor([[20.0, 20.0, 0.0]]), torch.tensor([[1, 2, 4]]))
    kappa = axis_variance_factor(power)
    e = np.array([math.cos(0.4), math.sin(0.4)])
    n = np.array([-e[1], e[0]])
    for agent, sigma, scale in ((0, 1.0, 1.0), (1, 0.5, 1.0), (2, 1.0, 0.5)):  # type 4 (other) -> vehicle
        for step, lat, lon in ((29, 1.0, 2.0), (49, 1.8, 3.6), (79, 3.0, 6.0)):  # 3, 5, 8 s
            m = _matrix(a[0, agent, 0, step], b[0, agent, 0, step], c[0, agent, 0, step])
            std_along = math.sqrt(kappa / (e @ m @ e))
            std_across = math.sqrt(kappa / (n @ m @ n))
            assert std_along == pytest.approx(sigma * scale * lon, rel=1e-4)
            assert std_across == pytest.approx(sigma * scale * lat, rel=1e-4)
    assert torch.isfinite(c).all()  # the floor near t = 0 keeps early steps finite


def test_floor_std_bounds_the_smallest_deviation():
    a = torch.tensor([0.0, 2.0, -1.0, 0.1])
    b = torch.tensor([0.0, 1.0, 0.5, 0.0])
    c = torch.tensor([20.0, 15.0, 0.0, -2.0])
    power = 1.5
    fa, fb, fc = floor_std(a, b, c, 0.03, power)
    hi, _ = axes_from_abc(fa, fb, fc)
    min_std = torch.sqrt(axis_variance_factor(power) / torch.exp(hi))
    assert (min_std >= 0.03 * (1 - 1e-5)).all()
    # Far from the floor (here >= 6.5 in c) the softplus min moves c by only e^-gap.
    torch.testing.assert_close(fc[2:], c[2:], atol=3e-3, rtol=0)


@pytest.mark.parametrize("mode", COVARIANCE_MODES)
def test_each_covariance_mode_gives_finite_gradients(mode, batch_factory):
    torch.manual_seed(0)
    config = TINY.replace(loss=LossConfig(covariance=CovarianceConfig(mode=mode)))
    model = Kraken(config)
    batch = batch_factory()
    result = kraken_nll(model(batch), batch, config.loss)
    assert torch.isfinite(result.loss)
    result.loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0


def test_trainable_min_survives_an_exact_hit():
    # At X = 0 and a huge predicted c the floor keeps the loss bounded.
    a = torch.zeros(3, requires_grad=True)
    c = torch.full((3,), 50.0, requires_grad=True)
    fa, fb, fc = floor_std(a, a * 0, c, 0.03, 1.5)
    logp = step_log_density(torch.zeros(3), torch.zeros(3), fa, fb, fc, 1.5, 1e-6)
    assert (logp < 10).all()
    logp.sum().backward()
    assert torch.isfinite(c.grad).all() and torch.isfinite(a.grad).all()
