"""The study: its table of videos checked and read (CSV, TOML, a folder), a video's config over the study's,
the results table across videos and orders, its report, and the README's copy of its schema."""

from __future__ import annotations

import json
import math
import os
import re
import socket
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.config import Config, ConfigError
from pipeline.gates import Check, Verdict
from pipeline.jobs.layout import ResultsDir
from pipeline.jobs.study import read_study, study_config_file, video_config
from pipeline.records import FitResult
from pipeline.study import (
    BUG,
    ERROR,
    RELIABLE,
    STUDY_COLUMNS,
    UNRELIABLE,
    StudyError,
    VideoResult,
    merge_mappings,
    numeric_labels,
    outcome_status,
    study_from_rows,
    study_table,
)
from pipeline.study_report import build_study_html
from pipeline.tables import schema_markdown

README = Path(__file__).resolve().parents[2] / "README.md"
E_PA = Config().whip.youngs_modulus_pa


def fit(order: int, k_theta: float, *, rms_m: float = 0.004, success: bool = True) -> FitResult:
    log10 = math.log10(k_theta)
    return FitResult(
        order=order,
        k_theta=k_theta,
        log10_k_theta=log10,
        interval_log10=(log10 - 0.01, log10 + 0.02),
        k_n_m_per_rad=0.05 * k_theta,
        damping_scale=1.0,
        release_offset_s=0.0,
        objective=1e-5,
        rms_m=rms_m,
        mean_average_percent=0.3,
        max_maximum_percent=1.2,
        sum_of_squares=math.nan,
        stations_used=1000,
        frames_used=100,
        status="Solve_Succeeded" if success else "Maximum_Iterations_Exceeded",
        success=success,
        iterations=8,
        wall_s=1.0,
        grid_best_log10=0.0,
    )


def gate(name: str, passed: bool, order: int | None) -> Check:
    return Check(name, "fit" if order else "track", passed, 0.0, "limit", f"{name} message", order)


def rows(*videos: dict) -> list[tuple[str, dict]]:
    return [(f"videos.csv line {index + 2}", row) for index, row in enumerate(videos)]


# ---------------------------------------------------------------- the study table


def test_rows_resolve_against_the_table_folder_and_keep_their_labels(tmp_path):
    study = study_from_rows(
        rows(
            {"video": "a.mp4", "length_m": 0.6, "material": "silicone"},
            {"video": "/elsewhere/b.mp4", "calibration": "cal2", "config": "b.toml", "length_m": 0.8},
        ),
        name="s",
        source=tmp_path / "videos.csv",
        base=tmp_path,
        calibration=tmp_path / "cal",
    )
    first, second = study.videos
    assert (first.name, first.video, first.calibration, first.config) == (
        "a",
        tmp_path / "a.mp4",
        tmp_path / "cal",
        None,
    )
    assert (second.video, second.calibration, second.config) == (
        Path("/elsewhere/b.mp4"),
        tmp_path / "cal2",
        tmp_path / "b.toml",
    )
    assert study.label_names == ("length_m", "material")
    assert second.labels == {"length_m": 0.8, "material": None}  # a label a row lacks is empty


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ([], "no videos in the study"),
        ([{"calibration": "c"}], "line 2: no video"),
        ([{"video": "a.mp4"}], "line 2: no calibration for a.mp4"),
        (
            [{"video": "x/a.mp4", "calibration": "c"}, {"video": "y/a.mp4", "calibration": "c"}],
            "distinct values",
        ),
        ([{"video": "a.mp4", "calibration": "c", "name": "../up"}], "cannot be a results folder name"),
        ([{"video": "a.mp4", "calibration": "c", "order": 4}], "label column 'order' is also a column"),
        ([{"video": "a.mp4", "calibration": "c", "tags": [1, 2]}], "labels must be numbers, text"),
    ],
)
def test_a_bad_study_table_is_refused_naming_the_row(tmp_path, table, message):
    with pytest.raises(StudyError, match=re.escape(message)):
        study_from_rows(rows(*table), name="s", source=tmp_path / "videos.csv", base=tmp_path)


