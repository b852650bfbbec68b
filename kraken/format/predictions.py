"""Prediction files: what `kraken predict` writes and metrics, GMP and submission read (version 2).

A prediction file is one KTB1 bundle (kraken.format.bundle), extension `.ktb`. P = predicted
agents, S = scenarios, K = modes (6), T = future steps (80, at 10 Hz after the current step).

Header meta (JSON object):
    format "kraken-predictions", version 2, split, scenario_ids [S strings],
    model {"name": str, "num_parameters": int, "config_hash": str} (the submission needs the
    parameter count), and anything else the writer adds.
Arrays:
    scenario_index  int32   (P,)          index into meta.scenario_ids
    object_id       int32   (P,)          WOMD track id (not a row index)
    object_type     int8    (P,)          ObjectType
    origin          float64 (S, 2)        each scenario's scene-frame origin, global frame, m
    trajectory      float32 (P, K, T, 2)  mode centres x, y in the scene frame (global axes,
                                          origin at origin[scenario_index]): add origin for the
                                          global frame
    probability     float32 (P, K)        mode confidences in [0, 1], summing to at most 1 per
                                          agent: the mixture weights (sum 1), or a hit-score
                                          model's P(mode k is the first hit) (the rest is
                                          P(no mode hits)); mAP ranks modes across agents by them
    sigma           float32 (P, K, T, 3)  a, b, c of each step's inverse covariance (the loss's
                                          parametrisation), in the agent frame
    heading         float32 (P,)          the agent's heading at the current step (rotates the
                                          agent frame of sigma into the scene frame)
Rows are sorted by (scenario_index, object_id). Readers refuse another format or version; version 1
(probabilities summing to exactly 1) is read as it is a special case of version 2.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.errors import FormatError
from kraken.format.bundle import decode_bundle, decode_bundle_meta, encode_bundle

__all__ = ["PREDICTIONS_FORMAT", "PREDICTIONS_VERSION", "Predictions", "write_predictions", "read_predictions"]

PREDICTIONS_FORMAT = "kraken-predictions"
PREDICTIONS_VERSION = 2
_READABLE_VERSIONS = (1, 2)
_ARRAYS = {
    "scenario_index": (np.int32, ("P",)),
    "object_id": (np.int32, ("P",)),
    "object_type": (np.int8, ("P",)),
    "origin": (np.float64, ("S", 2)),
    "trajectory": (np.float32, ("P", "K", "T", 2)),
    "probability": (np.float32, ("P", "K")),
    "sigma": (np.float32, ("P", "K", "T", 3)),
    "heading": (np.float32, ("P",)),
}


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Predicted modes for many agents of many scenarios (see the module docstring)."""

    scenario_ids: tuple[str, ...]
    scenario_index: np.ndarray
    object_id: np.ndarray
    object_type: np.ndarray
    origin: np.ndarray
    trajectory: np.ndarray
    probability: np.ndarray
    sigma: np.ndarray
    heading: np.ndarray
    split: str = "validation"
    model: dict = dataclasses.field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return len(self.object_id)

    def global_trajectory(self) -> np.ndarray:
        """float64 (P, K, T, 2) mode centres in the global frame."""
        return self.trajectory.astype(np.float64) + self.origin[self.scenario_index][:, None, None, :]

    def validate(self, where: str = "predictions") -> None:
        p, s = len(self.object_id), len(self.scenario_ids)
        k, t = (self.trajectory.shape[1], self.trajectory.shape[2]) if self.trajectory.ndim == 4 else (-1, -1)
        dims = {"P": p, "S": s, "K": k, "T": t}
        for name, (dtype, shape) in _ARRAYS.items():
            value = getattr(self, name)
            want = tuple(dims[d] if isinstance(d, str) else d for d in shape)
            if not isinstance(value, np.ndarray) or value.dtype != np.dtype(dtype) or value.shape != want:
                got = f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
                raise FormatError(f"{where}: {name} should be {np.dtype(dtype)} {want}, got {got}")
        if p and (self.scenario_index.min() < 0 or self.scenario_index.max() >= s):
            raise FormatError(
                f"{where}: scenario_index should be in [0, {s}), got {self.scenario_index.min()}.."
                f"{self.scenario_index.max()}"
            )
        if not np.all(np.isfinite(self.trajectory)) or not np.all(np.isfinite(self.probability)):
            raise FormatError(f"{where}: trajectory or probability holds NaN or inf")
        if p and self.probability.min() < 0:
            bad = int(np.argmin(self.probability.min(axis=1)))
            raise FormatError(f"{where}: probabilities of agent {bad} should be >= 0, got {self.probability[bad]}")
        sums = self.probability.sum(axis=1)
        if p and sums.max() > 1.0 + 1e-3:
            bad = int(np.argmax(sums))
            raise FormatError(f"{where}: probabilities of agent {bad} sum to {sums[bad]}, more than 1")


def write_predictions(path: str, predictions: Predictions) -> None:
    """Writes a prediction file atomically (a temporary name, then rename)."""
    import os

    predictions.validate(str(path))
    order = np.lexsort((predictions.object_id, predictions.scenario_index))
    arrays = {name: getattr(predictions, name) for name in _ARRAYS}
    arrays = {name: (a if name == "origin" else a[order]) for name, a in arrays.items()}
    meta = {
        "format": PREDICTIONS_FORMAT,
        "version": PREDICTIONS_VERSION,
        "split": predictions.split,
        "scenario_ids": list(predictions.scenario_ids),
        "model": dict(predictions.model),
    }
    data = encode_bundle(arrays, shuffle=("trajectory", "sigma", "probability"), meta=meta)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def read_predictions(path: str) -> Predictions:
    """Reads and validates a prediction file.

    Raises:
      FormatError: another format or version, or arrays that break the layout.
    """
    with open(path, "rb") as f:
        data = f.read()
    meta = decode_bundle_meta(data, where=str(path))
    if meta.get("format") != PREDICTIONS_FORMAT or meta.get("version") not in _READABLE_VERSIONS:
        raise FormatError(
            f"{path}: not a {PREDICTIONS_FORMAT} file of version {' or '.join(map(str, _READABLE_VERSIONS))} "
            f"(format {meta.get('format')!r}, version {meta.get('version')!r})"
        )
    arrays = decode_bundle(data, where=str(path))
    missing = sorted(set(_ARRAYS) - set(arrays))
    if missing:
        raise FormatError(f"{path}: missing arrays {missing}")
    predictions = Predictions(
        scenario_ids=tuple(meta["scenario_ids"]),
        split=meta.get("split", ""),
        model=meta.get("model", {}),
        **{name: arrays[name] for name in _ARRAYS},
    )
    predictions.validate(str(path))
    return predictions
