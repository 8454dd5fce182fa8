"""Every file name of a results folder, a calibration folder and a synthetic video, written once."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

SAMPLE_VIDEO = Path("videos") / "sample.mp4"
SAMPLE_CALIBRATION = Path("calibration") / "sample"
RESULTS_ROOT = Path("results")
REFERENCE_CACHE = RESULTS_ROOT / ".cache"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
STUDY_TABLES = ("videos.csv", "videos.toml")
"""The study table a study folder may hold (else every video file in it is a row)."""
STUDY_CONFIG = "whip.toml"
"""The study's own config, beside its table (or in its folder), used when no --config is given."""
SYNTH_STUDY = Path("studies") / "synthetic"


@dataclass(frozen=True)
class ResultsDir:
    """The files of one video's results folder, ``results/<video stem>/``."""

    root: Path

    @classmethod
    def for_video(cls, video: Path, out: Path = RESULTS_ROOT) -> ResultsDir:
        """``out/<video stem>``."""
        return cls(Path(out) / Path(video).stem)

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def manifest(self) -> Path:
        """Version, git revision, config, input hashes, timings, cache hits."""
        return self.root / "manifest.json"

    @property
    def cache(self) -> Path:
        """The stage cache (keys and outputs of each stage)."""
        return self.root / "cache.json"

    @property
    def lock(self) -> Path:
        """Held by the run writing to the folder."""
        return self.root / "whip.lock"

    @property
    def stale(self) -> Path:
        """Outputs of earlier runs that no longer match the latest one, moved aside."""
        return self.root / "stale"

    @property
    def verdict(self) -> Path:
        """Whether the result can be trusted: every gate and its value."""
        return self.root / "verdict.json"

    @property
    def calibration(self) -> Path:
        """The camera calibrated by ``whip process`` from a folder of views."""
        return self.root / "calibration.json"

    @property
    def camera(self) -> Path:
        """The camera the video was tracked with."""
        return self.root / "camera.json"

    @property
    def anchor(self) -> Path:
        """The whip's world frame (pivot, x direction) used by the tracking."""
        return self.root / "anchor.json"

    @property
    def tracks(self) -> Path:
        """The station table of every frame (Parquet)."""
        return self.root / "tracks.parquet"

    @property
    def tracks_csv(self) -> Path:
        """The same table as CSV, for spreadsheets."""
        return self.root / "tracks.csv"

    @property
    def track_info(self) -> Path:
        """Video header and hash, release, quality counts, warnings."""
        return self.root / "track.json"

    @property
    def hub_drive(self) -> Path:
        """A driven base's angle measured from the motor's hub over the tracked frames (CSV)."""
        return self.root / "hub_drive.csv"

    @property
    def fits_dir(self) -> Path:
        return self.root / "fits"

    @property
    def fits_index(self) -> Path:
        """Which orders the latest fit run produced."""
        return self.fits_dir / "index.json"

    def fit(self, order: int) -> Path:
        """One order's FitResult."""
        return self.fits_dir / f"N{order}.json"

    def model(self, order: int) -> Path:
        """One order's fitted model stations at the tracked times."""
        return self.fits_dir / f"N{order}.model.parquet"

    @property
    def sweep(self) -> Path:
        """Tab. 2's equivalent."""
        return self.root / "sweep.csv"

    @property
    def damping_study(self) -> Path:
        """``whip process --study damping``: every order fitted under every damping law."""
        return self.root / "study" / "damping.json"

    @property
    def errors(self) -> Path:
        """Order x time x station relative errors."""
        return self.root / "errors.csv"

    @property
    def report_markdown(self) -> Path:
        return self.root / "report.md"

    @property
    def report_html(self) -> Path:
        return self.root / "report.html"

    @property
    def figures_dir(self) -> Path:
        return self.root / "figures"

    def figure(self, name: str) -> Path:
        return self.figures_dir / name

    @property
    def recording(self) -> Path:
        """The rerun recording."""
        return self.root / "recording.rrd"

    @property
    def playable_video(self) -> Path:
        """An H.264 copy of the video, when the original is not playable by rerun."""
        return self.root / "video.mp4"


