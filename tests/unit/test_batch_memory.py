"""A study's worker gives back the memory a finished video freed (glibc keeps it in its thread's arena)."""

import sys
import threading
from pathlib import Path

import pytest

from pipeline.jobs.video_task import release_freed_memory

CHURN_MB = 200  # what the thread allocates in small blocks, as a video's frames and tables do
BLOCK_BYTES = 2000  # below glibc's mmap threshold (128 KiB): served from the thread's arena
KEEP_EVERY = 1000  # one block in a thousand outlives the thread, so the arena cannot shrink from its top
# At least this share of the churn must come back: the kept blocks pin a page each (0.4 MB in all), and
# the allocator may keep some slack.
RETURNED_SHARE = 0.5


def resident_mb() -> float:
    status = Path("/proc/self/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS"))) / 1024


def churn(kept: list) -> None:
    blocks = [bytearray(BLOCK_BYTES) for _ in range(CHURN_MB * 1_000_000 // BLOCK_BYTES)]
    kept.extend(blocks[::KEEP_EVERY])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and needs glibc's malloc_trim")
def test_memory_a_finished_thread_freed_goes_back_to_the_system():
    kept: list = []
    thread = threading.Thread(target=churn, args=(kept,))
    thread.start()
    thread.join()
    held = resident_mb()
    assert release_freed_memory()
    returned = held - resident_mb()
    assert returned >= RETURNED_SHARE * CHURN_MB, f"only {returned:.0f} MB of {CHURN_MB} MB given back"
    assert len(kept) == CHURN_MB * 1_000_000 // BLOCK_BYTES // KEEP_EVERY
