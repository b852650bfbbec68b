"""One OUTPUT, one writer: the run lock `OUTPUT/.kraken-run.lock`.

Local disks: the lock is an flock(2) on that file, held for the whole run by the launcher. The
kernel drops it when the process ends, however it ends, so a run that was SIGKILLed leaves at
most a stale file, which the next run takes over; no timeout, no guessing from a pid. The file
names the holder (host, pid, start time) so that a refused run can say who is writing. It is
removed when the run ends; the inode check after locking makes removing it safe (a run that
opened the file just before it was removed finds the path gone or new, and tries again).
flock works on local file systems; on NFS, Linux maps it to fcntl byte-range locks, which hold
across clients only with a working lock manager.

Object stores (gs://) have no flock; a run into a URL is not locked (the launcher says so). The
usual way, not built here: create the lock object with the precondition ifGenerationMatch=0
(the create fails if the object exists, atomically), with host, pid, start time and a heartbeat
the holder rewrites every minute with ifGenerationMatch=<its generation>; a lock whose
heartbeat is older than a few minutes belongs to a dead run and is taken over by a rewrite
matched to the generation that was read, so that of two runs taking it over, one wins; the
holder deletes it, generation-matched, at the end.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
from typing import Iterator

from pipelines.manifest import OutputConflict

__all__ = ["LOCK_NAME", "OutputLocked", "output_lock"]

LOCK_NAME = ".kraken-run.lock"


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


@contextlib.contextmanager
def output_lock(output: str) -> Iterator[dict | None]:
    """Holds the OUTPUT's run lock for the duration of the block (creating OUTPUT if needed).

    Yields:
      What the lock file says about this run (host, pid, started), or None for a URL (no lock).

    Raises:
      OutputLocked: another live run holds it, naming that run.
      OSError: OUTPUT cannot be created or written (naming it).
    """
    if "://" in output:
        yield None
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
            raise OutputLocked(f"--output {output} is being written by another run: {holder} (lock {path}). "
                               "Wait for it to finish, or write to another --output.") from None
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # the holder removed the file between our open and our flock: again
    info = {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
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
