"""The ``whip`` command line: argument parsing, progress, exit codes; each subcommand calls one job.

Exit codes: 0 done and reliable; 1 bad input, a failed solve, or a result
marked unreliable by its gates (the results are still written, so the user
can see why); 2 bad arguments; 3 a bug; 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.config import DAMPING_LAWS, MAX_ORDER, PAPER_ORDERS, STUDIES
from pipeline.errors import PipelineError

EXIT_OK = 0
EXIT_ERROR = 1  # an input or setting the user can fix, or a result its gates mark unreliable
EXIT_USAGE = 2  # argparse's own code for bad arguments
EXIT_BUG = 3  # anything unexpected
EXIT_INTERRUPTED = 130

log = logging.getLogger("whip")


def _warn(message: str) -> None:
    """A warning the user should read: one line on stderr (not through logging, which may be captured)."""
    print(f"whip: warning: {message}", file=sys.stderr)


def _integer(text: str) -> int:
    try:
        value = int(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from error
    return value


def _orders(text: str) -> tuple[int, ...]:
    """``4,9,19`` or ``paper`` (Tab. 2's twelve orders); each order once, in the order given."""
    if text.strip().lower() == "paper":
        return PAPER_ORDERS
    try:
        orders = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected orders such as 4,9,19 or 'paper', got {text!r}") from None
    if not orders or any(not 1 <= order <= MAX_ORDER for order in orders):
        raise argparse.ArgumentTypeError(f"orders must be between 1 and {MAX_ORDER}, got {text!r}")
    return tuple(dict.fromkeys(orders))


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    return width, height


def _config(args: argparse.Namespace):
    from pipeline.jobs.common import load_config

    return load_config(args.config)


# ---------------------------------------------------------------- progress


PROGRESS_UNITS = {"calibrate": "view", "track": "frame", "fit": "order", "report": "step"}


def _progress(label: str) -> Callable[[int, int | None], None] | None:
    """A progress bar on stderr for a long stage (tqdm), on a terminal only."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar: dict[str, Any] = {}

    def show(done: int, total: int | None) -> None:
        if "bar" not in bar:
            bar["bar"] = tqdm(total=total, desc=label, unit=PROGRESS_UNITS.get(label, "step"), leave=False)
        if total is not None and bar["bar"].total != total:  # a stage that found more work on the way
            bar["bar"].total = total
        bar["bar"].update(done - bar["bar"].n)
        if total and done >= total:
            bar["bar"].close()

    return show


def _stage_line(stage: str, cached: bool, seconds: float) -> None:
    """One plain line per finished stage, so a log file (or a terminal) shows where the run is."""
    print(f"whip: {stage:<9} {'cached' if cached else f'done in {seconds:.1f} s'}", file=sys.stderr)


# ---------------------------------------------------------------- simulate


def _add_simulate(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "simulate",
        parents=[common],
        help="simulate the N-R PRBM released from horizontal",
        description="Simulate the N-R PRBM released from horizontal at rest and write the 11 stations "
        "(s = 0, 0.1 L, ..., L) at every sample as a tidy table.",
    )
    parser.add_argument("--order", type=_integer, default=4, help=f"PRBM order N, 1..{MAX_ORDER} (default 4)")
    parser.add_argument(
        "--k-theta", type=float, default=1e-4, help="stiffness coefficient K_theta (default 1e-4)"
    )
    parser.add_argument("--duration", type=float, default=1.0, help="simulated time, s (default 1)")
    parser.add_argument("--fps", type=float, default=100.0, help="samples per second (default 100)")
    parser.add_argument(
        "--damping",
        choices=list(DAMPING_LAWS),
        default=None,
        help="damping law (default from the config): "
        + "; ".join(f"{name}: {law.summary}" for name, law in DAMPING_LAWS.items()),
    )
    parser.add_argument("--damping-scale", type=float, default=1.0, help="damping multiplier (default 1)")
    parser.add_argument("--config", type=Path, default=None, help="whip.toml with [whip] and [simulation]")
    parser.add_argument(
        "--table",
        type=Path,
        default=Path("results/simulate/stations.csv"),
        help="the station table to write, .csv or .parquet (default results/simulate/stations.csv)",
    )
    parser.add_argument("--plot", type=Path, default=None, help="also write a Fig. 3-style PNG here")
    parser.set_defaults(handler=_simulate)


def _simulate(args: argparse.Namespace) -> int:
    from pipeline.jobs.simulate import SimulateJob, run_simulate

    outcome = run_simulate(
        SimulateJob(
            order=args.order,
            k_theta=args.k_theta,
            duration_s=args.duration,
            fps=args.fps,
            out=args.table,
            damping_scale=args.damping_scale,
            damping=args.damping,
            plot=args.plot,
            config_file=args.config,
        ),
        _config(args),
    )
    print(
        f"simulated {args.order}R PRBM, K_theta = {args.k_theta:g}: {outcome.n_samples} samples "
        f"in {outcome.wall_s:.2f} s; tip at t = {args.duration:g} s: "
        f"({outcome.tip_final_m[0]:+.3f}, {outcome.tip_final_m[1]:+.3f}) m"
    )
    print(f"stations: {outcome.table}")
    if outcome.plot is not None:
        print(f"figure:   {outcome.plot}")
    print(f"manifest: {outcome.manifest}")
    return EXIT_OK


# ---------------------------------------------------------------- calibrate


def _add_calibrate(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        parents=[common],
        help="calibrate the camera and the swing plane from board photos",
        description="Calibrate from a folder with board.toml, views/ (photos of the board in varied "
        "poses) and optionally plane.png (the board flat in the swing plane, rows horizontal). "
        "Writes camera.json into the folder.",
    )
    parser.add_argument("folder", type=Path, help="calibration folder, e.g. calibration/sample")
    parser.add_argument(
        "--camera",
        type=Path,
        default=None,
        help="where to write the camera model (default: camera.json in the folder)",
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml ([calibrate])")
    parser.set_defaults(handler=_calibrate)


def _calibrate(args: argparse.Namespace) -> int:
    from pipeline.jobs.calibrate import CalibrateJob, run_calibrate

    outcome = run_calibrate(
        CalibrateJob(args.folder, out=args.camera), _config(args), progress=_progress("calibrate")
    )
    camera = outcome.camera
    k = camera.camera_matrix
    total = len(camera.views_used) + len(camera.views_rejected)
    print(f"views used      {len(camera.views_used)} of {total}")
    print(
        f"views rejected  {len(camera.views_rejected)}"
        + "".join(f"\n  {name}: {reason}" for name, reason in camera.views_rejected)
    )
    held = None if camera.model_selection is None else camera.model_selection.held_out_rms_px
    held_text = "" if held is None else f" (held-out {held[camera.distortion_model]:.3f} px)"
    print(f"RMS             {camera.rms_px:.3f} px{held_text}")
    sigma = None if camera.uncertainty is None else 3.0 * camera.uncertainty.sigma_matrix_px
    pm = (lambda i: "") if sigma is None else (lambda i: f" +- {sigma[i]:.2f}")
    print(
        f"fx, fy          {k[0, 0]:.2f}{pm(0)}, {k[1, 1]:.2f}{pm(1)} px"
        + ("" if sigma is None else " (3 sigma)")
    )
    print(
        f"cx, cy          {k[0, 2]:.2f}{pm(2)}, {k[1, 2]:.2f}{pm(3)} px"
        + ("" if sigma is None else " (3 sigma)")
    )
    _print_model(camera)
    _print_distortion(camera)
    _print_per_view(camera)
    if camera.plane is None:
        print("plane           none: intrinsics only (add plane.png to map pixels to the swing plane)")
    else:
        _print_plane(camera.plane)
        if outcome.pixel_size_at_pivot_m is None:
            print("pixel at pivot  unknown until tracking locates the pivot (no pivot_mm in board.toml)")
        else:
            print(f"pixel at pivot  {outcome.pixel_size_at_pivot_m * 1000:.3f} mm")
    for warning in outcome.warnings:
        _warn(warning)
    print(f"camera model    {outcome.camera_path}")
    return EXIT_OK


def _print_model(camera) -> None:
    selection = camera.model_selection
    if selection is None:
        print(f"distortion      {camera.distortion_model}")
        return
    held = ", ".join(f"{name} {rms:.3f}" for name, rms in selection.held_out_rms_px.items())
    print(f"distortion      {selection.chosen}: {selection.reason}")
    print(f"  held-out RMS  {held} px")


def _print_distortion(camera) -> None:
    sigma = None if camera.uncertainty is None else 3.0 * camera.uncertainty.sigma_distortion
    parts = [
        f"{name} {value:.5g}" + ("" if sigma is None else f" +- {sigma[i]:.2g}")
        for i, (name, value) in enumerate(zip(camera.distortion_names, camera.distortion, strict=True))
    ]
    note = "" if sigma is None else " (3 sigma)"
    for start in range(0, len(parts), 4):
        label = "coefficients" if start == 0 else ""
        end = note if start + 4 >= len(parts) else ","
        print(f"  {label:<14}{', '.join(parts[start : start + 4])}{end}")


def _print_per_view(camera) -> None:
    errors = camera.per_view_rms_px
    if not errors:
        return
    cells = [f"{name} {errors[name]:.3f}" for name in camera.views_used]
    width = max(len(c) for c in cells) + 2
    print("per-view RMS (px)")
    for start in range(0, len(cells), 4):
        print("  " + "".join(c.ljust(width) for c in cells[start : start + 4]).rstrip())


def _print_plane(plane) -> None:
    print(f"plane           plane.png reprojects to {plane.plane_rms_px:.3f} px RMS")
    u = plane.uncertainty
    if u is None:
        return
    tip = "" if u.tip_mm != u.tip_mm else f", {u.tip_mm:.2f} mm at the tip"  # NaN: no tip path
    print(
        f"plane error     {u.median_mm:.2f} mm median, {u.max_mm:.2f} mm max over the {u.region}{tip} "
        f"(1 sigma; 3 sigma {3 * u.max_mm:.2f} mm)"
    )


# ---------------------------------------------------------------- synth


def _add_synth(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "synth",
        parents=[common],
        help="render a synthetic whip video with ground truth (regenerates the bundled sample)",
        description="Render a whip video through a known camera from a reference motion (a Cosserat rod "
        "with PyElastica, else a 99R PRBM), with <video>.truth.parquet/.truth.json beside it and "
        "optionally a calibration folder. With no options it regenerates the bundled sample.",
    )
    parser.add_argument("--video", type=Path, default=Path("videos/sample.mp4"), help="output .mp4")
    parser.add_argument(
        "--calibration", type=Path, default=Path("calibration/sample"), help="calibration folder to write"
    )
    parser.add_argument("--no-calibration", action="store_true", help="do not write a calibration folder")
    parser.add_argument("--duration", type=float, default=1.0, help="seconds after release (default 1)")
    parser.add_argument("--fps", type=float, default=240.0, help="frame rate (default 240)")
    parser.add_argument("--size", type=_size, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)")
    parser.add_argument("--seed", type=_integer, default=0, help="random seed (default 0)")
    parser.add_argument("--occluder", action="store_true", help="a pole crosses the whip 0.25-0.4 s")
    parser.add_argument("--tip-out", action="store_true", help="frame the camera so the tip leaves the view")
    parser.add_argument(
        "--reference", choices=["auto", "pyelastica", "prbm"], default="auto", help="reference motion model"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml with the [whip] spec")
    motion = parser.add_argument_group(
        "the reference motion (default: released straight and horizontal at rest)"
    )
    motion.add_argument(
        "--release-angle",
        type=float,
        default=0.0,
        metavar="DEG",
        help="start turned about the pivot (below: < 0)",
    )
    motion.add_argument(
        "--sag", type=float, default=0.0, metavar="M", help="start sagging by M at its middle"
    )
    motion.add_argument(
        "--base",
        choices=["free", "driven"],
        default="free",
        help="free pivot, or a motor's clamp (its hub drawn; <video>.encoder.csv written)",
    )
    motion.add_argument(
        "--drive-amplitude", type=float, default=-30.0, metavar="DEG", help="driven swing A (default -30)"
    )
    motion.add_argument(
        "--drive-frequency",
        type=float,
        default=1.0,
        metavar="HZ",
        help="driven swing's frequency f (default 1)",
    )
    motion.add_argument(
        "--kelvin-voigt", type=float, default=0.0, metavar="PA_S", help="bending viscosity eta (Kelvin-Voigt)"
    )
    parser.set_defaults(handler=_synth)


def _synth_motion(args: argparse.Namespace) -> dict:
    """The reference's start, drive and damping options; a free base's drive options left out."""
    motion = {
        "release_angle_deg": args.release_angle,
        "sag_m": args.sag,
        "kelvin_voigt_pa_s": args.kelvin_voigt,
    }
    if args.base == "driven":
        motion.update(
            base="driven", drive_amplitude_deg=args.drive_amplitude, drive_frequency_hz=args.drive_frequency
        )
    return motion


def _synth(args: argparse.Namespace) -> int:
    from pipeline.jobs.synth import run_synth, synth_job

    outcome = run_synth(
        synth_job(
            args.video,
            None if args.no_calibration else args.calibration,
            duration_s=args.duration,
            fps=args.fps,
            seed=args.seed,
            occluder=args.occluder,
            tip_out=args.tip_out,
            image_size=args.size,
            reference_backend=args.reference,
            motion=_synth_motion(args),
        ),
        _config(args),
    )
    cached = " (cached)" if outcome.reference_cached else ""
    print(f"reference  {outcome.reference_source}{cached}")
    print(f"video      {outcome.video}: {outcome.frames} frames, release at frame {outcome.release_frame}")
    print(f"truth      {outcome.truth}")
    if outcome.calibration is not None:
        print(f"calibration {outcome.calibration}")
    print(f"wall time  {outcome.wall_s:.1f} s")
    return EXIT_OK


# ---------------------------------------------------------------- track


def _add_track(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "track",
        parents=[common],
        help="track the whip's 11 stations in every frame of a video",
        description="Segment and skeletonise the whip in every frame, place the 11 arc-length stations "
        "(base, 9 interior, tip) in pixels and metres, find the release instant, and write "
        "tracks.parquet and .csv into the results folder. Exits 1 when a tracking gate fails.",
    )
    parser.add_argument("video", type=Path, help="video file (mp4, avi, mov, mkv, ...)")
    parser.add_argument(
        "--calibration",
        type=Path,
        required=True,
        help="calibration folder (with camera.json or board.toml + views/) or a camera.json",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="results folder (default results/<video stem>)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml ([whip], [track.*], [video])")
    parser.set_defaults(handler=_track)


def _print_failed(checks: Sequence) -> None:
    for check in checks:
        print(f"whip: unreliable: {check.message}", file=sys.stderr)


def _track(args: argparse.Namespace) -> int:
    from pipeline.jobs.track import TrackJob, run_track

    outcome = run_track(
        TrackJob(args.video, args.calibration, results_dir=args.out),
        _config(args),
        progress=_progress("track"),
    )
    for warning in outcome.warnings:
        _warn(warning)
    numbers = outcome.summary
    print(f"frames          {numbers['frames']} at {numbers['fps']:g} fps")
    print(
        f"release         frame {numbers['release_frame']} "
        f"(t = {numbers['release_time_s']:.4f} s on the video's clock)"
    )
    print(f"frames ok       {100 * numbers['share_ok']:.1f} %")
    print(f"median length   {100 * numbers['median_length_ratio']:.2f} % of L")
    print(f"tracks          {outcome.tracks_path}")
    _print_failed(outcome.failed)
    return EXIT_ERROR if outcome.failed else EXIT_OK


# ---------------------------------------------------------------- fit


def _add_fit(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "fit",
        parents=[common],
        help="fit K_theta per PRBM order to tracked stations (grid + IPOPT)",
        description="Fit K_theta by least squares over every valid tracked station from release to the end "
        "of the window: the decade grid first, then IPOPT from its best point. Writes fits/N{N}.json "
        "and sweep.csv (Tab. 2's equivalent) into the results folder.",
    )
    parser.add_argument("results", type=Path, help="results folder with tracks.parquet")
    parser.add_argument(
        "--orders", type=_orders, default=None, help="e.g. 4,9,19 or 'paper' (default 1,4,9,19)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml ([whip], [simulation], [fit])")
    parser.set_defaults(handler=_fit)


def _print_fits(results: Sequence) -> None:
    print("order  K_theta     95% interval (log10)   K [N m/rad]  RMS [mm]  avg err %  status")
    for r in sorted(results, key=lambda r: r.order):
        low, high = r.interval_log10
        print(
            f"{r.order:>5}  {r.k_theta:<10.4g}  [{low:+.3f}, {high:+.3f}]       {r.k_n_m_per_rad:<11.4g}  "
            f"{1000 * r.rms_m:<8.2f}  {r.mean_average_percent:<9.2f}  {r.status}"
        )


def _not_converged(orders: Sequence[int]) -> None:
    print(
        f"whip: error: IPOPT did not converge for order(s) {', '.join(map(str, orders))}; "
        "their results are flagged (success = false), see fits/N*.json",
        file=sys.stderr,
    )


def _fit(args: argparse.Namespace) -> int:
    from pipeline.jobs.fit import FitJob, fit_notes, run_fit

    outcome = run_fit(FitJob(args.results, orders=args.orders), _config(args), progress=_progress("fit"))
    for note in fit_notes(outcome.results):
        _warn(note)
    _print_fits(outcome.results)
    print(f"sweep           {outcome.sweep_path}")
    if outcome.failed:
        _not_converged(outcome.failed)
        return EXIT_ERROR
    return EXIT_OK


# ---------------------------------------------------------------- report and view


def _add_report(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "report",
        parents=[common],
        help="rebuild the error tables, figures and report from saved results",
        description="Rebuild errors.csv, sweep.csv, figures/*.png, report.md, report.html and the verdict "
        "from the saved tracks and fits alone: no video decoding, no IPOPT unless --refit. Exits 1 when "
        "the result is unreliable.",
    )
    parser.add_argument("results", type=Path, help="results folder (results/<video-stem>)")
    parser.add_argument("--refit", action="store_true", help="re-run the fits first")
    parser.add_argument(
        "--recording", action="store_true", help="also rebuild recording.rrd (needs the video)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml")
    parser.set_defaults(handler=_report)


def _print_verdict(verdict) -> None:
    for note in verdict.notes:
        _warn(note.message)
    if verdict.reliable:
        print(f"verdict         reliable ({verdict.preferred_order}R: every gate passed)")
        return
    print("verdict         UNRELIABLE: see the report's first lines")
    _print_failed(verdict.failed)


def _report(args: argparse.Namespace) -> int:
    from pipeline.jobs.report import ReportJob, run_report

    outcome = run_report(
        ReportJob(args.results, refit=args.refit, recording=args.recording),
        _config(args),
        progress=_progress("report"),
    )
    print(f"errors          {outcome.errors}")
    print(f"figures         {len(outcome.figures)} in {outcome.markdown.parent / 'figures'}")
    if outcome.recording is not None:
        print(f"recording       {outcome.recording}")
    print(f"report          {outcome.html}")
    _print_verdict(outcome.verdict)
    return EXIT_OK if outcome.verdict.reliable else EXIT_ERROR


def _add_view(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "view",
        parents=[common],
        help="open a results folder's recording in the rerun viewer",
        description="Open results/<stem>/recording.rrd in the rerun viewer; without a display, say how to "
        "view it in a browser or elsewhere.",
    )
    parser.add_argument("results", type=Path, help="results folder or a .rrd file")
    parser.set_defaults(handler=_view)


def _view(args: argparse.Namespace) -> int:
    import subprocess

    from pipeline.jobs.report import view_command

    command, message = view_command(args.results)
    print(message)
    if command is not None:
        subprocess.Popen(command)  # the viewer runs on after we exit
    return EXIT_OK


# ---------------------------------------------------------------- process


def _add_process(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "process",
        parents=[common],
        help="the whole job: calibrate, track, fit, report, recording (cached)",
        description="Process a video end to end: calibrate (if given a folder of views), track the 11 "
        "stations, fit K_theta for each order (grid + IPOPT), write the report and the rerun recording. "
        "Each stage is cached by the hashes of its inputs, so a re-run does only what changed. "
        "With no VIDEO, processes the bundled sample (videos/sample.mp4 with calibration/sample). "
        "Exits 1 when the result is unreliable (its gates failed); the report says why.",
    )
    parser.add_argument("video", type=Path, nargs="?", default=None, help="video file (default: the sample)")
    parser.add_argument("--calibration", type=Path, default=None, help="calibration folder or camera.json")
    parser.add_argument(
        "--orders", type=_orders, default=None, help="e.g. 4,9,19 or 'paper' (default 1,4,9,19)"
    )
    parser.add_argument("--config", type=Path, default=None, help="whip.toml (every option of every stage)")
    parser.add_argument(
        "--out", type=Path, default=None, help="results folder (default results/<video stem>)"
    )
    parser.add_argument("--no-recording", action="store_true", help="skip the rerun recording")
    parser.add_argument(
        "--study",
        action="append",
        choices=STUDIES,
        default=[],
        help="add a study to the report: 'damping' fits --orders (default Tab. 2's twelve) under every "
        "damping law of [fit] study_laws and compares K_theta against N and the held-out errors",
    )
    parser.set_defaults(handler=_process)


def _process(args: argparse.Namespace) -> int:
    from pipeline.jobs.process import ProcessJob, run_process

    outcome = run_process(
        ProcessJob(
            video=args.video,
            calibration=args.calibration,
            orders=args.orders,
            results_dir=args.out,
            recording=not args.no_recording,
            config_file=args.config,
            studies=tuple(dict.fromkeys(args.study)),
        ),
        _config(args),
        progress_for=_progress,
        stage_done=_stage_line,
    )
    for warning in outcome.warnings:
        _warn(warning)
    cached = [stage for stage, hit in outcome.cache_hits.items() if hit]
    print(f"results         {outcome.results_dir}" + (f" (cached: {', '.join(cached)})" if cached else ""))
    _print_fits(outcome.fits)
    if outcome.recording is not None:
        print(
            f"recording       {outcome.recording}  "
            f"(open it with: whip view {shlex.quote(str(outcome.results_dir))})"
        )
    print(f"manifest        {outcome.manifest}")
    print(f"report          {outcome.report}")
    _print_verdict(outcome.verdict)
    if outcome.failed_orders:
        _not_converged(outcome.failed_orders)
    return EXIT_ERROR if outcome.failed_orders or not outcome.verdict.reliable else EXIT_OK


# ---------------------------------------------------------------- batch


def _add_batch(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "batch",
        parents=[common],
        help="a study of many videos through whip process, on this machine or a Dask cluster",
        description="Run every video of a study through whip process (the same stages and per-stage cache) "
        "on a Dask cluster, into results/<study>/<video>/, then write study.csv, study.parquet and "
        "study.html across the videos. STUDY is a folder of videos, a folder with videos.csv or videos.toml, "
        "or such a table (one row per video: video, calibration, optional config and name, free label "
        "columns). A bad video gets an error row and the rest go on. Exits 0 when every video is reliable, "
        "1 when one is not (or failed on its input), 3 when one hit a bug. With --synth, renders a small "
        "synthetic study with known truth into STUDY instead (default studies/synthetic).",
    )
    parser.add_argument("study", type=Path, nargs="?", default=None, help="study folder or table")
    parser.add_argument("--synth", action="store_true", help="render a synthetic study into STUDY and stop")
    parser.add_argument("--calibration", type=Path, default=None, help="calibration of rows that give none")
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="the study's whip.toml (default: whip.toml beside the table)",
    )
    parser.add_argument(
        "--orders", type=_orders, default=None, help="e.g. 4,9,19 or 'paper', for every video"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="the study's results folder (default results/<study>)"
    )
    parser.add_argument("--no-recording", action="store_true", help="skip each video's rerun recording")
    parser.add_argument(
        "--scheduler", default=None, metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://head:8786"
    )
    parser.add_argument(
        "--workers", type=_integer, default=None, help="local cluster's worker processes (default: the cores)"
    )
    parser.add_argument(
        "--dashboard",
        default=None,
        metavar="ADDRESS",
        help="serve the local cluster's Dask dashboard, e.g. :8787 (needs bokeh)",
    )
    parser.set_defaults(handler=_batch, batch_parser=parser)


class _BatchDisplay:
    """The progress of a study: a bar of videos with each running video's stage on a terminal, and a
    plain line per finished video either way."""

    def __init__(self) -> None:
        import threading

        self.bar: Any = None
        self.running: dict[str, str] = {}
        self.lock = threading.Lock()  # stages arrive on Dask's event thread, videos on the main one

    def start(self, study, cluster) -> None:
        print(
            f"whip: study {study.name}: {len(study.videos)} videos on {cluster.description}", file=sys.stderr
        )
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=len(study.videos), desc="videos", unit="video", leave=False)

    def stage(self, event) -> None:
        with self.lock:
            self.running[event.video] = event.text
            if self.bar is not None:
                self.bar.set_postfix_str(", ".join(f"{v}: {t}" for v, t in list(self.running.items())[-3:]))

    def video(self, result, done: int, total: int) -> None:
        line = f"whip: [{done}/{total}] {result.name:<16} {result.status:<10} {_video_summary(result)}"
        with self.lock:
            self.running.pop(result.name, None)
            if self.bar is not None:
                self.bar.write(line, file=sys.stderr)
                self.bar.update(1)
            else:
                print(line, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _video_summary(result) -> str:
    fit = result.preferred
    cached = " (cached)" if result.cached else ""
    if fit is None:
        return result.message
    low, high = result.preferred_interval
    return (
        f"{fit.order}R K_theta {fit.k_theta:.4g} [{low:.4g}, {high:.4g}], RMS {1000 * fit.rms_m:.2f} mm, "
        f"{result.wall_s:.1f} s{cached}"
    )


def _print_study(outcome) -> None:
    print("video             status      order  K_theta     95% interval           E equiv [GPa]  avg err %")
    for result in outcome.videos.values():
        fit = result.preferred
        if fit is None:
            print(f"{result.name:<17} {result.status:<10}  -")
            continue
        low, high = result.preferred_interval
        modulus = fit.k_theta * result.youngs_modulus_pa / 1e9
        print(
            f"{result.name:<17} {result.status:<10} {fit.order:>6}  {fit.k_theta:<10.4g}  "
            f"[{low:<8.4g}, {high:<8.4g}]   {modulus:<13.4g}  {fit.mean_average_percent:.2f}"
        )
    print(f"table           {outcome.table_csv} (and {outcome.table_parquet.name})")
    print(f"report          {outcome.report_html}")
    print(f"manifest        {outcome.manifest}")


def _batch(args: argparse.Namespace) -> int:
    from pipeline.jobs.batch import BatchJob, run_batch, run_batch_synth
    from pipeline.jobs.layout import SYNTH_STUDY
    from pipeline.jobs.study import load_study_config
    from pipeline.jobs.synth import SynthStudyJob

    if args.synth:
        job = SynthStudyJob(folder=args.study or SYNTH_STUDY)
        synthetic, cluster = run_batch_synth(
            job, _config(args), scheduler=args.scheduler, workers=args.workers
        )
        print(f"study           {synthetic.table}: {len(synthetic.videos)} videos")
        print(f"rendered on     {cluster.description}")
        print(f"config          {synthetic.config}")
        print(f"wall time       {synthetic.wall_s:.1f} s")
        print(f"next            whip batch {shlex.quote(str(args.study or SYNTH_STUDY))}")
        return EXIT_OK
    if args.study is None:
        args.batch_parser.error("give the study (a folder of videos or a table), or --synth to render one")
    config, config_file = load_study_config(args.study, args.config)
    display = _BatchDisplay()
    try:
        outcome = run_batch(
            BatchJob(
                study=args.study,
                calibration=args.calibration,
                config_file=config_file,
                orders=args.orders,
                out=args.out,
                recording=not args.no_recording,
                scheduler=args.scheduler,
                workers=args.workers,
                dashboard=args.dashboard,
            ),
            config,
            on_start=display.start,
            on_stage=display.stage,
            on_video=display.video,
        )
    finally:
        display.close()
    _print_study(outcome)
    for result in outcome.videos.values():
        for warning in result.warnings:
            _warn(f"{result.name}: {warning}")
        if result.status != "reliable":
            print(f"whip: {result.name}: {result.status}: {result.message}", file=sys.stderr)
        if result.traceback and args.debug:
            print(result.traceback, file=sys.stderr, end="")
    counts = outcome.counts
    if counts["reliable"] < len(outcome.videos):
        said = ", ".join(f"{n} {status}" for status, n in counts.items() if n and status != "reliable")
        print(f"whip: {counts['reliable']} of {len(outcome.videos)} videos reliable; {said}", file=sys.stderr)
    if counts["bug"]:
        return EXIT_BUG
    return EXIT_OK if counts["reliable"] == len(outcome.videos) else EXIT_ERROR


# ---------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    """The ``whip`` argument parser with every subcommand."""
    # --debug is accepted before or after the subcommand; SUPPRESS keeps a subcommand's default from
    # overwriting a --debug given before it.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="tracebacks, debug log"
    )
    parser = argparse.ArgumentParser(
        prog="whip",
        description="Turn a video of a falling flexible whip into a validated N-R PRBM.",
    )
    parser.add_argument("--version", action="version", version=f"whip-pipeline {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and the debug log")
    subparsers = parser.add_subparsers(title="commands", dest="command", required=True)
    for add in (
        _add_simulate,
        _add_calibrate,
        _add_synth,
        _add_track,
        _add_fit,
        _add_report,
        _add_view,
        _add_process,
        _add_batch,
    ):
        add(subparsers, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``whip`` command; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="whip: %(levelname)s: %(message)s")
    if args.debug:  # our own debug output only, not every library's
        log.setLevel(logging.DEBUG)
    started = time.perf_counter()
    try:
        code = args.handler(args)
        log.debug("%s finished in %.1f s", args.command, time.perf_counter() - started)
        return code
    except PipelineError as error:
        if args.debug:
            traceback.print_exc()
        print(f"whip: error: {error}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("whip: interrupted; finished results are kept, nothing half-written was left", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as error:  # a bug: say so, briefly, unless debugging
        if args.debug:
            traceback.print_exc()
        print(
            f"whip: internal error: {type(error).__name__}: {error} (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return EXIT_BUG


if __name__ == "__main__":
    sys.exit(main())
