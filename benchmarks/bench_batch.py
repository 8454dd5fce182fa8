"""whip batch against sequential whip process runs: 8 short videos on a local cluster of 2 worker processes.

Run from the repository root: ``python benchmarks/bench_batch.py``. Renders
(once, kept in results/bench-batch/) a synthetic study of 8 videos of the 1 m
whip (0.5 s after release, 640x360, 240 fps; orders 4 and 9, damping off) and
a 2.5 s video for tracking in ranges, then measures, in this order:

1. the baseline: ``whip process`` on each video in turn, each in a fresh
   process (start-up and imports paid every time, as a user's loop would);
2. ``whip batch`` on the study in a fresh process (a LocalCluster of 2
   workers; start-up paid once per worker); 1 and 2 are interleaved
   ``--repeat`` times (default 2) and the fastest of each counts, with its
   CPU time (user + system, its worker processes included);
3. the study twice more in this process, on one cluster it instruments
   (16 videos, the second time without rerun recordings): Dask's task
   stream (each task's compute and transfer time), the round trip of an
   empty task (client to worker and from inside a task, as a video's own
   small tasks go), and each worker's resident memory after every video;
4. the 2.5 s video tracked in ranges on that cluster (tasks of about 40
   frames): the tracking ranges' compute time against Dask's overhead.

Every run starts from empty results folders (no cache). The machine is shared:
the load average and the CPU time stolen by the hypervisor are printed.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "results" / "bench-batch"
STUDY = ROOT / "study"
LONG = ROOT / "long"
VIDEOS = 8
WORKERS = 2


def stolen_s() -> float:
    """CPU seconds the hypervisor gave to other machines so far (the steal column of /proc/stat)."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def render() -> None:
    """The study and the long video, rendered once with two worker processes."""
    from pipeline.config import Config
    from pipeline.jobs.common import process_pool
    from pipeline.jobs.synth import SynthStudyJob, run_synth_study

    if not (STUDY / "videos.csv").is_file():
        # Seed 1: every video tracks whole (seed 0 puts a whip-coloured block behind one video's pivot).
        job = SynthStudyJob(folder=STUDY, lengths_m=(1.0,), repeats=VIDEOS, duration_s=0.5, seed=1)
        with process_pool(WORKERS) as pool:
            run_synth_study(job, Config(), executor=pool)
    if not (LONG / "videos.csv").is_file():
        job = SynthStudyJob(folder=LONG, lengths_m=(1.0,), repeats=1, duration_s=2.5, window_s=0.5, seed=3)
        run_synth_study(replace(job, reference=replace(job.reference, duration_s=2.6)), Config())


def fresh(folder: Path) -> Path:
    import shutil

    shutil.rmtree(folder, ignore_errors=True)
    return folder


def children_cpu_s() -> float:
    """User + system CPU seconds of every finished child process so far (and of their children)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def whip(*arguments: str) -> tuple[float, float]:
    """Wall and CPU time of ``whip ARGUMENTS`` in a fresh process (exit 0 or 1: both finished)."""
    started, cpu = time.perf_counter(), children_cpu_s()
    completed = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *arguments], cwd=REPO, capture_output=True, text=True
    )
    if completed.returncode not in (0, 1):
        raise SystemExit(f"whip {' '.join(arguments)} failed:\n{completed.stderr}")
    return time.perf_counter() - started, children_cpu_s() - cpu


def sequential() -> tuple[float, float]:
    """Wall and CPU time of whip process on every video in turn, summed."""
    out = fresh(ROOT / "sequential")
    calibration, config = STUDY / "calibration", STUDY / "whip.toml"
    runs = [
        whip(
            "process",
            str(video),
            "--calibration",
            str(calibration),
            "--config",
            str(config),
            "--out",
            str(out / video.stem),
        )
        for video in sorted((STUDY / "videos").glob("*.mp4"))
    ]
    return sum(wall for wall, _ in runs), sum(cpu for _, cpu in runs)


def rss_mb() -> float:
    """This process's resident memory, MB (run on each worker)."""
    status = Path("/proc/self/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS"))) / 1024


