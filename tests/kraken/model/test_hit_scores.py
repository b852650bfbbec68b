"""Tests for the hit-score head (ModelConfig.hit_scores): its targets follow the challenge's miss
rule, its loss trains it, and predictions carry its scores."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kraken.metrics.config import CHALLENGE_CONFIG  # noqa: E402
from kraken.model.config import LossConfig  # noqa: E402
from kraken.model.kraken import KrakenOutput, first_hit_log_probs, kraken_tiny, modes_to_scene  # noqa: E402
from kraken.model.loss import first_hits, hit_score_loss, kraken_nll, training_loss  # noqa: E402
from kraken.train.network import float_output  # noqa: E402

pytestmark = pytest.mark.train

STEPS = (29, 49, 79)  # 3, 5 and 8 s at 10 Hz


def _turning_batch(batch_factory, seed=0):
    """A batch whose ground truth turns (heading changes along the future), so the rotation into the
    ground-truth heading at the measurement time matters."""
    batch = batch_factory(seed=seed)
    turn = torch.linspace(0, 1.2, 80)[None, None] * torch.tensor([[1.0, -0.5, 0.3, 0.8, -1.0, 0.2]] * 2)[..., None]
    batch.future_local[..., 2] = turn
    batch.future[..., 2] = batch.current[..., 2:3] + turn
    return batch


def _numpy_first_hits(modes_scene, batch):
    """The metric's miss rule (docs/METRICS.md), in the scene frame, with numpy: the reference."""
    gt = batch.future.double().numpy()
    v0 = np.hypot(batch.current[..., 3].double().numpy(), batch.current[..., 4].double().numpy())
    c = CHALLENGE_CONFIG
    scale = c.speed_scale(v0)
    b, a, k = modes_scene.shape[:3]
    first = np.full((b, a, 3), k)
    for j, (s, step) in enumerate(zip(STEPS, c.step_configurations)):
        for i in range(b):
            for n in range(a):
                for m in range(k):
                    dx, dy = modes_scene[i, n, m, s] - gt[i, n, s, :2]
                    h = gt[i, n, s, 2]
                    lon, lat = np.cos(h) * dx + np.sin(h) * dy, -np.sin(h) * dx + np.cos(h) * dy
                    if (
                        abs(lat) <= step.lateral_miss_threshold * scale[i, n]
                        and abs(lon) <= step.longitudinal_miss_threshold * scale[i, n]
                    ):
                        first[i, n, j] = m
                        break
    return first


def test_first_hits_follow_the_challenge_miss_rule(batch_factory):
    batch = _turning_batch(batch_factory)
    g = torch.Generator().manual_seed(3)
    # Modes around the ground truth, some inside the windows and some outside, in the agent frame.
    modes = batch.future_local[:, :, None, :, :2] + torch.randn(2, 6, 6, 80, 2, generator=g) * 1.5
    first, measured = first_hits(modes.double(), batch)
    expected = _numpy_first_hits(modes_to_scene(modes.double(), batch.current.double()).numpy(), batch)
    real = batch.agent_mask.numpy()
    assert np.array_equal(first.numpy()[real], expected[real])
    assert 0 < (expected[real] < 6).mean() < 1  # both hits and misses occur
    assert torch.equal(measured, batch.future_valid[:, :, list(STEPS)].bool())


def test_first_hits_take_the_lowest_index_and_count_the_threshold_as_a_hit(batch_factory):
    batch = batch_factory()
    batch.current[..., 3:5] = 0.0  # standing start: thresholds scaled by 0.5
    batch.future_local = batch.future_local.double()
    gt = batch.future_local[:, :, None, :, :2]
    modes = gt.repeat(1, 1, 6, 1, 1)
    modes[:, :, 0, :, 0] += 0.5 * 2.0 * 4.0  # far ahead: a miss everywhere
    modes[:, :, 1, 29, 1] += 0.5 * 1.0  # lateral exactly at the scaled 3 s threshold: a hit
    first, _ = first_hits(modes, batch)
    assert (first[batch.agent_mask][:, 0] == 1).all()  # mode 1 hits first at 3 s
    assert (first[batch.agent_mask][:, 1:] == 1).all()  # modes 1..5 all hit; the first one counts
    modes[:, :, 1:, :, 1] += 10.0
    first, _ = first_hits(modes, batch)
    assert (first[batch.agent_mask] == 6).all()  # no mode hits: class K


