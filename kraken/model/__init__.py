"""The Kraken trajectory-prediction model, its loss and a constant-velocity baseline (torch).

from kraken.model import SMALL, Kraken, kraken_nll
model = Kraken(SMALL)
out = model(batch)                      # kraken.data Batch
loss = kraken_nll(out, batch, model.config.loss).loss
"""

from kraken.model.baseline import ConstantVelocity
from kraken.model.config import (
    AGENT_SETS,
    COVARIANCE_MODES,
    PAPER,
    PRESETS,
    SMALL,
    TINY,
    CovarianceConfig,
    LossConfig,
    ModelConfig,
)
from kraken.model.inputs import RASTER_FEATURES, raster_features, select_agents
from kraken.model.kraken import (
    BUILDERS,
    Kraken,
    KrakenOutput,
    kraken_paper,
    kraken_small,
    kraken_tiny,
    modes_to_global,
    modes_to_scene,
)
from kraken.model.loss import (
    LossResult,
    first_hits,
    hit_score_loss,
    kraken_nll,
    log_normalizer,
    step_log_density,
    training_loss,
)

__all__ = [
    "AGENT_SETS",
    "COVARIANCE_MODES",
    "PAPER",
    "PRESETS",
    "SMALL",
    "TINY",
    "CovarianceConfig",
    "LossConfig",
    "ModelConfig",
    "RASTER_FEATURES",
    "raster_features",
    "select_agents",
    "BUILDERS",
    "Kraken",
    "KrakenOutput",
    "kraken_paper",
    "kraken_small",
    "kraken_tiny",
    "modes_to_global",
    "modes_to_scene",
    "ConstantVelocity",
    "LossResult",
    "kraken_nll",
    "first_hits",
    "hit_score_loss",
    "training_loss",
    "log_normalizer",
    "step_log_density",
]
