"""Checkpoints: written atomically (temporary file, fsync, os.replace), read with weights_only=True.

A checkpoint is a dict of tensors and plain Python types only, so torch.load(weights_only=True)
reads it (no pickled classes run on load):

    {"version": 2, "step": int, "epoch": int, "config": TrainConfig as a plain dict,
     "model": state_dict, "optimizer": state_dict, "scheduler": state_dict,
     "scaler": state_dict or None, "data": StreamPosition.to_dict() or None,
     "rng": {"python": ..., "numpy": ..., "torch": ByteTensor, "cuda": [ByteTensor] or []},
     "best_val_loss": float or None, "num_parameters": int, "model_name": str, "config_hash": str,
     "raster_geometry": RasterGeometry.to_meta() of the training data, or None before any batch}

Version 2 added raster_geometry: the model's raster is the data's, so the checkpoint keeps what
it was trained on and training (resume) and prediction refuse data of another geometry.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from kraken.errors import UserError

__all__ = ["CHECKPOINT_VERSION", "save_checkpoint", "load_checkpoint", "rng_state", "set_rng_state"]

CHECKPOINT_VERSION = 2


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Writes `state` to `path` atomically: a reader (or a resume after a kill at any moment)
    sees either the previous checkpoint or this one, never a partial file.

    The temporary file lives in the same folder (os.replace is atomic only within a file
    system) and is fsynced before the rename, so the rename never exposes unwritten data.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    # Make the rename itself durable.
    try:
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Reads a checkpoint with torch.load(weights_only=True).

    Raises:
      FileNotFoundError: no file at `path`.
      ValueError: not a checkpoint of CHECKPOINT_VERSION.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint should be a file, got {str(path)!r} (not found)")
    state = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        got = state.get("version") if isinstance(state, dict) else type(state).__name__
        raise UserError(
            f"checkpoint {str(path)!r} should be a Kraken training checkpoint of version "
            f"{CHECKPOINT_VERSION}, got version {got!r}"
        )
    return state


def rng_state() -> dict:
    """The python, numpy and torch (CPU and CUDA) RNG states as plain types and tensors."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": _listify(random.getstate()),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(np.asarray(keys, np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict) -> None:
    """Restores what rng_state returned."""
    random.setstate(_tuplify(state["python"]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _listify(value):
    return [_listify(v) for v in value] if isinstance(value, (tuple, list)) else value


def _tuplify(value):
    return tuple(_tuplify(v) for v in value) if isinstance(value, list) else value