def test_a_csv_table_is_read_with_its_line_numbers(tmp_path):
    (tmp_path / "calibration").mkdir()
    (tmp_path / "lengths.csv").write_text("video, length_m, repeat\na.mp4, 0.6, 1\nb.mp4, 0.8, 2\n,1.0,3\n")
    with pytest.raises(StudyError, match=re.escape("lengths.csv line 4: no video")):
        read_study(tmp_path / "lengths.csv")
    (tmp_path / "lengths.csv").write_text("video,length_m,repeat\na.mp4,0.6,1\nb.mp4,0.8,2\n")
    study = read_study(tmp_path / "lengths.csv")
    assert study.name == "lengths"  # the table's stem
    assert [v.calibration for v in study.videos] == [tmp_path / "calibration"] * 2  # the folder beside it
    assert [v.labels for v in study.videos] == [
        {"length_m": 0.6, "repeat": 1},
        {"length_m": 0.8, "repeat": 2},
    ]
    assert all(type(v.labels["repeat"]) is int for v in study.videos)  # plain Python, not numpy


def test_a_toml_table_names_its_study_and_its_default_calibration(tmp_path):
    folder = tmp_path / "day1"
    folder.mkdir()
    (folder / "videos.toml").write_text(
        '[study]\nname = "lengths"\ncalibration = "rig/camera.json"\n\n'
        '[[video]]\nvideo = "a.mp4"\nlength_m = 0.6\n\n'
        '[[video]]\nvideo = "b.mp4"\ncalibration = "other"\nmaterial = "rubber"\n'
    )
    study = read_study(folder)  # a folder holding videos.toml is that table
    assert study.name == "lengths"
    assert [v.calibration for v in study.videos] == [folder / "rig" / "camera.json", folder / "other"]
    assert study.label_names == ("length_m", "material")
    (folder / "videos.toml").write_text('[[video]]\nvideo = "a.mp4"\ncalibration = "c"\n[extra]\nx = 1\n')
    with pytest.raises(StudyError, match="unknown table 'extra'"):
        read_study(folder)
    (folder / "videos.toml").write_text('[[video]]\nvideo = "a.mp4"\ncalibration = "c"\n')
    assert read_study(folder / "videos.toml").name == "day1"  # a table named videos.* takes its folder's name
    (folder / "videos.csv").write_text("video\na.mp4\n")
    with pytest.raises(StudyError, match=re.escape("holds both videos.csv and videos.toml")):
        read_study(folder)


def test_a_folder_of_videos_is_a_study_of_its_video_files(tmp_path):
    folder = tmp_path / "takes"
    folder.mkdir()
    for name in ("b.mp4", "a.MOV", "notes.txt"):
        (folder / name).write_bytes(b"")
    with pytest.raises(StudyError, match=re.escape("no calibration for a.MOV")):
        read_study(folder)
    study = read_study(folder, calibration=tmp_path / "camera.json")
    assert study.name == "takes" and [v.name for v in study.videos] == ["a", "b"]
    assert study.label_names == ()
    with pytest.raises(StudyError, match="no videos"):
        read_study(tmp_path / "takes" / "..", calibration=tmp_path)
    with pytest.raises(StudyError, match="no such study"):
        read_study(tmp_path / "none")
    with pytest.raises(StudyError, match=re.escape("a .csv or .toml file")):
        read_study(folder / "notes.txt")


def test_the_study_config_is_given_or_beside_the_table(tmp_path):
    (tmp_path / "videos.csv").write_text("video\n")
    assert study_config_file(tmp_path, None) is None
    (tmp_path / "whip.toml").write_text("")
    assert study_config_file(tmp_path / "videos.csv", None) == tmp_path / "whip.toml"
    assert study_config_file(tmp_path, tmp_path / "other.toml") == tmp_path / "other.toml"