def test_hit_scores_model_scores_and_training_loss(batch_factory):
    torch.manual_seed(0)
    batch = batch_factory()
    model = kraken_tiny(hit_scores=True)
    out = model(batch)
    assert out.hit_logits.shape == (2, 6, 6)
    scores = out.scores()
    assert scores.shape == (2, 6, 6)
    # Scores are P(first hit = k): they sum to P(some mode hits) < 1.
    torch.testing.assert_close(scores, first_hit_log_probs(out.hit_logits)[..., :6].exp())
    assert (scores.sum(-1) < 1).all()
    total, nll = training_loss(float_output(out), batch, model.config.loss)
    ce = hit_score_loss(out, batch, model.config.loss)
    torch.testing.assert_close(total, nll.loss + ce)
    total.backward()
    # The predicted agents of the fake batch are vehicles and cyclists (type slots 0 and 2); each
    # decoder's hit row (the last output) learns from the cross-entropy.
    hit_rows = [dec.net[-1].weight.grad[-1] for dec in model.decoders]
    assert hit_rows[0].abs().sum() > 0 and hit_rows[2].abs().sum() > 0 and hit_rows[1].abs().sum() == 0
    # Without the head the scores are the mixture weights and the loss is the NLL.
    plain = kraken_tiny()(batch)
    assert plain.hit_logits is None
    torch.testing.assert_close(plain.scores(), plain.probabilities())
    torch.testing.assert_close(
        training_loss(plain, batch, LossConfig())[0], kraken_nll(plain, batch, LossConfig()).loss
    )


def test_first_hit_distribution_by_stick_breaking():
    logits = torch.tensor([[0.3, -1.0, 2.0, 0.0], [8.0, 8.0, 8.0, 8.0], [-9.0, 9.0, 9.0, -9.0]])
    p = first_hit_log_probs(logits).exp()
    torch.testing.assert_close(p.sum(-1), torch.ones(3))  # K modes + "none" is a distribution
    q = torch.sigmoid(logits)
    torch.testing.assert_close(p[0, 2], q[0, 2] * (1 - q[0, 0]) * (1 - q[0, 1]))
    torch.testing.assert_close(p[0, 4], torch.prod(1 - q[0]))
    # Identical sure modes (duplicates): the first takes the score, the others almost none.
    assert p[1, 0] > 0.999 and (p[1, 1:4] < 1e-3).all()
    # The first sure mode after unlikely ones takes it; its duplicate behind it does not.
    assert p[2, 1] > 0.999 and p[2, 2] < 1e-3


def test_hit_score_loss_learns_which_mode_hits(batch_factory):
    # Fixed modes: mode 2 is the ground truth, the others are far off. A few steps of Adam on the
    # head alone must make mode 2 the most probable first hit for every scored agent.
    torch.manual_seed(0)
    batch = batch_factory()
    model = kraken_tiny(hit_scores=True)
    gt = batch.future_local[:, :, None, :, :2]
    offsets = torch.tensor([30.0, 20.0, 0.0, -20.0, 40.0, 60.0])[None, None, :, None, None]
    modes = gt + offsets * torch.tensor([1.0, 0.0])
    opt = torch.optim.Adam(list(model.parameters()), lr=1e-2)
    for _ in range(60):
        out = model(batch)
        out = KrakenOutput(modes, out.a, out.b, out.c, out.logits, out.decoded, out.hit_logits)
        loss = hit_score_loss(out, batch, model.config.loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    scored = batch.is_predict & batch.agent_mask
    assert (model(batch).scores()[scored].argmax(-1) == 2).all()
    assert float(loss.detach()) < 0.1


def test_every_step_target_is_the_first_mode_that_hits_at_all_three(batch_factory):
    batch = batch_factory()
    batch.future_local = batch.future_local.double()
    batch.future_valid[:] = True
    modes = batch.future_local[:, :, None, :, :2].repeat(1, 1, 6, 1, 1)
    modes[:, :, 0, 29, 1] += 5.0  # mode 0 misses at 3 s only
    modes[:, :, 2:, :, 1] += 20.0  # modes 2.. miss everywhere
    each, measured = first_hits(modes, batch)
    assert (each[batch.agent_mask] == torch.tensor([1, 0, 0])).all() and measured.shape[-1] == 3
    every, measured = first_hits(modes, batch, every_step=True)
    assert every.shape[-1] == 1 and (every[batch.agent_mask] == 1).all() and measured[batch.agent_mask].all()
    # A step without ground truth does not count against a mode.
    batch.future_valid[:, :, 29] = False
    every, _ = first_hits(modes, batch, every_step=True)
    assert (every[batch.agent_mask] == 0).all()
    with pytest.raises(ValueError, match="hit_target"):
        LossConfig(hit_target="sometimes")