@dataclass(frozen=True)
class StudyDir:
    """The study-level files of ``results/<study>/``; each video's results folder is inside it."""

    root: Path

    @classmethod
    def for_study(cls, name: str, out: Path = RESULTS_ROOT) -> StudyDir:
        """``out/<study name>``."""
        return cls(Path(out) / name)

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def video(self, name: str) -> ResultsDir:
        """One video's results folder."""
        return ResultsDir(self.root / name)

    @property
    def table_csv(self) -> Path:
        """Video x order: labels, K_theta, equivalent E, errors, status, failed gates."""
        return self.root / "study.csv"

    @property
    def table_parquet(self) -> Path:
        """The same table as Parquet (types kept)."""
        return self.root / "study.parquet"

    @property
    def report_html(self) -> Path:
        """Figures across the videos and the table, self-contained."""
        return self.root / "study.html"

    @property
    def manifest(self) -> Path:
        """Version, config, the cluster, every video's outcome (tracebacks of bugs), timings."""
        return self.root / "study.json"

    @property
    def locked_folder(self) -> ResultsDir:
        """The study's folder as a results folder: its ``whip.lock`` is held by the study's run."""
        return ResultsDir(self.root)


@dataclass(frozen=True)
class SynthStudyFolder:
    """A rendered synthetic study: videos with their truth, one calibration, configs and the table."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def table(self) -> Path:
        """The study table (one row per video, with its labels)."""
        return self.root / STUDY_TABLES[0]

    @property
    def config(self) -> Path:
        """The study's whip.toml (fit settings shared by every video)."""
        return self.root / STUDY_CONFIG

    @property
    def calibration(self) -> Path:
        """The calibration folder every video was filmed with."""
        return self.root / "calibration"

    @property
    def videos_dir(self) -> Path:
        return self.root / "videos"

    def video(self, name: str) -> Path:
        return self.videos_dir / f"{name}.mp4"

    @property
    def configs_dir(self) -> Path:
        return self.root / "configs"

    def whip_config(self, length_m: float) -> Path:
        """The whip.toml of the whips of one length (its [whip] section)."""
        return self.configs_dir / f"length-{length_m:.2f}m.toml"


@dataclass(frozen=True)
class CalibrationFolder:
    """A calibration folder: ``board.toml``, ``views/``, optional ``plane.png``, written ``camera.json``."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def board(self) -> Path:
        return self.root / "board.toml"

    @property
    def views_dir(self) -> Path:
        return self.root / "views"

    @property
    def plane(self) -> Path:
        return self.root / "plane.png"

    @property
    def camera(self) -> Path:
        return self.root / "camera.json"

    def view_files(self) -> list[Path]:
        """The board photos in ``views/``, sorted by name."""
        if not self.views_dir.is_dir():
            return []
        return sorted(p for p in self.views_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def input_files(self) -> list[Path]:
        """Every file calibration reads: board.toml, the views, plane.png (those that exist)."""
        return [p for p in (self.board, self.plane, *self.view_files()) if p.is_file()]


def truth_files(video: Path) -> tuple[Path, Path]:
    """The truth table and metadata beside a synthetic video: ``<video>.truth.parquet``, ``.truth.json``."""
    video = Path(video)
    return video.with_suffix(".truth.parquet"), video.with_suffix(".truth.json")


def simulation_manifest(table: Path) -> Path:
    """The manifest beside ``whip simulate``'s table."""
    table = Path(table)
    return table.with_name(table.name + ".manifest.json")


def move_aside(results: ResultsDir, path: Path) -> Path:
    """Move an output that no longer matches the latest run into ``stale/`` (same relative path).

    Nothing is deleted: an earlier result of the same name in stale/ is replaced.
    """
    target = results.stale / Path(path).resolve().relative_to(results.root.resolve())
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(path, target)
    return target