def test_a_video_config_applies_over_the_study_config_key_by_key(tmp_path):
    study = Config()
    study = video_config(study, None)
    (tmp_path / "study.toml").write_text(
        '[fit]\norders = [4]\nwindow_s = 0.5\n[simulation]\ndamping = "off"\n'
    )
    (tmp_path / "short.toml").write_text("[whip]\nlength_m = 0.6\n[fit]\nwindow_s = 0.3\n")
    base = video_config(study, tmp_path / "study.toml")
    own = video_config(base, tmp_path / "short.toml")
    assert (own.whip.length_m, own.fit.window_s, own.fit.orders, own.simulation.damping) == (
        0.6,
        0.3,
        (4,),
        "off",
    )
    assert own.whip.mass_kg == Config().whip.mass_kg  # keys the video's file leaves out keep the study's
    (tmp_path / "bad.toml").write_text("[whip]\nlength_m = -1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: .*length_m"):
        video_config(base, tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match=re.escape("missing.toml: config file not found")):
        video_config(base, tmp_path / "missing.toml")


def test_merging_mappings_goes_into_nested_tables():
    base = {"track": {"segment": {"low_factor": 5.0, "high_factor": 12.0}}, "fit": {"orders": [1]}}
    merged = merge_mappings(base, {"track": {"segment": {"low_factor": 4.0}}, "video": {"fps": 240.0}})
    assert merged == {
        "track": {"segment": {"low_factor": 4.0, "high_factor": 12.0}},
        "fit": {"orders": [1]},
        "video": {"fps": 240.0},
    }
    assert base["track"]["segment"]["low_factor"] == 5.0  # the base is left as it was


# ---------------------------------------------------------------- the results table


@pytest.fixture
def results_table(tmp_path):
    study = study_from_rows(
        rows(
            {"video": "a.mp4", "length_m": 0.6, "repeat": 1, "material": "silicone"},
            {"video": "b.mp4", "length_m": 0.8, "repeat": 1, "material": 7},
            {"video": "c.mp4", "length_m": 1.0, "repeat": 2, "material": "rubber"},
        ),
        name="s",
        source=tmp_path / "videos.csv",
        base=tmp_path,
        calibration=tmp_path / "cal",
    )
    judged = Verdict(True, 9, (gate("frames_ok", True, None), gate("rms", False, 4), gate("rms", True, 9)))
    results = {
        "a": VideoResult(
            "a", RELIABLE, fits=(fit(9, 0.98), fit(4, 0.90)), verdict=judged, youngs_modulus_pa=E_PA
        ),
        "b": VideoResult("b", ERROR, message="b.mp4: not a video file", youngs_modulus_pa=E_PA),
        "c": VideoResult("c", BUG, message="internal error: KeyError: 'x'"),
    }
    return study, study_table(study, results, tmp_path / "results"), tmp_path


def test_the_results_table_has_a_row_per_video_and_order(results_table):
    _, table, tmp_path = results_table
    assert list(table.columns) == [
        "video",
        "length_m",
        "repeat",
        "material",
        *[c.name for c in STUDY_COLUMNS[1:]],
    ]
    assert list(table.video) == ["a", "a", "b", "c"] and table.order.tolist()[:2] == [4, 9]  # orders sorted
    four, nine = table.iloc[0], table.iloc[1]
    assert (bool(four.preferred), bool(nine.preferred)) == (False, True)
    assert four.failed_gates == "rms" and four.message == "rms message"  # the order's own failed gate
    assert nine.failed_gates == "" and nine.status == RELIABLE
    assert nine.e_equivalent_pa == pytest.approx(0.98 * E_PA, rel=1e-15)
    assert nine.k_theta_low95 == pytest.approx(10 ** (math.log10(0.98) - 0.01), rel=1e-12)
    assert nine.e_equivalent_high95_pa == pytest.approx(10 ** (math.log10(0.98) + 0.02) * E_PA, rel=1e-12)
    assert nine.results_dir == str(tmp_path / "results" / "a")
    error = table.iloc[2]
    assert pd.isna(error.order) and pd.isna(error.k_theta) and error.message == "b.mp4: not a video file"
    assert str(table.order.dtype) == "Int64" and str(table.preferred.dtype) == "boolean"
    assert table.material.tolist() == ["silicone", "silicone", "7", "rubber"]  # mixed kinds kept as text


