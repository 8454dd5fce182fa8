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

The machine is shared: the load average before and after is printed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "results" / "bench-sweep"
TARGET_S = {"eq12": 10.0, "consistent": 20.0, "off": 60.0}
ISSUE_TODAY_S = {"eq12": 46.0, "consistent": 161.0, "off": 726.0}


def whip(*arguments: str, tree: Path = REPO) -> float:
    """Run ``whip`` (the package of checkout ``tree``) in a fresh process; its wall time in seconds."""
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *arguments], capture_output=True, text=True, cwd=tree
    )
    wall = time.perf_counter() - started
    if done.returncode not in (0, 1):  # 1: a gate failed (an order unreliable); the timing still counts
        raise RuntimeError(f"whip {' '.join(arguments)} exited {done.returncode}: {done.stderr.strip()}")
    return wall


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
            before = float("nan")
            if args.before is not None:
                before = min(whip(*sweep, two, tree=args.before.resolve()) for _ in range(args.repeat))
            best = min(whip(*sweep, two) for _ in range(args.repeat))
            one = float("nan") if args.no_baseline else whip(*sweep, str(config_file(Path(folder), law, 1)))
            rows.append((law, before, one, best))
            print(f"  {law}: before {before:.1f} s, 1 worker {one:.1f} s, 2 workers {best:.1f} s", flush=True)
    print()
    print(
        "| damping | before, 2 workers s | 1 worker s (baseline) | 2 workers s | target s | issue's today s "
        "| met |"
    )
    print("|---|---|---|---|---|---|---|")
    for law, before, one, two in rows:
        target = TARGET_S.get(law, float("nan"))
        print(
            f"| {law} | {before:.1f} | {one:.1f} | {two:.1f} | {target:g} "
            f"| {ISSUE_TODAY_S.get(law, float('nan')):g} | {'yes' if two <= target else 'no'} |"
        )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
