"""whip batch on a real LocalCluster of two worker processes: a synthetic study with a corrupt video and a
missing one, the numbers against whip process alone, a worker killed mid-video, a re-run from the cache,
the CLI on its own cluster, Ctrl-C."""

from __future__ import annotations

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.config import WhipSpec
from pipeline.jobs import synth as synth_module
from pipeline.jobs.batch import BatchJob, run_batch
from pipeline.jobs.study import load_study_config
from pipeline.jobs.synth import SynthStudyJob
from pipeline.reference import reference_key, resolve_backend
from pipeline.study import ERROR, RELIABLE
from tests.files import all_files_whole

distributed = pytest.importorskip("distributed")

REPO = Path(__file__).resolve().parents[2]
REFERENCE_NPZ = REPO / "tests" / "data" / "reference" / "rod_0p6s.npz"
# The same code on the same frames: only the order of floating-point sums could differ between processes.
SAME_NUMBERS_RTOL = 1e-9
GOOD = ("L1.00-r1", "L1.00-r2")
LEAN = ("--no-recording", "--no-figures")  # what the comparisons read is in the tables


def seeded_cache(folder: Path, job: SynthStudyJob) -> Path:
    """A reference cache holding the committed rod motion under the key the study's 1 m whip asks for."""
    reference = replace(job.reference, duration_s=max(job.reference.duration_s, job.duration_s + 0.01))
    key = reference_key(WhipSpec(), reference, resolve_backend(reference))
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(REFERENCE_NPZ, folder / f"reference-{key}.npz")
    return folder


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes of one thread each: tasks and their arguments cross process boundaries."""
    # The scheduler serves HTTP even without a dashboard: on a free port, not 8787, which may be taken.
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",
        scheduler_kwargs={"dashboard": False},
    ) as local:
        yield local


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """``whip batch --synth`` (on its own local cluster) made small: two short videos of the 1 m whip
    (two, so that both workers run one); then a corrupt file and a missing one added to its table.

    Orders 1 and 4 (two orders: the sweep's orders are tasks of their own), damping off (the rod is
    undamped) and a 0.3 s window keep each video a few seconds; 0.4 s of footage keeps the whip off most
    pixels for most of the clip, as the background needs.
    """
    folder = tmp_path_factory.mktemp("study")
    small = functools.partial(
        SynthStudyJob,
        lengths_m=(1.0,),
        repeats=len(GOOD),
        duration_s=0.4,
        orders=(1, 4),
        window_s=0.3,
        seed=0,
        calibration_views=8,
    )
    small = functools.partial(small, cache_dir=seeded_cache(folder / "cache", small(folder=folder)))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(synth_module, "SynthStudyJob", small)  # the CLI builds its job from this name
        assert main(["batch", "--synth", str(folder), "--workers", "2"]) == 0
    assert sorted(p.stem for p in (folder / "videos").glob("*.mp4")) == list(GOOD)
    (folder / "videos" / "corrupt.mp4").write_bytes(np.random.default_rng(5).bytes(20_000))
    table = pd.read_csv(folder / "videos.csv")
    extra = pd.DataFrame(
        {
            "video": ["videos/corrupt.mp4", "videos/missing.mp4"],
            "calibration": ["calibration"] * 2,
            "config": [table.config[0]] * 2,
            "length_m": [1.0, 1.0],
            "repeat": [len(GOOD) + 1, len(GOOD) + 2],
        }
    )
    table = pd.concat([table, extra], ignore_index=True)
    table["material"] = ["silicone", "rubber", "rubber", "rubber"]
    table.to_csv(folder / "videos.csv", index=False)
    return folder


def executing_video(client) -> tuple[str, str] | None:
    """(worker address, key) of a good video's task that a worker is running now, if any."""

    def running(dask_worker):
        return [str(key) for key, task in dask_worker.state.tasks.items() if task.state == "executing"]

    for address, keys in client.run(running).items():
        videos = [k for k in keys if any(k.startswith(f"whip-video-{name}-") for name in GOOD)]
        if videos:
            return address, videos[0]
    return None


def kill_a_worker_running_a_video(address: str, killed: dict[str, str]) -> None:
    """SIGKILL the process of a worker once it has run a good video's task for a second (its lock taken,
    a stage under way); says which in ``killed``."""
    with distributed.Client(address) as client:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            found = executing_video(client)
            if found is None:
                time.sleep(0.05)
                continue
            time.sleep(1.0)
            worker, key = found
            if executing_video(client) == found:
                pid = client.run(os.getpid, workers=[worker])[worker]
                os.kill(pid, signal.SIGKILL)
                killed.update(worker=worker, key=key)


