"""Process set-up for every pipeline worker (and the launcher): no GPUs, Beam's logs quiet.

`python -m pipelines.worker` is the local FnApiRunner's worker process (pipelines.preprocess
starts its multi-processing workers with it instead of Beam's sdk_worker_main): it sets the log
level before Beam is imported, so that Beam's import-time warnings (`crcmod package not
found`, printed once per process) follow --log-level like everything else, and at the default
level (critical) it also mutes the tracebacks Beam prints itself.

A worker keeps the memory a scene frees for the next scene (reuse_freed_memory): with glibc's
defaults each scene's large arrays were given back to the kernel and faulted in again, ~6,000
minor page faults a scene with rasters and vectors, 40 % of a worker's CPU time in the kernel.
Measured on 400 synthetic scenes in one process: 2.4 M page faults and 3.7 s of system time
with the defaults, 0.14 M and 0.7 s with the thresholds below, the peak RSS 495 and 507 MiB.
(An earlier design held whole shards of samples and fixed the thresholds low, 64 KB / 128 KB,
against fragmentation; that cost page faults too.)
"""

from __future__ import annotations

import logging
import os
import sys

__all__ = ["prepare_process", "reuse_freed_memory", "fix_mmap_threshold", "LOG_LEVEL_ENV", "quiet_logging", "main"]

# The launcher's --log-level, for the worker processes it starts (they inherit its environment).
LOG_LEVEL_ENV = "KRAKEN_LOG_LEVEL"


def prepare_process() -> None:
    """Hides GPUs from this process and the processes it starts; idempotent.

    Nothing in the pipeline needs a GPU; if TensorFlow were ever imported it must not take one.
    """
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")


# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


def _glibc():
    import ctypes

    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def reuse_freed_memory() -> None:
    """Has glibc keep freed memory in this process (a worker) for later allocations: blocks up to
    32 MiB from the heap rather than their own mappings, and up to 128 MiB of free heap kept
    rather than returned, grown 16 MiB at a time (see the module docstring). A no-op where the C
    library is not glibc."""
    libc = _glibc()
    if libc is None:
        return
    libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)
    libc.mallopt(_M_TRIM_THRESHOLD, 128 << 20)
    libc.mallopt(_M_TOP_PAD, 16 << 20)


def fix_mmap_threshold(size: int = 128 * 1024) -> None:
    """Fixes glibc's mmap threshold of this process (the launcher's) at `size`, its initial value.

    By default glibc raises the threshold to the size of each large block freed, so later large
    blocks come from the heap and their pages stay with the process. On the local runner every
    PCollection passes through the launcher in buffers of up to megabytes (the planner's framing
    of every input file above all): measured on reruns into a finished 100k-scene output, the
    launcher peaked at 201 MiB with the default and 191 MiB with the threshold fixed, against
    189 MiB when the framing carried nothing. Not in the workers: they reuse_freed_memory. A
    no-op where the C library is not glibc.
    """
    libc = _glibc()
    if libc is None:
        return
    libc.mallopt(_M_MMAP_THRESHOLD, size)


def quiet_logging(level: str) -> None:
    """Root logger at `level` ("debug", "info", "warning", "error", "critical"), stderr handler;
    called before Beam is imported, so that its import-time warnings obey it too."""
    logging.basicConfig(format="%(levelname)s:%(name)s:%(message)s")
    logging.getLogger().setLevel(level.upper())


def main() -> None:
    """A Beam SDK worker process (the local FnApiRunner starts it with a shell command)."""
    prepare_process()
    level = os.environ.get(LOG_LEVEL_ENV, "critical")
    quiet_logging(level)
    from apache_beam.runners.worker import sdk_worker_main  # an import error still shows

    if level == "critical":
        # Beam also prints a failed bundle's traceback to the worker's stderr; the same text
        # reaches the launcher in the bundle's response, which explains it or re-raises it.
        sys.stderr = open(os.devnull, "w")  # noqa: SIM115 - for the life of the process

    sdk_worker_main.main(sys.argv)


if __name__ == "__main__":
    main()
