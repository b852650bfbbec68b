"""How often a DDP rank aborts at exit, with the interpreter's teardown and without it.

    .venv-train/bin/python tools/ddp_exit_check.py --runs 40      # interleaved, ~10 s a launch here

Each launch is `torchrun --standalone --nproc_per_node 2` of a tiny gloo DDP script: a Linear
layer wrapped in DistributedDataParallel, three steps, an all_gather_object, then
destroy_process_group. "teardown" then lets the interpreter exit; "os._exit" skips its teardown,
as `kraken train` does under torchrun (kraken/cli/train.py). DDP keeps the process group alive
past destroy_process_group (its gloo threads stay up), and with torch 2.13 about 6 % of teardowns
abort a rank: "terminate called without an active exception", SIGABRT, torchrun exits 1. Rerun
this after a torch upgrade: when "teardown" stops failing, the os._exit can go.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

SCRIPT = """
import os, sys, torch, torch.distributed as dist
dist.init_process_group("gloo")
net = torch.nn.parallel.DistributedDataParallel(torch.nn.Linear(4, 2))
for _ in range(3):
    net(torch.ones(3, 4)).sum().backward()
out = [None, None]
dist.all_gather_object(out, 1.0)
dist.destroy_process_group()
if sys.argv[1] == "os._exit":
    sys.stdout.flush()
    os._exit(0)
"""
ARMS = ("teardown", "os._exit")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40, help="launches of each arm, interleaved")
    args = parser.parse_args(argv)
    failed = {arm: 0 for arm in ARMS}
    with tempfile.NamedTemporaryFile("w", suffix=".py") as script:
        script.write(SCRIPT)
        script.flush()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        for i in range(args.runs):
            for arm in ARMS:
                done = subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "torch.distributed.run",
                        "--standalone",
                        "--nproc_per_node",
                        "2",
                        script.name,
                        arm,
                    ],
                    capture_output=True,
                    text=True,
                    env=env,
                    timeout=120,
                )
                if done.returncode:
                    failed[arm] += 1
                    why = "terminate called" in done.stderr and "SIGABRT" in done.stderr
                    print(
                        f"launch {i + 1} {arm}: exit {done.returncode}"
                        f"{' (a rank aborted at exit: terminate called, SIGABRT)' if why else ''}",
                        flush=True,
                    )
    import torch

    print(f"torch {torch.__version__}, {args.runs} launches of each arm:")
    for arm in ARMS:
        print(f"  {arm}: {failed[arm]} failed ({100 * failed[arm] / args.runs:.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
