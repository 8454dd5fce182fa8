"""``whip simulate``: one PRBM released from horizontal -> a station table (and a Fig. 3 plot)."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline import report, storage
from pipeline.config import Config, ConfigError
from pipeline.jobs.common import deferred_interrupts, manifest
from pipeline.jobs.layout import simulation_manifest
from pipeline.prbm import build_model
from pipeline.simulate import simulate
from pipeline.tables import station_table


@dataclass(frozen=True)
class SimulateJob:
    """What ``whip simulate`` was asked to do.

    Attributes
    ----------
    order : int
    k_theta : float
    duration_s, fps : float
        Simulated time and output samples per second.
    out : Path
        The station table, .csv or .parquet.
    damping_scale : float
    damping : str or None
        A damping law overriding ``[simulation] damping``.
    plot : Path or None
        Also draw Fig. 3 here.
    config_file : Path or None
        The whip.toml the config came from, hashed into the manifest (never re-read).
    """

    order: int
    k_theta: float
    duration_s: float
    fps: float
    out: Path
    damping_scale: float = 1.0
    damping: str | None = None
    plot: Path | None = None
    config_file: Path | None = None


@dataclass(frozen=True)
class SimulateOutcome:
    """What ``whip simulate`` wrote."""

    table: Path
    manifest: Path
    plot: Path | None
    n_samples: int
    tip_final_m: tuple[float, float]
    wall_s: float


def run_simulate(job: SimulateJob, config: Config) -> SimulateOutcome:
    """Simulate one PRBM and write its station table (and Fig. 3 plot)."""
    if not (job.duration_s > 0 and np.isfinite(job.duration_s)):
        raise ConfigError(f"--duration: expected a positive number of seconds, got {job.duration_s!r}")
    if not (job.fps > 0 and np.isfinite(job.fps)):
        raise ConfigError(f"--fps: expected a positive frame rate, got {job.fps!r}")
    if Path(job.out).suffix.lower() not in storage.TABLE_SUFFIXES:
        raise storage.StorageError(f"--out {job.out}: expected a .csv or .parquet file name")
    if job.damping is not None:
        config = replace(config, simulation=replace(config.simulation, damping=job.damping))
    n_samples = int(np.floor(job.duration_s * job.fps + 1e-9)) + 1
    t_s = np.arange(n_samples) / job.fps

    started = time.perf_counter()
    with deferred_interrupts():  # Ctrl-C waits for the integration rather than dumping CasADi's inputs
        model = build_model(config.whip, job.order, damping=config.simulation.damping)
        built = time.perf_counter()
        result = simulate(model, job.k_theta, t_s, damping_scale=job.damping_scale, params=config.simulation)
    simulated = time.perf_counter()

    storage.write_table(job.out, station_table(result.stations))
    plot_path = None
    if job.plot is not None:
        plot_path = Path(job.plot)
        storage.write_bytes(plot_path, report.model_positions_png(result))
    timings = {
        "build_s": built - started,
        "simulate_s": simulated - built,
        "write_s": time.perf_counter() - simulated,
    }
    inputs = {} if job.config_file is None else {str(job.config_file): storage.file_sha256(job.config_file)}
    manifest_path = simulation_manifest(job.out)
    extra = {
        "job": "simulate",
        "order": job.order,
        "k_theta": job.k_theta,
        "damping_scale": job.damping_scale,
        "duration_s": job.duration_s,
        "fps": job.fps,
    }
    storage.write_json(manifest_path, manifest(config, inputs=inputs, timings_s=timings, extra=extra))
    tip = result.stations_m[-1, -1]
    return SimulateOutcome(
        table=Path(job.out),
        manifest=manifest_path,
        plot=plot_path,
        n_samples=n_samples,
        tip_final_m=(float(tip[0]), float(tip[1])),
        wall_s=simulated - started,
    )
