"""One writer per results folder: a lock file naming its holder, taken over when the holder is gone."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.jobs.layout import ResultsDir
from pipeline.storage import StorageError


class LockError(PipelineError):
    """Another run is writing to the same results folder."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: alive
    return True


def _holder(path: Path) -> dict | None:
    try:
        holder = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return holder if isinstance(holder, dict) else None


@contextlib.contextmanager
def results_lock(results: ResultsDir) -> Iterator[str | None]:
    """Hold ``results/whip.lock`` while writing; yields a message when a stale lock was taken over.

    The lock names its holder (pid, host, start time, command). A lock held by
    this process already (a job inside ``whip process``) is entered again
    without being released at the inner exit. A lock whose process is gone
    (same host, pid not running) is taken over.

    Raises
    ------
    LockError
        When a live process holds it: who, since when, and what to do.
    """
    path = results.lock
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise StorageError(
            f"cannot write to {path.parent}: {error.strerror}; choose a writable output folder"
        ) from None
    me = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": " ".join(sys.argv[:3]),
    }
    took_over = None
    for _attempt in range(2):
        try:
            descriptor = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except PermissionError as error:
            raise StorageError(
                f"cannot write to {path.parent}: {error.strerror}; choose a writable output folder"
            ) from None
        except FileExistsError:
            holder = _holder(path)
            if holder and holder.get("pid") == me["pid"] and holder.get("host") == me["host"]:
                yield None  # re-entered by a job of the run that holds it
                return
            if holder and (holder.get("host") != me["host"] or _alive(int(holder.get("pid", -1)))):
                raise LockError(
                    f"{results.root} is being written by another run ({holder.get('command', 'whip')}, pid "
                    f"{holder.get('pid')} on {holder.get('host')}, since {holder.get('started')}); wait for "
                    f"it, use another --out, or delete {path} if that run is gone"
                ) from None
            took_over = (
                f"took over the lock of a run that is gone (pid {holder.get('pid') if holder else '?'})"
            )
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        with os.fdopen(descriptor, "w", encoding="utf-8") as stream:
            json.dump(me, stream)
        break
    else:
        raise LockError(f"{path}: could not take the lock; delete it if no whip is running")
    try:
        yield took_over
    finally:
        with contextlib.suppress(FileNotFoundError):
            if (_holder(path) or {}).get("pid") == me["pid"]:
                path.unlink()
