"""What every job shares: reading the config and JSON files, manifests, worker pools, logging."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import platform
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path
from typing import Any

from pipeline import __version__, storage
from pipeline.config import Config, ConfigError, config_from_toml, config_to_mapping

log = logging.getLogger("whip")

Progress = Callable[[int, int | None], None]
"""``progress(done, total)``: called as a long stage advances (total None when unknown)."""


def load_config(path: Path | None) -> Config:
    """Read a ``whip.toml``; the defaults when ``path`` is None.

    Raises
    ------
    ConfigError
        Naming the file, and the key when a value is wrong.
    """
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as error:
        raise ConfigError(f"{path}: config file not found; pass an existing whip.toml") from error
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the config file ({error})") from error
    try:
        return config_from_toml(text)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from error


def read_json(path: Path, what: str) -> Any:
    """A JSON results file, or a clear error naming it and ``what`` makes it."""
    path = Path(path)
    if not path.is_file():
        raise storage.StorageError(f"{path}: missing; {what}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise storage.StorageError(f"{path}: not valid JSON ({error}); {what}") from error


def git_revision() -> str | None:
    """The git commit of the package's source tree, if it is a checkout."""
    try:
        completed = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return (completed.stdout.strip() or None) if completed.returncode == 0 else None


def sources_digest(root: Path) -> str:
    """SHA-256 of the Python sources under ``root`` (each module's path and bytes), 16 hex digits."""
    digest = hashlib.sha256()
    for module in sorted(Path(root).rglob("*.py")):
        digest.update(module.relative_to(root).as_posix().encode())
        digest.update(b"\0")
        digest.update(module.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()[:16]


@functools.cache
def code_digest() -> str:
    """The digest of this package's sources (:func:`sources_digest`), read once per process.

    Stage caches and cluster workers are matched on it as well as on the version: the version
    changes with a release, the sources with every commit of a working copy, and a result cached by
    other code must be recomputed (a folder tracked before a ``git pull`` would otherwise keep its
    old tracks). About a hundred small files: a few milliseconds.
    """
    return sources_digest(Path(__file__).resolve().parent.parent)


def code_identity() -> str:
    """The version and the sources' digest, as a worker states them: ``0.1.0 (code 1a2b...)``."""
    return f"{__version__} (code {code_digest()})"


def manifest(config: Config, *, inputs: dict[str, str], timings_s: dict[str, float], extra: dict) -> dict:
    """The reproducibility record written beside every result."""
    return {
        "package": "whip-pipeline",
        "version": __version__,
        "code_sha256": code_digest(),
        "git_revision": git_revision(),
        "python": platform.python_version(),
        "config": config_to_mapping(config),
        "inputs_sha256": inputs,
        "timings_s": timings_s,
        **extra,
    }


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[Callable[[], bool]]:
    """While CasADi runs in this process, Ctrl-C is noted rather than raised; raised on leaving.

    CasADi checks for Ctrl-C inside its integrators and, when it finds one,
    prints the failing function's inputs and raises a RuntimeError. Noting
    the key press instead lets the computation stop at a point of our
    choosing: yields ``stop_requested()``, which long loops (the fit's
    solver callbacks) poll; a KeyboardInterrupt follows when the block ends.
    """
    pressed: list[bool] = []
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous is signal.SIG_IGN:
        yield lambda: False  # signals reach only the main thread; an ignored Ctrl-C stays ignored
        return
    signal.signal(signal.SIGINT, lambda signum, frame: pressed.append(True))
    try:
        yield lambda: bool(pressed)
    finally:
        signal.signal(signal.SIGINT, previous)
    if pressed:
        raise KeyboardInterrupt


def _worker_initialiser() -> None:
    """Set up a worker process.

    Ctrl-C reaches every process of the terminal's group: the workers ignore
    it and the parent, which alone decides, stops them (:class:`WorkerPool`).
    A worker starts with Ctrl-C held (:func:`_ctrl_c_held`); once it ignores
    it, it is let through again, so that what the worker runs starts as any
    program would. Workers share the cores between them, so OpenCV's own
    thread pool would only oversubscribe them.
    """
    import cv2

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # also drops a Ctrl-C held since the worker started
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    cv2.setNumThreads(1)


@contextlib.contextmanager
def _ctrl_c_held() -> Iterator[None]:
    """Ctrl-C held pending in this thread, and in the processes it starts, until the block ends.

    A process started here begins with Ctrl-C blocked (a mask that a new
    process inherits), so one pressed while it imports does not print its
    traceback; it waits until the process ignores it (a worker, the fork
    server), which drops it. Blocked rather than ignored in this process: a
    Ctrl-C in the instant is delivered when the block ends, not lost. Where
    there are no signal masks (Windows), it is ignored for the instant.
    """
    if not hasattr(signal, "pthread_sigmask"):
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


class WorkerPool(ProcessPoolExecutor):
    """A process pool that, when left by an exception (Ctrl-C included), stops its workers at once.

    The standard pool waits for running tasks on exit, which for a fit can be
    many seconds after the user asked to stop. Workers start with Ctrl-C held
    (:func:`_ctrl_c_held`), so that one pressed while a worker is still
    importing does not print its traceback.
    """

    def submit(self, fn, /, *args, **kwargs):
        if threading.current_thread() is not threading.main_thread():
            return super().submit(fn, *args, **kwargs)
        # Submit starts the pool's processes and, with a fork server, waits for the server's imports
        # (a second or more) before it forks a worker. A Ctrl-C meanwhile is raised once the processes
        # are ours to stop: raised inside, it would leave a process half started (the server forking a
        # worker for a parent that has gone prints a traceback).
        with deferred_interrupts():
            if self._mp_context.get_start_method() != "forkserver":
                with _ctrl_c_held():  # spawned workers start holding it
                    return super().submit(fn, *args, **kwargs)
            from multiprocessing import forkserver

            with _ctrl_c_held():  # the server holds it, and so the workers it forks
                forkserver.ensure_running()
            return super().submit(fn, *args, **kwargs)

    def __exit__(self, exc_type, exc, traceback):
        if exc_type is None:
            return super().__exit__(exc_type, exc, traceback)
        self.shutdown(wait=False, cancel_futures=True)
        # The pool keeps its worker processes in a private mapping; terminating them is the only way
        # to stop a task that is already running.
        processes = getattr(self, "_processes", None) or {}
        for process in list(processes.values()):
            with contextlib.suppress(OSError, AttributeError):
                process.terminate()
        return False


def process_pool(workers: int, *, preload: tuple[str, ...] = ()) -> Executor:
    """The default executor: ``workers`` fresh processes, each single-threaded in OpenCV.

    Spawned (each imports what its tasks need), or with ``preload`` forked
    from multiprocessing's fork server, which imports those modules once for
    all of them and for every later pool of this process: a worker then
    starts in milliseconds, sharing the server's memory, instead of spending
    about a second of CPU importing. The server only imports: no thread of
    Python's, OpenCV's or FFmpeg's runs in it when it forks (the BLAS
    libraries' pools, started on import, stop for a fork and restart after it),
    so forking it is safe where forking this process might not be. It is
    started once per process: the first ``preload`` given is the one it keeps.
    Where there is no fork server (Windows), the workers are spawned.
    """
    method = "forkserver" if preload and "forkserver" in get_all_start_methods() else "spawn"
    context = get_context(method)
    if method == "forkserver":
        context.set_forkserver_preload(list(preload))
    return WorkerPool(max_workers=workers, mp_context=context, initializer=_worker_initialiser)
