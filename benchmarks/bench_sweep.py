"""Tab. 2's twelve orders fitted on the tracked bundled sample, under each damping law.

Run from the repository root: ``python benchmarks/bench_sweep.py [--laws eq12,consistent,off]``.
Tracks the sample once (kept in ``results/bench-sweep/``), then times
``whip fit RESULTS --orders paper`` in a fresh process per law, as
``whip process --orders paper`` runs its fit stage (2 worker processes, start-up
and the compiled-model cache as a user's second run has them: each law is run
once first to fill that cache, untimed, and then ``--repeat`` times). The
baseline measured in the same run is the same sweep on one worker
(``[execution] workers = 1``): what two cores buy. The "issue" column is the
figure the performance issue measured before this work, on its machine.
``--before DIR`` also times the same 2-worker sweep with the code of another
checkout (``DIR``, e.g. ``git archive <commit> | tar -x -C DIR``) in the same
run, on the same tracks: the code before a change, beside it.

The machine is shared: the load average before and after is printed, and beside each
wall time the CPU time (user + system) of the sweep's processes (``whip`` and the workers it
waited for): steadier than wall time when others load the machine, and divided by the
workers it bounds what the sweep's wall time would be on two idle cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "results" / "bench-sweep"
TARGET_S = {"eq12": 10.0, "consistent": 20.0, "off": 60.0}
ISSUE_TODAY_S = {"eq12": 46.0, "consistent": 161.0, "off": 726.0}


@dataclass(frozen=True)
class Timing:
    """Wall time and the CPU time (user + system) of a process and the descendants it waited for, s."""

    wall_s: float
    cpu_s: float

    def __str__(self) -> str:
        return f"{self.wall_s:.1f} s (CPU {self.cpu_s:.1f} s)"


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def whip(*arguments: str, tree: Path = REPO) -> Timing:
    """Run ``whip`` (the package of checkout ``tree``) in a fresh process and time it."""
    started, cpu_before = time.perf_counter(), children_cpu_s()
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *arguments], capture_output=True, text=True, cwd=tree
    )
    timing = Timing(time.perf_counter() - started, children_cpu_s() - cpu_before)
    if done.returncode not in (0, 1):  # 1: a gate failed (an order unreliable); the timing still counts
        raise RuntimeError(f"whip {' '.join(arguments)} exited {done.returncode}: {done.stderr.strip()}")
    return timing


def fastest(timings: list[Timing]) -> Timing:
    """The fastest wall time and, apart, the least CPU time of repeats."""
    return Timing(min(t.wall_s for t in timings), min(t.cpu_s for t in timings))


NOT_RUN = Timing(float("nan"), float("nan"))


def tracked_sample() -> Path:
    """The bundled sample tracked once (tracks.parquet beside camera.json)."""
    results = ROOT / "sample"
    if not (results / "tracks.parquet").is_file():
        video, calibration = REPO / "videos" / "sample.mp4", REPO / "calibration" / "sample"
        whip("track", str(video), "--calibration", str(calibration), "--out", str(results))
    return results


def config_file(folder: Path, law: str, workers: int) -> Path:
    path = folder / f"{law}-{workers}.toml"
    path.write_text(f'[simulation]\ndamping = "{law}"\n\n[execution]\nworkers = {workers}\n')
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--laws", default="eq12,consistent,off")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--no-baseline", action="store_true", help="skip the one-worker sweeps")
    parser.add_argument("--no-warmup", action="store_true", help="the compiled-model cache is already full")
    parser.add_argument("--before", type=Path, help="a checkout whose code is timed beside this one's")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()}")
    results = tracked_sample()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for law in args.laws.split(","):
            sweep = ("fit", str(results), "--orders", "paper", "--config")
            two = str(config_file(Path(folder), law, 2))
            if not args.no_warmup:
                whip(*sweep, two)  # fills the compiled-model cache
            before = NOT_RUN
            if args.before is not None:
                before = fastest([whip(*sweep, two, tree=args.before.resolve()) for _ in range(args.repeat)])
            best = fastest([whip(*sweep, two) for _ in range(args.repeat)])
            one = NOT_RUN if args.no_baseline else whip(*sweep, str(config_file(Path(folder), law, 1)))
            rows.append((law, before, one, best))
            print(
                f"  {law}: before {before}, 1 worker {one}, 2 workers {best}; load {os.getloadavg()[0]:.1f}",
                flush=True,
            )
    print()
    print(
        "| damping | before, 2 workers s | 1 worker s (baseline) | 2 workers s | 2 workers CPU s / 2 "
        "| target s | issue's today s | met (wall) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for law, before, one, two in rows:
        target = TARGET_S.get(law, float("nan"))
        print(
            f"| {law} | {before} | {one} | {two.wall_s:.1f} | {two.cpu_s / 2:.1f} | {target:g} "
            f"| {ISSUE_TODAY_S.get(law, float('nan')):g} | {'yes' if two.wall_s <= target else 'no'} |"
        )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
