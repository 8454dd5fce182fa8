"""A study on disk: reading its table of videos, the configs of its videos, writing its tables and report.

A study is a folder of videos, a folder with ``videos.csv`` or
``videos.toml``, or such a table (one row per video: ``video``,
``calibration``, optional ``config`` and ``name``, free label columns). Its
results are ``results/<study>/``: a folder per video (written by ``whip
process``) and the study's own study.csv, study.parquet, study.html and
study.json, written here (by ``whip batch``'s client, with atomic writes).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline import __version__, storage
from pipeline.config import Config, ConfigError, config_from_mapping, config_to_mapping
from pipeline.jobs.common import load_config, manifest
from pipeline.jobs.layout import STUDY_CONFIG, STUDY_TABLES, VIDEO_SUFFIXES, StudyDir
from pipeline.study import (
    RELIABLE,
    STATUSES,
    Study,
    StudyError,
    VideoResult,
    merge_mappings,
    study_from_rows,
    study_table,
)
from pipeline.study_report import build_study_html


def _csv_rows(path: Path) -> list[tuple[str, dict[str, Any]]]:
    try:
        table = pd.read_csv(path, skipinitialspace=True)
    except (OSError, ValueError, UnicodeDecodeError) as error:
        raise StudyError(f"{path}: cannot read the study table ({error})") from None
    table.columns = [str(c).strip() for c in table.columns]
    if "video" not in table.columns:
        raise StudyError(
            f"{path}: no 'video' column; a study table has one row per video with at least a "
            "'video' column (and 'calibration', 'config', 'name' and labels as needed)"
        )
    records = table.to_dict("records")
    return [
        (f"{path.name} line {index + 2}", {str(k): v for k, v in row.items()})
        for index, row in enumerate(records)
    ]


def _toml_rows(path: Path) -> tuple[list[tuple[str, dict[str, Any]]], dict[str, Any]]:
    """The ``[[video]]`` rows of a TOML study table and its optional ``[study]`` table."""
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise StudyError(f"{path}: cannot read the study table ({error})") from None
    unknown = sorted(set(document) - {"study", "video"})
    if unknown:
        raise StudyError(
            f"{path}: unknown table {unknown[0]!r}; a TOML study has [[video]] rows and an optional [study]"
        )
    study = document.get("study", {})
    if not isinstance(study, dict) or set(study) - {"name", "calibration"}:
        raise StudyError(f"{path}: [study] takes name and calibration only")
    rows = document.get("video", [])
    if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        raise StudyError(f"{path}: write the videos as [[video]] tables, one per video")
    return [(f"{path.name} [[video]] {index + 1}", row) for index, row in enumerate(rows)], study


def _folder_rows(folder: Path) -> list[tuple[str, dict[str, Any]]]:
    videos = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
    if not videos:
        raise StudyError(
            f"{folder}: no videos ({', '.join(VIDEO_SUFFIXES)}) and no {' or '.join(STUDY_TABLES)}; "
            "give a folder of videos or a study table"
        )
    return [(p.name, {"video": p.name}) for p in videos]


def _study_table_in(folder: Path) -> Path | None:
    found = [folder / name for name in STUDY_TABLES if (folder / name).is_file()]
    if len(found) > 1:
        raise StudyError(f"{folder}: holds both {found[0].name} and {found[1].name}; keep one")
    return found[0] if found else None


def _default_calibration(base: Path) -> Path | None:
    """The calibration beside a study table: a calibration/ folder, else a camera.json."""
    for candidate in (base / "calibration", base / "camera.json"):
        if candidate.exists():
            return candidate
    return None


def read_study(path: Path, *, calibration: Path | None = None) -> Study:
    """A study from a folder of videos, a folder with videos.csv/.toml, or a CSV or TOML table.

    The study's name (its results folder) is the folder's name, or the
    table's stem (a table named videos.csv/.toml takes its folder's name),
    or ``[study] name`` in a TOML table. Paths in a table are relative to
    the table's folder. A row without a calibration takes ``calibration``,
    else the table's ``[study] calibration``, else a calibration/ folder or
    camera.json beside the table.

    Raises
    ------
    StudyError
        Naming the table, the row and what to change.
    """
    path = Path(path).absolute()
    if not path.exists():
        raise StudyError(f"{path}: no such study; give a folder of videos or a study table (.csv or .toml)")
    table = _study_table_in(path) if path.is_dir() else path
    study: dict[str, Any] = {}
    if table is None:
        rows, base, name = _folder_rows(path), path, path.name
    elif table.suffix.lower() == ".csv":
        rows, base = _csv_rows(table), table.parent
    elif table.suffix.lower() == ".toml":
        (rows, study), base = _toml_rows(table), table.parent
    else:
        raise StudyError(f"{table}: a study table is a .csv or .toml file, got {table.suffix or 'no suffix'}")
    if table is not None:
        name = str(study.get("name") or (base.name if table.name in STUDY_TABLES else table.stem))
    default = calibration or (base / study["calibration"] if "calibration" in study else None)
    return study_from_rows(
        rows,
        name=name,
        source=table or path,
        base=base,
        calibration=Path(default).absolute() if default else _default_calibration(base),
    )


def study_config_file(study: Path, given: Path | None) -> Path | None:
    """The study's whip.toml: ``given`` (--config), else a whip.toml beside the table or in the folder."""
    if given is not None:
        return Path(given)
    path = Path(study)
    candidate = (path if path.is_dir() else path.parent) / STUDY_CONFIG
    return candidate if candidate.is_file() else None


