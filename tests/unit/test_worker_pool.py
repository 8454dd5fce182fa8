"""The worker pool's handling of Ctrl-C while it starts its processes (pipeline.jobs.common).

A Ctrl-C is sent to the main thread alone (``pthread_kill``), at a chosen
instant, so that where it lands does not depend on which of the process's
threads the kernel would pick.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from multiprocessing import forkserver
from pathlib import Path

import pytest

from pipeline.jobs import common
from pipeline.jobs.common import deferred_interrupts, process_pool


@pytest.fixture(autouse=True)
def _ctrl_c_raises():
    """Ctrl-C raising KeyboardInterrupt in this process, as in a terminal, whatever the runner set."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _ctrl_c_to_main_thread() -> None:
    signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)


def _blocks_ctrl_c(pid: int) -> bool:
    """Whether process ``pid``'s main thread holds SIGINT blocked (its SigBlk mask in /proc)."""
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    mask = int(next(line.split()[1] for line in status if line.startswith("SigBlk:")), 16)
    return bool(mask & (1 << (signal.SIGINT - 1)))


def test_a_ctrl_c_while_held_is_raised_when_the_hold_ends_not_lost():
    reached_the_end_of_the_hold = False
    with pytest.raises(KeyboardInterrupt), common._ctrl_c_held():
        _ctrl_c_to_main_thread()
        reached_the_end_of_the_hold = True
    assert reached_the_end_of_the_hold


def test_a_process_started_while_ctrl_c_is_held_starts_holding_it():
    """Held (blocked) in what it starts, so that a Ctrl-C during a worker's imports prints nothing."""
    sleeper = [sys.executable, "-c", "import time; time.sleep(30)"]
    with common._ctrl_c_held():
        held = subprocess.Popen(sleeper)
    free = subprocess.Popen(sleeper)
    try:
        assert _blocks_ctrl_c(held.pid)
        assert not _blocks_ctrl_c(free.pid)
    finally:
        for child in (held, free):
            child.kill()
            child.wait()


def test_a_ctrl_c_as_the_pool_starts_its_fork_server_stops_the_pool(monkeypatch):
    """The instant the server is spawned (Ctrl-C held): raised once the pool's worker exists, which
    the pool then stops. Ignored in that instant instead, it was lost and the run went on."""
    start_server = forkserver.ensure_running

    def start_then_ctrl_c() -> None:
        start_server()
        _ctrl_c_to_main_thread()

    monkeypatch.setattr(forkserver, "ensure_running", start_then_ctrl_c)
    pool = process_pool(1, preload=("pipeline.jobs.frames",))
    with pytest.raises(KeyboardInterrupt), pool:
        pool.submit(sum, [1, 2])
    workers = list((getattr(pool, "_processes", None) or {}).values())
    for worker in workers:
        worker.join(timeout=30)
        assert not worker.is_alive()


def test_a_worker_ignores_ctrl_c_and_no_longer_holds_it():
    pool = process_pool(1, preload=("pipeline.jobs.frames",))
    with pool:
        worker_pid = pool.submit(_own_pid).result(timeout=60)
        assert not _blocks_ctrl_c(worker_pid)
        assert pool.submit(signal.getsignal, signal.SIGINT).result(timeout=60) == signal.SIG_IGN


def test_deferred_interrupts_raise_after_the_block():
    ran_to_the_end = False
    with pytest.raises(KeyboardInterrupt), deferred_interrupts() as stop_requested:
        _ctrl_c_to_main_thread()
        time.sleep(0.01)  # the handler runs between two of Python's instructions
        assert stop_requested()
        ran_to_the_end = True
    assert ran_to_the_end


def _own_pid() -> int:
    import os

    return os.getpid()
