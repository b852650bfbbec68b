"""Training and prediction for the Kraken model (torch; train environment only).

from kraken.train import load_config, train
summary = train(load_config("configs/cpu-small.toml"), "runs/cpu-small")

from kraken.train import load_predictor, predict_shards
from kraken.format.predictions import write_predictions
predictions, summary = predict_shards(load_predictor("runs/cpu-small/best.pt"), "data/demo/val/manifest.json")
write_predictions("runs/cpu-small/val.ktb", predictions)
"""

from kraken.train.checkpoint import CHECKPOINT_VERSION, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from kraken.train.config import (
    DataConfig,
    OptimConfig,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    model_config_from_dict,
    model_config_hash,
)
from kraken.train.log import MetricsLog, progress_line
from kraken.train.loop import BEST_NAME, CHECKPOINT_NAME, METRICS_NAME, train
from kraken.train.network import PooledUNet, build_model, float_output, num_parameters
from kraken.train.predict import (
    BASELINES,
    Predictor,
    constant_velocity_predictor,
    displacement_headings,
    load_predictor,
    predict_batches,
    predict_shards,
)
from kraken.train.validation import min_ade, validation_scores

__all__ = [
    "CHECKPOINT_VERSION",
    "load_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "DataConfig",
    "OptimConfig",
    "TrainConfig",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "model_config_from_dict",
    "model_config_hash",
    "MetricsLog",
    "progress_line",
    "BEST_NAME",
    "CHECKPOINT_NAME",
    "METRICS_NAME",
    "train",
    "PooledUNet",
    "build_model",
    "validation_scores",
    "float_output",
    "min_ade",
    "num_parameters",
    "BASELINES",
    "Predictor",
    "constant_velocity_predictor",
    "load_predictor",
    "displacement_headings",
    "predict_batches",
    "predict_shards",
]
