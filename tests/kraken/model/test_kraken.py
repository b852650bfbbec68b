"""Tests for kraken.model.kraken: every builder's shapes and backprop, masks, switches, frames."""

from __future__ import annotations

import copy

import pytest

torch = pytest.importorskip("torch")

from kraken.model.config import LossConfig  # noqa: E402
from kraken.model.kraken import BUILDERS, Kraken, KrakenOutput, kraken_tiny  # noqa: E402
from kraken.model.loss import kraken_nll  # noqa: E402

pytestmark = pytest.mark.train

B, A, K, T = 2, 6, 6, 80


def _fields(out: KrakenOutput):
    return {"modes_xy": out.modes_xy, "a": out.a, "b": out.b, "c": out.c, "logits": out.logits}


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_builder_output_shapes_and_input_backprop(name, batch_factory):
    # Every preset's architecture, on a 64 px raster so the paper-size one runs in seconds.
    torch.manual_seed(0)
    model = BUILDERS[name]()
    batch = batch_factory()
    batch.current.requires_grad_(True)
    batch.history.requires_grad_(True)
    out = model(batch)
    assert out.modes_xy.shape == (B, A, K, T, 2)
    for field in ("a", "b", "c"):
        assert getattr(out, field).shape == (B, A, K, T)
    assert out.logits.shape == (B, A, K) and out.decoded.shape == (B, A)
    assert torch.equal(out.decoded, batch.is_predict & batch.agent_mask)
    result = kraken_nll(out, batch, model.config.loss)
    (result.loss + out.logits.sum() + out.modes_xy.square().mean()).backward()
    for tensor in (batch.current, batch.history):
        assert torch.isfinite(tensor.grad).all()
        assert tensor.grad[batch.agent_mask].abs().sum() > 0
        assert (tensor.grad[~batch.agent_mask] == 0).all()  # padded slots reach nothing


@pytest.mark.parametrize("mode", ["train", "eval", "inference"])
def test_padded_agents_change_nothing(mode, batch_factory):
    # "inference" (eval + no_grad) takes PyTorch's fused transformer fast path.
    torch.manual_seed(0)
    model = kraken_tiny(decode_agents="all", encode_agents="all", loss=LossConfig(agents="all")).train(mode == "train")
    torch.set_grad_enabled(mode != "inference")
    try:
        _check_padded_agents_change_nothing(model, batch_factory())
    finally:
        torch.set_grad_enabled(True)


def _check_padded_agents_change_nothing(model, batch):
    out = model(batch)
    loss = kraken_nll(out, batch, model.config.loss).loss
    other = copy.deepcopy(batch)
    pad = ~other.agent_mask
    other.current[pad] += 37.0
    other.history[pad] *= -3.0
    other.type[pad] = 2
    other.is_predict[pad] = True
    other.is_interest[pad] = True
    other.future_local[pad] += 5.0
    other.future_valid[pad] = True
    out2 = model(other)
    for key, value in _fields(out2).items():
        torch.testing.assert_close(value, _fields(out)[key], rtol=0, atol=1e-6, msg=key)
        assert (value[pad] == 0).all()
    assert torch.equal(out2.decoded, out.decoded) and not out.decoded[pad].any()
    torch.testing.assert_close(kraken_nll(out2, other, model.config.loss).loss, loss, rtol=0, atol=1e-6)


def test_scenes_do_not_see_each_other_in_eval_mode(batch_factory):
    torch.manual_seed(0)
    model = kraken_tiny().eval()
    batch = batch_factory()
    out = model(batch)
    other = copy.deepcopy(batch)
    other.current[0] += 1.0
    other.raster_map[0] = 1 - other.raster_map[0]
    out2 = model(other)
    torch.testing.assert_close(out2.modes_xy[1], out.modes_xy[1], rtol=0, atol=1e-6)
    assert not torch.allclose(out2.modes_xy[0], out.modes_xy[0])


def _mode_coupling(model: Kraken, batch) -> float:
    """|d mode 0's outputs / d mode 1's embedding|."""
    out = model(batch)
    (grad,) = torch.autograd.grad(out.modes_xy[:, :, 0].sum() + out.logits[:, :, 0].sum(), model.mode_embeddings.weight)
    return grad[1].abs().sum().item()


