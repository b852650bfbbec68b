"""`kraken train`: train a Kraken model from a TOML config (Adam, plateau LR, exact resume, DDP).

Examples:
  kraken train --config configs/cpu-small.toml --out runs/cpu-small
  kraken train --config configs/cpu-small.toml --out runs/cpu-small --resume
  kraken train --config configs/paper.toml --out runs/paper --max-steps 5          # a quick look
  torchrun --nproc_per_node 2 -m kraken train --config configs/cpu-small.toml --out runs/ddp

The output folder gets checkpoint.pt (latest, atomic), best.pt (lowest validation loss),
metrics.jsonl (one JSON record a line) and config.json. --resume continues checkpoint.pt
exactly: same batches, same RNG, same loss curve. Under torchrun (WORLD_SIZE > 1) it runs
DistributedDataParallel (gloo on CPU, nccl on GPU). --train / --validation override the
config's data paths; --max-steps, --epochs its run length.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "train",
        help="train a Kraken model from a TOML config",
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", required=True, help="TOML training config (see configs/)")
    parser.add_argument("--out", default=None, help="output folder (default: runs/<config name>)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--train", default=None, help="override data.train (manifest.json, brace pattern or tar)")
    parser.add_argument("--validation", default=None, help='override data.validation ("" disables validation)')
    parser.add_argument("--max-steps", type=int, default=None, help="override max_steps")
    parser.add_argument("--epochs", type=int, default=None, help="override epochs")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None, help="override device")
    parser.add_argument(
        "--stop-after",
        type=int,
        default=None,
        metavar="STEP",
        help="stop with a checkpoint at this step, as if killed there (for resume checks)",
    )
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from kraken.train import load_config, train

    overrides: dict = {}
    data = {k: v for k, v in (("train", args.train), ("validation", args.validation)) if v is not None}
    if data:
        overrides["data"] = data
    for key in ("max_steps", "epochs", "device"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    config = load_config(args.config, overrides)
    out = args.out or str(Path("runs") / Path(args.config).stem)
    train(config, out, resume=args.resume, stop_at=args.stop_after)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # DistributedDataParallel keeps the gloo process group alive past destroy_process_group
        # (its worker threads stay up), and in ~6 % of exits (torch 2.13) the interpreter's
        # teardown then aborts the rank ("terminate called without an active exception", SIGABRT):
        # torchrun reports a finished run as failed. Everything is written and closed by now; skip
        # the teardown. tools/ddp_exit_check.py measures it again after a torch upgrade.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0
