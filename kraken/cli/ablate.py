"""`kraken ablate`: train named variants of one config over seeds, predict, score, tabulate.

Examples:
  kraken ablate --config configs/cpu-small.toml --train T/manifest.json --validation V/manifest.json \
      --truth 'V-raw/*.tfrecord*' --out runs/ablate --seeds 0 1 2 \
      --variants baseline no_mode_transformer cov_constant cov_trainable cov_trainable_min gmp
  kraken ablate ... --max-minutes 5          # every run cut at 5 minutes of training
  kraken ablate --list                       # the variants and what each changes

Writes OUT/VARIANT/seedN/ (the run, predictions.ktb, metrics.json; finished runs are skipped on
a rerun), OUT/ablation.md (mean ± std over seeds of minADE, minFDE, miss rate and mAP, averaged
over types and 3/5/8 s, then per type), OUT/ablation.json and OUT/validation.png (the validation
curves of every run).
"""

from __future__ import annotations

import json
from pathlib import Path

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "ablate", help="train and score named variants of a config over seeds", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--config", help="the base TOML config")
    parser.add_argument("--train", help="training shards (manifest.json)")
    parser.add_argument("--validation", help="validation shards (manifest.json)")
    parser.add_argument("--truth", help="validation ground truth for kraken eval (TFRecords or *.zarr)")
    parser.add_argument("--out", default="runs/ablate", help="ablation folder (runs/ablate)")
    parser.add_argument("--variants", nargs="+", default=["baseline"], metavar="NAME", help="variants (see --list)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], metavar="N", help="training seeds (0)")
    parser.add_argument("--max-minutes", type=float, help="override every run's max_minutes")
    parser.add_argument("--max-steps", type=int, help="override every run's max_steps")
    parser.add_argument("--list", action="store_true", help="print the variants and exit")
    parser.set_defaults(run=run)


def run(args) -> int:
    from kraken.cli.scoring_files import load_ground_truth
    from kraken.train.ablation import EVAL_VARIANTS, VARIANTS, markdown_table, plot_validation, run_ablation

    if args.list:
        for name, changes in VARIANTS.items():
            print(f"{name:<22} {json.dumps(changes)}")
        for name, (trained, _gmp) in EVAL_VARIANTS.items():
            print(f"{name:<22} scores {trained}'s checkpoints with GMP (default GmpConfig)")
        return 0
    missing = [n for n in ("config", "train", "validation", "truth") if not getattr(args, n)]
    if missing:
        raise UserError(f"kraken ablate needs --{', --'.join(missing)}")
    run_length = {}
    if args.max_minutes is not None:
        run_length["max_minutes"] = args.max_minutes
    if args.max_steps is not None:
        run_length["max_steps"] = args.max_steps
    truth = load_ground_truth(args.truth)
    results = run_ablation(
        args.config, args.variants, args.seeds, args.train, args.validation, truth, args.out, run_length
    )
    out = Path(args.out)
    groups = ["average"] + sorted({g for r in results.values() for s in r.values() for g in s if g != "average"})
    text = [
        f"# Ablation of {args.config}",
        "",
        f"Seeds {args.seeds}; metrics of best.pt on {args.validation} (kraken eval, mean ± std over seeds).",
        "",
    ]
    for group in groups:
        text += [f"## {group}", "", markdown_table(results, group), ""]
    (out / "ablation.md").write_text("\n".join(text))
    (out / "ablation.json").write_text(json.dumps(results, indent=1) + "\n")
    png = plot_validation(out, out / "validation.png", variants=set(args.variants))
    print(markdown_table(results))
    print(f"ablate: {out / 'ablation.md'}, {png}")
    return 0
