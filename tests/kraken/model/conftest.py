"""Synthetic padded batches with the fields of the kraken.data Batch, for the model tests."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from kraken.format import RasterGeometry


@dataclasses.dataclass
class FakeBatch:
    """The kraken.data collate's Batch fields (same names, dtypes and shapes)."""

    raster_map: torch.Tensor
    raster_velocity: torch.Tensor
    agent_mask: torch.Tensor
    type: torch.Tensor
    current: torch.Tensor
    history: torch.Tensor
    history_valid: torch.Tensor
    future: torch.Tensor
    future_local: torch.Tensor
    future_valid: torch.Tensor
    is_predict: torch.Tensor
    is_sdc: torch.Tensor
    is_interest: torch.Tensor
    difficulty: torch.Tensor
    origin: torch.Tensor
    target: torch.Tensor
    geometry: RasterGeometry


def make_batch(
    size: int = 64, agents: tuple[int, ...] = (5, 3), slots: int = 6, seed: int = 0, steps: int = 80
) -> FakeBatch:
    """A batch of len(agents) scenes; scene i has agents[i] real agents in `slots` slots.

    Real agents move at constant velocity along their heading (so future_local is consistent
    with future and current); padded slots hold random junk, never zeros, so tests notice if
    it leaks.
    """
    g = torch.Generator().manual_seed(seed)
    b = len(agents)
    extent = size * 0.75 / 2
    raster_map = (torch.rand(b, 11, size, size, generator=g) < 0.05).to(torch.uint8)
    raster_map[:, 1] *= torch.randint(1, 256, (b, size, size), generator=g, dtype=torch.uint8)
    raster_map[:, 2] *= torch.randint(1, 256, (b, size, size), generator=g, dtype=torch.uint8)
    raster_velocity = torch.randint(-1500, 1500, (b, 6, size, size), generator=g, dtype=torch.int16)
    raster_velocity *= raster_map[:, 8:11].repeat_interleave(2, dim=1).to(torch.int16)
    agent_mask = torch.arange(slots)[None] < torch.tensor(agents)[:, None]
    junk = lambda *shape: torch.randn(*shape, generator=g) * 50  # noqa: E731
    heading = (torch.rand(b, slots, generator=g) * 2 - 1) * torch.pi
    speed = torch.rand(b, slots, generator=g) * 12
    xy = (torch.rand(b, slots, 2, generator=g) * 2 - 1) * extent * 0.8
    c, s = torch.cos(heading), torch.sin(heading)
    current = torch.cat(
        [
            xy,
            heading[..., None],
            (speed * c)[..., None],
            (speed * s)[..., None],
            torch.rand(b, slots, 3, generator=g) * 4 + 1,
        ],
        dim=-1,
    )
    t_hist = (torch.arange(11) - 10) * 0.1
    history = torch.zeros(b, slots, 11, 5)
    history[..., 0] = speed[..., None] * t_hist
    history[..., 3] = speed[..., None]
    history_valid = torch.rand(b, slots, 11, generator=g) < 0.9
    history_valid[..., -1] = True
    t_fut = (torch.arange(steps) + 1) * 0.1
    future_local = torch.zeros(b, slots, steps, 3)
    future_local[..., 0] = speed[..., None] * t_fut
    future_local[..., 1] = torch.randn(b, slots, steps, generator=g).cumsum(-1) * 0.05
    future = torch.stack(
        [
            xy[..., 0, None] + c[..., None] * future_local[..., 0] - s[..., None] * future_local[..., 1],
            xy[..., 1, None] + s[..., None] * future_local[..., 0] + c[..., None] * future_local[..., 1],
            heading[..., None].expand(b, slots, steps),
        ],
        dim=-1,
    )
    future_valid = torch.rand(b, slots, steps, generator=g) < 0.9
    types = torch.tensor([1, 2, 3, 4, 1, 1] * ((slots + 5) // 6))[:slots].expand(b, slots).clone()
    is_predict = agent_mask & (torch.arange(slots)[None] % 2 == 0)
    is_interest = agent_mask & (torch.arange(slots)[None] < 2)
    is_sdc = agent_mask & (torch.arange(slots)[None] == 0)
    pad = ~agent_mask
    # Junk in padded slots.
    current[pad] = junk(int(pad.sum()), 8)
    history[pad] = junk(int(pad.sum()), 11, 5)
    future[pad] = junk(int(pad.sum()), steps, 3)
    future_local[pad] = junk(int(pad.sum()), steps, 3)
    return FakeBatch(
        raster_map=raster_map,
        raster_velocity=raster_velocity,
        agent_mask=agent_mask,
        type=types,
        current=current,
        history=history,
        history_valid=history_valid,
        future=future,
        future_local=future_local,
        future_valid=future_valid,
        is_predict=is_predict,
        is_sdc=is_sdc,
        is_interest=is_interest,
        difficulty=is_predict.to(torch.int8),
        origin=torch.tensor([[1000.0, -2000.0]] * b, dtype=torch.float64),
        target=torch.full((b,), -1, dtype=torch.int64),
        geometry=RasterGeometry(size, 0.75, False),
    )


@pytest.fixture
def batch_factory():
    """`make_batch`, as a fixture."""
    return make_batch
