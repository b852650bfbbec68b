"""GPU readiness of the paper-size Kraken: mixed precision, pinned memory, non-blocking copies, DDP over nccl.

    python tools/gpu_check.py --steps 200                       # one GPU: bf16 autocast, then fp16 + GradScaler
    torchrun --nproc_per_node 1 tools/gpu_check.py --steps 100 --ddp   # DDP over nccl (any GPU count)

Scenes come from kraken.synth featurized at the pipeline's 400 px (no shards needed), collated
into Batches once, pinned, and copied to the GPU with non_blocking=True every step, as the
training loop does. Per precision it prints samples/s over the steps after the first 10
(start-up: cuDNN autotuning, allocator growth), the peak GPU memory
(torch.cuda.max_memory_allocated), and the last loss; it fails on a non-finite loss. tools/gpu_check.sh
runs both forms.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch


def make_batches(scenes: int, batch_size: int, seed: int, pin: bool = True):
    from kraken.data import collate
    from kraken.data.views import items_from_sample
    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.synth import generate_scene

    config = FeaturizeConfig()
    items = []
    for i in range(scenes):
        sample = sample_from_scene(
            generate_scene(seed, "training", 0, i), config, source="synth", record=i, split="training"
        )
        items += items_from_sample(sample, "scene")
    batches = [collate(items[k : k + batch_size]) for k in range(0, len(items) - batch_size + 1, batch_size)]
    return [b.pin_memory() for b in batches] if pin else batches


def run(precision: str, batches, steps: int, device, ddp: bool, preset: str) -> dict:
    from kraken.model import PRESETS, kraken_nll
    from kraken.train.network import build_model, float_output

    torch.manual_seed(0)
    cfg = PRESETS[preset]
    model = build_model(cfg).to(device)
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index]) if ddp else model
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    scaler = torch.amp.GradScaler("cuda") if precision == "fp16" else None
    torch.cuda.reset_peak_memory_stats(device)
    warmup, samples, t0, loss = 10, 0, None, None
    for step in range(steps):
        if step == warmup:
            torch.cuda.synchronize(device)
            t0 = time.perf_counter()
        batch = batches[step % len(batches)].to(device, non_blocking=True)
        with torch.autocast(device_type="cuda", dtype=dtype):
            out = net(batch)
        loss = kraken_nll(float_output(out), batch, cfg.loss).loss
        opt.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            scaler.step(opt)
            scaler.update()
        else:
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
        if step >= warmup:
            samples += len(batch)
    torch.cuda.synchronize(device)
    seconds = time.perf_counter() - t0
    value = float(loss)
    if value != value or abs(value) == float("inf"):
        raise SystemExit(f"gpu_check: {precision} loss is not finite ({value})")
    return {
        "precision": precision,
        "preset": preset,
        "ddp": ddp,
        "steps": steps,
        "samples_per_s": round(samples / seconds, 2),
        "peak_gpu_memory_gib": round(torch.cuda.max_memory_allocated(device) / 2**30, 3),
        "last_loss": round(value, 3),
        "gpu": torch.cuda.get_device_name(device),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--precisions", nargs="+", default=["bf16", "fp16"], choices=["bf16", "fp16"])
    ap.add_argument("--ddp", action="store_true", help="DDP over nccl (run under torchrun)")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("gpu_check: torch sees no CUDA device")
    if args.steps <= 10:
        raise SystemExit(f"--steps should be > 10 (the first 10 are start-up), got {args.steps}")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if args.ddp:
        torch.distributed.init_process_group("nccl")
    device = torch.device("cuda", local_rank)
    torch.cuda.set_device(device)
    batches = make_batches(args.scenes, args.batch_size, seed=local_rank)
    for precision in args.precisions:
        result = run(precision, batches, args.steps, device, args.ddp, args.preset)
        result["rank"] = local_rank
        print("gpu_check:", json.dumps(result), flush=True)
    if args.ddp:
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
