"""A real S3-compatible server for the cloud tests: moto's standalone server, on loopback, in its own process.

`s3_server` (one per pytest run) starts `python -m moto.server` on a free port of 127.0.0.1,
waits until it answers, yields it and stops it at the end; `make test` needs nothing else.
`restartable_s3` starts tests/cloud/s3_server.py instead (moto's application in a server whose
HTTP side stops and starts again on signals, its objects kept), for the tests of a server that
goes down. The credentials are moto's dummies, set for the whole pytest run; no request leaves
the machine (the endpoint is always given, and boto3 reads no config file of this user).
"""

from __future__ import annotations

import hashlib
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
# The synthetic inputs: small, so that each run has a few shards (tests/pipelines/conftest.py's sizes).
NUM_FILES = 2
SCENES_PER_FILE = 5
SCENES_PER_SHARD = 3
INPUT_BUCKET = "kin"
INPUT_PREFIX = "womd"
INPUT_GLOB = f"s3://{INPUT_BUCKET}/{INPUT_PREFIX}/*"
_AWS_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
    "AWS_EC2_METADATA_DISABLED": "true",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_serving(endpoint: str, proc: subprocess.Popen, timeout: float = 60) -> None:
    """Until the server answers an HTTP request (any status), or fails naming why."""
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the S3 server at {endpoint} exited with {proc.returncode} before it served")
        try:
            with urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=5):
                return
        except urllib.error.HTTPError:
            return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the S3 server at {endpoint} did not answer within {timeout:.0f} s") from None
            time.sleep(0.1)


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class S3:
    """One server: its endpoint, a boto3 client to it, and the helpers the tests compare with."""

    def __init__(self, endpoint: str, proc: subprocess.Popen):
        import boto3

        self.endpoint = endpoint
        self.proc = proc
        self.client = boto3.client(
            "s3",
            endpoint_url=endpoint,
            region_name=_AWS_ENV["AWS_DEFAULT_REGION"],
            aws_access_key_id=_AWS_ENV["AWS_ACCESS_KEY_ID"],
            aws_secret_access_key=_AWS_ENV["AWS_SECRET_ACCESS_KEY"],
        )

    @property
    def args(self) -> list[str]:
        """What a pipeline run is given to reach this server (Beam's S3Options)."""
        return [f"--s3_endpoint_url={self.endpoint}"]

    def bucket(self, name: str) -> str:
        """Creates the bucket if needed; returns its name."""
        try:
            self.client.create_bucket(Bucket=name)
        except self.client.exceptions.BucketAlreadyOwnedByYou:
            pass
        return name

    def upload_folder(self, folder: Path, url: str) -> None:
        bucket, _, prefix = url[len("s3://") :].partition("/")
        self.bucket(bucket)
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            key = f"{prefix.rstrip('/')}/{path.relative_to(folder).as_posix()}".lstrip("/")
            self.client.upload_file(str(path), bucket, key)

    def keys(self, url: str) -> dict[str, int]:
        """Key relative to `url` -> size, of every object under it."""
        bucket, _, prefix = url[len("s3://") :].partition("/")
        prefix = prefix.rstrip("/") + "/"
        out = {}
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
            for obj in page.get("Contents", ()):
                out[obj["Key"][len(prefix) :]] = obj["Size"]
        return out

    def read(self, url: str) -> bytes:
        bucket, _, key = url[len("s3://") :].partition("/")
        return self.client.get_object(Bucket=bucket, Key=key)["Body"].read()

    def digest(self, url: str) -> dict[str, str]:
        """Relative key -> sha256 of every object under `url` (hidden objects too: a run leaves
        none); see `content_hash`."""
        return {rel: content_hash(rel, self.read(f"{url.rstrip('/')}/{rel}")) for rel in self.keys(url)}


def content_hash(rel: str, data: bytes) -> str:
    """sha256 of a file of an OUTPUT; for manifest.json, of its bytes with the value of
    code_version blanked: that is `git describe --dirty` of the checkout, which changes when
    someone commits to a shared working tree between two pipeline runs of one pytest run."""
    if rel == "manifest.json":
        data = re.sub(rb'"code_version": \{[^{}]*\}', b'"code_version": {}', data)
    return hashlib.sha256(data).hexdigest()


def local_digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under a local OUTPUT (hidden files too); see `content_hash`."""
    return {
        p.relative_to(root).as_posix(): content_hash(p.relative_to(root).as_posix(), p.read_bytes())
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def uncommitted(s3: S3, output: str) -> list[str]:
    """Final-named shard objects without their shard's summary (staging objects are not final)."""
    keys = s3.keys(f"{output}/shards")
    committed = {k[: -len(".summary.json")] for k in keys if k.endswith(".summary.json") and "/" not in k}
    return sorted(k for k in keys if not k.startswith(".staging/") and k.split("/")[0].split(".")[0] not in committed)


