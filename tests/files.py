"""Checks of a results folder's files that several test modules share."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd


def all_files_whole(folder: Path) -> bool:
    """No temporary names, no lock left, every JSON parses and every table reads: nothing half-written."""
    for path in folder.rglob("*"):
        if ".part" in path.name or path.name == "whip.lock":
            return False
        if path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".parquet":
            pd.read_parquet(path)
    return True


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}