def test_no_mt_switch_replaces_the_mode_transformer_by_a_dense_layer(batch_factory):
    torch.manual_seed(0)
    batch = batch_factory()
    with_mt, without = kraken_tiny(), kraken_tiny(use_mode_transformer=False)
    assert with_mt.mode_transformer is not None and without.mode_transformer is None
    assert without(batch).modes_xy.shape == (B, A, K, T, 2)
    # The Mode Transformer lets modes see each other; the dense layer keeps them independent.
    assert _mode_coupling(with_mt, batch) > 0
    assert _mode_coupling(without, batch) == 0


@pytest.mark.parametrize(
    "changes",
    [
        {"use_actor_transformer": False},
        {"per_type_decoders": False},
        {"position_channels": False},
        {"agent_attributes": True},
        {"cv_anchor": True},
        {"encode_agents": "all"},
        {"decode_agents": "interest", "loss": LossConfig(agents="interest")},
        {"decode_agents": "all", "encode_agents": "all"},
    ],
)
def test_ablation_switches_run(changes, batch_factory):
    torch.manual_seed(0)
    model = kraken_tiny(**changes)
    batch = batch_factory()
    out = model(batch)
    assert out.modes_xy.shape == (B, A, K, T, 2)
    result = kraken_nll(out, batch, model.config.loss)
    result.loss.backward()
    assert torch.isfinite(result.loss)
    if model.config.decode_agents == "all":
        assert torch.equal(out.decoded, batch.agent_mask)


def test_other_uses_the_vehicle_decoder(batch_factory):
    torch.manual_seed(0)
    model = kraken_tiny(decode_agents="all", encode_agents="all", loss=LossConfig(agents="all")).eval()
    batch = batch_factory()
    out = model(batch)
    with torch.no_grad():
        for p in model.decoders[1].parameters():  # the pedestrian decoder
            p.add_(0.5)
    out2 = model(batch)
    changed = (out2.modes_xy != out.modes_xy).flatten(2).any(-1)
    assert torch.equal(changed, (batch.type == 2) & batch.agent_mask)  # types 1, 3, 4 untouched


def test_frame_helpers_invert_future_local(batch_factory):
    batch = batch_factory()
    modes = batch.future_local[..., :2][:, :, None].expand(B, A, K, T, 2)
    zeros = torch.zeros(B, A, K, T)
    out = KrakenOutput(modes, zeros, zeros, zeros, torch.zeros(B, A, K), batch.agent_mask)
    real = batch.agent_mask
    scene = out.to_scene(batch.current)
    torch.testing.assert_close(scene[real][:, 0], batch.future[real][..., :2], atol=1e-4, rtol=0)
    world = out.to_global(batch.current, batch.origin)
    assert world.dtype == torch.float64
    expected = batch.future[..., :2].double() + batch.origin[:, None, None]
    torch.testing.assert_close(world[real][:, 3], expected[real], atol=1e-4, rtol=0)


def test_a_scene_without_agents_is_finite(batch_factory):
    torch.manual_seed(0)
    model = kraken_tiny(decode_agents="all", encode_agents="all", loss=LossConfig(agents="all"))
    batch = batch_factory(agents=(3, 0))
    out = model(batch)
    assert torch.isfinite(out.modes_xy).all() and not out.decoded[1].any()
    assert torch.isfinite(kraken_nll(out, batch, model.config.loss).loss)


def test_nothing_to_decode_gives_a_zero_loss_with_a_graph(batch_factory):
    torch.manual_seed(0)
    model = kraken_tiny()
    batch = batch_factory()
    batch.is_predict[:] = False
    out = model(batch)
    assert not out.decoded.any() and (out.modes_xy == 0).all()
    result = kraken_nll(out, batch, model.config.loss)
    assert result.loss.item() == 0 and not result.mask.any()
    result.loss.backward()  # a step on such a batch is a no-op, not an error


def _non_interesting(batch):
    return batch.agent_mask & ~(batch.is_predict | batch.is_interest | batch.is_sdc)


@pytest.mark.parametrize("encode", ["interesting", "all"])
def test_only_the_interesting_agents_are_encoded(encode, batch_factory):
    # A bystander (real, but not to predict, of interest or the SDC) reaches the predicted
    # agents through the Actor Transformer only when every agent is encoded.
    torch.manual_seed(0)
    model = kraken_tiny(encode_agents=encode).eval()
    batch = batch_factory(agents=(6, 5))
    bystanders = _non_interesting(batch)
    assert bystanders.any()
    before = model(batch).modes_xy
    changed = copy.deepcopy(batch)
    changed.history[bystanders] += 3.0
    changed.current[bystanders, 3:5] += 2.0
    after = model(changed).modes_xy
    moved = (after - before).abs().amax()
    assert (moved == 0) if encode == "interesting" else (moved > 1e-4)


