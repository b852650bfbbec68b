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
the ranks compare a fingerprint of their parameters and stop on a mismatch. A script of your
own that calls train() under torchrun should end as `kraken train` does, with os._exit once
train() returns (kraken/cli/train.py): the interpreter's teardown of the process group that DDP
keeps alive aborts ~6 % of exits (tools/ddp_exit_check.py).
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
from kraken.errors import UserError
from kraken.format import RasterGeometry
from kraken.model import training_loss
from kraken.train.checkpoint import CHECKPOINT_VERSION, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from kraken.train.config import OptimConfig, TrainConfig, config_to_dict, model_config_hash
from kraken.train.log import MetricsLog, progress_line
from kraken.train.network import build_model, check_geometry, float_output, num_parameters
from kraken.train.validation import validation_scores

__all__ = [
    "train",
    "plateau_scheduler",
    "MODEL_NAME",
    "CHECKPOINT_NAME",
    "BEST_NAME",
    "METRICS_NAME",
    "RESUMABLE_CHANGES",
]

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
            raise UserError("device should be 'cpu' or 'auto' here: device = 'cuda' but torch sees no CUDA device")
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
    diffs = [
        f"{k}: {saved.get(k)!r} saved, {v!r} now"
        for k, v in now.items()
        if k not in RESUMABLE_CHANGES and saved.get(k) != v
    ]
    if diffs:
        raise UserError(
            "resume needs the configuration the checkpoint was trained with, except "
            f"{', '.join(RESUMABLE_CHANGES)}; differences: " + "; ".join(diffs)
        )


def plateau_scheduler(optimizer: torch.optim.Optimizer, optim: OptimConfig):
    """ReduceLROnPlateau as the paper has it: a validation counts as better only when it beats
    the best so far by optim.plateau_threshold in absolute terms (Keras' min_delta). A relative
    threshold (best * (1 - thr)) misbehaves on the NLL, which can be negative: there it accepts
    a slightly worse loss as an improvement."""
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer,
        mode="min",
        factor=optim.plateau_factor,
        patience=optim.plateau_patience,
        threshold=optim.plateau_threshold,
        threshold_mode="abs",
        min_lr=optim.min_lr,
    )


def _autocast_factory(config: TrainConfig, device: torch.device):
    if device.type != "cuda" or not config.amp:
        return None
    dtype = torch.bfloat16 if config.amp_dtype == "bfloat16" else torch.float16
    return lambda: torch.autocast(device_type="cuda", dtype=dtype)


def train(
    config: TrainConfig, out_dir: str | Path, resume: bool = False, stop_at: int | None = None, stream=sys.stdout
) -> dict:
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
    ddp = _setup_distributed(
        "cuda" if config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available()) else "cpu"
    )
    try:
        return _train(config, out_dir, resume, stop_at, stream, ddp)
    finally:
        if ddp.owned:
            dist.destroy_process_group()


def _train(config: TrainConfig, out_dir: Path, resume: bool, stop_at: int | None, stream, ddp: _Dist) -> dict:
    run = _Run(config, out_dir, stop_at, stream, ddp)
    if resume:
        run.resume()
    run.start(resume)
    run.net.train()
    while run.epoch < config.epochs and not run.done():
        if not run.train_epoch():
            break  # stopped by max_steps / stop_at / the time budget inside the epoch: the checkpoint is written
        run.end_epoch()
        if run.done():
            break
    return run.finish()


def _loader(
    shards: str, config: TrainConfig, ddp: _Dist, device: torch.device, *, view: str, batch_size: int, shuffle: bool
) -> tuple[ShardStream, DataLoader]:
    """This rank's ShardStream over `shards` and its DataLoader (training: shuffled; validation:
    in shard order, unshuffled). The loader gets its own generator, so creating it does not
    advance the global torch RNG."""
    # The model reads rasters and agents: the vector map (map.ktb) is left undecoded.
    ds = ShardStream(
        shards,
        view=view,
        seed=config.seed,
        shuffle_shards=shuffle,
        contents=("rasters",),
        shuffle_buffer=config.data.shuffle_buffer if shuffle else 0,
        rank=ddp.rank,
        world_size=ddp.world,
    )
    loader = DataLoader(
        ds,
        batch_size=batch_size,
        num_workers=config.data.num_workers,
        collate_fn=collate,
        pin_memory=device.type == "cuda",
        generator=torch.Generator().manual_seed(config.seed),
    )
    return ds, loader


