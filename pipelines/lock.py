"""One OUTPUT, one writer: the run lock `OUTPUT/.kraken-run.lock`.

Local disks: the lock is an flock(2) on that file, held for the whole run by the launcher. The
kernel drops it when the process ends, however it ends, so a run that was SIGKILLed leaves at
most a stale file, which the next run takes over; no timeout, no guessing from a pid. The file
names the holder (host, pid, start time) so that a refused run can say who is writing. It is
removed when the run ends; the inode check after locking makes removing it safe (a run that
opened the file just before it was removed finds the path gone or new, and tries again).
flock works on local file systems; on NFS, Linux maps it to fcntl byte-range locks, which hold
across clients only with a working lock manager.

Object stores have no flock. There the lock is an object created only if it does not exist,
atomically on the server: S3's conditional write (`PutObject` with `If-None-Match: *`), GCS's
generation precondition (`ifGenerationMatch=0`), each behind the same four calls
(`ObjectStore`: create, read, replace, delete; replace and delete match the ETag or
generation read, so that of two runs that act on what they read, one wins). Its body names the
holder as on disk, plus a `heartbeat` that the holder rewrites every `HEARTBEAT_S` seconds
(matched to its own last write) and what tells whether its process still runs: the kernel's
boot id, the pid namespace and the process's start time. Nothing releases an object when its
writer dies, so a lock left by a killed run is taken over by the next run when
  - its holder ran on this machine (same boot, same pid namespace) and that process is gone
    (the pid is not running, or runs a process started at another time): at once, as on disk;
  - or its heartbeat is older than `STALE_S` (a holder elsewhere, whose process cannot be
    looked at): after that long.
Otherwise the run is refused, naming the holder and the age of its heartbeat. A takeover is a
replace matched to the lock read, so of two runs taking over one dead lock, one wins and the
other is refused. The holder deletes the lock, matched to its own write, when the run ends; a
holder that finds its lock taken over (its heartbeat was missed for STALE_S, say the store was
unreachable) stops heartbeating and the launcher fails the run (`lost()`).

S3-compatible servers need conditional writes (AWS S3 since 2024; moto, MinIO); one that ignores
`If-None-Match` would let two runs in. GCS: written against the same interface (`GcsStore`,
google-cloud-storage, which apache-beam[gcp] brings), not tested here. Other schemes: no lock
(the launcher says so).
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import json
import os
import socket
import threading
import uuid
from collections.abc import Iterator
from typing import Protocol

from kraken.paths import is_remote
from pipelines.manifest import OutputConflict

__all__ = [
    "LOCK_NAME",
    "HEARTBEAT_S",
    "STALE_S",
    "OutputLocked",
    "ObjectStore",
    "S3Store",
    "GcsStore",
    "ObjectLock",
    "object_store",
    "output_lock",
]

LOCK_NAME = ".kraken-run.lock"
# The holder rewrites its heartbeat this often; a lock whose heartbeat is older than STALE_S is
# a dead run's (ten missed beats: a launcher that lost the store for a minute keeps its lock).
HEARTBEAT_S = 30.0
STALE_S = 300.0
_ATTEMPTS = 5  # create / read / take over rounds before giving up (each loses only to another run)


class OutputLocked(OutputConflict):
    """Another run is writing the OUTPUT."""


def _holder(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    try:
        info = json.loads(os.read(fd, 4096).decode() or "{}")
    except ValueError:
        info = {}
    if not info:
        return "a run that has not yet written its name"
    return f"pid {info.get('pid')} on host {info.get('host')}, started {info.get('started')}"


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


@contextlib.contextmanager
def output_lock(output: str, options=None) -> Iterator[dict | None]:
    """Holds the OUTPUT's run lock for the duration of the block (creating OUTPUT if needed).

    Args:
      output: a local folder or an object-store URL.
      options: unused for local folders; for URLs, what `object_store` builds the store's client
        from (the pipeline's options: S3Options; by default those Beam's filesystems were given).

    Yields:
      What the lock says about this run (host, pid, started; on an object store also heartbeat
      and the process identity), or None for a URL of a scheme without a lock.

    Raises:
      OutputLocked: another live run holds it, naming that run.
      OSError: OUTPUT cannot be created or written, or the store cannot be reached (naming it).
    """
    if is_remote(output):
        store = object_store(output, options)
        if store is None:
            yield None
            return
        lock = ObjectLock(store, f"{output.rstrip('/')}/{LOCK_NAME}")
        info = lock.acquire()
        try:
            yield info
        finally:
            lost = lock.release()
        if lost is not None:  # the block ended without an error of its own: say it now
            raise OutputLocked(f"--output {output}: {lost}; check what that run wrote")
        return
    try:
        os.makedirs(output, exist_ok=True)
    except OSError as err:
        raise OSError(err.errno, f"cannot create --output {output}: {err.strerror}") from None
    path = os.path.join(output, LOCK_NAME)
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise OSError(err.errno, f"cannot write in --output {output} ({path}): {err.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise OutputLocked(
                f"--output {output} is being written by another run: {holder} (lock {path}). "
                "Wait for it to finish, or write to another --output."
            ) from None
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # the holder removed the file between our open and our flock: again
    info = {"host": socket.gethostname(), "pid": os.getpid(), "started": _now()}
    try:
        try:
            os.ftruncate(fd, 0)
            os.write(fd, (json.dumps(info, sort_keys=True) + "\n").encode())
        except OSError as err:
            raise OSError(err.errno, f"cannot write the run lock {path}: {err.strerror}") from None
        yield info
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)


class ObjectStore(Protocol):
    """The four atomic calls a lock needs from an object store. A token is what the store
    matches a later call against (S3's ETag, GCS's generation); every call raises OSError
    naming the object when the store cannot be reached."""

    def create(self, url: str, body: bytes) -> str | None:
        """Writes the object only if none exists; its token, or None when one exists."""

    def read(self, url: str) -> tuple[bytes, str] | None:
        """(body, token), or None when there is no object."""

    def replace(self, url: str, body: bytes, token: str) -> str | None:
        """Overwrites the object only if it is still the one of `token`; the new token, or None."""

    def delete(self, url: str, token: str) -> bool:
        """Deletes the object only if it is still the one of `token`; whether it did."""


class S3Store:
    """ObjectStore on S3 and S3-compatible servers: conditional PutObject and DeleteObject
    (`If-None-Match: *`, `If-Match: <ETag>`), through the pipeline's S3 client
    (pipelines.write.s3_client: S3Options)."""

    def __init__(self, client=None):
        if client is None:
            from pipelines.write import s3_client

            client = s3_client()
        self._client = client

    @staticmethod
    def _where(url: str) -> tuple[str, str]:
        bucket, _, key = url[len("s3://") :].partition("/")
        return bucket, key

    def _call(self, what: str, url: str, call, **kwargs):
        """`call(**kwargs)`; None when a precondition failed (412, or 409: a concurrent
        conditional write to the same key won), an OSError naming the object otherwise."""
        from botocore.exceptions import BotoCoreError, ClientError

        from pipelines.write import _store_error

        try:
            return call(**kwargs)
        except ClientError as err:
            code = str(err.response.get("Error", {}).get("Code", ""))
            status = err.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
            if status in (409, 412) or code in ("PreconditionFailed", "ConditionalRequestConflict"):
                return None
            raise _store_error(err, what, url) from None
        except (BotoCoreError, OSError) as err:
            raise _store_error(err, what, url) from None

    def create(self, url: str, body: bytes) -> str | None:
        bucket, key = self._where(url)
        done = self._call(
            "create",
            url,
            self._client.put_object,
            Bucket=bucket,
            Key=key,
            Body=body,
            IfNoneMatch="*",
            ContentType="application/json",
        )
        return None if done is None else done["ETag"]

    def read(self, url: str) -> tuple[bytes, str] | None:
        from botocore.exceptions import ClientError

        from pipelines.write import _store_error

        bucket, key = self._where(url)
        try:
            got = self._client.get_object(Bucket=bucket, Key=key)
            return got["Body"].read(), got["ETag"]
        except ClientError as err:
            error = _store_error(err, "read", url)
            if error.errno == errno.ENOENT:  # no lock
                return None
            raise error from None
        except Exception as err:  # noqa: BLE001 - botocore's connection errors, named
            raise _store_error(err, "read", url) from None

    def replace(self, url: str, body: bytes, token: str) -> str | None:
        bucket, key = self._where(url)
        try:
            done = self._call(
                "write",
                url,
                self._client.put_object,
                Bucket=bucket,
                Key=key,
                Body=body,
                IfMatch=token,
                ContentType="application/json",
            )
        except OSError as err:
            if err.errno == errno.ENOENT:  # removed: not the object of `token` any more
                return None
            raise
        return None if done is None else done["ETag"]

    def delete(self, url: str, token: str) -> bool:
        bucket, key = self._where(url)
        try:
            return (
                self._call("delete", url, self._client.delete_object, Bucket=bucket, Key=key, IfMatch=token) is not None
            )
        except OSError as err:
            if err.errno == errno.ENOENT:
                return False
            raise


class GcsStore:
    """ObjectStore on Google Cloud Storage: generation preconditions (`ifGenerationMatch=0` to
    create, `=<generation>` to replace or delete), through google-cloud-storage. Not tested here
    (no GCS server in the test suite); the same rules as S3Store."""

    def __init__(self, client=None):
        if client is None:
            try:
                from google.cloud import storage
            except ImportError:
                raise OSError(
                    2,
                    "the run lock on gs:// needs google-cloud-storage (pip install "
                    "'apache-beam[gcp]', which Beam's gs:// filesystem needs too)",
                ) from None
            client = storage.Client()
        self._client = client

    def _blob(self, url: str):
        bucket, _, key = url[len("gs://") :].partition("/")
        return self._client.bucket(bucket).blob(key)

    @staticmethod
    def _conditional(what: str, url: str, call, **kwargs) -> bool:
        """Runs `call`; False when its precondition failed, an OSError naming the object when
        the store fails (NotFound passes through)."""
        from google.api_core import exceptions

        try:
            call(**kwargs)
        except (exceptions.PreconditionFailed, exceptions.Conflict):
            return False
        except exceptions.NotFound:
            raise
        except (exceptions.GoogleAPIError, OSError) as err:
            raise OSError(errno.EIO, f"cannot {what} {url}: {err}", url) from None
        return True

    def create(self, url: str, body: bytes) -> str | None:
        blob = self._blob(url)
        if not self._conditional(
            "create", url, blob.upload_from_string, data=body, content_type="application/json", if_generation_match=0
        ):
            return None
        return str(blob.generation)

    def read(self, url: str) -> tuple[bytes, str] | None:
        from google.api_core import exceptions

        bucket, _, key = url[len("gs://") :].partition("/")
        try:
            blob = self._client.bucket(bucket).get_blob(key)
            if blob is None:
                return None
            # Matched to the generation just read, so that body and token belong together.
            return blob.download_as_bytes(if_generation_match=blob.generation), str(blob.generation)
        except (exceptions.NotFound, exceptions.PreconditionFailed):
            return None
        except (exceptions.GoogleAPIError, OSError) as err:
            raise OSError(errno.EIO, f"cannot read {url}: {err}", url) from None

    def replace(self, url: str, body: bytes, token: str) -> str | None:
        from google.api_core import exceptions

        blob = self._blob(url)
        try:
            if not self._conditional(
                "write",
                url,
                blob.upload_from_string,
                data=body,
                content_type="application/json",
                if_generation_match=int(token),
            ):
                return None
        except exceptions.NotFound:
            return None
        return str(blob.generation)

    def delete(self, url: str, token: str) -> bool:
        from google.api_core import exceptions

        try:
            return self._conditional("delete", url, self._blob(url).delete, if_generation_match=int(token))
        except exceptions.NotFound:
            return False


def object_store(url: str, options=None) -> ObjectStore | None:
    """The ObjectStore for a URL's scheme, or None for a scheme without a lock.

    Args:
      options: the pipeline options to build the client from; None: those Beam's filesystems
        were given (FileSystems.set_options), as the writer uses.
    """
    if url.startswith("s3://"):
        if options is not None:
            from apache_beam.io.aws.clients.s3 import boto3_client

            return S3Store(boto3_client.Client(options).client)
        return S3Store()
    if url.startswith("gs://"):
        return GcsStore()
    return None


def _boot_id() -> str | None:
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()
    except OSError:
        return None


def _pid_namespace() -> str | None:
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


def _process_start(pid: int) -> int | None:
    """The process's start time (clock ticks after boot, /proc/PID/stat field 22), or None
    when no such process runs."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _age_s(stamp: str | None) -> float | None:
    try:
        then = datetime.datetime.fromisoformat(stamp)
    except (TypeError, ValueError):
        return None
    return (datetime.datetime.now(datetime.UTC) - then).total_seconds()