def test_encoding_all_agents_is_needed_to_decode_all():
    with pytest.raises(ValueError, match="encode_agents should be 'all'"):
        kraken_tiny(decode_agents="all", loss=LossConfig(agents="all"))


def test_cv_anchor_starts_from_constant_velocity(batch_factory):
    # With the decoders' position outputs zeroed the anchored model is the constant-velocity
    # extrapolation; the fake batch's agents move at constant velocity along their heading.
    torch.manual_seed(0)
    model = kraken_tiny(cv_anchor=True).eval()
    with torch.no_grad():
        for dec in model.decoders:
            dec.net[-1].weight.zero_()
            dec.net[-1].bias.zero_()
    batch = batch_factory()
    out = model(batch)
    d = out.decoded
    expected = batch.future_local[..., 0][d]  # along the heading: speed * t
    torch.testing.assert_close(out.modes_xy[d][..., 0], expected[:, None].expand(-1, K, -1), atol=1e-4, rtol=0)
    assert out.modes_xy[d][..., 1].abs().max() < 1e-4
    plain = kraken_tiny(cv_anchor=False).eval()
    plain.load_state_dict(model.state_dict())
    assert plain(batch).modes_xy[d].abs().max() == 0


def test_untrained_anchored_model_is_the_constant_velocity_baseline(batch_factory):
    # The baseline's speed factors as anchors and zeroed output layers: every mode is the
    # baseline's mode of the same index, the probabilities uniform; training moves them.
    from kraken.model import ConstantVelocity

    factors = (1.0, 0.8, 1.2, 0.6, 1.4, 0.0)
    torch.manual_seed(0)
    model = kraken_tiny(cv_anchor=True, anchor_speeds=factors, zero_init_decoders=True).eval()
    batch = batch_factory()
    out, cv = model(batch), ConstantVelocity(factors, future_steps=T)(batch)
    d = out.decoded
    torch.testing.assert_close(out.modes_xy[d], cv.modes_xy[d], atol=1e-4, rtol=0)
    assert out.modes_xy[d][:, 5].abs().max() < 1e-4 and out.modes_xy[d][:, 4].abs().max() > 1.0
    torch.testing.assert_close(out.probabilities()[d], torch.full((int(d.sum()), K), 1 / K))
    result = kraken_nll(model.train()(batch), batch, model.config.loss)
    result.loss.backward()
    assert model.decoders[0].net[-1].weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "bad",
    [
        {"anchor_speeds": (1.0, 0.8)},
        {"anchor_speeds": (1.0,) * 6, "cv_anchor": False},
        {"anchor_speeds": (1.0, 0.8, 1.2, 0.6, 1.4, float("nan"))},
    ],
)
def test_anchor_speeds_are_one_finite_factor_per_mode_with_cv_anchor(bad):
    changes = {"cv_anchor": True, **bad}
    with pytest.raises(ValueError, match="anchor_speeds"):
        kraken_tiny(**changes)


def test_cv_mode_keeps_mode_zero_on_the_constant_velocity_path_through_training(batch_factory):
    # Mode 0 is the baseline's mode 0 whatever the decoder weights; the other modes are learned.
    from kraken.model import ConstantVelocity

    torch.manual_seed(0)
    model = kraken_tiny(cv_anchor=True, cv_mode=True, hit_scores=True)
    batch = batch_factory()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        kraken_nll(model(batch), batch, model.config.loss).loss.backward()
        opt.step()
    out = model.eval()(batch)
    cv = ConstantVelocity((1.0,) * K, future_steps=T)(batch)
    d = out.decoded
    torch.testing.assert_close(out.modes_xy[d][:, 0], cv.modes_xy[d][:, 0], atol=1e-5, rtol=0)
    assert (out.modes_xy[d][:, 1:] - cv.modes_xy[d][:, 1:]).abs().max() > 1e-2
    # Outside the mixture: probability 0, so the NLL is the learned modes' alone.
    assert out.probabilities()[d][:, 0].max() == 0
    torch.testing.assert_close(out.probabilities()[d].sum(-1), torch.ones(int(d.sum())))
    assert model.decoders[0].net[-1].weight.grad.abs().sum() > 0


def test_cv_mode_needs_cv_anchor():
    with pytest.raises(ValueError, match="cv_mode needs cv_anchor"):
        kraken_tiny(cv_mode=True)