def noop() -> None:
    return None


def round_trips_inside(count: int) -> list[float]:
    """In a task: ``count`` empty tasks one after the other through the executor a video's task uses."""
    from pipeline.jobs.cluster import DaskExecutor

    times = []
    with DaskExecutor(priority=10, seceding=True) as pool:
        for _ in range(count):
            started = time.perf_counter()
            pool.submit(noop).result()
            times.append(time.perf_counter() - started)
    return times


def group(key: object) -> str:
    text = str(key)
    for name in ("whip-video", "_fit_in_worker", "_track_range", "_read_samples", "_reference_task"):
        if text.startswith(name):
            return {"whip-video": "a video (whip process)", "_fit_in_worker": "one order's fit"}.get(
                name, "a tracking range" if name == "_track_range" else name
            )
    return "other"


def task_table(records: list[dict]) -> dict[str, dict[str, float]]:
    """Per kind of task: count, median compute s, median transfer + deserialise s."""
    kinds: dict[str, dict[str, list[float]]] = {}
    for record in records:
        compute = sum(s["stop"] - s["start"] for s in record["startstops"] if s["action"] == "compute")
        moving = sum(
            s["stop"] - s["start"] for s in record["startstops"] if s["action"] in ("transfer", "deserialize")
        )
        kind = kinds.setdefault(group(record["key"]), {"compute": [], "moving": []})
        kind["compute"].append(compute)
        kind["moving"].append(moving)
    return {
        name: {
            "count": len(v["compute"]),
            "compute_s": statistics.median(v["compute"]),
            "moving_s": statistics.median(v["moving"]),
        }
        for name, v in kinds.items()
    }


def instrumented() -> tuple[float, dict, dict, list[float], list[float]]:
    """The batch on a cluster made here: wall time, task kinds, RSS per worker per video, round trips."""
    import dask
    from distributed import Client, LocalCluster, get_task_stream

    from pipeline.jobs.batch import BatchJob, run_batch
    from pipeline.jobs.cluster import DaskExecutor
    from pipeline.jobs.study import load_study_config

    started = time.perf_counter()
    # As whip batch's own local cluster: without Dask's profiler, whose hour of call trees grows a worker.
    with (
        dask.config.set({"distributed.worker.profile.enabled": False}),
        LocalCluster(
            n_workers=WORKERS,
            threads_per_worker=1,
            dashboard_address=":0",
            scheduler_kwargs={"dashboard": False},
        ) as cluster,
        Client(cluster) as client,
    ):
        memory: dict[str, list[float]] = {}

        def sample(result, done, total) -> None:
            for address, megabytes in client.run(rss_mb).items():
                memory.setdefault(address, []).append(megabytes)

        config, config_file = load_study_config(STUDY, None)
        with get_task_stream(client) as stream:
            for run in (1, 2):  # the same videos again from nothing: 16 videos through each worker's memory
                job = BatchJob(
                    STUDY,
                    config_file=config_file,
                    out=fresh(ROOT / f"instrumented{run}"),
                    recording=run == 1,  # the second time without: what the recordings keep shows apart
                    scheduler=cluster.scheduler_address,
                )
                outcome = run_batch(job, config, on_video=sample)
                reliable = outcome.counts["reliable"]
                print(f"instrumented run {run}: {reliable} of {len(outcome.videos)} videos reliable")
                if run == 1:
                    wall = time.perf_counter() - started
        kinds = task_table(stream.data)
        with DaskExecutor(client) as pool:
            outside = []
            for _ in range(200):
                begun = time.perf_counter()
                pool.submit(noop).result()
                outside.append(time.perf_counter() - begun)
            inside = pool.submit(round_trips_inside, 200).result()
        kinds.update(tracked_in_ranges(client))
    return wall, kinds, memory, outside, inside