@pytest.fixture(scope="session")
def aws_credentials(tmp_path_factory):
    """moto's dummy credentials for this process and the runs it starts; no config file read."""
    empty = tmp_path_factory.mktemp("aws") / "none"
    patch = pytest.MonkeyPatch()
    for name, value in {**_AWS_ENV, "AWS_CONFIG_FILE": str(empty), "AWS_SHARED_CREDENTIALS_FILE": str(empty)}.items():
        patch.setenv(name, value)
    for name in ("AWS_SESSION_TOKEN", "AWS_PROFILE", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3"):
        patch.delenv(name, raising=False)
    yield
    patch.undo()


@pytest.fixture(scope="session")
def s3_server(aws_credentials) -> S3:
    """`python -m moto.server` on a free loopback port, for the whole pytest run."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        endpoint = f"http://127.0.0.1:{port}"
        wait_until_serving(endpoint, proc)
        yield S3(endpoint, proc)
    finally:
        stop_process(proc)


class RestartableS3(S3):
    """tests/cloud/s3_server.py: stop() takes the server down (connections refused and cut),
    start() brings it back on the same port with the same objects."""

    def _signal(self, sig: int, expect: str) -> None:
        self.proc.send_signal(sig)
        line = self.proc.stdout.readline().strip()
        assert line.startswith(expect), f"the S3 server said {line!r}, expected {expect!r}"

    def stop(self) -> None:
        self._signal(signal.SIGUSR1, "stopped")

    def start(self) -> None:
        self._signal(signal.SIGUSR2, "serving")


@pytest.fixture
def restartable_s3(aws_credentials) -> RestartableS3:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "s3_server.py"), str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout.readline().startswith("serving"), "tests/cloud/s3_server.py did not start"
        endpoint = f"http://127.0.0.1:{port}"
        wait_until_serving(endpoint, proc)
        yield RestartableS3(endpoint, proc)
    finally:
        stop_process(proc)


@pytest.fixture(scope="session")
def synth_folder(tmp_path_factory) -> Path:
    """NUM_FILES synthetic WOMD files of SCENES_PER_FILE scenes (seed 0), on local disk."""
    from kraken.synth.writer import write_files

    out = tmp_path_factory.mktemp("synth")
    write_files(str(out), num_files=NUM_FILES, scenes_per_file=SCENES_PER_FILE, seed=0, workers=1)
    return out


@pytest.fixture(scope="session")
def s3_inputs(s3_server, synth_folder) -> str:
    """The synthetic inputs at INPUT_GLOB on `s3_server`; returns the glob."""
    s3_server.upload_folder(synth_folder, f"s3://{INPUT_BUCKET}/{INPUT_PREFIX}")
    return INPUT_GLOB


def preprocess_argv(inputs: str, output: str, s3: S3, *extra: str, workers: int = 2) -> list[str]:
    mode = ["--direct_running_mode=multi_processing"] if workers > 1 else []
    return [
        "--input",
        inputs,
        "--output",
        output,
        "--scenes-per-shard",
        str(SCENES_PER_SHARD),
        f"--direct_num_workers={workers}",
        *mode,
        *s3.args,
        *extra,
    ]


def preprocess_command(inputs: str, output: str, s3: S3, *extra: str, workers: int = 2) -> list[str]:
    return [sys.executable, "-m", "pipelines.preprocess", *preprocess_argv(inputs, output, s3, *extra, workers=workers)]


@pytest.fixture(scope="session")
def s3_reference_dir(s3_server, s3_inputs, tmp_path_factory) -> Path:
    """An undisturbed run of the S3 inputs into a local folder (two local workers)."""
    from pipelines.preprocess import run

    out = tmp_path_factory.mktemp("s3-reference") / "out"
    assert run(preprocess_argv(s3_inputs, str(out), s3_server)) == 0
    return out


@pytest.fixture(scope="session")
def s3_reference(s3_reference_dir) -> dict[str, str]:
    """Its digest: what every run of the same inputs must write, wherever it writes."""
    return local_digest(s3_reference_dir)


@pytest.fixture(scope="session")
def s3_run(s3_server, s3_inputs) -> str:
    """One undisturbed run from the S3 inputs into a bucket (two local workers); its URL."""
    from pipelines.preprocess import run

    output = f"s3://{s3_server.bucket('kout-run')}/run"
    assert run(preprocess_argv(s3_inputs, output, s3_server)) == 0
    return output


def copy_output(s3: S3, src: str, dest: str) -> None:
    """Server-side copies of every object of one output to another prefix."""
    src_bucket, _, src_prefix = src[len("s3://") :].partition("/")
    dest_bucket, _, dest_prefix = dest[len("s3://") :].partition("/")
    for rel in s3.keys(src):
        s3.client.copy_object(
            Bucket=dest_bucket,
            Key=f"{dest_prefix}/{rel}",
            CopySource={"Bucket": src_bucket, "Key": f"{src_prefix}/{rel}"},
        )


@pytest.fixture
def bucket(s3_server, request) -> str:
    """A new, empty output bucket for one test."""
    name = "kout-" + hashlib.sha256(request.node.nodeid.encode()).hexdigest()[:12]
    s3_server.bucket(name)
    return name