def test_the_results_table_survives_parquet_with_its_types(results_table, tmp_path):
    _, table, _ = results_table
    table.to_parquet(tmp_path / "study.parquet", index=False)
    back = pd.read_parquet(tmp_path / "study.parquet")
    pd.testing.assert_frame_equal(back, table, check_dtype=False)
    assert str(back.order.dtype) == "Int64"


def test_numeric_labels_are_those_with_varying_numbers(results_table):
    study, table, _ = results_table
    assert numeric_labels(table, study.label_names) == ["length_m", "repeat"]
    assert numeric_labels(table.assign(repeat=1), study.label_names) == [
        "length_m"
    ]  # constant: nothing to plot


def test_outcome_status_is_whip_process_exit_rule():
    passed = Verdict(True, 4, (gate("rms", True, 4),))
    failed = Verdict(False, 4, (gate("rms", False, 4),))
    assert outcome_status(passed, ()) == (RELIABLE, "")
    assert outcome_status(failed, ()) == (UNRELIABLE, "rms message")
    status, message = outcome_status(passed, (9,))
    assert status == UNRELIABLE and "IPOPT did not converge for order(s) 9" in message


def test_a_video_result_knows_its_status_and_preferred_fit():
    with pytest.raises(ValueError, match="status"):
        VideoResult("a", "fine")
    result = VideoResult("a", RELIABLE, fits=(fit(4, 0.9), fit(9, 1.0)), verdict=Verdict(True, 9, ()))
    assert result.preferred is not None and result.preferred.order == 9
    assert not result.cached and VideoResult("a", RELIABLE, cache_hits={"track": True}).cached


def test_the_study_report_is_self_contained_with_its_figures(results_table):
    study, table, _ = results_table
    html = build_study_html(table, name="s", label_names=study.label_names, lines=["3 videos."])
    # K_theta against length_m and repeat, the error per video, the preferred order per video
    assert html.count("data:image/png;base64,") == 4
    assert "<h2>K_theta against length_m</h2>" in html and "3 videos." in html
    assert "src='http" not in html and "<script" not in html
    only_errors = table[table.status != RELIABLE]
    html = build_study_html(only_errors, name="s", label_names=study.label_names)
    assert html.count("data:image/png;base64,") == 1  # nothing fitted: only the status of each video


# A marker's core is drawn in its colour exactly; anti-aliasing only touches its rim.
COLOUR_TOLERANCE = 3  # per channel, 0..255


def _pixels_of(png: bytes, colour: str) -> int:
    import cv2

    from pipeline.report.style import rgb

    image = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return int(np.all(np.abs(image.astype(int) - rgb(colour)) <= COLOUR_TOLERANCE, axis=2).sum())


def test_the_study_figures_give_each_order_the_colour_the_reports_give_it(results_table):
    """A study's figures sit beside the per-video reports: 4R and 9R in the reports' colours (the plotting
    library's own cycle would give 4R the colour the reports keep for 1R), at the reports' resolution."""
    from pipeline.report.style import PNG_DPI, order_colours
    from pipeline.study_report import FIGURE_SIZE_IN, figure_error_per_video, figure_k_theta_against

    _, table, _ = results_table
    colours = order_colours([4, 9])
    one_r = order_colours([1])[1]
    for png in (figure_k_theta_against(table, "length_m"), figure_error_per_video(table)):
        assert all(_pixels_of(png, colours[order]) > 0 for order in (4, 9))
        assert _pixels_of(png, one_r) == 0
    import cv2

    height_px = cv2.imdecode(np.frombuffer(figure_k_theta_against(table, "length_m"), np.uint8), 0).shape[0]
    assert height_px == round(FIGURE_SIZE_IN[1] * PNG_DPI)


