"""``whip fit``: the tracks of a results folder -> fits/N{N}.json, the models' stations and sweep.csv."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from pipeline import storage
from pipeline.config import PAPER_ORDERS, Config
from pipeline.fit import FitError, damping_study, sweep, window
from pipeline.fit_drive import drive_shift
from pipeline.gates import Check, drive_accuracy_check, drive_check, fit_checks
from pipeline.jobs.cache import StageCache
from pipeline.jobs.common import Progress, deferred_interrupts, process_pool, read_json
from pipeline.jobs.drive import base_drive_of, drive_summary
from pipeline.jobs.layout import ResultsDir, move_aside
from pipeline.jobs.lock import results_lock
from pipeline.records import DampingStudy, FitResult, RecordError, StationTracks
from pipeline.tables import TableError, station_table, station_tracks, sweep_table


@dataclass(frozen=True)
class FitJob:
    """What ``whip fit`` was asked to do.

    Attributes
    ----------
    results_dir : Path
        A results folder with tracks.parquet.
    orders : tuple of int, optional
        Overrides ``[fit] orders``.
    """

    results_dir: Path
    orders: tuple[int, ...] | None = None


@dataclass(frozen=True)
class FitOutcome:
    """What ``whip fit`` wrote."""

    results: tuple[FitResult, ...]
    sweep_path: Path
    failed: tuple[int, ...]
    checks: tuple[Check, ...]


def read_tracks(results: ResultsDir, length_m: float) -> StationTracks:
    """The tracked stations of a results folder, or a clear error naming the file and the column."""
    path = results.tracks
    if not path.is_file():
        raise storage.StorageError(f"{path}: no tracks here; run whip track (or whip process) first")
    try:
        return station_tracks(storage.read_table(path), length_m=length_m, source=str(path))
    except TableError as error:
        raise TableError(f"{error}; re-run whip track, or fix the table") from None


def fit_outputs(results: ResultsDir, orders: tuple[int, ...]) -> list[Path]:
    """The files :func:`run_fit` writes for ``orders``."""
    per_order = [path for order in orders for path in (results.fit(order), results.model(order))]
    return [results.fits_index, results.sweep, *per_order]


def run_fit(
    job: FitJob,
    config: Config,
    *,
    executor_for: Callable[[int], Executor] | None = None,
    progress: Progress | None = None,
) -> FitOutcome:
    """Fit every order to the tracks; write fits/N{N}.json, model tables, fits/index.json and sweep.csv.

    ``executor_for(workers)`` gives the executor for a sweep of several orders
    (default :func:`pipeline.jobs.common.process_pool`); a single order runs
    here with its grid in ``execution.workers`` threads.
    """
    results_dir = ResultsDir(job.results_dir)
    with results_lock(results_dir):
        return _fit(job, config, results_dir, executor_for, progress)


def _fit(
    job: FitJob,
    config: Config,
    results_dir: ResultsDir,
    executor_for: Callable[[int], Executor] | None,
    progress: Progress | None,
) -> FitOutcome:
    orders = config.fit.orders if job.orders is None else tuple(dict.fromkeys(job.orders))
    fit_params = replace(config.fit, orders=orders)
    observations = read_tracks(results_dir, config.whip.length_m)
    StageCache(results_dir).invalidate_from("fit")
    workers = config.execution.workers
    arguments = (config.whip, observations, config.simulation, fit_params)
    drive = base_drive_of(config, observations, results_dir)
    if len(fit_params.orders) > 1 and workers > 1:
        with (executor_for or process_pool)(workers) as executor:
            results = sweep(*arguments, executor=executor, progress=progress, drive=drive)
    else:
        with deferred_interrupts() as stop_requested:
            results = sweep(
                *arguments, threads=workers, progress=progress, stop_requested=stop_requested, drive=drive
            )
    window_obs = window(observations, fit_params.window_s)
    checks: list[Check] = []
    if drive is not None and drive.sigma_rad is not None:  # a drive measured from the footage
        checks.append(drive_accuracy_check(drive.sigma_rad, drive.pivot_sigma_rad))
    for result in results:
        storage.write_json(results_dir.fit(result.order), result.to_json())
        if result.model_stations_m is None:
            raise FitError(f"{result.order}R: the fit returned no model stations")
        model = StationTracks(
            t_s=window_obs.t_s, station_s_m=window_obs.station_s_m, stations_m=result.model_stations_m
        )
        storage.write_table(
            results_dir.model(result.order), station_table(model, constants={"order": result.order})
        )
        checks += fit_checks(
            result, model, observations, config.whip, config.gates, window_s=fit_params.window_s
        )
        if drive is not None and result.success:
            with deferred_interrupts():  # Ctrl-C waits for the integrations (CasADi would dump its inputs)
                shift = drive_shift(config.whip, observations, config.simulation, fit_params, result, drive)
            if shift is not None:
                checks.append(drive_check(result, shift.log10_k_theta, shift.sigma_rad))
    storage.write_table(results_dir.sweep, sweep_table(results))
    # Which fits belong to this run: a report never mixes in older fits of other orders.
    storage.write_json(
        results_dir.fits_index,
        {
            "orders": [r.order for r in results],
            "fit": asdict(fit_params),
            "simulation": asdict(config.simulation),
            "drive": drive_summary(drive),
            "checks": [c.to_json() for c in checks],
        },
    )
    _move_other_orders_aside(results_dir, {r.order for r in results})
    failed = tuple(r.order for r in results if not r.success)
    return FitOutcome(tuple(results), results_dir.sweep, failed, tuple(checks))


def fit_notes(fits: tuple[FitResult, ...] | list[FitResult]) -> list[str]:
    """What the user should be told about these fits (a start that fell back...), each note once."""
    return list(dict.fromkeys(note for fit in fits for note in fit.notes))


def _move_other_orders_aside(results: ResultsDir, orders: set[int]) -> None:
    """Fits of orders this run did not fit go to stale/, so the folder holds one run's results."""
    for path in sorted(results.fits_dir.glob("N*.*")):
        order = path.name[1:].split(".")[0]
        if order.isdigit() and int(order) not in orders:
            move_aside(results, path)