class ObjectLock:
    """The run lock as one object on an object store (see the module docstring).

    lock = ObjectLock(store, "s3://bucket/out/.kraken-run.lock")
    info = lock.acquire()      # or OutputLocked naming the holder
    try: ... finally: lock.release()
    """

    def __init__(self, store: ObjectStore, url: str, heartbeat_s: float | None = None, stale_s: float | None = None):
        self.store = store
        self.url = url
        self.heartbeat_s = HEARTBEAT_S if heartbeat_s is None else heartbeat_s
        self.stale_s = STALE_S if stale_s is None else stale_s
        self._token: str | None = None
        self._info: dict = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lost: str | None = None
        self._beats = 0

    def _body(self) -> bytes:
        self._info["heartbeat"] = _now()
        self._info["beat"] = self._beats  # every write differs, so every token does
        self._beats += 1
        return (json.dumps(self._info, sort_keys=True) + "\n").encode()

    def _dead(self, holder: dict) -> str | None:
        """Why the holder is dead (its process is gone, or its heartbeat is stale), or None."""
        same_machine = (
            holder.get("boot_id")
            and holder.get("boot_id") == _boot_id()
            and holder.get("pid_ns") == _pid_namespace()
            and holder.get("process_start") is not None
        )
        if same_machine and isinstance(holder.get("pid"), int):
            if _process_start(holder["pid"]) != holder.get("process_start"):
                return f"its process (pid {holder['pid']} on this machine) has ended"
            return None  # it runs: its heartbeat does not matter
        age = _age_s(holder.get("heartbeat"))
        if age is None or age > self.stale_s:
            return f"its heartbeat is {'missing' if age is None else f'{age:.0f} s old'} (stale after {self.stale_s:.0f} s)"
        return None

    def acquire(self) -> dict:
        """Creates the lock, or takes over a dead run's; starts the heartbeat.

        Returns:
          The lock's content (host, pid, started, heartbeat, boot_id, pid_ns, process_start, run).

        Raises:
          OutputLocked: a live run holds it (naming it), or other runs kept winning.
          OSError: the store cannot be reached (naming the lock object).
        """
        self._info = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started": _now(),
            "boot_id": _boot_id(),
            "pid_ns": _pid_namespace(),
            "process_start": _process_start(os.getpid()),
            "run": uuid.uuid4().hex,
        }
        output = self.url.rsplit("/", 1)[0]
        for _ in range(_ATTEMPTS):
            token = self.store.create(self.url, self._body())
            if token is None:
                found = self.store.read(self.url)
                if found is None:
                    continue  # removed between our create and our read: again
                body, read_token = found
                try:
                    holder = json.loads(body.decode() or "{}")
                except ValueError:
                    holder = {}
                why = self._dead(holder)
                if why is None:
                    age = _age_s(holder.get("heartbeat"))
                    raise OutputLocked(
                        f"--output {output} is being written by another run: pid {holder.get('pid')} on host "
                        f"{holder.get('host')}, started {holder.get('started')}, heartbeat "
                        f"{'?' if age is None else f'{age:.0f} s'} ago (lock {self.url}). Wait for it to finish, "
                        f"or write to another --output; a lock whose heartbeat is older than {self.stale_s:.0f} s "
                        "is taken over."
                    )
                token = self.store.replace(self.url, self._body(), read_token)
                if token is None:
                    continue  # another run took it over first, or it was removed: look again
                self._info["took_over"] = (
                    f"pid {holder.get('pid')} on host {holder.get('host')}, started {holder.get('started')}: {why}"
                )
            self._token = token
            self._thread = threading.Thread(target=self._beat, name="kraken-lock-heartbeat", daemon=True)
            self._thread.start()
            return {k: v for k, v in self._info.items() if k != "beat"}
        raise OutputLocked(
            f"--output {output}: the run lock {self.url} kept changing hands ({_ATTEMPTS} tries); "
            "another run is starting there. Wait for it, or write to another --output."
        )

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                token = self.store.replace(self.url, self._body(), self._token)
            except OSError:
                continue  # the store is unreachable for now: the next beat tries again
            if token is None:
                self._lost = (
                    f"the run lock {self.url} was taken over by another run (this run's heartbeat "
                    f"was missed for over {self.stale_s:.0f} s)"
                )
                return
            self._token = token

    def lost(self) -> str | None:
        """Why this run no longer holds the lock, or None while it does."""
        return self._lost

    def release(self) -> str | None:
        """Stops the heartbeat and deletes the lock if it is still this run's (best effort: an
        unreachable store leaves it, and the next run takes it over as a dead run's).

        Returns:
          `lost()`: why the lock was no longer this run's, or None.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._lost is None and self._token is not None:
            with contextlib.suppress(OSError):
                self.store.delete(self.url, self._token)
        return self._lost
