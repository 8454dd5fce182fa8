"""The CLI's notice for a slow start (pipeline.cli.display.load_tracker_kernels)."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from pipeline.cli import display
from pipeline.cli.display import KERNELS_NOTICE, load_tracker_kernels

SLOW_LOAD_S = 0.6  # a compile stood in by a sleep: many times the notice's delay below
NOTICE_AFTER_S = 0.05
NO_NOTICE_AFTER_S = 120.0  # far beyond any import, a cold compile on a loaded machine (15 s) included


def timers_alive() -> list[threading.Thread]:
    return [thread for thread in threading.enumerate() if isinstance(thread, threading.Timer)]


@pytest.fixture
def terminal(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> pytest.CaptureFixture[str]:
    """Captured stderr that says it is a terminal, as the notice's user's is."""
    monkeypatch.setattr(display, "on_terminal", lambda: True)
    return capsys


def test_a_slow_load_prints_the_notice_once_on_a_terminal(terminal: pytest.CaptureFixture[str]) -> None:
    load_tracker_kernels(after_s=NOTICE_AFTER_S, load=lambda: time.sleep(SLOW_LOAD_S))
    time.sleep(2 * NOTICE_AFTER_S)  # a second notice would have had time to appear
    assert terminal.readouterr().err.count(KERNELS_NOTICE) == 1


def test_a_slow_load_prints_nothing_into_a_log(capsys: pytest.CaptureFixture[str]) -> None:
    load_tracker_kernels(after_s=NOTICE_AFTER_S, load=lambda: time.sleep(SLOW_LOAD_S))
    assert capsys.readouterr().err == ""


def test_a_fast_load_prints_nothing_and_leaves_no_timer(terminal: pytest.CaptureFixture[str]) -> None:
    before = timers_alive()
    load_tracker_kernels(after_s=NO_NOTICE_AFTER_S)  # the real kernels, already imported or cached
    time.sleep(NOTICE_AFTER_S)
    assert terminal.readouterr().err == ""
    assert [timer for timer in timers_alive() if timer not in before] == []


def test_a_failed_load_cancels_the_notice(terminal: pytest.CaptureFixture[str]) -> None:
    def failing() -> None:
        raise ImportError("no numba")

    with pytest.raises(ImportError, match="no numba"):
        load_tracker_kernels(after_s=3 * NOTICE_AFTER_S, load=failing)
    time.sleep(6 * NOTICE_AFTER_S)  # past the delay: a timer left running would have printed by now
    assert terminal.readouterr().err == ""


def test_the_real_import_loads_the_kernels() -> None:
    load_tracker_kernels(after_s=NO_NOTICE_AFTER_S)
    assert "pipeline.track_kernels" in sys.modules
