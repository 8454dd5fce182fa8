"""What every job shares: reading the config and JSON files, manifests, worker pools, logging."""

from __future__ import annotations

import json
import logging
import platform
import subprocess
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from multiprocessing import get_context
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


def manifest(config: Config, *, inputs: dict[str, str], timings_s: dict[str, float], extra: dict) -> dict:
    """The reproducibility record written beside every result."""
    return {
        "package": "whip-pipeline",
        "version": __version__,
        "git_revision": git_revision(),
        "python": platform.python_version(),
        "config": config_to_mapping(config),
        "inputs_sha256": inputs,
        "timings_s": timings_s,
        **extra,
    }


def _worker_initialiser() -> None:
    """Workers share the cores between them: OpenCV's own thread pool would only oversubscribe them."""
    import cv2

    cv2.setNumThreads(1)


def process_pool(workers: int) -> Executor:
    """The default executor: ``workers`` fresh (spawned) processes, each single-threaded in OpenCV."""
    return ProcessPoolExecutor(
        max_workers=workers, mp_context=get_context("spawn"), initializer=_worker_initialiser
    )
