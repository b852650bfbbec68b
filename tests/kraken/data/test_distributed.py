"""Two real processes (gloo), two DataLoader workers each: exactly-once epochs, order, resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

pytestmark = [pytest.mark.train, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[3]

# Run as a script so torch.multiprocessing.spawn can re-import it in each rank's process.
SCRIPT = r"""
import json, sys
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.data import DataLoader
from kraken.data import PositionTracker, ShardStream, StreamPosition, collate, gather_position


def keys(loader, tracker=None, stop=None):
    out = []
    for n, batch in enumerate(loader):
        if n == stop:
            break
        if tracker is not None:
            tracker.update(batch)
        out += [[sid, t] for sid, t in zip(batch.scenario_id, batch.target.tolist())]
    return out


def loader_of(ds):
    # Workers forked from the rank's process: start-up in milliseconds. (Under mp.spawn the default
    # would be spawn, a fresh interpreter per worker; test_stream covers spawned workers.)
    return DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, multiprocessing_context="fork")


def run(rank, world, manifest, out):
    dist.init_process_group("gloo", init_method=f"file://{out}/rendezvous", rank=rank, world_size=world)
    for view in ("scene", "agent"):
        with open(f"{out}/{view}-rank{rank}.json", "w") as f:
            json.dump(epochs(rank, world, manifest, view), f)
    dist.destroy_process_group()


def epochs(rank, world, manifest, view):
    make = lambda: ShardStream(manifest, view=view, seed=9, shuffle_buffer=4)  # rank from torch.distributed
    ds = make()
    assert (ds.rank, ds.world_size) == (rank, world)
    loader = loader_of(ds)
    result = {}
    for name, epoch in (("e0", 0), ("e0_again", 0), ("e1", 1)):
        ds.set_epoch(epoch)
        result[name] = keys(loader)
    ds.set_epoch(2)
    tracker = PositionTracker(loader)
    result["first"] = keys(loader, tracker, stop=2)
    saved = json.dumps(gather_position(tracker.position()).to_dict())   # every rank's streams
    again = make()
    again.resume(StreamPosition.from_dict(json.loads(saved)))
    result["rest"] = keys(loader_of(again))
    result["position_ranks"] = sorted(StreamPosition.from_dict(json.loads(saved)).ranks())
    return result


if __name__ == "__main__":
    manifest, out = sys.argv[1:3]
    mp.spawn(run, args=(2, manifest, out), nprocs=2)
"""


@pytest.fixture(scope="module")
def ddp_results(shard_dir, tmp_path_factory) -> Path:
    """Runs SCRIPT once: two ranks, both views; returns the folder of per-rank results."""
    tmp_path = tmp_path_factory.mktemp("ddp")
    script = tmp_path / "ddp.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    proc = subprocess.run(
        [sys.executable, str(script), str(shard_dir / "manifest.json"), str(tmp_path)],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp_path


@pytest.mark.parametrize("view", ["scene", "agent"])
def test_two_ranks_two_workers(ddp_results, samples, view):
    ranks = [json.loads((ddp_results / f"{view}-rank{r}.json").read_text()) for r in range(2)]
    if view == "scene":
        everything = Counter((s.scenario_id, -1) for s in samples)
    else:
        everything = Counter((s.scenario_id, int(i)) for s in samples for i in s.is_predict.nonzero()[0])

    def as_keys(rows):
        return [tuple(r) for r in rows]

    for name in ("e0", "e1"):
        assert all(r[name] for r in ranks), f"a rank got nothing in {name}"
        # One epoch: every item exactly once across the ranks, and no item on both.
        assert Counter(as_keys(ranks[0][name]) + as_keys(ranks[1][name])) == everything, name
    for r in ranks:
        assert r["e0_again"] == r["e0"]  # same seed and epoch: same order
        assert r["e1"] != r["e0"]  # another epoch: another order
        assert r["position_ranks"] == [0, 1]
    first = as_keys(ranks[0]["first"] + ranks[1]["first"])
    rest = as_keys(ranks[0]["rest"] + ranks[1]["rest"])
    assert first and rest and not set(first) & set(rest)
    assert Counter(first + rest) == everything