def load_fits(results: ResultsDir, length_m: float) -> tuple[list[FitResult], dict[int, StationTracks]]:
    """The latest fit run's fits and model stations (the orders fits/index.json lists)."""
    fits: list[FitResult] = []
    models: dict[int, StationTracks] = {}
    if not results.fits_index.is_file():
        return fits, models
    for order in read_json(results.fits_index, "re-run whip fit")["orders"]:
        path = results.fit(order)
        try:
            fit = FitResult.from_json(read_json(path, "re-run whip fit"), source=str(path))
        except RecordError as error:
            raise storage.StorageError(str(error)) from None
        model_path = results.model(order)
        if not model_path.is_file():
            raise storage.StorageError(f"{model_path}: missing; re-run whip fit")
        models[int(order)] = station_tracks(
            storage.read_table(model_path), length_m=length_m, source=str(model_path)
        )
        fits.append(fit)
    return fits, models


@dataclass(frozen=True)
class StudyJob:
    """``whip process --study damping``: every order under every damping law on the folder's tracks.

    Attributes
    ----------
    results_dir : Path
        A results folder with tracks.parquet.
    orders : tuple of int, optional
        The orders to compare (default Tab. 2's twelve).
    """

    results_dir: Path
    orders: tuple[int, ...] | None = None


def run_damping_study(
    job: StudyJob,
    config: Config,
    *,
    executor_for: Callable[[int], Executor] | None = None,
    progress: Progress | None = None,
) -> DampingStudy:
    """Fit the study's orders under each of ``[fit] study_laws``; write study/damping.json.

    Each fit also records its held-out RMS (:func:`pipeline.fit.damping_study`),
    which says which law the data prefer. The study records the hash of the
    tracks it was fitted to, so a report never shows it beside other tracks.
    """
    results_dir = ResultsDir(job.results_dir)
    with results_lock(results_dir):
        orders = PAPER_ORDERS if job.orders is None else tuple(dict.fromkeys(job.orders))
        params = replace(config.fit, orders=orders)
        observations = read_tracks(results_dir, config.whip.length_m)
        arguments = (config.whip, observations, config.simulation, params)
        drive = base_drive_of(config, observations, results_dir)
        workers = config.execution.workers
        if workers > 1:
            with (executor_for or process_pool)(workers) as executor:
                study = damping_study(*arguments, executor=executor, progress=progress, drive=drive)
        else:
            with deferred_interrupts() as stop_requested:
                study = damping_study(
                    *arguments, progress=progress, stop_requested=stop_requested, drive=drive
                )
        study = replace(study, tracks_sha256=storage.file_sha256(results_dir.tracks))
        storage.write_json(results_dir.damping_study, study.to_json())
    return study


def load_damping_study(results: ResultsDir) -> DampingStudy | None:
    """The folder's damping study, if there is one and it was fitted to the folder's current tracks."""
    path = results.damping_study
    if not path.is_file():
        return None
    try:
        study = DampingStudy.from_json(
            read_json(path, "re-run whip process --study damping"), source=str(path)
        )
    except RecordError as error:
        raise storage.StorageError(str(error)) from None
    if not results.tracks.is_file() or study.tracks_sha256 != storage.file_sha256(results.tracks):
        return None  # fitted to other tracks: stale
    return study
