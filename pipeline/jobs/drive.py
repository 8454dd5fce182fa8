"""A driven base's angle for the fit: the encoder's CSV, the motor's hub in the footage, or the stations.

Which one is ``[fit] drive`` (:meth:`pipeline.config.Config.drive_source`). The
hub is measured over the tracked frames (:func:`measure_hub`): the video is read
again, the hub's arm found in every frame the tracks hold, and the drive written
to ``hub_drive.csv`` (frame, t_s, the smoothed angle in radians and degrees, and
each frame's own measure, the uncertainty and the pivot's share), the arm measured about
the pivot combined with the hub's centre from its rim (:func:`pipeline.hub.combined_anchor`);
cached by the tracks, the camera, the video and the hub's geometry, so ``whip fit`` and
``whip process`` measure it once.
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import storage
from pipeline.camera_json import anchor_from_json
from pipeline.config import Config
from pipeline.hub import (
    HubError,
    band_angles_rad,
    bands_mean_rad,
    combined_anchor,
    drive_uncertainty,
    rim_centre,
    smooth_drive,
)
from pipeline.jobs.cache import StageCache, content_key
from pipeline.jobs.calibrate import load_camera
from pipeline.jobs.common import Progress, read_json
from pipeline.jobs.layout import ResultsDir
from pipeline.kinematics import (
    BASE_STATIONS,
    DriveError,
    base_angle_from_stations,
    check_encoder,
    encoder_drive,
)
from pipeline.records import BaseDrive, StationTracks
from pipeline.video import FrameReader

HUB_COLUMNS = ("frame", "t_s", "angle_rad", "angle_deg", "measured_rad")
"""hub_drive.csv: the frame, its time from release, the drive (smoothed in time, radians and degrees)
and the arm's angle measured in that frame alone (the mean of its bands of rings', radians)."""

HUB_SIGMA_COLUMNS = ("sigma_rad", "pivot_sigma_rad")
"""hub_drive.csv's uncertainty (:func:`pipeline.hub.drive_uncertainty`): the drive's standard uncertainty
and the pivot's share of it (empty when the pivot's uncertainty was not estimated), radians; the same in
every row today. Files written before they were added read as not estimated."""

STATIONS_SOURCE = f"the whip's tangent at the pivot (its first {BASE_STATIONS} stations)"


def base_drive_of(
    config: Config, observations: StationTracks, results: ResultsDir | None = None
) -> BaseDrive | None:
    """A driven base's angle from where ``[fit] drive`` says (None for a free base).

    Parameters
    ----------
    config : Config
    observations : StationTracks
        The tracked stations (their times are the drive's, the encoder is checked against them).
    results : ResultsDir, optional
        The results folder, needed for the hub (its measure is cached there).

    Raises
    ------
    DriveError
        For an encoder file that cannot be read, is too short, or is on another clock or zero than the
        footage; stations that cannot give the angle at the pivot (one line saying which and how to fix it).
    HubError
        For a hub that cannot be measured (no arm seen in a frame, too small in the image).
    """
    source = config.drive_source()
    if source == "":
        return None
    if source == "encoder":
        return _encoder(config, observations)
    if source == "hub":
        if results is None:
            raise DriveError(
                'fit.drive = "hub" measures the hub in a results folder\'s video; none was given'
            )
        return measure_hub(results, config)
    return replace(base_angle_from_stations(observations), source=STATIONS_SOURCE)


def require_encoder(config: Config) -> None:
    """Refuse a drive from an encoder file that is not there, before any work (DriveError)."""
    if config.drive_source() == "encoder" and not Path(config.fit.encoder_csv).is_file():
        raise DriveError(f"{config.fit.encoder_csv}: no such encoder file (fit.encoder_csv)")


def _encoder(config: Config, observations: StationTracks) -> BaseDrive:
    path = Path(config.fit.encoder_csv)
    encoder = encoder_drive(*_encoder_columns(path), source=str(path))
    try:
        footage = base_angle_from_stations(observations)
    except DriveError:
        footage = None  # the footage cannot say: only the encoder's length is checked
    check_encoder(encoder, footage, window_s=config.fit.window_s)
    return encoder


def _encoder_columns(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, angle_rad) of an encoder CSV with columns t_s and angle_rad or angle_deg."""
    if not path.is_file():
        raise DriveError(f"{path}: no such encoder file (fit.encoder_csv)")
    try:
        table = pd.read_csv(path)
    except (ValueError, OSError, UnicodeDecodeError) as error:
        raise DriveError(f"{path}: not a CSV table ({error})") from None
    if "t_s" not in table or not ({"angle_rad", "angle_deg"} & set(table.columns)):
        raise DriveError(
            f"{path}: expected columns t_s and angle_rad (or angle_deg), got "
            + ", ".join(map(str, table.columns))
        )
    try:
        t_s = table["t_s"].to_numpy(float)
        angle = (
            table["angle_rad"].to_numpy(float)
            if "angle_rad" in table
            else np.radians(table["angle_deg"].to_numpy(float))
        )
    except ValueError:
        raise DriveError(f"{path}: t_s and the angle must be numbers") from None
    return t_s, angle


def encoder_input(config: Config) -> dict[str, str]:
    """The encoder's file and hash when the drive comes from it (an input of the fit), else nothing."""
    if config.drive_source() != "encoder":
        return {}
    path = Path(config.fit.encoder_csv)
    return {str(path): storage.file_sha256(path)} if path.is_file() else {}


# ---------------------------------------------------------------- the hub


def _tracked_video(results: ResultsDir) -> tuple[Path, str]:
    """The video the folder's tracks come from and its hash as tracking recorded them (track.json)."""
    video = read_json(results.track_info, "re-run whip track").get("video", {})
    path, digest = video.get("path"), video.get("sha256")
    if not path or not digest:
        raise storage.StorageError(f"{results.track_info}: no video recorded; re-run whip track")
    return Path(path), str(digest)


def hub_key(results: ResultsDir, config: Config) -> str:
    """The hub's measure's cache key: the tracks, camera, anchor, video and the hub's geometry."""
    files = [results.tracks, results.camera, results.anchor]
    missing = [path for path in files if not path.is_file()]
    if missing:
        raise storage.StorageError(f"{missing[0]}: missing; run whip track (or whip process) first")
    _, video_sha256 = _tracked_video(results)
    hashes = [storage.file_sha256(path) for path in files]
    # The measure's own rings and smoothing are in the key through the code's digest (content_key).
    return content_key("hub", *hashes, video_sha256, asdict(config.hub))


def measure_hub(
    results: ResultsDir,
    config: Config,
    *,
    cache: StageCache | None = None,
    progress: Progress | None = None,
) -> BaseDrive:
    """The drive from the hub's arm over the folder's tracked frames; hub_drive.csv written, or reused.

    The caller holds the folder's lock (``whip fit``, ``whip process``); ``cache`` is the caller's
    stage cache, if it has one (one instance per run, so that the stages it records are all kept).

    Raises
    ------
    HubError
        A one-line message naming the frame where no arm is seen (or the hub too small in the image) and
        what to set instead; nothing is written then.
    """
    if not config.hub.given:
        raise HubError(
            "the hub's drive needs its geometry: set [hub] radius_m and arm_width_m (metres), or choose "
            '[fit] drive = "encoder" or "stations"'
        )
    cache = StageCache(results) if cache is None else cache
    cache.stage(
        "hub",
        hub_key(results, config),
        [results.hub_drive],
        lambda: _measure(results, config, progress),
    )
    return read_hub_drive(results)


def _measure(results: ResultsDir, config: Config, progress: Progress | None) -> None:
    tracks = storage.read_table(results.tracks).drop_duplicates("frame").sort_values("frame")
    frames, t_s = tracks["frame"].to_numpy(np.int64), tracks["t_s"].to_numpy(float)
    video, _ = _tracked_video(results)
    if not video.is_file():
        raise storage.StorageError(
            f"{video}: the tracked video is not there; the hub's drive is measured from its frames "
            "(re-run whip process with the video where it is)"
        )
    camera = load_camera(results.camera)
    anchor = anchor_from_json(read_json(results.anchor, "re-run whip track"))
    wanted = set(frames.tolist())

    def chosen():
        return (
            frame for index, frame in enumerate(FrameReader(video, pixel_format="gray")) if index in wanted
        )

    hub = config.hub
    # The pivot combined with the hub's centre from its rim (a first pass over the frames), when the
    # pivot's uncertainty is known (from the motion): the arm's angle is measured about the combined centre.
    if anchor.pivot_sigma_px is not None:
        anchor = combined_anchor(anchor, rim_centre(chosen(), camera, anchor, radius_m=hub.radius_m))
    try:
        bands = band_angles_rad(
            _counted(chosen(), frames.size, progress),
            camera,
            anchor,
            radius_m=hub.radius_m,
            arm_m=hub.arm_width_m,
        )
    except HubError as error:
        raise HubError(
            f"{video}: {_named_frame(error, frames)}; check [hub] radius_m and arm_width_m, or choose "
            '[fit] drive = "encoder" or "stations"'
        ) from None
    if bands.shape[1] != frames.size:
        raise HubError(
            f"{video}: {bands.shape[1]} of the {frames.size} tracked frames decode; re-run whip track"
        )
    measured = bands_mean_rad(bands)
    drive = smooth_drive(t_s, bands, source=_hub_source(results))
    sigma_rad, pivot_rad = drive_uncertainty(drive.sigma_rad or 0.0, camera, anchor, radius_m=hub.radius_m)
    table = pd.DataFrame(
        {
            "frame": frames,
            "t_s": t_s,
            "angle_rad": drive.angle_rad,
            "angle_deg": np.degrees(drive.angle_rad),
            "measured_rad": measured,
            "sigma_rad": sigma_rad,
            "pivot_sigma_rad": math.nan if pivot_rad is None else pivot_rad,
        }
    )
    storage.write_table(results.hub_drive, table)


def _named_frame(error: HubError, frames: np.ndarray) -> str:
    """The error with the video's frame number instead of the position among the tracked frames."""
    text = str(error)
    head, _, rest = text.partition(": ")
    if head.startswith("frame ") and head[6:].isdigit() and int(head[6:]) < frames.size:
        return f"frame {int(frames[int(head[6:])])}: {rest}"
    return text


def _counted(frames, total: int, progress: Progress | None):
    for done, frame in enumerate(frames, start=1):
        yield frame
        if progress is not None:
            progress(done, total)


def _hub_source(results: ResultsDir) -> str:
    return f"the hub's arm in the footage ({results.hub_drive.name})"


def read_hub_drive(results: ResultsDir) -> BaseDrive:
    """hub_drive.csv as a drive.

    Raises
    ------
    StorageError
        For a missing file or a table without the columns :data:`HUB_COLUMNS`.
    """
    path = results.hub_drive
    table = storage.read_table(path)
    missing = [name for name in HUB_COLUMNS if name not in table.columns]
    if missing:
        raise storage.StorageError(f"{path}: missing column {missing[0]!r}; re-run whip fit")
    angle = table["angle_rad"].to_numpy(float)
    if not np.all(np.isfinite(angle)):
        raise storage.StorageError(f"{path}: angle_rad: expected finite angles; re-run whip fit")
    return BaseDrive(
        table["t_s"].to_numpy(float),
        angle,
        _hub_source(results),
        sigma_rad=_column_sigma(table, "sigma_rad"),
        pivot_sigma_rad=_column_sigma(table, "pivot_sigma_rad"),
    )


def _column_sigma(table: pd.DataFrame, column: str) -> float | None:
    """The largest of a column of standard uncertainties; None when absent, empty or not all >= 0."""
    sigma = table[column].to_numpy(float) if column in table else np.array([math.nan])
    known = bool(np.all(np.isfinite(sigma)) and np.all(sigma >= 0))
    return float(sigma.max()) if known else None


def drive_summary(drive: BaseDrive | None) -> dict[str, object]:
    """Where the drive came from, its range and standard uncertainty and the pivot's share of it, for the
    manifest and the report (empty for a free base; ``sigma_deg`` and ``pivot_sigma_deg`` None where the
    source gives none)."""
    if drive is None:
        return {}
    return {
        "source": drive.source,
        "sigma_deg": None if drive.sigma_rad is None else math.degrees(drive.sigma_rad),
        "pivot_sigma_deg": None if drive.pivot_sigma_rad is None else math.degrees(drive.pivot_sigma_rad),
        "t_s": [float(drive.t_s[0]), float(drive.t_s[-1])],
        "angle_deg": [float(np.degrees(drive.angle_rad.min())), float(np.degrees(drive.angle_rad.max()))],
        "frames": int(drive.t_s.size),
        "step_s": float(np.median(np.diff(drive.t_s))) if drive.t_s.size > 1 else math.nan,
    }
