"""Live progress of a local run: a launcher thread that polls the committed shard summaries.

The pipeline writes `OUTPUT/.kraken-plan.json` (shards and records planned) as soon as the
framing scan is done; every shard's summary is its commit marker (pipelines/write.py). The
poller counts summaries, so what it shows is what is on disk: shards done of total, scenes
written, dead letters, scenes/s of this run and the ETA. On a terminal it redraws one line
twice a second; otherwise (a log file, CI) it prints a line every `LOG_INTERVAL_S` seconds.
An output on an object store is polled every `REMOTE_INTERVAL_S` seconds, on a terminal too:
each poll is one listing of the summaries' prefix (pipelines.write.complete_shards) and one
read of each new summary, a few requests a minute; a poll that fails (the store unreachable)
is skipped. The runner's console shows the "kraken" counters as well.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

from kraken.paths import is_remote

__all__ = ["PLAN_NAME", "LOG_INTERVAL_S", "REMOTE_INTERVAL_S", "plan_path", "write_plan", "Progress", "progress_line"]

PLAN_NAME = ".kraken-plan.json"
LOG_INTERVAL_S = 10.0
REMOTE_INTERVAL_S = 30.0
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
    return (
        f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
        if seconds >= 3600
        else f"{seconds // 60}:{seconds % 60:02d}"
    )


def progress_line(
    plan: dict | None, shards: int, records: int, scenes: int, errors: int, new_records: int, elapsed: float
) -> str:
    """One progress line; `new_records` are the records this run committed in `elapsed` s."""
    rate = new_records / elapsed if elapsed > 0 else 0.0
    if plan is None and not shards:
        return f"preprocess: planning (scanning the inputs' framing), {elapsed:.0f} s"
    if plan is None:  # some runners (Dask) may write the plan late
        return f"preprocess: shards {shards}/?, scenes {scenes} ({errors} dead letters), {rate:.1f} scenes/s"
    left = plan["records"] - records
    eta = _eta(left / rate) if rate > 0 else "-"
    return (
        f"preprocess: shards {shards}/{plan['shards']}, scenes {scenes} ({errors} dead letters), "
        f"{rate:.1f} scenes/s, ETA {eta}"
    )


class Progress:
    """Polls OUTPUT's summaries in a daemon thread while the run goes on.

    with Progress(output, split):
        ... run the pipeline ...
    """

    def __init__(self, output: str, split: str, stream=None, interval_s: float | None = None):
        self._output = output
        self._remote = is_remote(output)
        self._split = split
        self._shards = os.path.join(output, "shards")
        self._prefix = f"{split}-"
        self._stream = stream or sys.stdout
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._stop = threading.Event()
        self._thread = None
        if interval_s is None:
            interval_s = REMOTE_INTERVAL_S if self._remote else _TTY_INTERVAL_S if self._tty else LOG_INTERVAL_S
        self._interval_s = interval_s
        self._seen: dict[str, tuple[int, int]] = {}  # summary name -> (scenes, dead letters)
        self._before: set[str] = set()

    def __enter__(self):
        try:
            self._before = set(self._summaries())
        except OSError:
            self._before = set()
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
        """The names of the committed summaries (OSError: an object store cannot be listed)."""
        if self._remote:
            from pipelines.write import complete_shards

            return [p.rsplit("/", 1)[-1] for p in complete_shards(self._output, self._split).values()]
        try:
            names = os.listdir(self._shards)
        except OSError:
            return []
        return [n for n in names if n.startswith(self._prefix) and n.endswith(".summary.json")]

    def _read(self, path: str) -> dict:
        if self._remote:
            from pipelines.write import read_text

            return json.loads(read_text(path))
        with open(path, "rb") as f:
            return json.loads(f.read())

    def _poll(self) -> str | None:
        """The progress line, or None when the output cannot be listed now."""
        try:
            names = self._summaries()
        except OSError:
            return None
        for name in names:
            if name not in self._seen:
                try:
                    summary = self._read(
                        f"{self._output}/shards/{name}" if self._remote else os.path.join(self._shards, name)
                    )
                except (OSError, ValueError):
                    continue  # a summary appears whole (rename); a vanished one is not done
                self._seen[name] = (summary["scenes"], len(summary["dead_letter"]))
        try:
            plan = self._read(plan_path(self._output))
        except (OSError, ValueError):
            plan = None
        scenes = sum(s for s, _ in self._seen.values())
        errors = sum(e for _, e in self._seen.values())
        new = sum(s + e for n, (s, e) in self._seen.items() if n not in self._before)
        return progress_line(
            plan, len(self._seen), scenes + errors, scenes, errors, new, time.monotonic() - self._start
        )

    def _loop(self) -> None:
        while not self._stop.wait(self._interval_s):
            line = self._poll()
            if line is None:
                continue
            if self._tty:
                self._stream.write("\r\x1b[K" + line)
            else:
                self._stream.write(line + "\n")
            self._stream.flush()
