"""Frozen training configuration (TrainConfig nesting ModelConfig, DataConfig, OptimConfig), read from TOML."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

from kraken.errors import UserError
from kraken.model import PRESETS, CovarianceConfig, LossConfig, ModelConfig
from kraken.tomlfile import read_toml

__all__ = [
    "DataConfig",
    "OptimConfig",
    "TrainConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "model_config_hash",
    "model_config_from_dict",
]

VIEWS = ("scene", "agent")
DEVICES = ("auto", "cpu", "cuda")
AMP_DTYPES = ("bfloat16", "float16")


def _int(name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} should be an int >= {minimum}, got {value!r}")


def _float(name: str, value, minimum: float = 0.0, strict: bool = True) -> None:
    bad = isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
    if bad or value < minimum or (strict and value == minimum):
        raise ValueError(f"{name} should be a finite number {'>' if strict else '>='} {minimum}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the shards are and how they are batched.

    Attributes:
      train: the training shards: a manifest.json (its tar shards are streamed with
        kraken.data.ShardStream), a brace pattern or a tar path.
      validation: the validation shards (same forms), read in the scene view whatever `view`
        is (each tracks_to_predict agent scored once); "" disables validation (and with it the
        plateau scheduler, which needs a validation loss).
      view: "scene" (one item per scene, every tracks_to_predict agent scored) or "agent" (one
        item per tracks_to_predict agent).
      batch_size: items per step per rank (the global batch is batch_size * world size).
      val_batch_size: items per validation step per rank.
      num_workers: DataLoader worker processes per rank (0: load in the training process).
      shuffle_buffer: ShardStream sample shuffle buffer (raw samples per worker; 0 disables).
      val_max_batches: cap on validation batches per rank per validation (0: the whole set).
      raster_pool: average-pool the raster features by this factor before the UNet (1: off).
        The model then sees an (S / raster_pool) px raster at raster_pool times the data's
        metres per pixel (e.g. 400 px at 0.75 m pooled by 4 -> 100 px at 3.0 m), derived from
        the data's geometry (Batch.geometry). It makes a 400 px pipeline shard cheap enough to
        train on CPU.
    """

    train: str = ""
    validation: str = ""
    view: str = "scene"
    batch_size: int = 8
    val_batch_size: int = 8
    num_workers: int = 0
    shuffle_buffer: int = 64
    val_max_batches: int = 0
    raster_pool: int = 1

    def __post_init__(self):
        if not isinstance(self.train, str) or not self.train:
            raise ValueError(f"data.train should be a non-empty path to the training shards, got {self.train!r}")
        if not isinstance(self.validation, str):
            raise ValueError(f'data.validation should be a path (or ""), got {self.validation!r}')
        if self.view not in VIEWS:
            raise ValueError(f"data.view should be one of {VIEWS}, got {self.view!r}")
        for name in ("batch_size", "val_batch_size", "raster_pool"):
            _int(f"data.{name}", getattr(self, name), 1)
        for name in ("num_workers", "shuffle_buffer", "val_max_batches"):
            _int(f"data.{name}", getattr(self, name), 0)


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Adam and ReduceLROnPlateau on the validation loss (paper, "Loss function and optimization").

    Attributes:
      lr: Adam's initial learning rate.
      betas: Adam's (beta1, beta2).
      weight_decay: Adam's L2 penalty (0 in the paper).
      grad_clip: clip the gradient's global norm to this (0: no clipping).
      plateau_factor: multiply the learning rate by this when the validation loss plateaus.
      plateau_threshold: absolute improvement of the validation loss below which a validation
        counts as no better (the paper's "does not improve by 1e-3"; absolute because the NLL
        can be negative).
      plateau_patience: validations without improvement before the learning rate drops.
      min_lr: the scheduler never goes below this.
    """

    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    grad_clip: float = 0.0
    plateau_factor: float = 0.1
    plateau_threshold: float = 1e-3
    plateau_patience: int = 10
    min_lr: float = 0.0

    def __post_init__(self):
        _float("optim.lr", self.lr)
        if (
            not isinstance(self.betas, tuple)
            or len(self.betas) != 2
            or not all(isinstance(b, (int, float)) and 0 <= b < 1 for b in self.betas)
        ):
            raise ValueError(f"optim.betas should be two numbers in [0, 1), got {self.betas!r}")
        for name in ("weight_decay", "grad_clip", "plateau_threshold", "min_lr"):
            _float(f"optim.{name}", getattr(self, name), strict=False)
        if not (isinstance(self.plateau_factor, (int, float)) and 0 < self.plateau_factor < 1):
            raise ValueError(f"optim.plateau_factor should be in (0, 1), got {self.plateau_factor!r}")
        _int("optim.plateau_patience", self.plateau_patience, 0)
        if self.min_lr > self.lr:
            raise ValueError(f"optim.min_lr should be <= optim.lr ({self.lr}), got {self.min_lr!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
      model: the architecture and its loss.
      data: the shards and batching.
      optim: optimizer and scheduler.
      seed: seeds model initialisation, the data shuffles and the python / numpy / torch RNGs.
      epochs: passes over the training shards.
      max_steps: stop after this many optimizer steps in total (0: run all epochs).
      validate_every: validate every this many steps (and at the end of each epoch); several
        times per epoch for the plateau scheduler to react within an epoch. 0: at epoch ends only.
      checkpoint_every: write the checkpoint every this many steps (and at every validation
        and the end). 0: at validations and the end only. With DataLoader workers it must be
        a multiple of data.num_workers (the loader deals batches round-robin from its workers,
        and a resume restarts the deal at worker 0).
      log_every: progress line and JSONL training record every this many steps.
      device: "auto" (cuda when available), "cpu" or "cuda".
      amp: mixed precision (torch.autocast) on cuda; ignored on CPU.
      amp_dtype: "bfloat16" (no loss scaling needed) or "float16" (with a GradScaler).
      threads: torch intra-op threads (0: torch's default).
      max_minutes: stop (validating and checkpointing as at max_steps) once this much wall
        time has passed since the run (or its resume) started; 0: no limit. A run stopped by it
        depends on the machine's speed, so it is not reproducible step for step; max_steps is.
    """

    model: ModelConfig
    data: DataConfig
    optim: OptimConfig = OptimConfig()
    seed: int = 0
    epochs: int = 1
    max_steps: int = 0
    validate_every: int = 0
    checkpoint_every: int = 0
    log_every: int = 10
    device: str = "auto"
    amp: bool = True
    amp_dtype: str = "bfloat16"
    threads: int = 0
    max_minutes: float = 0.0

    def __post_init__(self):
        for name, kind in (("model", ModelConfig), ("data", DataConfig), ("optim", OptimConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} should be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        _int("seed", self.seed, 0)
        _int("epochs", self.epochs, 1)
        for name in ("max_steps", "validate_every", "checkpoint_every", "threads"):
            _int(name, getattr(self, name), 0)
        _int("log_every", self.log_every, 1)
        _float("max_minutes", self.max_minutes, strict=False)
        if self.device not in DEVICES:
            raise ValueError(f"device should be one of {DEVICES}, got {self.device!r}")
        if not isinstance(self.amp, bool):
            raise ValueError(f"amp should be true or false, got {self.amp!r}")
        if self.amp_dtype not in AMP_DTYPES:
            raise ValueError(f"amp_dtype should be one of {AMP_DTYPES}, got {self.amp_dtype!r}")
        workers = self.data.num_workers
        for name in ("validate_every", "checkpoint_every"):
            every = getattr(self, name)
            if workers > 1 and every % workers:
                raise ValueError(
                    f"{name} should be a multiple of data.num_workers ({workers}) so that a resume "
                    f"continues the loader's round-robin exactly, got {every}"
                )
        if self.model.loss.agents == "all" and self.data.view == "agent":
            raise NotImplementedError(
                "model.loss.agents = 'all' with data.view = 'agent' would count each scene's "
                "agents once per sample; use data.view = 'scene'"
            )


# -- dict / TOML conversion ------------------------------------------------------------------


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _build(cls, data: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(names)}")
    return cls(**{k: _tuples(v) for k, v in data.items()})


def model_config_from_dict(data: dict) -> ModelConfig:
    """A ModelConfig from `preset` (default "small") plus field overrides, with nested loss /
    loss.covariance tables."""
    data = dict(data)
    preset = data.pop("preset", "small")
    if preset not in PRESETS:
        raise ValueError(f"model.preset should be one of {sorted(PRESETS)}, got {preset!r}")
    base = PRESETS[preset]
    loss = dict(data.pop("loss", {}))
    cov = dict(loss.pop("covariance", {}))
    cov_cfg = _build(CovarianceConfig, {**dataclasses.asdict(base.loss.covariance), **cov}, "model.loss.covariance")
    loss_fields = {k: v for k, v in dataclasses.asdict(base.loss).items() if k != "covariance"}
    loss_cfg = _build(LossConfig, {**loss_fields, **loss, "covariance": cov_cfg}, "model.loss")
    fields = {k: v for k, v in dataclasses.asdict(base).items() if k != "loss"}
    return _build(ModelConfig, {**fields, **data, "loss": loss_cfg}, "model")


def config_from_dict(data: dict) -> TrainConfig:
    """A TrainConfig from its dict form (the TOML tables; see configs/*.toml).

    Raises:
      ValueError: unknown fields or values that fail the checks.
    """
    data = dict(data)
    model = model_config_from_dict(data.pop("model", {}))
    dcfg = _build(DataConfig, data.pop("data", {}), "data")
    ocfg = _build(OptimConfig, data.pop("optim", {}), "optim")
    return _build(TrainConfig, {**data, "model": model, "data": dcfg, "optim": ocfg}, "config")


def load_config(path: str | Path, overrides: dict | None = None) -> TrainConfig:
    """Reads a TOML training config; `overrides` ({"data": {"train": ...}, "max_steps": 5}) win.

    Relative data paths are taken as relative to the current directory (run from the repo root).

    Raises:
      FileNotFoundError: no such file.
      UserError: the file is not TOML or its values fail the checks (naming the file).
    """
    data = read_toml(path, "config")
    try:
        for key, value in (overrides or {}).items():
            if isinstance(value, dict):
                data[key] = {**data.get(key, {}), **value}
            else:
                data[key] = value
        return config_from_dict(data)
    except (ValueError, NotImplementedError) as err:  # TOML syntax, unknown fields, failed checks: the user's file
        raise UserError(f"{path}: {err}") from err


def _plain(value):
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def config_to_dict(config) -> dict:
    """Plain dict (lists for tuples) of a TrainConfig or ModelConfig: JSON-, TOML- and
    torch.load(weights_only=True)-safe. Model configs come out without `preset`, complete."""
    return _plain(dataclasses.asdict(config))


def model_config_hash(config: ModelConfig) -> str:
    """16 hex digits identifying an architecture (sha256 of its canonical JSON)."""
    text = json.dumps(config_to_dict(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
