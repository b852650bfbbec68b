"""Benchmark the Kraken model: forward+backward samples/s and parameter counts, as a markdown table.

    .venv-train/bin/python tools/bench_model.py                       # small and paper, CPU
    .venv-train/bin/python tools/bench_model.py --configs tiny,small --batch 4 --agents 64 --iters 5
    .venv-train/bin/python tools/bench_model.py --device cuda --batch 16

A sample is one scene: a --raster-size px raster at 0.75 m/px (default 400, the featurizer's
default; the model takes its raster geometry from the data) and `--agents` real agents, of which
`--predict` are decoded and scored, on synthetic inputs (the cost does not depend on values).
"""

from __future__ import annotations

import argparse
import time
import types

import torch

from kraken.format import RasterGeometry
from kraken.model import PRESETS, ConstantVelocity, Kraken, kraken_nll
from kraken.scene.timeline import FUTURE_STEPS, HISTORY_STEPS


def synthetic_batch(size: int, batch: int, agents: int, predict: int, device: str) -> types.SimpleNamespace:
    """A Batch-shaped namespace of random inputs."""
    g = torch.Generator().manual_seed(0)
    raster_map = (torch.rand(batch, 11, size, size, generator=g) < 0.05).to(torch.uint8)
    raster_velocity = torch.randint(-1000, 1000, (batch, 6, size, size), generator=g, dtype=torch.int16)
    extent = size * 0.75 / 2 * 0.8
    current = torch.cat(
        [
            (torch.rand(batch, agents, 2, generator=g) * 2 - 1) * extent,
            torch.rand(batch, agents, 1, generator=g) * 6 - 3,
            torch.randn(batch, agents, 2, generator=g) * 5,
            torch.rand(batch, agents, 3, generator=g) * 4 + 1,
        ],
        dim=-1,
    )
    slots = torch.arange(agents)[None].expand(batch, agents)
    fields = dict(
        raster_map=raster_map,
        raster_velocity=raster_velocity,
        agent_mask=torch.ones(batch, agents, dtype=torch.bool),
        type=torch.randint(1, 5, (batch, agents), generator=g),
        current=current,
        history=torch.randn(batch, agents, HISTORY_STEPS, 5, generator=g),
        history_valid=torch.ones(batch, agents, HISTORY_STEPS, dtype=torch.bool),
        future=torch.randn(batch, agents, FUTURE_STEPS, 3, generator=g) * 20,
        future_local=torch.randn(batch, agents, FUTURE_STEPS, 3, generator=g) * 20,
        future_valid=torch.ones(batch, agents, FUTURE_STEPS, dtype=torch.bool),
        is_predict=slots < predict,
        is_sdc=slots == 0,
        is_interest=slots < 2,
        difficulty=torch.zeros(batch, agents, dtype=torch.int8),
        origin=torch.zeros(batch, 2, dtype=torch.float64),
        target=torch.full((batch,), -1, dtype=torch.int64),
    )
    return types.SimpleNamespace(
        geometry=RasterGeometry(size, 0.75, False), **{k: v.to(device) for k, v in fields.items()}
    )


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench(model: torch.nn.Module, loss_config, batch, iters: int, device: str) -> float:
    """Forward+backward samples/s (after one warm-up step)."""
    params = [p for p in model.parameters() if p.requires_grad]
    for i in range(iters + 1):
        if i == 1:
            _sync(device)
            start = time.perf_counter()
        out = model(batch)
        loss = kraken_nll(out, batch, loss_config).loss
        if params:
            loss.backward()
            for p in params:
                p.grad = None
    _sync(device)
    return iters * batch.agent_mask.shape[0] / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="small,paper", help=f"comma-separated presets of {sorted(PRESETS)}")
    parser.add_argument("--batch", type=int, default=2, help="scenes per step")
    parser.add_argument("--agents", type=int, default=32, help="real agents per scene (all encoded)")
    parser.add_argument("--predict", type=int, default=8, help="agents per scene decoded and scored")
    parser.add_argument("--iters", type=int, default=2, help="timed steps after one warm-up")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--raster-size", type=int, default=400, help="raster side in pixels (default 400)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.configs.split(",") if n.strip()]
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        parser.error(f"--configs should name presets of {sorted(PRESETS)}, got {unknown}")
    print(
        f"device {args.device}, torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, "
        f"{args.agents} agents/scene ({args.predict} decoded), {args.iters} timed steps\n"
    )
    print("| model | raster | parameters | fwd+bwd samples/s | s/sample |")
    print("| --- | --- | ---: | ---: | ---: |")
    rows = [(name, PRESETS[name]) for name in names]
    for name, config in rows:
        torch.manual_seed(0)
        model = Kraken(config).to(args.device).train()
        batch = synthetic_batch(args.raster_size, args.batch, args.agents, args.predict, args.device)
        rate = bench(model, config.loss, batch, args.iters, args.device)
        count = sum(p.numel() for p in model.parameters())
        print(f"| {name} | {args.raster_size} px | {count:,} | {rate:.2f} | {1 / rate:.2f} |", flush=True)
    batch = synthetic_batch(args.raster_size, args.batch, args.agents, args.predict, args.device)
    rate = bench(ConstantVelocity().to(args.device), rows[0][1].loss, batch, args.iters, args.device)
    print(f"| constant velocity | - | 0 | {rate:.1f} | {1 / rate:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