def video_config(config: Config, video_config_file: Path | None) -> Config:
    """The study's config with a video's own whip.toml (if any) applied over it, key by key.

    Raises
    ------
    ConfigError
        Naming the video's file and the key.
    """
    if video_config_file is None:
        return config
    path = Path(video_config_file)
    try:
        override = tomllib.loads(path.read_text(encoding="utf-8"))
        return config_from_mapping(merge_mappings(config_to_mapping(config), override))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found; fix the study table's config column") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, ConfigError) as error:
        raise ConfigError(f"{path}: {error}") from None


def load_study_config(study: Path, given: Path | None) -> tuple[Config, Path | None]:
    """The study's config and the file it came from (see :func:`study_config_file`)."""
    path = study_config_file(study, given)
    return load_config(path), path


def summary_lines(study: Study, results: Mapping[str, VideoResult], where: str) -> list[str]:
    """The study report's first paragraphs: how many videos came out how, and where they ran."""
    counts = {status: sum(r.status == status for r in results.values()) for status in STATUSES}
    said = ", ".join(f"{count} {status}" for status, count in counts.items() if count)
    lines = [
        f"{len(study.videos)} videos from {study.source}: {said}.",
        f"Run on {where} with whip-pipeline {__version__}.",
    ]
    if counts[RELIABLE] < len(study.videos):
        lines.append(
            "Only reliable videos' numbers should be cited; the table's message column says why not."
        )
    return lines


def write_study_files(
    study: Study,
    root: StudyDir,
    results: Mapping[str, VideoResult],
    *,
    config: Config,
    config_file: Path | None,
    cluster: dict[str, Any],
    wall_s: float,
) -> pd.DataFrame:
    """study.csv, study.parquet, study.html and study.json (the study's manifest); returns the table.

    Parameters
    ----------
    results : mapping
        Video name -> its result (the table keeps the study table's order).
    cluster : dict
        Where the study ran (for the manifest; its ``description`` for the report).
    """
    table = study_table(study, results, root.root)
    storage.write_table(root.table_csv, table)
    storage.write_table(root.table_parquet, table)
    lines = summary_lines(study, results, str(cluster.get("description", "")))
    html = build_study_html(table, name=study.name, label_names=study.label_names, lines=lines)
    storage.write_bytes(root.report_html, html.encode())
    inputs = {str(study.source): storage.file_sha256(study.source)} if Path(study.source).is_file() else {}
    if config_file is not None:
        inputs[str(config_file)] = storage.file_sha256(config_file)
    extra = {
        "job": "batch",
        "study": {"name": study.name, "source": str(study.source), "labels": list(study.label_names)},
        "cluster": cluster,
        "videos": [_video_record(results[v.name]) for v in study.videos if v.name in results],
    }
    storage.write_json(
        root.manifest, manifest(config, inputs=inputs, timings_s={"total_s": wall_s}, extra=extra)
    )
    return table


def _video_record(result: VideoResult) -> dict[str, Any]:
    return {
        "name": result.name,
        "status": result.status,
        "message": result.message,
        "warnings": list(result.warnings),
        "cache_hits": result.cache_hits,
        "wall_s": None if math.isnan(result.wall_s) else result.wall_s,
        "worker": result.worker,
        "traceback": result.traceback or None,
    }
