"""Live progress of a local run: a launcher thread that polls the committed shard summaries.

The pipeline writes `OUTPUT/.kraken-plan.json` (shards and records planned) as soon as the
framing scan is done; every shard's summary is its commit marker (pipelines/write.py). The
poller counts summaries, so what it shows is what is on disk: shards done of total, scenes
written, dead letters, scenes/s of this run and the ETA. On a terminal it redraws one line
twice a second; otherwise (a log file, CI) it prints a line every `LOG_INTERVAL_S` seconds.
Outputs on object stores are not polled (listing a bucket twice a second costs money; the
runner's console shows the "kraken" counters there).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

__all__ = ["PLAN_NAME", "LOG_INTERVAL_S", "plan_path", "write_plan", "Progress", "progress_line"]

PLAN_NAME = ".kraken-plan.json"
LOG_INTERVAL_S = 10.0
_TTY_INTERVAL_S = 0.5


def plan_path(output: str) -> str:
    return f"{output}/{PLAN_NAME}"


def write_plan(layout, output: str, complete: frozenset) -> None:
    """Records what the run will do (a beam.Map on the planner's ShardLayout)."""
    from pipelines.write import write_text

    plan = {"shards": layout.num_shards, "records": layout.total, "already_complete": len(complete)}
    write_text(plan_path(output), json.dumps(plan, sort_keys=True) + "\n")


def _eta(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else f"{seconds // 60}:{seconds % 60:02d}"


def progress_line(plan: dict | None, shards: int, records: int, scenes: int, errors: int, new_records: int,
                  elapsed: float) -> str:
    """One progress line; `new_records` are the records this run committed in `elapsed` s."""
    rate = new_records / elapsed if elapsed > 0 else 0.0
    if plan is None and not shards:
        return f"preprocess: planning (scanning the inputs' framing), {elapsed:.0f} s"
    if plan is None:  # some runners (Dask) may write the plan late
        return f"preprocess: shards {shards}/?, scenes {scenes} ({errors} dead letters), {rate:.1f} scenes/s"
    left = plan["records"] - records
    eta = _eta(left / rate) if rate > 0 else "-"
    return (f"preprocess: shards {shards}/{plan['shards']}, scenes {scenes} ({errors} dead letters), "
            f"{rate:.1f} scenes/s, ETA {eta}")


class Progress:
    """Polls OUTPUT's summaries in a daemon thread while the run goes on.

        with Progress(output, split):
            ... run the pipeline ...
    """

    def __init__(self, output: str, split: str, stream=None):
        self._output = output
        self._shards = os.path.join(output, "shards")
        self._prefix = f"{split}-"
        self._stream = stream or sys.stdout
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._stop = threading.Event()
        self._thread = None
        self._seen: dict[str, tuple[int, int]] = {}  # summary name -> (scenes, dead letters)
        self._before: set[str] = set()

    def __enter__(self):
        if "://" in self._output:
            return self
        self._before = set(self._summaries())
        self._start = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="kraken-progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            if self._tty:
                self._stream.write("\r\x1b[K")  # the summary replaces the live line
                self._stream.flush()

    def _summaries(self) -> list[str]:
        try:
            names = os.listdir(self._shards)
        except OSError:
            return []
        return [n for n in names if n.startswith(self._prefix) and n.endswith(".summary.json")]

    def _poll(self) -> str:
        for name in self._summaries():
            if name not in self._seen:
                try:
                    with open(os.path.join(self._shards, name), "rb") as f:
                        summary = json.loads(f.read())
                except (OSError, ValueError):
                    continue  # a summary appears whole (rename); a vanished one is not done
                self._seen[name] = (summary["scenes"], len(summary["dead_letter"]))
        try:
            with open(plan_path(self._output), "rb") as f:
                plan = json.loads(f.read())
        except (OSError, ValueError):
            plan = None
        scenes = sum(s for s, _ in self._seen.values())
        errors = sum(e for _, e in self._seen.values())
        new = sum(s + e for n, (s, e) in self._seen.items() if n not in self._before)
        return progress_line(plan, len(self._seen), scenes + errors, scenes, errors, new,
                             time.monotonic() - self._start)

    def _loop(self) -> None:
        interval = _TTY_INTERVAL_S if self._tty else LOG_INTERVAL_S
        while not self._stop.wait(interval):
            line = self._poll()
            if self._tty:
                self._stream.write("\r\x1b[K" + line)
            else:
                self._stream.write(line + "\n")
            self._stream.flush()
