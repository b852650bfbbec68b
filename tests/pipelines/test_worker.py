"""Worker process set-up."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


@pytest.mark.etl
def test_prepare_process_hides_gpus_from_tensorflow():
    code = (
        "from pipelines.worker import prepare_process; prepare_process(); prepare_process()\n"
        "import os, tensorflow as tf\n"
        "print(repr(os.environ['CUDA_VISIBLE_DEVICES']), len(tf.config.list_physical_devices('GPU')))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("CUDA_VISIBLE")}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[-2:] == ["''", "0"]


@pytest.mark.etl
def test_a_worker_reuses_freed_memory_instead_of_faulting_it_in_again():
    # The launcher fixes glibc's mmap threshold low; a worker that runs in its process (the
    # in-process runner) must still reuse the memory one scene frees for the next.
    pytest.importorskip("ctypes").CDLL("libc.so.6")
    code = (
        "import resource, sys, numpy as np\n"
        "from pipelines.worker import fix_mmap_threshold, reuse_freed_memory\n"
        "fix_mmap_threshold()\n"
        "if sys.argv[1] == 'reuse': reuse_freed_memory(); reuse_freed_memory()\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "for _ in range(200): np.ones(1 << 17)\n"  # 1 MiB (numpy asks huge pages from 4 MiB), freed
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n"
    )
    faults = {}
    for mode in ("default", "reuse"):
        done = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        faults[mode] = int(done.stdout.split()[-1])
    assert faults["default"] > 200 * 100, faults  # each array's 256 pages faulted in anew
    assert faults["reuse"] < faults["default"] / 10, faults