@pytest.fixture(scope="module")
def first_run(study, cluster, tmp_path_factory):
    """The study on the two-worker cluster, one of whose workers is killed while it runs a video."""
    out = tmp_path_factory.mktemp("results") / "study"
    config, config_file = load_study_config(study, None)
    job = BatchJob(
        study=study, config_file=config_file, out=out, recording=False, scheduler=cluster.scheduler_address
    )
    seen: list[str] = []
    killed: dict[str, str] = {}
    killer = threading.Thread(target=kill_a_worker_running_a_video, args=(cluster.scheduler_address, killed))
    killer.start()
    outcome = run_batch(job, config, on_video=lambda result, done, total: seen.append(result.name))
    killer.join()
    return outcome, out, seen, killed


def numbers(results_dir: Path) -> dict[str, float]:
    """Each order's fitted K_theta, RMS and objective."""
    found = {}
    for order in (1, 4):
        fit = json.loads((results_dir / "fits" / f"N{order}.json").read_text())
        found.update({f"{key}_{order}": fit[key] for key in ("k_theta", "rms_m", "objective")})
    return found


def test_a_study_isolates_bad_videos_and_tables_every_video_and_order(first_run, study, cluster):
    outcome, out, seen, _ = first_run
    assert sorted(seen) == sorted([*GOOD, "corrupt", "missing"])  # a progress call per video
    statuses = {name: result.status for name, result in outcome.videos.items()}
    assert statuses == {**dict.fromkeys(GOOD, RELIABLE), "corrupt": ERROR, "missing": ERROR}
    assert "not a video" in outcome.videos["corrupt"].message
    assert "no such video file" in outcome.videos["missing"].message
    workers = set(cluster.scheduler_info["workers"])
    assert {outcome.videos[name].worker for name in GOOD} <= workers  # run by the worker processes

    table = pd.read_csv(out / "study.csv")
    two_orders = [name for name in GOOD for _ in (1, 4)]
    assert list(table.video) == [*two_orders, "corrupt", "missing"]  # the study table's order
    assert list(table.columns[:4]) == ["video", "length_m", "repeat", "material"]  # labels after the name
    fitted = table[table.status == RELIABLE]
    assert fitted.order.tolist() == [1, 4] * len(GOOD) and fitted.success.all()
    good = fitted[fitted.order == 4]
    assert good.preferred.all() and not fitted[fitted.order == 1].preferred.any()  # 4R: the smaller RMS
    csv_digits = 1e-8  # study.csv keeps 9 significant digits
    assert np.allclose(good.e_equivalent_pa, good.k_theta * WhipSpec().youngs_modulus_pa, rtol=csv_digits)
    assert (good.k_theta_low95 < good.k_theta).all() and (good.k_theta < good.k_theta_high95).all()
    # Known truth: the rod's E. A 4R PRBM stands in for the continuous rod with K_theta about 0.9 (0.90 on
    # the README's sample); a wrong scale or clock would put it far off, and the repeats agree closely.
    truth_4r = 0.12
    assert np.all(np.abs(good.e_equivalent_pa / WhipSpec().youngs_modulus_pa - 1) < truth_4r)
    assert good.k_theta.max() / good.k_theta.min() < 1.06
    # Repeats of one whip are one K_theta: their 95 % intervals must share it (an interval narrower
    # than the take-to-take spread would be a confident wrong number).
    assert good.k_theta_low95.max() < good.k_theta_high95.min()
    bad = table[table.status == ERROR]
    assert bad.order.isna().all() and bad.k_theta.isna().all() and bad.message.str.len().gt(0).all()
    parquet = pd.read_parquet(out / "study.parquet")
    assert list(parquet.columns) == list(table.columns) and str(parquet.order.dtype) == "Int64"
    html = (out / "study.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "src='http" not in html  # self-contained
    manifest = json.loads((out / "study.json").read_text())
    assert [v["status"] for v in manifest["videos"]] == [RELIABLE] * len(GOOD) + [ERROR] * 2
    assert all_files_whole(out)
    assert not (out / "corrupt").exists()  # a video refused on its input leaves no folder


def test_each_video_equals_whip_process_on_it_alone(first_run, study, tmp_path, capsys):
    _, out, _, _ = first_run
    for name in GOOD:
        alone = tmp_path / name
        arguments = [
            "process",
            str(study / "videos" / f"{name}.mp4"),
            "--calibration",
            str(study / "calibration"),
        ]
        assert main([*arguments, "--config", str(study / "whip.toml"), "--out", str(alone), *LEAN]) == 0
        batch, single = numbers(out / name), numbers(alone)
        for key, value in single.items():
            assert batch[key] == pytest.approx(value, rel=SAME_NUMBERS_RTOL), (name, key)
        tracks = pd.read_parquet(out / name / "tracks.parquet")
        assert tracks.equals(pd.read_parquet(alone / "tracks.parquet"))
    capsys.readouterr()


def test_a_worker_killed_while_it_runs_a_video_is_retried_and_the_study_completes(first_run):
    # The numbers after the kill are those of whip process alone: test_each_video_equals_whip_process...
    outcome, out, _, killed = first_run
    assert killed, "no worker was seen running a video"
    name = next(n for n in GOOD if killed["key"].startswith(f"whip-video-{n}-"))
    assert outcome.videos[name].status == RELIABLE
    assert any("took over the lock" in warning for warning in outcome.videos[name].warnings)
    assert all_files_whole(out / name)  # the killed worker's temporary files were cleared by the retry


def test_a_rerun_on_its_own_local_cluster_is_all_cache_hits(first_run, study, capsys):
    _, out, _, _ = first_run
    before = pd.read_csv(out / "study.csv")
    code = main(["batch", str(study), "--out", str(out), "--no-recording", "--workers", "2"])
    assert code == 1  # the corrupt and the missing video are not reliable
    captured = capsys.readouterr()
    assert "a local cluster of 2 worker processes" in captured.err
    assert "whip: corrupt: error:" in captured.err
    assert f"{len(GOOD)} of {len(GOOD) + 2} videos reliable; 2 error" in captured.err
    after = pd.read_csv(out / "study.csv")
    assert after[after.status == RELIABLE].cached.all()
    for name in GOOD:
        hits = json.loads((out / name / "manifest.json").read_text())["cache_hits"]
        assert all(hits.values()), (name, hits)
    changing = ["cached", "wall_s"]
    pd.testing.assert_frame_equal(before.drop(columns=changing), after.drop(columns=changing))


@pytest.mark.slow
def test_ctrl_c_cancels_the_study_in_one_line_and_a_rerun_resumes(study, cluster, tmp_path):
    out = tmp_path / "study"
    command = [sys.executable, "-m", "pipeline.cli", "batch", str(study), "--out", str(out), "--no-recording"]
    child = subprocess.Popen(
        [*command, "--workers", "2"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group, so the signal reaches its workers too, as a terminal's does
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any((out / name / "cache.json").is_file() for name in GOOD):
        time.sleep(0.05)
    time.sleep(0.5)
    os.killpg(child.pid, signal.SIGINT)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130, err
    assert [line for line in err.splitlines() if not line.startswith("whip: ")] == [], err  # no tracebacks
    assert err.count("whip: interrupted") == 1
    assert not (out / "study.csv").exists()  # no study table from half a study
    assert all_files_whole(out)  # the stopped workers' locks released, their temporary files gone
    started = [name for name in GOOD if (out / name / "cache.json").is_file()]
    config, config_file = load_study_config(study, None)
    job = BatchJob(
        study, config_file=config_file, out=out, recording=False, scheduler=cluster.scheduler_address
    )
    again = run_batch(job, config)
    assert {name: again.videos[name].status for name in GOOD} == dict.fromkeys(GOOD, RELIABLE)
    for name in started:  # what the interrupted run finished is not redone
        assert again.videos[name].cache_hits["calibrate"], name
        assert not any("took over the lock" in warning for warning in again.videos[name].warnings)


# ---------------------------------------------------------------- the command line, before any cluster


def test_batch_without_a_study_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["batch"])
    assert exit_info.value.code == 2
    assert "give the study" in capsys.readouterr().err


def test_a_missing_study_is_one_line(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err
    assert err.count("whip: error:") == 1 and "no such study" in err and "Traceback" not in err


@pytest.fixture
def takes(tmp_path) -> list[str]:
    """A folder of one (unread) video and its calibration, as arguments."""
    (tmp_path / "takes").mkdir()
    (tmp_path / "takes" / "a.mp4").write_bytes(b"")
    return [str(tmp_path / "takes"), "--calibration", str(tmp_path / "camera.json")]


def test_a_scheduler_that_is_not_there_is_one_line(takes, tmp_path, capsys, monkeypatch):
    from pipeline.jobs import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2.0)
    arguments = ["batch", *takes, "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9"]
    assert main(arguments) == 1
    err = capsys.readouterr().err
    assert "whip: error: --scheduler tcp://127.0.0.1:9: cannot connect" in err and "dask scheduler" in err
    assert not (tmp_path / "out" / "whip.lock").exists()


def test_local_cluster_options_with_a_scheduler_are_refused(takes, tmp_path, capsys):
    arguments = ["batch", *takes, "--scheduler", "tcp://127.0.0.1:9", "--workers", "4"]
    assert main([*arguments, "--out", str(tmp_path / "out")]) == 1
    assert "--workers and --dashboard are for a local cluster" in capsys.readouterr().err


def test_the_local_clusters_workers_do_not_keep_a_profile():
    """Dask's profiler keeps a call tree per second of work for an hour: a worker's memory would grow
    with every video (about 20 MB each here, measured). The study's local cluster runs without it."""
    from pipeline.jobs.cluster import dask_cluster

    def profiling(dask_worker) -> bool:
        return "profile" in dask_worker.periodic_callbacks or bool(dask_worker.profile_history)

    with dask_cluster(workers=1) as (client, _):
        assert list(client.run(profiling).values()) == [False]
