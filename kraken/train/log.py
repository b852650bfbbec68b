"""Training logs: JSONL metrics records (one JSON object a line) and a one-line progress display."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

__all__ = ["MetricsLog", "progress_line"]


class MetricsLog:
    """Appends records to a JSONL file (rank 0 only; other ranks pass path=None and log nothing).

    Every record has "kind" ("train", "val", "start", "end") and "step". On resume, records of
    steps after the checkpoint's (written by the run that was killed) are dropped first, so
    the file holds one continuous curve.

    The numeric fields of "train" and "val" records also go to TensorBoard event files in
    `tensorboard/` beside the JSONL file (tags "train/loss", "val/min_ade", ...); on resume
    the events after the checkpoint's step are purged the same way (SummaryWriter purge_step).

    Args:
      path: the .jsonl file, or None for a no-op log.
      resume_step: keep only records with step <= this (None: start a new file).
      tensorboard: also write the event files.
    """

    TENSORBOARD_DIR = "tensorboard"

    def __init__(self, path: str | Path | None, resume_step: int | None = None, tensorboard: bool = True):
        self.path = None if path is None else Path(path)
        self.writer = None
        if self.path is None:
            return
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(
                str(self.path.parent / self.TENSORBOARD_DIR),
                purge_step=None if resume_step is None else resume_step + 1,
            )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kept = []
        if resume_step is not None and self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut short by the kill
                if record.get("step", 0) <= resume_step:
                    kept.append(line)
        self.path.write_text("".join(line + "\n" for line in kept))

    def write(self, kind: str, step: int, **fields) -> dict:
        record = {"kind": kind, "step": int(step), "time": round(time.time(), 3), **fields}
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(json.dumps(record, allow_nan=True) + "\n")
        if self.writer is not None and kind in ("train", "val"):
            for name, value in fields.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and name not in ("epoch",):
                    self.writer.add_scalar(f"{kind}/{name}", value, int(step))
            self.writer.flush()
        return record

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _fmt(value: float) -> str:
    return "nan" if value is None or not math.isfinite(value) else f"{value:.4g}"


def progress_line(
    step: int, max_steps: int | None, epoch: int, loss: float, lr: float, samples_per_s: float, stream=sys.stdout
) -> None:
    """Prints `step 120/4000 (3%) epoch 0 loss 12.31 lr 0.001 8.2 samples/s` (one line, flushed)."""
    total = f"/{max_steps} ({100 * step / max_steps:.0f}%)" if max_steps else ""
    print(
        f"step {step}{total} epoch {epoch} loss {_fmt(loss)} lr {lr:.3g} {samples_per_s:.2f} samples/s",
        file=stream,
        flush=True,
    )
