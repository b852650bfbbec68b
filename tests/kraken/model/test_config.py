"""Tests for kraken.model.config: presets, checks and cross-field rules."""

from __future__ import annotations

import dataclasses

import pytest

from kraken.model.config import COVARIANCE_MODES, PAPER, PRESETS, TINY, CovarianceConfig, LossConfig, ModelConfig

pytestmark = pytest.mark.train


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_are_valid_and_frozen(name):
    config = PRESETS[name]
    assert isinstance(config, ModelConfig)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.d_model = 1  # type: ignore[misc]


def test_paper_preset_matches_the_paper():
    assert (PAPER.d_model, PAPER.num_modes, PAPER.future_steps) == (256, 6, 80)
    assert PAPER.loss.power == 1.5 and PAPER.loss.covariance.mode == "waymo" and PAPER.loss.agents == "predict"


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"d_model": 30}, "actor_heads"),
        ({"decode_agents": "some"}, "decode_agents"),
        ({"encoder_blocks": (1,)}, "encoder_blocks"),
        ({"dropout": 1.0}, "dropout"),
        ({"patch_size": 0}, "patch_size"),
        ({"loss": LossConfig(agents="all")}, "loss.agents"),
    ],
)
def test_bad_fields_name_themselves(changes, field):
    with pytest.raises(ValueError, match=field):
        PAPER.replace(**changes)


def test_loss_over_all_agents_needs_all_decoded():
    with pytest.raises(ValueError, match="loss.agents should equal decode_agents"):
        PAPER.replace(loss=LossConfig(agents="all"))  # decode_agents is "predict"
    with pytest.raises(ValueError, match="encode_agents should be 'all' when decode_agents is 'all'"):
        PAPER.replace(decode_agents="all", loss=LossConfig(agents="all"))
    PAPER.replace(decode_agents="all", encode_agents="all", loss=LossConfig(agents="all"))  # accepted


@pytest.mark.parametrize("mode", COVARIANCE_MODES)
def test_params_per_step_follows_the_covariance_mode(mode):
    config = PAPER.replace(loss=LossConfig(covariance=CovarianceConfig(mode=mode)))
    assert config.params_per_step == (5 if mode.startswith("trainable") else 2)


def test_covariance_checks():
    with pytest.raises(ValueError, match="mode"):
        CovarianceConfig(mode="learned")
    with pytest.raises(ValueError, match="sigma"):
        CovarianceConfig(sigma=(1.0, 1.0))
    with pytest.raises(ValueError, match="speed_lower"):
        CovarianceConfig(speed_lower=12.0)
    with pytest.raises(ValueError, match="power"):
        LossConfig(power=0.0)


def test_the_paper_preset_is_the_papers_model():
    # Inputs: raster, local-frame history, global position channels; nothing else.
    assert PAPER.agent_attributes is False
    assert PAPER.position_channels is True
    assert PAPER.cv_anchor is False
    # Embeddings of the interesting objects only; loss on them; Waymo-window covariance, r = 1.5.
    assert PAPER.encode_agents == "interesting" and PAPER.decode_agents == "predict"
    assert PAPER.loss.agents == "predict" and PAPER.loss.power == 1.5 and PAPER.loss.covariance.mode == "waymo"
    # Attention dimension 256, six modes, 80 steps, both transformers, three decoders.
    assert (PAPER.d_model, PAPER.num_modes, PAPER.future_steps) == (256, 6, 80)
    assert PAPER.use_actor_transformer and PAPER.use_mode_transformer and PAPER.per_type_decoders
    # The raster is the data's, not the model's: no preset can name another (the paper's
    # 400 px at 0.75 m is the featurizer's default).
    assert not {"raster_size", "resolution"} & {f.name for f in dataclasses.fields(ModelConfig)}


def test_raster_too_small_for_the_unet_is_refused():
    TINY.check_raster_size(2)  # two levels: one 2x down-sampling
    with pytest.raises(ValueError, match="at least 2\\*\\*\\(levels - 1\\) = 8 px .* got 4 px"):
        PAPER.check_raster_size(4)


def test_encode_agents_is_checked():
    with pytest.raises(ValueError, match="encode_agents should be one of"):
        PAPER.replace(encode_agents="predict")
