"""GMP tuning: pick the criterion, threshold and elimination option per object type by mAP.

The metrics pool per object type, and GMP of one type does not touch the others, so one
evaluation per candidate setting (applied to every type at once) gives every type's score;
each type takes its best candidate (ties: the earlier candidate, "off" first). The score of
a type is its mAP (or soft mAP) averaged over the measurement steps.

GmpConfig as data: gmp_config_to_dict / gmp_config_from_dict (JSON objects
{"vehicle": {"criterion": "final", "threshold": 1.0, "elimination": "keep_most_probable"},
"pedestrian": ..., "cyclist": ...}; a "metrics" key may hold a MotionMetricsConfig in
config_from_dict form, default the challenge config).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig, config_from_dict
from kraken.metrics.gmp import Criterion, Elimination, GmpConfig, GmpTypeConfig
from kraken.scene.codes import ObjectType

__all__ = ["DEFAULT_THRESHOLDS", "gmp_config_to_dict", "gmp_config_from_dict", "candidates", "tune_gmp"]

DEFAULT_THRESHOLDS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
_TYPES = {t.name.lower(): t for t in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST)}
_OFF = GmpTypeConfig(threshold=0.0)


def _type_to_dict(c: GmpTypeConfig) -> dict:
    return {"criterion": c.criterion.value, "threshold": float(c.threshold), "elimination": c.elimination.value}


def gmp_config_to_dict(config: GmpConfig) -> dict:
    out = {name: _type_to_dict(getattr(config, name)) for name in _TYPES}
    if config.metrics != CHALLENGE_CONFIG:
        m = config.metrics
        out["metrics"] = {f.name: getattr(m, f.name) for f in dataclasses.fields(m) if f.name != "step_configurations"}
        out["metrics"]["step_configurations"] = [dataclasses.asdict(s) for s in m.step_configurations]
    return out


def gmp_config_from_dict(data: dict) -> GmpConfig:
    """Inverse of gmp_config_to_dict; missing types get the GmpTypeConfig defaults.

    Raises:
      ValueError: unknown keys or values.
    """
    extra = set(data) - set(_TYPES) - {"metrics", "tuning"}
    if extra:
        raise ValueError(f"GMP config: unknown keys {sorted(extra)} (known: {sorted(_TYPES)}, metrics)")
    kwargs = {}
    for name in _TYPES:
        if name in data:
            d = data[name]
            bad = set(d) - {"criterion", "threshold", "elimination"}
            if bad:
                raise ValueError(f"GMP config {name}: unknown keys {sorted(bad)}")
            kwargs[name] = GmpTypeConfig(**d)
    if "metrics" in data:
        kwargs["metrics"] = config_from_dict(data["metrics"])
    return GmpConfig(**kwargs)


def candidates(thresholds=DEFAULT_THRESHOLDS, criteria=tuple(Criterion), eliminations=tuple(Elimination)):
    """The candidate settings: "off" first, then every (criterion, threshold, elimination)."""
    out = [_OFF]
    for c, t, e in itertools.product(criteria, thresholds, eliminations):
        if t > 0:
            out.append(GmpTypeConfig(Criterion(c), float(t), Elimination(e)))
    return out


def _type_scores(metrics, metric: str, num_steps: int) -> np.ndarray:
    values = getattr(metrics, metric).reshape(3, num_steps)
    seen = metrics.valid.reshape(3, num_steps)
    return np.where(seen.any(1), np.where(seen, values, 0).sum(1) / np.maximum(seen.sum(1), 1), np.nan)


def tune_gmp(
    predictions,
    ground_truth,
    thresholds=DEFAULT_THRESHOLDS,
    criteria=tuple(Criterion),
    eliminations=tuple(Elimination),
    metric: str = "mean_average_precision",
    config: MotionMetricsConfig = CHALLENGE_CONFIG,
    progress=None,
):
    """Best GMP setting per type on a validation prediction file.

    Args:
      predictions: kraken.format.predictions.Predictions (validation, with ground truth).
      ground_truth: GroundTruth by scenario id (kraken.metrics.ground_truth).
      metric: "mean_average_precision" or "soft_mean_average_precision".
      progress: called as progress(i, n, candidate, scores) after each candidate.

    Returns:
      (GmpConfig, report) where report = {"metric", "raw": {type: score}, "best": {type:
      score}, "candidates": [{"setting": {...}, "scores": {type: score}}, ...]}.
    """
    from kraken.metrics.eval import apply_gmp, marginal_batches
    from kraken.metrics.motion import MotionMetricsAccumulator

    if metric not in ("mean_average_precision", "soft_mean_average_precision"):
        raise ValueError(f"metric should be mean_average_precision or soft_mean_average_precision, got {metric!r}")
    num_steps = len(config.step_configurations)
    cands = candidates(thresholds, criteria, eliminations)
    table = []
    for n, cand in enumerate(cands):
        gmp = GmpConfig(vehicle=cand, pedestrian=cand, cyclist=cand, metrics=config)
        traj, prob = (None, None) if cand.threshold == 0 else apply_gmp(predictions, ground_truth, gmp)[:2]
        acc = MotionMetricsAccumulator(config)
        for batch in marginal_batches(predictions, ground_truth, traj, prob, config=config):
            acc.add(batch)
        scores = _type_scores(acc.result(), metric, num_steps)
        table.append(scores)
        if progress is not None:
            progress(n, len(cands), cand, scores)
    table = np.array(table)  # [candidates, 3]
    best, report_best, raw = {}, {}, {}
    for name, t in _TYPES.items():
        col = table[:, t - 1]
        raw[name] = None if np.isnan(col[0]) else float(col[0])
        if np.all(np.isnan(col)):
            best[name] = _OFF
            report_best[name] = None
            continue
        i = int(np.nanargmax(col))
        best[name], report_best[name] = cands[i], float(col[i])
    report = {
        "metric": metric,
        "raw": raw,
        "best": report_best,
        "candidates": [
            {
                "setting": _type_to_dict(c),
                "scores": {n: (None if np.isnan(s[t - 1]) else float(s[t - 1])) for n, t in _TYPES.items()},
            }
            for c, s in zip(cands, table)
        ],
    }
    return GmpConfig(metrics=config, **best), report
