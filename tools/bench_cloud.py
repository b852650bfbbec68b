"""ShardStream samples/s from an S3-compatible server on loopback against the same shards on local disk.

    .venv-train/bin/python tools/bench_cloud.py [--scenes 64] [--per-shard 16] [--repeats 3] [--workers 0]

Starts moto's standalone server (`python -m moto.server`, as tests/cloud/ does) on a free port
of 127.0.0.1, writes --scenes synthetic scenes (the default featurizer: 400 px rasters and the
vector map) into WebDataset tars of --per-shard scenes with a manifest, by kraken.format's
writers, uploads them to a bucket, and times --repeats full passes of ShardStream over each copy
(scene view, sparse rasters, no shuffles; --workers DataLoader workers, 0: in this process).
Prints the median samples/s of each, and the ratio. moto is a Python server on the same two
cores as the reader, so the figure bounds what the fsspec path costs here; it is not a
figure for AWS S3.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server() -> tuple[subprocess.Popen, str]:
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    endpoint = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            with urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=5):
                break
        except urllib.error.HTTPError:
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"bench_cloud: the S3 server at {endpoint} did not start") from None
            time.sleep(0.1)
    return proc, endpoint


def write_shards(out: Path, scenes: int, per_shard: int) -> int:
    """A pipeline-shaped OUTPUT of tars and a manifest; returns the bytes written."""
    import json

    from kraken.features import FeaturizeConfig, sample_from_scene
    from kraken.format import CONTRACT_VERSION, encode_members
    from kraken.format.tar import TarShardWriter
    from kraken.synth import generate_scene

    config = FeaturizeConfig()
    (out / "shards").mkdir(parents=True)
    entries, total = [], 0
    for k in range(0, scenes, per_shard):
        name = f"training-{k // per_shard:06d}"
        count = min(per_shard, scenes - k)
        path = out / "shards" / f"{name}.tar"
        with TarShardWriter(str(path)) as tar:
            for i in range(k, k + count):
                sample = sample_from_scene(
                    generate_scene(11, "training", 0, i), config, source="synth", record=i, split="training"
                )
                tar.write(sample.scenario_id, encode_members(sample))
        total += path.stat().st_size
        entries.append(
            {
                "shard": k // per_shard,
                "name": name,
                "scenes": count,
                "errors": 0,
                "first_record": k,
                "files": [{"path": f"{name}.tar", "bytes": path.stat().st_size, "sha256": ""}],
            }
        )
    (out / "manifest.json").write_text(
        json.dumps(
            {
                "kraken_manifest_version": 1,
                "contract_version": CONTRACT_VERSION,
                "files": {"stats": "stats.json", "dead_letter": "dead_letter.jsonl", "shards": "shards/"},
                "shards": entries,
            }
        )
    )
    return total


def _upload(endpoint: str, folder: Path, bucket: str) -> None:
    import boto3

    client = boto3.client("s3", endpoint_url=endpoint)
    client.create_bucket(Bucket=bucket)
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        client.upload_file(str(path), bucket, path.relative_to(folder).as_posix())


def _pass(manifest: str, workers: int) -> tuple[int, float]:
    from kraken.data import ShardStream, collate

    ds = ShardStream(manifest, shuffle_shards=False, shuffle_buffer=0, rank=0, world_size=1)
    start = time.perf_counter()
    if workers == 0:
        n = sum(1 for _ in ds)
    else:
        from torch.utils.data import DataLoader

        n = sum(len(b.scenario_id) for b in DataLoader(ds, batch_size=8, num_workers=workers, collate_fn=collate))
    return n, time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--per-shard", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=0)
    args = parser.parse_args(argv)
    for name, value in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }.items():
        os.environ.setdefault(name, value)
    proc, endpoint = _start_server()
    try:
        os.environ["AWS_ENDPOINT_URL"] = endpoint  # fsspec's s3fs (and the DataLoader workers) read it
        with tempfile.TemporaryDirectory(prefix="bench-cloud-") as tmp:
            local = Path(tmp) / "out"
            size = write_shards(local, args.scenes, args.per_shard)
            _upload(endpoint, local, "bench")
            rates: dict[str, list[float]] = {"local": [], "s3": []}
            for _ in range(args.repeats):
                for where, manifest in (("local", str(local / "manifest.json")), ("s3", "s3://bench/manifest.json")):
                    n, seconds = _pass(manifest, args.workers)
                    assert n == args.scenes, (where, n)
                    rates[where].append(n / seconds)
        local_rate, s3_rate = statistics.median(rates["local"]), statistics.median(rates["s3"])
        print(
            f"bench_cloud: {args.scenes} scenes in {-(-args.scenes // args.per_shard)} tars "
            f"({size / args.scenes / 1024:.0f} KiB a scene), {args.workers} DataLoader workers, "
            f"median of {args.repeats} passes"
        )
        print(f"  local disk   {local_rate:8.1f} samples/s   (passes: {', '.join(f'{r:.1f}' for r in rates['local'])})")
        print(f"  s3 (moto)    {s3_rate:8.1f} samples/s   (passes: {', '.join(f'{r:.1f}' for r in rates['s3'])})")
        print(f"  s3 / local   {s3_rate / local_rate:8.2f}")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
