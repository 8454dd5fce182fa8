"""Result files: atomic writes, JSON and tables on disk, file hashes.

Every file is written to a temporary name in its destination folder and
renamed into place, so an interrupted run never leaves a half-written
result and an earlier result stays intact until the new one is complete.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from pipeline.errors import PipelineError

if TYPE_CHECKING:
    import pandas as pd

TABLE_SUFFIXES = (".csv", ".parquet")


class StorageError(PipelineError):
    """A result cannot be read or written."""


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; rename it to ``path`` on success.

    On any exception the temporary file is removed and ``path`` is untouched.
    """
    with atomic_path(path) as temporary, open(temporary, mode) as stream:
        yield stream
        stream.flush()
        os.fsync(stream.fileno())


def _publish(temporary: str, path: Path) -> None:
    """Give the temporary file the permissions of a normally created file, then rename it."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(temporary, 0o666 & ~umask)
    os.replace(temporary, path)


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary file name beside ``path`` for writers that need a name; renamed on success.

    The temporary name keeps ``path``'s suffix, so format-guessing writers work.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(
            prefix=f".{path.stem}.part.", suffix=path.suffix, dir=path.parent
        )
        os.close(handle)
    except OSError as error:
        raise StorageError(
            f"cannot write to {path.parent}: {error.strerror}; choose a writable output folder"
        ) from error
    try:
        yield Path(temporary)
        _publish(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as stream:
        stream.write(data)


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON, atomically."""
    write_bytes(path, (json.dumps(payload, indent=2, sort_keys=True, default=_json_default) + "\n").encode())


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot store {type(value).__name__} as JSON")


def write_table(path: Path, table: pd.DataFrame) -> None:
    """Write a table as CSV or Parquet, chosen by the suffix of ``path``, atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise StorageError(f"{path}: expected a .csv or .parquet file name, got {suffix or 'no suffix'!r}")
    with atomic_open(path, "wb") as stream:
        if suffix == ".csv":
            table.to_csv(stream, index=False, float_format="%.9g")
        else:
            table.to_parquet(stream, index=False)


def read_table(path: Path) -> pd.DataFrame:
    """Read a table written by :func:`write_table`."""
    # Imported here: pandas takes half a second to import, and the tracking workers, which import this
    # module through the jobs layer, never read a table.
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise StorageError(f"{path}: file not found")
    try:
        return pd.read_csv(path) if path.suffix.lower() == ".csv" else pd.read_parquet(path)
    except (ValueError, OSError) as error:
        raise StorageError(f"{path}: cannot read the table ({error})") from error


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def user_cache_dir(name: str) -> Path:
    """A folder of the user's cache for ``name``: ``$WHIP_CACHE_DIR/name``, else
    ``$XDG_CACHE_HOME/whip-pipeline/name``, else ``~/.cache/whip-pipeline/name`` (not created)."""
    if os.environ.get("WHIP_CACHE_DIR"):
        return Path(os.environ["WHIP_CACHE_DIR"]) / name
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "whip-pipeline" / name