class _Run:
    """One training run: the model, optimizer and loaders, and the state its steps, validations
    and checkpoints share (step, epoch, best validation loss, the data's raster geometry)."""

    def __init__(self, config: TrainConfig, out_dir: Path, stop_at: int | None, stream, ddp: _Dist):
        self.start_time = time.perf_counter()
        self.config, self.out_dir, self.stop_at, self.stream, self.ddp = config, out_dir, stop_at, stream, ddp
        if config.threads:
            torch.set_num_threads(config.threads)
        self.device = device = _device(config, ddp.local_rank)

        _seed_everything(config.seed)
        self.model = build_model(config.model, config.data.raster_pool).to(device)
        self.n_params = num_parameters(self.model)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(),
            lr=config.optim.lr,
            betas=config.optim.betas,
            weight_decay=config.optim.weight_decay,
        )
        self.scheduler = plateau_scheduler(self.optimizer, config.optim)
        self.autocast = _autocast_factory(config, device)
        self.scaler = (
            torch.amp.GradScaler("cuda") if self.autocast is not None and config.amp_dtype == "float16" else None
        )

        data = config.data
        self.train_ds, self.loader = _loader(
            data.train, config, ddp, device, view=data.view, batch_size=data.batch_size, shuffle=True
        )
        self.val_loader = None
        if data.validation:
            _, self.val_loader = _loader(
                data.validation, config, ddp, device, view="scene", batch_size=data.val_batch_size, shuffle=False
            )

        self.step, self.epoch, self.best, self.data_position = 0, 0, None, None
        # The raster geometry of the data, from the first batch (or the checkpoint); every later
        # batch, training or validation, must have the same.
        self.geometry: RasterGeometry | None = None
        self.ckpt_path, self.best_path = out_dir / CHECKPOINT_NAME, out_dir / BEST_NAME
        self.net = None  # the model, behind DistributedDataParallel under torchrun (`start`)
        self.train_losses, self.val_records = [], []
        self.out_of_time = False  # set once a step, the same on every rank
        self.validated_at = -1  # the step of the epoch's last validation
        self.window = _Window()
        self.log = None

    def say(self, *parts) -> None:
        if self.ddp.main:
            print(*parts, file=self.stream, flush=True)

    def resume(self) -> None:
        """Loads checkpoint.pt: model, optimizer, scheduler, scaler, counters, RNGs, data position."""
        state = load_checkpoint(self.ckpt_path)
        _check_resumable(state["config"], self.config)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.step, self.epoch, self.best = int(state["step"]), int(state["epoch"]), state["best_val_loss"]
        if state.get("raster_geometry") is not None:
            self.geometry = RasterGeometry.from_meta(state["raster_geometry"], f"checkpoint {self.ckpt_path}")
        self.data_position = state["data"]
        set_rng_state(state["rng"])
        if self.data_position is not None:
            self.train_ds.resume(StreamPosition.from_dict(self.data_position))

    def start(self, resume: bool) -> None:
        """Opens the metrics log, writes config.json and the start line; wraps the model for DDP
        (after a resume has loaded its weights)."""
        config, ddp = self.config, self.ddp
        self.log = MetricsLog(
            self.out_dir / METRICS_NAME if ddp.main else None, resume_step=self.step if resume else None
        )
        if ddp.main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "config.json").write_text(json.dumps(config_to_dict(config), indent=2) + "\n")
        n = self.n_params
        self.say(
            f"kraken train: {n:,} parameters ({n / 1e6:.2f} M), device {self.device}, world size {ddp.world}"
            f"{f', resuming at step {self.step} epoch {self.epoch}' if resume else ''}"
        )
        self.log.write(
            "start",
            self.step,
            num_parameters=n,
            world_size=ddp.world,
            device=str(self.device),
            resume=bool(resume),
            config_hash=model_config_hash(config.model),
        )
        self.net = torch.nn.parallel.DistributedDataParallel(self.model) if ddp.active else self.model
        self.window.restart()

    def done(self) -> bool:
        config = self.config
        return bool(
            (config.max_steps and self.step >= config.max_steps)
            or (self.stop_at is not None and self.step >= self.stop_at)
            or self.out_of_time
        )

    def check_geometry(self, batch, shards: str) -> None:
        """The first batch sets the run's raster geometry (checked against the model's UNet and
        pooling, and against the checkpoint on a resume); every batch must have it."""
        if self.geometry is None:
            pool = self.config.data.raster_pool
            size = batch.geometry.size
            if size % pool:
                raise UserError(
                    f"{shards}: the data's raster size {size} px should be divisible by data.raster_pool ({pool})"
                )
            self.config.model.check_raster_size(size // pool)
            self.geometry = batch.geometry
        check_geometry(self.geometry, batch.geometry, shards)

    def _checked(self, batches, shards: str):
        for batch in batches:
            self.check_geometry(batch, shards)
            yield batch

    def train_epoch(self) -> bool:
        """Trains until the epoch's data runs out (True) or the run is done (False)."""
        if self.data_position is None or StreamPosition.from_dict(self.data_position).epoch != self.epoch:
            self.train_ds.set_epoch(self.epoch)
        self.data_position = None
        tracker = PositionTracker(self.loader)
        batches = iter(self.loader)
        self.validated_at = -1
        while not self.done():
            batch = next(batches, None)
            if not _everyone_has_batch(batch is not None, self.ddp):
                return True
            self.check_geometry(batch, self.config.data.train)
            tracker.update(batch)
            loss = self.train_step(batch)
            self.window.add(loss, len(batch))
            if self.step % self.config.log_every == 0 or self.done():
                self.log_window()
            stopping = self.done()
            # A run cut by its time budget validates its last weights, so best.pt considers them.
            val_due = (self.config.validate_every and self.step % self.config.validate_every == 0) or (
                stopping and self.config.max_minutes and self.val_loader is not None
            )
            improved = False
            if val_due:
                improved = self.validate()
                self.validated_at = self.step
                self.window.restart()  # keep validation time out of samples/s
            if val_due or (self.config.checkpoint_every and self.step % self.config.checkpoint_every == 0) or stopping:
                self.checkpoint(gather_position(tracker.position()), self.epoch, also_best=improved)
                self.window.restart()
        return False

    def train_step(self, batch) -> float:
        """One optimizer step on `batch`; returns its loss."""
        config, optimizer, scaler = self.config, self.optimizer, self.scaler
        batch = batch.to(self.device, non_blocking=True)
        with self.autocast() if self.autocast is not None else contextlib.nullcontext():
            out = self.net(batch)
        loss, _ = training_loss(float_output(out), batch, config.model.loss)
        optimizer.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
        else:
            loss.backward()
        if config.optim.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.optim.grad_clip)
        if scaler is not None:
            scaler.step(optimizer)
            scaler.update()
        else:
            optimizer.step()
        self.step += 1
        if config.max_minutes:
            in_time = time.perf_counter() - self.start_time < 60 * config.max_minutes
            self.out_of_time = not _everyone_has_batch(in_time, self.ddp)
        return float(loss.detach())

    def log_window(self) -> None:
        """The "train" record and progress line of the steps since the last one."""
        w = self.window
        total_loss, total_n, total_samples = _all_sum([w.loss, w.steps, w.samples], self.ddp)
        elapsed = time.perf_counter() - w.start
        mean_loss = total_loss / max(total_n, 1)
        rate = total_samples / elapsed if elapsed > 0 else math.nan
        lr = self.optimizer.param_groups[0]["lr"]
        self.log.write(
            "train",
            self.step,
            epoch=self.epoch,
            loss=mean_loss,
            lr=lr,
            samples_per_s=round(rate, 4),
            samples=int(total_samples),
        )
        self.train_losses.append((self.step, mean_loss))
        if self.ddp.main:
            progress_line(self.step, self.config.max_steps or None, self.epoch, mean_loss, lr, rate, self.stream)
        self.window = _Window()

    def validate(self) -> bool:
        """Validates (when there is validation data), steps the scheduler; True if the loss improved."""
        if self.val_loader is None:
            return False
        t0 = time.perf_counter()
        batches = self._checked(self.val_loader, self.config.data.validation)
        r = validation_scores(
            self.model, batches, self.config.model.loss, self.device, self.autocast, self.config.data.val_max_batches
        )
        loss_sum, ade_sum, agents = _all_sum([r["loss_sum"], r["ade_sum"], float(r["agents"])], self.ddp)
        val_loss = loss_sum / agents if agents else math.nan
        ade = ade_sum / agents if agents else math.nan
        if math.isfinite(val_loss):
            self.scheduler.step(val_loss)
        record = self.log.write(
            "val",
            self.step,
            epoch=self.epoch,
            loss=val_loss,
            min_ade=ade,
            agents=int(agents),
            lr=self.optimizer.param_groups[0]["lr"],
            seconds=round(time.perf_counter() - t0, 3),
        )
        self.val_records.append(record)
        self.say(f"validation step {self.step}: loss {val_loss:.4g} minADE {ade:.3f} m over {int(agents)} agents")
        improved = math.isfinite(val_loss) and (self.best is None or val_loss < self.best)
        if improved:
            self.best = val_loss
        return improved

    def checkpoint(self, position: StreamPosition | None, next_epoch: int, also_best: bool = False) -> None:
        fp = _check_ranks_agree(self.model, self.ddp)
        if not self.ddp.main:
            return
        state = {
            "version": CHECKPOINT_VERSION,
            "step": self.step,
            "epoch": next_epoch,
            "config": config_to_dict(self.config),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "data": None if position is None else position.to_dict(),
            "rng": rng_state(),
            "best_val_loss": self.best,
            "num_parameters": self.n_params,
            "model_name": MODEL_NAME,
            "config_hash": model_config_hash(self.config.model),
            "param_fingerprint": fp,
            "raster_geometry": None if self.geometry is None else self.geometry.to_meta(),
        }
        save_checkpoint(self.ckpt_path, state)
        if also_best:
            save_checkpoint(self.best_path, state)

    def end_epoch(self) -> None:
        """The epoch's data ran out: validate (unless just done), and checkpoint the next epoch."""
        improved = False
        if self.validated_at != self.step:
            improved = self.validate()
        self.epoch += 1
        # Always written, even right after a step checkpoint: this one says "next epoch, nothing
        # consumed", which the step checkpoint of the last batch cannot.
        self.checkpoint(None, self.epoch, also_best=improved)
        self.window.restart()

    def finish(self) -> dict:
        seconds = time.perf_counter() - self.start_time
        self.log.write("end", self.step, epoch=self.epoch, seconds=round(seconds, 3), best_val_loss=self.best)
        self.log.close()
        self.say(
            f"kraken train: stopped at step {self.step} epoch {self.epoch} after {seconds:.1f} s; "
            f"best validation loss {self.best}"
        )
        return {
            "step": self.step,
            "epoch": self.epoch,
            "train_losses": self.train_losses,
            "val": self.val_records,
            "num_parameters": self.n_params,
            "best_val_loss": self.best,
            "seconds": seconds,
        }


@dataclasses.dataclass
class _Window:
    """Training loss, steps and samples since the last "train" record, and when it began."""

    loss: float = 0.0
    steps: int = 0
    samples: int = 0
    start: float = dataclasses.field(default_factory=time.perf_counter)

    def add(self, loss: float, samples: int) -> None:
        self.loss += loss
        self.steps += 1
        self.samples += samples

    def restart(self) -> None:
        self.start = time.perf_counter()
