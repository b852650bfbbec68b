"""Training throughput (samples/s, forward + backward + Adam step) of a training config on this machine.

    .venv-train/bin/python tools/train_throughput.py configs/small.toml configs/paper.toml --device cpu --batch-size 2

Runs `steps` optimizer steps of each config on its training shards (no validation, into a
temporary folder) and reports the mean rate over the steps after the first (the first pays
for start-up and allocation).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("configs", nargs="+")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--train", default=None, help="override data.train")
    args = parser.parse_args(argv)

    from kraken.train import load_config, train

    for path in args.configs:
        data = {"batch_size": args.batch_size, "num_workers": 0, "validation": ""}
        if args.train:
            data["train"] = args.train
        config = load_config(
            path,
            {
                "data": data,
                "max_steps": args.steps,
                "log_every": 1,
                "device": args.device,
                "validate_every": 0,
                "checkpoint_every": 0,
            },
        )
        with tempfile.TemporaryDirectory() as out:
            summary = train(config, out, stream=io.StringIO())
            records = [json.loads(line) for line in open(f"{out}/metrics.jsonl") if '"train"' in line]
        rates = [r["samples_per_s"] for r in records[1:]] or [records[0]["samples_per_s"]]
        result = {
            "config": path,
            "device": args.device,
            "batch_size": args.batch_size,
            "num_parameters": summary["num_parameters"],
            "samples_per_s": round(sum(rates) / len(rates), 3),
            "steps_timed": len(rates),
        }
        print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
