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
