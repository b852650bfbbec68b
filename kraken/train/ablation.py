"""Ablations: named variants of one base config, trained over seeds, predicted, scored, tabulated.

    from kraken.cli.scoring_files import load_ground_truth
    from kraken.train.ablation import VARIANTS, run_ablation, markdown_table
    results = run_ablation("configs/cpu-small.toml", ["baseline", "no_mode_transformer"], seeds=[0, 1, 2],
                           train="T/manifest.json", validation="V/manifest.json",
                           truth=load_ground_truth("V-raw/*.tfrecord*"), out="runs/ablate")
    print(markdown_table(results))

A variant is a deep override of the base config's tables (VARIANTS), or, for the eval-time
ones (`gmp`), a way of scoring another variant's checkpoints. Every run writes its own folder
(out/variant/seedN: the training run, predictions.ktb, metrics.json) and is skipped when its
metrics.json exists, so an interrupted ablation resumes where it stopped.
"""

from __future__ import annotations

import copy
import io
import json
import math
import tomllib
from pathlib import Path

from kraken.errors import UserError

__all__ = [
    "VARIANTS",
    "EVAL_VARIANTS",
    "deep_merge",
    "variant_config",
    "run_one",
    "run_ablation",
    "aggregate",
    "markdown_table",
    "plot_validation",
]

# The paper's ablation directions (Table of ablations), as overrides of the base config.
VARIANTS: dict[str, dict] = {
    "baseline": {},
    "no_mode_transformer": {"model": {"use_mode_transformer": False}},
    "cov_waymo": {"model": {"loss": {"covariance": {"mode": "waymo"}}}},
    "cov_constant": {"model": {"loss": {"covariance": {"mode": "constant"}}}},
    "cov_trainable": {"model": {"loss": {"covariance": {"mode": "trainable"}}}},
    "cov_trainable_min": {"model": {"loss": {"covariance": {"mode": "trainable_min"}}}},
    "r1": {"model": {"loss": {"power": 1.0}}},
    "r2": {"model": {"loss": {"power": 2.0}}},
    "loss_all_agents": {"model": {"decode_agents": "all", "encode_agents": "all", "loss": {"agents": "all"}}},
    "shared_decoder": {"model": {"per_type_decoders": False}},
    "encode_all_agents": {"model": {"encode_agents": "all"}},
    "no_cv_anchor": {"model": {"cv_anchor": False}},
    "no_agent_attributes": {"model": {"agent_attributes": False}},
    "hit_scores": {"model": {"hit_scores": True}},
    "no_hit_scores": {"model": {"hit_scores": False}},
    "cv_mode": {"model": {"cv_mode": True}},
    "no_cv_mode": {"model": {"cv_mode": False}},
}
# Scored from another variant's checkpoints: name -> (trained variant, GMP on).
EVAL_VARIANTS: dict[str, tuple[str, bool]] = {"gmp": ("baseline", True)}
METRICS = ("min_ade", "min_fde", "miss_rate", "mean_average_precision")


def deep_merge(base: dict, changes: dict) -> dict:
    """base with changes applied table by table (nested dicts merge, other values replace)."""
    out = copy.deepcopy(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def variant_config(
    base: str | Path | dict, changes: dict, seed: int, train: str, validation: str, run_length: dict | None = None
):
    """The TrainConfig of one run: base TOML (or its dict) + changes + seed, data paths and run length."""
    from kraken.train.config import config_from_dict

    if not isinstance(base, dict):
        with open(base, "rb") as f:
            base = tomllib.load(f)
    data = deep_merge(base, changes)
    data = deep_merge(
        data, {"seed": int(seed), "data": {"train": train, "validation": validation}, **(run_length or {})}
    )
    return config_from_dict(data)


def _summary(metrics_json: dict) -> dict:
    out = {"average": {k: metrics_json["average"][k] for k in METRICS}}
    for t, row in metrics_json["by_type"].items():
        out[t] = {k: row[k] for k in METRICS}
    return out


def run_one(config, out: Path, truth, gmp: bool = False, checkpoint: Path | None = None) -> dict:
    """Trains (unless `checkpoint` is given), predicts best.pt over the validation shards, scores it.

    Returns:
      {"average": {metric: value}, "TYPE_VEHICLE": {...}, ...} (also written to out/metrics.json).
    """
    from kraken.format.predictions import write_predictions
    from kraken.metrics.eval import metrics_summary, score_predictions
    from kraken.metrics.gmp import GmpConfig
    from kraken.train.loop import train
    from kraken.train.predict import load_predictor, predict_shards

    out.mkdir(parents=True, exist_ok=True)
    done = out / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text())
    if checkpoint is None:
        log = io.StringIO()
        train(config, out, stream=log)
        (out / "train.log").write_text(log.getvalue())
        checkpoint = out / "best.pt"
    predictions, _ = predict_shards(load_predictor(str(checkpoint)), config.data.validation)
    write_predictions(str(out / "predictions.ktb"), predictions)
    metrics = metrics_summary(score_predictions(predictions, truth, gmp=GmpConfig() if gmp else None))
    result = _summary(metrics)
    done.write_text(json.dumps(result, indent=1) + "\n")
    return result


