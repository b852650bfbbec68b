"""The training loop: Adam + ReduceLROnPlateau, periodic validation, atomic exact-resume
checkpoints, DDP under torchrun, mixed precision on GPU, JSONL metrics.

    from kraken.train import load_config, train
    summary = train(load_config("configs/cpu-small.toml"), "runs/cpu-small")
    summary = train(config, "runs/cpu-small", resume=True)      # continues runs/cpu-small/checkpoint.pt

Output folder:
    checkpoint.pt    the latest state (written atomically; what --resume reads)
    best.pt          the state with the lowest validation loss so far
    metrics.jsonl    one JSON object a line: kind "start" / "train" / "val" / "end"
    tensorboard/     the same train and val figures as TensorBoard event files
    config.json      the resolved TrainConfig

Exact resume. A checkpoint holds the model, Adam, the scheduler, the GradScaler, the step and
epoch, the python / numpy / torch RNG states, and the data position: for every (rank, worker)
stream of the epoch, how many items the loop received (kraken.data.position). ShardStream
regenerates each stream and skips that many, so a resumed run sees the batches the original
would have seen next, in the same order (see TrainConfig.checkpoint_every for workers), and with
the same RNG states its loss curve continues the original's exactly (tested on CPU).
DataLoaders get their own generator, so creating one does not advance the global torch RNG.

DDP. Under torchrun (WORLD_SIZE > 1) the loop joins the process group (gloo on CPU, nccl on
cuda), wraps the model in DistributedDataParallel, and every rank streams its own shards. Ranks
agree each step on whether all of them still have a batch, so an epoch ends on every rank at
once (the ranks' shares may differ by a batch). Validation sums over ranks. At every checkpoint
the ranks compare a fingerprint of their parameters and stop on a mismatch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from kraken.data import PositionTracker, ShardStream, StreamPosition, collate, gather_position
from kraken.model import kraken_nll
from kraken.train.checkpoint import CHECKPOINT_VERSION, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from kraken.train.config import OptimConfig, TrainConfig, config_from_dict, config_to_dict, model_config_hash
from kraken.train.log import MetricsLog, progress_line
from kraken.train.modeling import build_model, evaluate, float_output, num_parameters

__all__ = ["train", "plateau_scheduler", "MODEL_NAME", "CHECKPOINT_NAME", "BEST_NAME", "METRICS_NAME", "RESUMABLE_CHANGES"]

MODEL_NAME = "kraken"
CHECKPOINT_NAME = "checkpoint.pt"
BEST_NAME = "best.pt"
METRICS_NAME = "metrics.jsonl"
# Fields a resumed run may change: they do not change what is computed, only how long it runs,
# how often it talks and where.
RESUMABLE_CHANGES = ("epochs", "max_steps", "log_every", "device", "threads", "max_minutes")


@dataclasses.dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owned: bool = False  # we initialised the process group (and destroy it)

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def _setup_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    owned = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")
        owned = True
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), owned)


def _device(config: TrainConfig, local_rank: int) -> torch.device:
    kind = config.device
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device should be 'cpu' or 'auto' here: device = 'cuda' but torch sees no CUDA device")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _all_sum(values: list[float], ddp: _Dist) -> list[float]:
    if not ddp.active:
        return values
    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t)
    return t.tolist()


def _everyone_has_batch(has: bool, ddp: _Dist) -> bool:
    if not ddp.active:
        return has
    t = torch.tensor([1 if has else 0], dtype=torch.int64)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def _fingerprint(model: torch.nn.Module) -> float:
    """A cheap parameter fingerprint (float64 sum of |p| and of p * index) to compare ranks."""
    total = 0.0
    for i, p in enumerate(model.parameters()):
        d = p.detach().double()
        total += float(d.abs().sum()) + (i + 1) * float(d.sum())
    return total


def _check_ranks_agree(model: torch.nn.Module, ddp: _Dist) -> float:
    fp = _fingerprint(model)
    if ddp.active:
        out = [None] * ddp.world
        dist.all_gather_object(out, fp)
        if any(abs(v - out[0]) > 1e-9 * max(1.0, abs(out[0])) for v in out):
            raise RuntimeError(f"DDP ranks disagree on the parameters (fingerprints {out})")
    return fp


def _check_resumable(saved: dict, config: TrainConfig) -> None:
    now = config_to_dict(config)
    diffs = [f"{k}: {saved.get(k)!r} saved, {v!r} now" for k, v in now.items()
             if k not in RESUMABLE_CHANGES and saved.get(k) != v]
    if diffs:
        raise ValueError("resume needs the configuration the checkpoint was trained with, except "
                         f"{', '.join(RESUMABLE_CHANGES)}; differences: " + "; ".join(diffs))


def plateau_scheduler(optimizer: torch.optim.Optimizer, optim: OptimConfig):
    """ReduceLROnPlateau as the paper has it: a validation counts as better only when it beats
    the best so far by optim.plateau_threshold in absolute terms (Keras' min_delta). A relative
    threshold (best * (1 - thr)) misbehaves on the NLL, which can be negative: there it accepts
    a slightly worse loss as an improvement."""
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, mode="min", factor=optim.plateau_factor, patience=optim.plateau_patience,
        threshold=optim.plateau_threshold, threshold_mode="abs", min_lr=optim.min_lr)


def _autocast_factory(config: TrainConfig, device: torch.device):
    if device.type != "cuda" or not config.amp:
        return None
    dtype = torch.bfloat16 if config.amp_dtype == "bfloat16" else torch.float16
    return lambda: torch.autocast(device_type="cuda", dtype=dtype)


def train(config: TrainConfig, out_dir: str | Path, resume: bool = False, stop_at: int | None = None,
          stream=sys.stdout) -> dict:
    """Trains a Kraken model; see the module docstring.

    Args:
      config: the run.
      out_dir: where checkpoints and metrics go (created).
      resume: continue from out_dir/checkpoint.pt (which must exist).
      stop_at: stop (with a checkpoint) once the step count reaches this, as if killed there
        after the checkpoint; None: run to max_steps / the last epoch.
      stream: where the progress lines go (rank 0 only).

    Returns:
      {"step", "epoch", "train_losses" [(step, loss) of each log record], "val" [val records],
       "num_parameters", "best_val_loss", "seconds"} (on every rank; val figures are global).

    Raises:
      FileNotFoundError: resume without a checkpoint.
      ValueError: a resume with another configuration, or data that does not fit the model.
    """
    out_dir = Path(out_dir)
    ddp = _setup_distributed("cuda" if config.device == "cuda" or (config.device == "auto"
                                                                   and torch.cuda.is_available()) else "cpu")
    try:
        return _train(config, out_dir, resume, stop_at, stream, ddp)
    finally:
        if ddp.owned:
            dist.destroy_process_group()


def _train(config, out_dir, resume, stop_at, stream, ddp: _Dist) -> dict:
    start_time = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    device = _device(config, ddp.local_rank)
    say = (lambda *a: print(*a, file=stream, flush=True)) if ddp.main else (lambda *a: None)

    _seed_everything(config.seed)
    model = build_model(config.model, config.data.raster_pool).to(device)
    n_params = num_parameters(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.optim.lr, betas=config.optim.betas,
                                 weight_decay=config.optim.weight_decay)
    scheduler = plateau_scheduler(optimizer, config.optim)
    autocast = _autocast_factory(config, device)
    scaler = torch.amp.GradScaler("cuda") if autocast is not None and config.amp_dtype == "float16" else None

    train_ds = ShardStream(config.data.train, view=config.data.view, seed=config.seed,
                           shuffle_buffer=config.data.shuffle_buffer, rank=ddp.rank, world_size=ddp.world)
    loader = DataLoader(train_ds, batch_size=config.data.batch_size, num_workers=config.data.num_workers,
                        collate_fn=collate, pin_memory=device.type == "cuda",
                        generator=torch.Generator().manual_seed(config.seed))
    val_loader = None
    if config.data.validation:
        val_ds = ShardStream(config.data.validation, view="scene", seed=config.seed, shuffle_shards=False,
                             shuffle_buffer=0, rank=ddp.rank, world_size=ddp.world)
        val_loader = DataLoader(val_ds, batch_size=config.data.val_batch_size, num_workers=config.data.num_workers,
                                collate_fn=collate, pin_memory=device.type == "cuda",
                                generator=torch.Generator().manual_seed(config.seed))

    step, epoch, best, data_position = 0, 0, None, None
    ckpt_path, best_path = out_dir / CHECKPOINT_NAME, out_dir / BEST_NAME
    if resume:
        state = load_checkpoint(ckpt_path)
        _check_resumable(state["config"], config)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if scaler is not None and state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        step, epoch, best = int(state["step"]), int(state["epoch"]), state["best_val_loss"]
        data_position = state["data"]
        set_rng_state(state["rng"])
        if data_position is not None:
            train_ds.resume(StreamPosition.from_dict(data_position))
    log = MetricsLog(out_dir / METRICS_NAME if ddp.main else None, resume_step=step if resume else None)
    if ddp.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(config_to_dict(config), indent=2) + "\n")
    say(f"kraken train: {n_params:,} parameters ({n_params / 1e6:.2f} M), device {device}, world size {ddp.world}"
        f"{f', resuming at step {step} epoch {epoch}' if resume else ''}")
    log.write("start", step, num_parameters=n_params, world_size=ddp.world, device=str(device), resume=bool(resume),
              config_hash=model_config_hash(config.model))

    net = torch.nn.parallel.DistributedDataParallel(model) if ddp.active else model
    loss_cfg = config.model.loss
    train_losses, val_records = [], []
    checked_raster = False

    def validate() -> dict | None:
        nonlocal best
        if val_loader is None:
            return None
        t0 = time.perf_counter()
        r = evaluate(model, val_loader, loss_cfg, device, autocast, config.data.val_max_batches)
        loss_sum, ade_sum, agents = _all_sum([r["loss_sum"], r["ade_sum"], float(r["agents"])], ddp)
        val_loss = loss_sum / agents if agents else math.nan
        ade = ade_sum / agents if agents else math.nan
        if math.isfinite(val_loss):
            scheduler.step(val_loss)
        record = log.write("val", step, epoch=epoch, loss=val_loss, min_ade=ade, agents=int(agents),
                           lr=optimizer.param_groups[0]["lr"], seconds=round(time.perf_counter() - t0, 3))
        val_records.append(record)
        say(f"validation step {step}: loss {val_loss:.4g} minADE {ade:.3f} m over {int(agents)} agents")
        improved = math.isfinite(val_loss) and (best is None or val_loss < best)
        if improved:
            best = val_loss
        return {"improved": improved}

    def checkpoint(position: StreamPosition | None, next_epoch: int, also_best: bool = False) -> None:
        fp = _check_ranks_agree(model, ddp)
        if not ddp.main:
            return
        state = {
            "version": CHECKPOINT_VERSION, "step": step, "epoch": next_epoch, "config": config_to_dict(config),
            "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "data": None if position is None else position.to_dict(), "rng": rng_state(),
            "best_val_loss": best, "num_parameters": n_params, "model_name": MODEL_NAME,
            "config_hash": model_config_hash(config.model), "param_fingerprint": fp,
        }
        save_checkpoint(ckpt_path, state)
        if also_best:
            save_checkpoint(best_path, state)

    out_of_time = False  # set once a step, the same on every rank

    def done() -> bool:
        return bool((config.max_steps and step >= config.max_steps) or (stop_at is not None and step >= stop_at)
                    or out_of_time)

    window_loss, window_n, window_samples, window_t = 0.0, 0, 0, time.perf_counter()
    net.train()
    while epoch < config.epochs and not done():
        if data_position is None or StreamPosition.from_dict(data_position).epoch != epoch:
            train_ds.set_epoch(epoch)
        data_position = None
        tracker = PositionTracker(loader)
        batches = iter(loader)
        validated_at = -1
        while not done():
            batch = next(batches, None)
            if not _everyone_has_batch(batch is not None, ddp):
                break
            if not checked_raster:
                size = batch.raster_size
                if size != config.model.raster_size * config.data.raster_pool:
                    raise ValueError(
                        f"model.raster_size * data.raster_pool should equal the data's raster size {size}, got "
                        f"{config.model.raster_size} * {config.data.raster_pool}")
                checked_raster = True
            tracker.update(batch)
            batch = batch.to(device, non_blocking=True)
            with (autocast() if autocast is not None else contextlib.nullcontext()):
                out = net(batch)
            loss = kraken_nll(float_output(out), batch, loss_cfg).loss
            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(loss).backward()
                scaler.unscale_(optimizer)
            else:
                loss.backward()
            if config.optim.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
            if scaler is not None:
                scaler.step(optimizer)
                scaler.update()
            else:
                optimizer.step()
            step += 1
            if config.max_minutes:
                out_of_time = not _everyone_has_batch(time.perf_counter() - start_time < 60 * config.max_minutes, ddp)
            window_loss += float(loss.detach())
            window_n += 1
            window_samples += len(batch)
            if step % config.log_every == 0 or done():
                total_loss, total_n, total_samples = _all_sum([window_loss, window_n, window_samples], ddp)
                elapsed = time.perf_counter() - window_t
                mean_loss = total_loss / max(total_n, 1)
                rate = total_samples / elapsed if elapsed > 0 else math.nan
                lr = optimizer.param_groups[0]["lr"]
                log.write("train", step, epoch=epoch, loss=mean_loss, lr=lr, samples_per_s=round(rate, 4),
                          samples=int(total_samples))
                train_losses.append((step, mean_loss))
                if ddp.main:
                    progress_line(step, config.max_steps or None, epoch, mean_loss, lr, rate, stream)
                window_loss, window_n, window_samples, window_t = 0.0, 0, 0, time.perf_counter()
            stopping = done()
            # A run cut by its time budget validates its last weights, so best.pt considers them.
            val_due = (config.validate_every and step % config.validate_every == 0) or (
                stopping and config.max_minutes and val_loader is not None)
            improved = False
            if val_due:
                improved = bool((validate() or {}).get("improved"))
                validated_at = step
                window_t = time.perf_counter()  # keep validation time out of samples/s
            if val_due or (config.checkpoint_every and step % config.checkpoint_every == 0) or stopping:
                checkpoint(gather_position(tracker.position()), epoch, also_best=improved)
                window_t = time.perf_counter()
        else:
            continue  # stopped by max_steps / stop_at inside the epoch: the checkpoint is written
        # The epoch ran out.
        improved = False
        if validated_at != step:
            improved = bool((validate() or {}).get("improved"))
        epoch += 1
        # Always written, even right after a step checkpoint: this one says "next epoch, nothing
        # consumed", which the step checkpoint of the last batch cannot.
        checkpoint(None, epoch, also_best=improved)
        window_t = time.perf_counter()
        if done():
            break

    seconds = time.perf_counter() - start_time
    log.write("end", step, epoch=epoch, seconds=round(seconds, 3), best_val_loss=best)
    log.close()
    say(f"kraken train: stopped at step {step} epoch {epoch} after {seconds:.1f} s; best validation loss {best}")
    return {"step": step, "epoch": epoch, "train_losses": train_losses, "val": val_records,
            "num_parameters": n_params, "best_val_loss": best, "seconds": seconds}


def config_of_checkpoint(state: dict) -> TrainConfig:
    """The TrainConfig a checkpoint was trained with."""
    return config_from_dict(state["config"])
