"""``whip synth``: a rendered whip video with its ground truth (the bundled sample by default)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import EXIT_OK, config_for, image_size, integer


def add(subparsers, common: argparse.ArgumentParser) -> None:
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
    parser.add_argument(
        "--size", type=image_size, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)"
    )
    parser.add_argument("--seed", type=integer, default=0, help="random seed (default 0)")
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
    parser.set_defaults(handler=run)


def synth_motion(args: argparse.Namespace) -> dict:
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


def run(args: argparse.Namespace) -> int:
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
            motion=synth_motion(args),
        ),
        config_for(args),
    )
    cached = " (cached)" if outcome.reference_cached else ""
    print(f"reference  {outcome.reference_source}{cached}")
    print(f"video      {outcome.video}: {outcome.frames} frames, release at frame {outcome.release_frame}")
    print(f"truth      {outcome.truth}")
    if outcome.calibration is not None:
        print(f"calibration {outcome.calibration}")
    print(f"wall time  {outcome.wall_s:.1f} s")
    return EXIT_OK
