"""Dask distributed for the jobs: a cluster to run on, and an Executor whose calls are its tasks.

:func:`dask_cluster` connects to a running scheduler or starts a local
cluster sized to the machine (one single-threaded worker process per core,
each set up once by a worker plugin: one OpenCV thread, the heavy imports
paid at start, Ctrl-C left to the client); :class:`DaskExecutor` is the
``concurrent.futures`` seam through which a job's small tasks (tracking
ranges, the orders of a sweep) run on that cluster. This and
:mod:`pipeline.jobs.batch` are the only modules that import Dask, lazily:
importing them costs nothing until a cluster is used.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import logging
import os
import pickle
import signal
import threading
from collections.abc import Iterator
from concurrent import futures as cf
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import PipelineError
from pipeline.jobs.common import code_identity

log = logging.getLogger("whip")

SCATTER_BYTES = 256 * 1024  # larger task arguments (a tracking context's background) are sent once
CONNECT_TIMEOUT_S = 20.0  # a scheduler that does not answer in this long is not there


class ClusterError(PipelineError):
    """The cluster cannot be used: unreachable, wrongly sized, or its workers lack this package."""


def one_line(error: BaseException) -> str:
    """An error's message on one line (its type's name when it has none)."""
    return " ".join(str(error).split()) or type(error).__name__


def _relay(future: Any) -> cf.Future:
    """A concurrent.futures Future that follows a Dask future (and cancels it when cancelled)."""
    relay: cf.Future = cf.Future()

    def follow(finished: Any) -> None:
        with contextlib.suppress(cf.InvalidStateError):
            if finished.status == "finished":
                try:
                    relay.set_result(finished.result())
                except BaseException as error:  # the result could not be fetched
                    relay.set_exception(error)
            elif finished.status == "cancelled":
                relay.cancel()
                relay.set_running_or_notify_cancel()  # wakes wait() and as_completed()
            else:
                relay.set_exception(finished.exception())

    future.add_done_callback(follow)
    relay.add_done_callback(lambda done: future.cancel() if done.cancelled() else None)
    return relay


class DaskExecutor(cf.Executor):
    """A :class:`concurrent.futures.Executor` whose calls are tasks of a Dask cluster.

    Parameters
    ----------
    client : distributed.Client, optional
        The cluster's client; None with ``seceding`` (the worker's own is used).
    priority : int
        Dask priority of the tasks (higher runs first).
    seceding : bool
        Used inside a Dask task: entering the executor secedes the task's
        thread from its worker's pool (its slot runs other tasks while this
        one only waits for its own) and leaving it rejoins.
    scatter_bytes : int
        Arguments larger than this, pickled, are sent to the cluster once per
        executor and passed by reference (a tracking context goes to every range).

    Calls take positional arguments; keyword arguments are bound first.
    Leaving the executor by an exception cancels its pending tasks.
    """

    def __init__(
        self,
        client: Any = None,
        *,
        priority: int = 0,
        seceding: bool = False,
        scatter_bytes: int = SCATTER_BYTES,
    ) -> None:
        self._client = client
        self._priority = priority
        self._seceding = seceding
        self._scatter_bytes = scatter_bytes
        self._stack = contextlib.ExitStack()
        self._futures: list[Any] = []
        self._shipped: dict[int, tuple[Any, Any]] = {}  # id -> (the value, kept alive; its Dask future)

    def __enter__(self) -> DaskExecutor:
        if self._seceding:
            from distributed import worker_client

            self._client = self._stack.enter_context(worker_client())
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.shutdown(wait=exc_type is None, cancel_futures=exc_type is not None)
        finally:
            self._stack.close()

    def _ship(self, value: Any) -> Any:
        if value is None or isinstance(value, str | bytes | int | float | bool | Path):
            return value
        key = id(value)
        if key not in self._shipped:
            try:
                size = len(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
            except (pickle.PicklingError, TypeError, AttributeError):
                size = 0  # left to Dask's own serialisation (cloudpickle)
            scattered = self._client.scatter(value, hash=False) if size > self._scatter_bytes else None
            self._shipped[key] = (value, scattered)
        return self._shipped[key][1] if self._shipped[key][1] is not None else value

    def submit(self, fn, /, *args, **kwargs) -> cf.Future:
        if self._client is None:
            raise RuntimeError(
                "DaskExecutor: use it as a context manager inside a Dask task, or give a client"
            )
        if kwargs:
            fn = functools.partial(fn, **kwargs)
        future = self._client.submit(fn, *(self._ship(a) for a in args), pure=False, priority=self._priority)
        self._futures.append(future)
        return _relay(future)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._client is None:
            return
        from distributed import wait as wait_for

        pending = [f for f in self._futures if not f.done()]
        if pending and cancel_futures:
            self._client.cancel(pending)
        elif pending and wait:
            wait_for(pending)
        self._futures.clear()
        self._shipped.clear()


def _ignore_interrupts() -> None:
    """Ctrl-C reaches every process of the terminal: local workers ignore it and the client stops them."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _worker_version() -> str:
    return code_identity()