def test_the_readme_shows_the_study_table_as_the_code_has_it():
    assert schema_markdown(STUDY_COLUMNS) in README.read_text()


# ---------------------------------------------------------------- locks left by lost workers


def write_lock(results: ResultsDir, **holder) -> None:
    results.root.mkdir(parents=True, exist_ok=True)
    results.lock.write_text(json.dumps(holder))


def test_only_a_lock_of_a_batch_worker_the_cluster_lost_is_taken_over(tmp_path):
    from pipeline.jobs.video_task import _held_by_lost_worker

    results = ResultsDir(tmp_path / "video")
    live = {("node7", 4242)}
    write_lock(results, host="node7", pid=4242, command="dask worker tcp://head:8786")
    assert not _held_by_lost_worker(results, lambda: live)  # a live worker of the cluster
    write_lock(results, host="node7", pid=999, command="dask worker tcp://head:8786")
    assert _held_by_lost_worker(results, lambda: live)  # gone from the cluster
    write_lock(results, host="node7", pid=999, command="whip process a.mp4")
    assert not _held_by_lost_worker(results, lambda: live)  # someone's own run: theirs to finish
    write_lock(results, host=socket.gethostname(), pid=os.getpid(), command="whip batch s")
    assert not _held_by_lost_worker(results, lambda: live)  # this host: the lock's own rule decides


def test_seeded_numbers_are_plain_python(rng):
    values = rng.normal(size=3)
    study = study_from_rows(
        rows(*[{"video": f"{i}.mp4", "calibration": "c", "x": np.float64(v)} for i, v in enumerate(values)]),
        name="s",
        source=Path("t.csv"),
        base=Path("."),
    )
    assert [type(v.labels["x"]) for v in study.videos] == [float] * 3


def test_an_interval_thousands_of_decades_wide_is_infinite_and_plotted_without_a_bar(tmp_path):
    loose = fit(1, 2.5e-7)
    loose = FitResult(**{**loose.__dict__, "interval_log10": (-128510.2, 128496.9)})  # as a 1R fit gave
    study = study_from_rows(
        rows({"video": "a.mp4", "length_m": 0.6}, {"video": "b.mp4", "length_m": 0.8}),
        name="s",
        source=tmp_path / "videos.csv",
        base=tmp_path,
        calibration=tmp_path,
    )
    judged = Verdict(True, 4, ())
    results = {
        name: VideoResult(name, RELIABLE, fits=(loose, fit(4, 0.9)), verdict=judged, youngs_modulus_pa=E_PA)
        for name in ("a", "b")
    }
    table = study_table(study, results, tmp_path)
    first = table.iloc[0]
    assert first.k_theta_low95 == 0.0 and first.k_theta_high95 == math.inf
    assert first.e_equivalent_high95_pa == math.inf
    html = build_study_html(table, name="s", label_names=study.label_names)  # warnings are errors here
    assert html.count("data:image/png;base64,") == 3


def test_each_videos_job_carries_the_studys_recording_and_figures_choices(tmp_path):
    from pipeline.jobs.batch import BatchJob, _tasks
    from pipeline.jobs.layout import StudyDir

    folder = tmp_path / "takes"
    folder.mkdir()
    for name in ("a.mp4", "b.mp4"):
        (folder / name).write_bytes(b"")
    study = read_study(folder, calibration=tmp_path / "camera.json")
    for recording, figures in ((True, True), (False, False), (True, False)):
        job = BatchJob(study=folder, out=tmp_path / "out", recording=recording, figures=figures)
        tasks, refused = _tasks(study, job, Config(), StudyDir(tmp_path / "out"), "topic")
        assert not refused and [task.job.results_dir.name for task in tasks] == ["a", "b"]
        assert {(task.job.recording, task.job.figures) for task in tasks} == {(recording, figures)}
