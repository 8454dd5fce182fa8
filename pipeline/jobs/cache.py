"""The stage cache of a results folder: a stage is skipped when its key and its outputs are unchanged."""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline import __version__, storage
from pipeline.jobs.common import code_digest, log
from pipeline.jobs.layout import ResultsDir

STAGES = ("calibrate", "track", "hub", "fit", "study", "report")
"""The cached stages of ``whip process``, in order (``hub`` only for a driven base measured from the
motor's hub, ``study`` only with ``--study``)."""


def content_key(*parts: object) -> str:
    """A content key: SHA-256 of the JSON of ``parts``, the package version and its code, 16 hex digits."""
    text = json.dumps([__version__, code_digest(), *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class StageCache:
    """Stage keys and outputs in ``cache.json``, and the hits and timings of this run.

    Output paths are stored relative to the results folder, so a copied or
    moved folder keeps its cache.
    """

    def __init__(self, results: ResultsDir) -> None:
        self.results = results
        self.entries: dict[str, Any] = {}
        with contextlib.suppress(json.JSONDecodeError, UnicodeDecodeError, OSError):
            if results.cache.is_file():
                loaded = json.loads(results.cache.read_text(encoding="utf-8"))
                self.entries = loaded if isinstance(loaded, dict) else {}  # a damaged cache costs a recompute
        self.hits: dict[str, bool] = {}
        self.timings_s: dict[str, float] = {}
        self.keys: dict[str, str] = {}

    def _relative(self, path: Path) -> str:
        path = Path(path)
        with contextlib.suppress(ValueError):
            return str(path.resolve().relative_to(self.results.root.resolve()))
        return str(path)

    def _exists(self, name: str) -> bool:
        path = Path(name)
        return (path if path.is_absolute() else self.results.root / path).exists()

    def hit(self, stage: str, key: str) -> bool:
        """Whether ``stage`` last ran with ``key`` and all its outputs are still there."""
        entry = self.entries.get(stage)
        if not isinstance(entry, dict) or entry.get("key") != key:
            return False
        return all(self._exists(name) for name in entry.get("outputs", []))

    def store(self, stage: str, key: str, outputs: Sequence[Path]) -> None:
        """Record that ``stage`` ran with ``key`` and wrote ``outputs``."""
        self.entries[stage] = {"key": key, "outputs": [self._relative(p) for p in outputs]}
        storage.write_json(self.results.cache, self.entries)

    def invalidate_from(self, stage: str) -> None:
        """Drop ``stage``'s entry and those of every stage after it: their outputs are being rewritten.

        A job run on its own (``whip fit``, ``whip report``) calls this, so a
        later ``whip process`` never takes their outputs for its own.
        """
        later = STAGES[STAGES.index(stage) :]
        if any(self.entries.pop(name, None) is not None for name in later):
            storage.write_json(self.results.cache, self.entries)

    def stage(self, stage: str, key: str, outputs: Sequence[Path], compute: Callable[[], object]) -> bool:
        """Run ``compute`` unless the stage is cached; record the hit, the key and the time taken.

        Returns whether it was a cache hit.
        """
        started = time.perf_counter()
        hit = self.hit(stage, key)
        log.debug("stage %s: key %s, %s", stage, key, "cached" if hit else "running")
        if not hit:
            compute()
            self.store(stage, key, outputs)
        self.hits[stage] = hit
        self.keys[stage] = key
        self.timings_s[f"{stage}_s"] = time.perf_counter() - started
        return hit