def run_ablation(
    base,
    variants,
    seeds,
    train: str,
    validation: str,
    truth: dict,
    out: str | Path,
    run_length: dict | None = None,
    say=print,
) -> dict:
    """Every variant over every seed; returns {variant: {seed: run_one's result}}.

    Args:
      base: the base TOML config.
      variants: names from VARIANTS or EVAL_VARIANTS.
      seeds: training seeds.
      train, validation: shard manifests.
      truth: the validation ground truth, GroundTruth by scenario id (kraken.cli.scoring_files
        loads it from the validation TFRecords or shards).
      out: the ablation folder.
      run_length: top-level overrides of every run (e.g. {"max_minutes": 5}).
    """
    unknown = sorted(set(variants) - set(VARIANTS) - set(EVAL_VARIANTS))
    if unknown:
        raise UserError(f"variants should be among {sorted(VARIANTS) + sorted(EVAL_VARIANTS)}, got {unknown}")
    out = Path(out)
    results: dict = {}
    order = [v for v in variants if v in VARIANTS] + [v for v in variants if v in EVAL_VARIANTS]
    for name in order:
        trained, gmp = EVAL_VARIANTS.get(name, (name, False))
        for seed in seeds:
            config = variant_config(base, VARIANTS[trained], seed, train, validation, run_length)
            ckpt = out / trained / f"seed{seed}" / "best.pt" if name in EVAL_VARIANTS else None
            if ckpt is not None and not ckpt.is_file():
                run_one(config, out / trained / f"seed{seed}", truth)
            result = run_one(config, out / name / f"seed{seed}", truth, gmp=gmp, checkpoint=ckpt)
            results.setdefault(name, {})[seed] = result
            say(f"ablate: {name} seed {seed}: " + ", ".join(f"{k} {v:.4f}" for k, v in result["average"].items()))
    return results


def aggregate(results: dict) -> dict:
    """{variant: {group: {metric: (mean, std over seeds, n)}}}; std is the sample std (0 for one seed)."""
    out = {}
    for name, by_seed in results.items():
        groups = {}
        for result in by_seed.values():
            for group, row in result.items():
                for metric, value in row.items():
                    groups.setdefault(group, {}).setdefault(metric, []).append(value)
        out[name] = {g: {m: (sum(v) / len(v), _std(v), len(v)) for m, v in rows.items()} for g, rows in groups.items()}
    return out


def _std(values: list[float]) -> float:
    if len(values) < 2:
        return 0.0
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def markdown_table(results: dict, group: str = "average") -> str:
    """mean ± std over seeds of minADE, minFDE, miss rate, mAP per variant, for one group
    ("average" or a type such as "TYPE_VEHICLE")."""
    agg = aggregate(results)
    head = "| variant | seeds | minADE | minFDE | miss rate | mAP |\n| --- | ---: | ---: | ---: | ---: | ---: |"
    rows = []
    for name, groups in agg.items():
        row = groups.get(group)
        if row is None:
            continue
        n = next(iter(row.values()))[2]
        cells = " | ".join(f"{row[m][0]:.3f} ± {row[m][1]:.3f}" for m in METRICS)
        rows.append(f"| {name} | {n} | {cells} |")
    return "\n".join([head, *rows])


def plot_validation(out: str | Path, png: str | Path, variants=None) -> Path:
    """The curves of every trained run under an ablation folder, one PNG: one line a variant
    (the mean over its seeds) with the seeds' min-max band."""
    from kraken.train.plot import plot_runs, read_metrics

    out = Path(out)
    runs: dict[str, list] = {}
    for path in sorted(out.glob("*/seed*/metrics.jsonl")):
        variant = path.parent.parent.name
        if variants is None or variant in variants:
            runs.setdefault(variant, []).append(read_metrics(path))
    seeds = sorted({len(v) for v in runs.values()})
    return plot_runs(
        {f"{k} ({len(v)})" if len(seeds) > 1 else k: v for k, v in runs.items()},
        png,
        title=f"{out}: mean over {'/'.join(map(str, seeds))} seeds, band = min-max",
    )
