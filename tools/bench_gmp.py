"""Does Greedy Mode Processing raise mAP? Synthetic validation scenes, constant-velocity modes.

Usage:
  .venv-train/bin/python tools/bench_gmp.py [--scenes 200] [--seed 0] [--json out.json]

Builds kraken.synth validation scenes (generate_scene(seed, "validation", 0, i)), predicts
each tracks_to_predict agent with 6 constant-velocity modes perturbed in speed and yaw rate
(half of them near-duplicates of an earlier mode) plus noise
(kraken.metrics.synthetic.synthetic_predictions), tunes GMP per type on the first half of the scenes
(kraken.metrics.tune.tune_gmp) and reports raw vs GMP mAP / soft mAP on the second half, and
with the default GMP settings on all scenes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from kraken.format.predictions import Predictions
from kraken.metrics.eval import metrics_summary, score_predictions
from kraken.metrics.gmp import GmpConfig
from kraken.metrics.ground_truth import ground_truth_from_scene
from kraken.metrics.synthetic import synthetic_predictions
from kraken.metrics.tune import gmp_config_to_dict, tune_gmp
from kraken.synth import generate_scene


def subset(pred: Predictions, scenarios: set[int]) -> Predictions:
    import dataclasses

    keep = np.isin(pred.scenario_index, sorted(scenarios))
    return dataclasses.replace(
        pred,
        **{
            k: getattr(pred, k)[keep]
            for k in ("scenario_index", "object_id", "object_type", "trajectory", "probability", "sigma", "heading")
        },
    )


def scores(pred, gt, gmp=None) -> dict:
    s = metrics_summary(score_predictions(pred, gt, gmp=gmp))
    return {
        "mAP": s["average"]["mean_average_precision"],
        "soft_mAP": s["average"]["soft_mean_average_precision"],
        "miss_rate": s["average"]["miss_rate"],
        "min_ade": s["average"]["min_ade"],
        "by_type_mAP": {t: v["mean_average_precision"] for t, v in s["by_type"].items()},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json")
    args = parser.parse_args()
    t0 = time.time()
    scenes = [generate_scene(args.seed, "validation", 0, i) for i in range(args.scenes)]
    gt = {s.scenario_id: ground_truth_from_scene(s) for s in scenes}
    pred = synthetic_predictions(scenes, seed=args.seed)
    half = args.scenes // 2
    tune_part, test_part = subset(pred, set(range(half))), subset(pred, set(range(half, args.scenes)))
    t1 = time.time()
    config, report = tune_gmp(tune_part, gt)
    t2 = time.time()
    out = {
        "scenes": args.scenes,
        "agents": int(pred.num_agents),
        "seed": args.seed,
        "held_out": {
            "raw": scores(test_part, gt),
            "gmp_tuned": scores(test_part, gt, config),
            "gmp_default": scores(test_part, gt, GmpConfig()),
        },
        "all": {"raw": scores(pred, gt), "gmp_default": scores(pred, gt, GmpConfig())},
        "tuned_config": gmp_config_to_dict(config),
        "seconds": {"scenes": round(t1 - t0, 1), "tune": round(t2 - t1, 1), "total": round(time.time() - t0, 1)},
    }
    h = out["held_out"]
    print(
        f"{args.scenes} scenes, {pred.num_agents} agents; GMP tuned on scenes 0..{half - 1}, scored on "
        f"{half}..{args.scenes - 1}"
    )
    print(
        f"held-out mAP raw {h['raw']['mAP']:.4f} -> tuned GMP {h['gmp_tuned']['mAP']:.4f} "
        f"({h['gmp_tuned']['mAP'] - h['raw']['mAP']:+.4f}); soft mAP {h['raw']['soft_mAP']:.4f} -> "
        f"{h['gmp_tuned']['soft_mAP']:.4f}; miss rate {h['raw']['miss_rate']:.4f} -> "
        f"{h['gmp_tuned']['miss_rate']:.4f}"
    )
    a = out["all"]
    print(
        f"all scenes mAP raw {a['raw']['mAP']:.4f} -> default GMP {a['gmp_default']['mAP']:.4f} "
        f"({a['gmp_default']['mAP'] - a['raw']['mAP']:+.4f})"
    )
    print(
        f"held-out mAP with default GMP {h['gmp_default']['mAP']:.4f} "
        f"({h['gmp_default']['mAP'] - h['raw']['mAP']:+.4f})"
    )
    print("tuned:", json.dumps(out["tuned_config"]))
    print(f"time: {out['seconds']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