def _prepare_worker(*, local: bool) -> None:
    """A worker's set-up: one OpenCV thread (a worker is one core), the heavy imports paid once."""
    import cv2

    import pipeline.jobs.process  # noqa: F401  (casadi, OpenCV, PyAV: imported at start, not by the first video)

    cv2.setNumThreads(1)
    if local:
        _ignore_interrupts()


def _worker_plugin(*, local: bool):
    from distributed.diagnostics.plugin import WorkerPlugin

    class WhipWorker(WorkerPlugin):
        """Run on every worker, those that join or restart later included."""

        idempotent = True
        name = "whip-pipeline"

        def setup(self, worker) -> None:
            _prepare_worker(local=local)

    return WhipWorker()


def machine_workers() -> int:
    """Worker processes of a local cluster sized to the machine: its usable cores."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class ClusterInfo:
    """Where a study runs."""

    description: str
    scheduler: str
    workers: int
    threads: int
    dashboard: str | None = None


def _check_workers(client: Any, scheduler: str) -> None:
    """Every current worker runs this version of the package (a worker without it fails every video)."""
    try:
        versions = client.run(_worker_version)
    except Exception as error:
        raise ClusterError(
            f"{scheduler}: a worker cannot run whip-pipeline ({type(error).__name__}: {one_line(error)}); "
            f"install whip-pipeline {__version__} on every worker"
        ) from None
    client_version = code_identity()
    wrong = {address: version for address, version in versions.items() if version != client_version}
    if wrong:
        address, version = next(iter(wrong.items()))
        raise ClusterError(
            f"{scheduler}: worker {address} has whip-pipeline {version}, this client {client_version}; "
            "install the same version (the same sources) on every worker"
        )


def _describe(client: Any, scheduler: str, *, local: bool, dashboard: str | None) -> ClusterInfo:
    threads = client.nthreads()
    total = sum(threads.values())
    where = f"a local cluster of {len(threads)} worker processes" if local else f"the cluster at {scheduler}"
    return ClusterInfo(f"{where} ({total} threads)", scheduler, len(threads), total, dashboard)


@contextlib.contextmanager
def dask_cluster(
    *, scheduler: str | None = None, workers: int | None = None, dashboard: str | None = None
) -> Iterator[tuple[Any, ClusterInfo]]:
    """A Dask client: connected to ``scheduler``, or to a new local cluster of ``workers`` processes.

    The local cluster has one thread per process (tracking and CasADi are
    single-threaded here, and processes keep one video's memory apart from
    another's), its workers ignore Ctrl-C, it serves Dask's dashboard at
    ``dashboard`` (an address such as ":8787"; needs bokeh) when asked, and it
    is closed on leaving.

    Raises
    ------
    BatchError
        When the scheduler cannot be reached, or its workers lack the package.
    """
    with _dask_logging():
        if scheduler is not None:
            if workers is not None or dashboard is not None:
                raise ClusterError(
                    "--workers and --dashboard are for a local cluster; with --scheduler, the cluster is "
                    "sized where it runs and its dashboard is the scheduler's"
                )
            yield from _remote_cluster(scheduler)
        else:
            yield from _local_cluster(workers or machine_workers(), dashboard)


def _remote_cluster(scheduler: str) -> Iterator[tuple[Any, ClusterInfo]]:
    from distributed import Client

    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as error:
        raise ClusterError(
            f"--scheduler {scheduler}: cannot connect ({one_line(error)}); start one with "
            "`dask scheduler` and workers with `dask worker ADDRESS` (see the README)"
        ) from None
    try:
        _check_workers(client, scheduler)
        client.register_plugin(_worker_plugin(local=False))
        yield client, _describe(client, scheduler, local=False, dashboard=client.dashboard_link)
    finally:
        with quiet_dask():
            client.close()


def _local_cluster(count: int, dashboard: str | None) -> Iterator[tuple[Any, ClusterInfo]]:
    import dask
    from distributed import Client, LocalCluster

    if count < 1:
        raise ClusterError(f"--workers: expected at least 1, got {count}")
    if dashboard is not None and importlib.util.find_spec("bokeh") is None:
        raise ClusterError("--dashboard needs bokeh: pip install bokeh, or leave --dashboard out")
    # Workers start with Ctrl-C ignored (a disposition a new process inherits): the client stops them.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    # Dask's statistical profiler keeps a call tree per second of work for the last hour (tens of
    # thousands of dicts per video of this pipeline's deep stacks), so a worker's memory would grow by
    # about 20 MB a video; it stays on only with the dashboard, which shows it.
    profiling = {"distributed.worker.profile.enabled": dashboard is not None}
    try:
        with dask.config.set(profiling):
            cluster = LocalCluster(
                n_workers=count,
                threads_per_worker=1,
                processes=True,
                # The scheduler always serves HTTP; on a free port, unless a dashboard was asked for.
                dashboard_address=dashboard or ":0",
                scheduler_kwargs={"dashboard": dashboard is not None},
                silence_logs=logging.ERROR,
            )
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    try:
        client = Client(cluster)
        client.register_plugin(_worker_plugin(local=True))
        link = client.dashboard_link if dashboard is not None else None
        yield client, _describe(client, cluster.scheduler_address, local=True, dashboard=link)
    finally:
        with quiet_dask():
            with contextlib.suppress(Exception):
                # The scheduler closes before its workers: a worker's heartbeat in between would log an
                # error to the terminal (after Ctrl-C too) about a shutdown that is going as it should.
                client.run(_quiet_worker_logs)
            with contextlib.suppress(Exception):
                client.close()
            cluster.close()


DASK_LOGGERS = ("distributed", "tornado", "asyncio")  # Dask's own, and those of its event loop


def _loggers(roots: tuple[str, ...], *, children: bool) -> list[logging.Logger]:
    """The ``roots`` loggers and, with ``children``, every child of theirs that exists so far (a child
    given a level of its own does not follow its parent's)."""
    names = [*roots]
    if children:
        names += [n for n in logging.root.manager.loggerDict if n.split(".")[0] in roots and n not in roots]
    return [logging.getLogger(name) for name in names]


@contextlib.contextmanager
def _at_least(loggers: list[logging.Logger], level: int) -> Iterator[None]:
    """While inside: each of ``loggers`` says nothing below ``level``; their own levels after."""
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(max(level, logger.level))
    try:
        yield
    finally:
        for logger, previous in zip(loggers, levels, strict=True):
            logger.setLevel(previous)


def _quiet_worker_logs() -> None:
    """On a local worker about to be closed: Dask's own logging says nothing below critical."""
    for logger in _loggers(DASK_LOGGERS, children=True):
        logger.setLevel(logging.CRITICAL)


@contextlib.contextmanager
def _dask_logging() -> Iterator[None]:
    """While a study runs, Dask's own log says only errors (warnings too with --debug): its information
    lines (workers starting, connections) would bury the study's progress."""
    import distributed  # noqa: F401  (its loggers exist, with their configured levels, from its import)

    level = logging.WARNING if log.isEnabledFor(logging.DEBUG) else logging.ERROR
    with _at_least(_loggers(("distributed",), children=True), level):
        yield


@contextlib.contextmanager
def quiet_dask() -> Iterator[None]:
    """While a cluster closes (after Ctrl-C too): Dask's own logging says nothing below an error."""
    with _at_least(_loggers(DASK_LOGGERS, children=False), logging.CRITICAL):
        yield
