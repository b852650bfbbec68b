"""`kraken sweep-sigma`: sweep the covariance scale per object type and write the tuned values into a config.

Examples:
  kraken sweep-sigma --config configs/cpu-small.toml --mode waymo --values 0.25 0.5 1 2 \
      --train T/manifest.json --validation V/manifest.json --truth 'V-raw/*.tfrecord*' \
      --out runs/sigma-waymo --write configs/cpu-small-sigma.toml [--seeds 0 1] [--max-minutes 5]

--mode waymo sweeps model.loss.covariance.sigma (the standard deviation in units of the Waymo
miss threshold), --mode constant sweeps constant_std (metres). Each value is trained once per
seed for all types at once (the loss is a sum over agents and each type has its own decoder,
so one run scores every type); each type then takes the value with the best validation mAP
(averaged over 3/5/8 s and the seeds), ties to the smaller value. The config written is the
base TOML with the covariance table's mode and tuned per-type tuple set. The runs live in
OUT/<value>/seedN (kraken.train.ablation.run_one; finished ones are skipped on a rerun);
OUT/sweep.json and OUT/sweep.png hold the per-type mAP against the value (the paper's sigma figure).
Train environment.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


# kraken.train.sweep.FIELD's keys; kraken.train imports torch, which `kraken --help` must not need.
MODES = ("constant", "waymo")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "sweep-sigma",
        help="tune the covariance scale per object type by validation mAP",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", required=True, help="base training config (TOML)")
    parser.add_argument("--mode", choices=MODES, required=True, help="covariance mode to sweep")
    parser.add_argument("--values", nargs="+", type=float, required=True, help="values to try (> 0)")
    parser.add_argument("--train", required=True, help="training manifest")
    parser.add_argument("--validation", required=True, help="validation manifest")
    parser.add_argument("--truth", required=True, help="validation ground truth (TFRecords) for kraken eval")
    parser.add_argument("--out", required=True, help="folder for the runs, sweep.json and sweep.png")
    parser.add_argument("--write", required=True, help="the tuned config to write")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds per value (0)")
    parser.add_argument("--max-minutes", type=float, help="cap each run's wall time")
    parser.add_argument("--max-steps", type=int, help="cap each run's steps")
    parser.set_defaults(run=run)


def run(args) -> int:
    import tomllib

    from kraken.cli.scoring_files import load_ground_truth
    from kraken.train.ablation import run_one, variant_config
    from kraken.train.sweep import FIELD, TYPES, pick, write_config

    if any(v <= 0 for v in args.values):
        raise UserError(f"--values should all be > 0, got {args.values}")
    base_text = Path(args.config).read_text()
    base = tomllib.loads(base_text)
    run_length = {k: v for k, v in (("max_minutes", args.max_minutes), ("max_steps", args.max_steps)) if v is not None}
    gt = load_ground_truth(args.truth)
    out = Path(args.out)
    scores: dict[float, dict[str, float]] = {}
    for value in args.values:
        changes = {"model": {"loss": {"covariance": {"mode": args.mode, FIELD[args.mode]: [value] * 3}}}}
        per_type: dict[str, list[float]] = {}
        for seed in args.seeds:
            config = variant_config(base, changes, seed, args.train, args.validation, run_length)
            result = run_one(config, out / f"{value:g}" / f"seed{seed}", gt)
            for t in TYPES:
                if t in result:
                    per_type.setdefault(t, []).append(result[t]["mean_average_precision"])
        scores[value] = {t: sum(v) / len(v) for t, v in per_type.items()}
        print(
            f"sweep {args.mode} {FIELD[args.mode]} = {value:g}: "
            + ", ".join(f"{t} mAP {s:.4f}" for t, s in scores[value].items())
        )
    best = pick(scores)
    default = getattr(variant_config(base, {}, 0, args.train, args.validation).model.loss.covariance, FIELD[args.mode])
    tuned = tuple(best[t] if best[t] is not None else default[i] for i, t in enumerate(TYPES))
    note = (
        f"Tuned by kraken sweep-sigma: {FIELD[args.mode]} per type (vehicle, pedestrian, cyclist) by validation "
        f"mAP over {sorted(args.values)}, seeds {args.seeds}."
    )
    Path(args.write).write_text(write_config(base_text, args.mode, tuned, note))
    (out / "sweep.json").write_text(
        json.dumps(
            {"mode": args.mode, "scores": {str(k): v for k, v in scores.items()}, "tuned": dict(zip(TYPES, tuned))},
            indent=1,
        )
        + "\n"
    )
    _plot(scores, out / "sweep.png", args.mode)
    print(f"tuned {FIELD[args.mode]} = {tuned} -> {args.write}; {out / 'sweep.png'}")
    return 0


def _plot(scores, png: Path, mode: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kraken.train.sweep import FIELD, TYPES

    fig, ax = plt.subplots(figsize=(6, 4))
    for t in TYPES:
        pts = [(v, s[t]) for v, s in sorted(scores.items()) if t in s]
        if pts:
            ax.plot(*zip(*pts), marker="o", label=t.replace("TYPE_", "").lower())
    ax.set_xscale("log")
    ax.set_xlabel(FIELD[mode])
    ax.set_ylabel("validation mAP (3/5/8 s mean)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=90, metadata={"Software": None})
    plt.close(fig)
