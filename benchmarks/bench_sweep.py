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


def whip(*arguments: str) -> float:
    """Run ``whip`` in a fresh process; its wall time in seconds (raises if it fails)."""
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", *arguments], capture_output=True, text=True)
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
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()}")
    results = tracked_sample()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for law in args.laws.split(","):
            sweep = ("fit", str(results), "--orders", "paper", "--config")
            two = str(config_file(Path(folder), law, 2))
            whip(*sweep, two)  # fills the compiled-model cache
            best = min(whip(*sweep, two) for _ in range(args.repeat))
            one = float("nan") if args.no_baseline else whip(*sweep, str(config_file(Path(folder), law, 1)))
            rows.append((law, one, best))
            print(f"  {law}: 1 worker {one:.1f} s, 2 workers {best:.1f} s", flush=True)
    print()
    print("| damping | 1 worker s (baseline) | 2 workers s | target s | issue's today s | met |")
    print("|---|---|---|---|---|---|")
    for law, one, two in rows:
        target = TARGET_S.get(law, float("nan"))
        print(
            f"| {law} | {one:.1f} | {two:.1f} | {target:g} | {ISSUE_TODAY_S.get(law, float('nan')):g} "
            f"| {'yes' if two <= target else 'no'} |"
        )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