def tracked_in_ranges(client) -> dict[str, dict[str, float]]:
    """The long video tracked in ranges through the cluster (as a long video of a study is)."""
    from distributed import get_task_stream

    from pipeline.jobs.cluster import DaskExecutor
    from pipeline.jobs.study import load_study_config
    from pipeline.jobs.track import TrackJob, run_track

    config, _ = load_study_config(LONG, None)
    video = next((LONG / "videos").glob("*.mp4"))
    job = TrackJob(video, LONG / "calibration", results_dir=fresh(ROOT / "long-tracked"))
    with get_task_stream(client) as stream:
        run_track(job, config, executor_for=lambda workers: DaskExecutor(client, priority=10))
    return {k: v for k, v in task_table(stream.data).items() if k == "a tracking range"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--repeat", type=int, default=2, help="interleaved runs of 1 and 2; the fastest counts"
    )
    repeat = parser.parse_args().repeat
    render()
    load_before, stolen_before, begun = os.getloadavg()[0], stolen_s(), time.perf_counter()
    singles, batches = [], []
    for _ in range(repeat):  # interleaved, so a busy spell of the shared machine hits both alike
        singles.append(sequential())
        batches.append(
            whip("batch", str(STUDY), "--out", str(fresh(ROOT / "batch")), "--workers", str(WORKERS))
        )
    (single_s, single_cpu), (batch_s, batch_cpu) = min(singles), min(batches)
    wall, kinds, memory, outside, inside = instrumented()
    steal = (stolen_s() - stolen_before) / ((time.perf_counter() - begun) * os.cpu_count())
    latency_s = statistics.median(inside)
    load_after = os.getloadavg()[0]
    print(f"load average {load_before:.1f} at the start, {load_after:.1f} at the end; CPU stolen {steal:.0%}")
    print()
    print("| run | wall time | CPU time |")
    print("|---|---|---|")
    print(
        f"| {VIDEOS} x whip process in turn (fresh processes), sum | {single_s:.1f} s | {single_cpu:.1f} s |"
    )
    print(
        f"| whip batch, a LocalCluster of {WORKERS} (a fresh process) | {batch_s:.1f} s | {batch_cpu:.1f} s |"
    )
    print(f"| batch / sequential (target <= 0.6) | {batch_s / single_s:.2f} | {batch_cpu / single_cpu:.2f} |")
    print(f"| whip batch in this process, instrumented (cluster start included) | {wall:.1f} s | |")
    walls = [", ".join(f"{wall:.1f}" for wall, _ in runs) for runs in (singles, batches)]
    print(f"every run: sequential {walls[0]} s; batch {walls[1]} s")
    print()
    print(
        f"Empty task's round trip: {1000 * statistics.median(outside):.1f} ms from the client, "
        f"{1000 * latency_s:.1f} ms from inside a task (median of 200)."
    )
    print()
    print("| task | tasks | median compute | median transfer + deserialise | overhead / compute |")
    print("|---|---|---|---|---|")
    for name, row in sorted(kinds.items(), key=lambda item: -item[1]["compute_s"]):
        if name == "other":
            continue
        overhead = latency_s + row["moving_s"]
        print(
            f"| {name} | {row['count']} | {row['compute_s']:.3f} s | {1000 * row['moving_s']:.1f} ms "
            f"| {overhead / row['compute_s']:.1%} |"
        )
    print()
    print("Videos 9 to 16 are made without a rerun recording.")
    print("| worker | RSS after video 1 | after 4 | after 8 | after 12 | after 16 | largest |")
    print("|---|---|---|---|---|---|---|")
    for address, samples in memory.items():
        picks = " | ".join(f"{samples[min(i, len(samples) - 1)]:.0f} MB" for i in (0, 3, 7, 11, 15))
        print(f"| {address} | {picks} | {max(samples):.0f} MB |")


if __name__ == "__main__":
    main()
