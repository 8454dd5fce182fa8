"""Progress on the terminal: a bar per long stage, a line per finished stage, and a study's videos."""

from __future__ import annotations

import importlib
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

PROGRESS_UNITS = {"calibrate": "view", "track": "frame", "hub": "frame", "fit": "order", "report": "step"}


def on_terminal() -> bool:
    """Whether stderr is a terminal: bars and notices are for a person watching, not for a log."""
    return sys.stderr.isatty()


def progress_bar(label: str) -> Callable[[int, int | None], None] | None:
    """A progress bar on stderr for a long stage (tqdm), on a terminal only."""
    if not on_terminal():
        return None
    from tqdm import tqdm

    bar: dict[str, Any] = {}

    def show(done: int, total: int | None) -> None:
        if "bar" not in bar:
            bar["bar"] = tqdm(total=total, desc=label, unit=PROGRESS_UNITS.get(label, "step"), leave=False)
        if total is not None and bar["bar"].total != total:  # a stage that found more work on the way
            bar["bar"].total = total
        bar["bar"].update(done - bar["bar"].n)
        if total and done >= total:
            bar["bar"].close()

    return show


KERNELS_NOTICE_AFTER_S = 3.0
"""How long loading the tracker's compiled kernels may take before a line says why the run is quiet. Loading
them from numba's on-disk cache takes 0.7-1.1 s on the project's 2-core machine; compiling them, on a
machine's first run, 10-15 s."""

KERNELS_NOTICE = (
    "whip: preparing the tracker's compiled kernels (a machine's first run compiles them: about 10-15 s)"
)


@contextmanager
def notice_if_slow(message: str, after_s: float) -> Iterator[None]:
    """Print ``message`` on stderr once if the block is still running after ``after_s`` seconds."""
    timer = threading.Timer(after_s, lambda: print(message, file=sys.stderr, flush=True))
    timer.daemon = True  # never keeps the process alive
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def load_tracker_kernels(
    *,
    after_s: float = KERNELS_NOTICE_AFTER_S,
    load: Callable[[], object] = lambda: importlib.import_module("pipeline.track_kernels"),
) -> None:
    """Import the tracker's numba kernels before a command that tracks, saying so on a terminal if that
    takes long.

    Importing them compiles them on a machine's first run (then numba caches them on disk), and that
    would otherwise be 10-15 s of silence before the first progress bar. Like the bars, the line is for
    a terminal only: a log or a calling program gets exactly the lines it got before. ``load`` is the
    import (replaceable for tests).
    """
    if not on_terminal():
        load()
        return
    with notice_if_slow(KERNELS_NOTICE, after_s):
        load()


def stage_line(stage: str, cached: bool, seconds: float) -> None:
    """One plain line per finished stage, so a log file (or a terminal) shows where the run is."""
    print(f"whip: {stage:<9} {'cached' if cached else f'done in {seconds:.1f} s'}", file=sys.stderr)


class BatchDisplay:
    """The progress of a study: a bar of videos with each running video's stage on a terminal, and a
    plain line per finished video either way."""

    def __init__(self) -> None:
        import threading

        self.bar: Any = None
        self.running: dict[str, str] = {}
        self.lock = threading.Lock()  # stages arrive on Dask's event thread, videos on the main one

    def start(self, study, cluster) -> None:
        print(
            f"whip: study {study.name}: {len(study.videos)} videos on {cluster.description}", file=sys.stderr
        )
        if on_terminal():
            from tqdm import tqdm

            self.bar = tqdm(total=len(study.videos), desc="videos", unit="video", leave=False)

    def stage(self, event) -> None:
        with self.lock:
            self.running[event.video] = event.text
            if self.bar is not None:
                self.bar.set_postfix_str(", ".join(f"{v}: {t}" for v, t in list(self.running.items())[-3:]))

    def video(self, result, done: int, total: int) -> None:
        line = f"whip: [{done}/{total}] {result.name:<16} {result.status:<10} {_video_summary(result)}"
        with self.lock:
            self.running.pop(result.name, None)
            if self.bar is not None:
                self.bar.write(line, file=sys.stderr)
                self.bar.update(1)
            else:
                print(line, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _video_summary(result) -> str:
    fit = result.preferred
    cached = " (cached)" if result.cached else ""
    if fit is None:
        return result.message
    low, high = result.preferred_interval
    return (
        f"{fit.order}R K_theta {fit.k_theta:.4g} [{low:.4g}, {high:.4g}], RMS {1000 * fit.rms_m:.2f} mm, "
        f"{result.wall_s:.1f} s{cached}"
    )
