"""Process set-up for every pipeline worker (and the launcher): no GPUs.

Glibc's allocator is left at its defaults, on purpose. An earlier design held whole shards of
samples, and fixing the mmap and trim thresholds (64 KB / 128 KB) kept its heap from
fragmenting. Now a worker holds one scene at a time and that fix only cost page faults:
measured on 2,000 scenes with 2 workers, 26.4-27.6 s with it and 21.1-23.1 s without, and the
peak RSS at 30 and 300 scenes in one process was 201 and 204 MiB without it (193 and 193 with).
"""

from __future__ import annotations

import os

__all__ = ["prepare_process"]


def prepare_process() -> None:
    """Hides GPUs from this process and the processes it starts; idempotent.

    Nothing in the pipeline needs a GPU; if TensorFlow were ever imported it must not take one.
    """
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
