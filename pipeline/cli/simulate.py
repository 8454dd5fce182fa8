"""``whip simulate``: the N-R PRBM released from horizontal, its stations written."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import EXIT_OK, config_for, integer
from pipeline.config import DAMPING_LAWS, MAX_ORDER


def add(subparsers, common: argparse.ArgumentParser) -> None:
    parser = subparsers.add_parser(
        "simulate",
        parents=[common],
        help="simulate the N-R PRBM released from horizontal",
        description="Simulate the N-R PRBM released from horizontal at rest and write the 11 stations "
        "(s = 0, 0.1 L, ..., L) at every sample as a tidy table.",
    )
    parser.add_argument("--order", type=integer, default=4, help=f"PRBM order N, 1..{MAX_ORDER} (default 4)")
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
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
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
        config_for(args),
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
