"""Reports and recordings from a results folder of the bundled sample."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from pipeline.cli import main
from pipeline.jobs.common import load_config
from pipeline.jobs.fit import FitJob, run_fit
from pipeline.jobs.report import ReportJob, run_report
from pipeline.jobs.track import TrackJob, run_track
from pipeline.tables import SWEEP_COLUMNS

REPO = Path(__file__).resolve().parents[2]
FIGURE_MIN_BYTES = 10_000
FIGURE_MIN_STD = 10.0  # grey-level spread of a figure with content (a blank one is ~0)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "sample"
    config_file = out.parent / "fast.toml"
    config_file.write_text('[simulation]\ndamping = "off"\n[fit]\nwindow_s = 1.0\n[execution]\nworkers = 1\n')
    config = load_config(config_file)
    run_track(
        TrackJob(REPO / "videos" / "sample.mp4", REPO / "calibration" / "sample", results_dir=out), config
    )
    run_fit(FitJob(out, orders=(1, 4)), config)
    outcome = run_report(ReportJob(out, recording=True), config)
    return out, outcome


def test_report_files_exist_and_figures_have_content(results):
    out, outcome = results
    assert outcome.html.is_file() and outcome.markdown.is_file() and (out / "errors.csv").is_file()
    names = {p.name for p in outcome.figures}
    for expected in (
        "fig3_model_positions.png",
        "fig4_observed_vs_model.png",
        "fig5_station_errors.png",
        "fig6_7_grid_N1.png",
        "fig6_7_grid_N4.png",
        "fig8_orders.png",
        "fig9_error_over_time.png",
        "objective.png",
        "tracked_vs_truth.png",
        "model_vs_reference.png",
    ):
        assert expected in names
    for path in outcome.figures:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        assert path.stat().st_size > FIGURE_MIN_BYTES and image.std() > FIGURE_MIN_STD, path.name
    html = outcome.html.read_text()
    assert html.count("data:image/png;base64,") == len(outcome.figures)  # self-contained


def test_report_numbers_equal_the_fits_and_the_error_table(results):
    out, outcome = results
    markdown = outcome.markdown.read_text()
    fits = {o: json.loads((out / "fits" / f"N{o}.json").read_text()) for o in (1, 4)}
    for fit in fits.values():
        assert f"| {fit['order']} | {fit['k_theta']:.4g} |" in markdown
    errors = pd.read_csv(out / "errors.csv")
    best = min(fits.values(), key=lambda f: f["rms_m"])["order"]
    at = errors[(errors.order == best) & (np.isclose(errors.t_s, 0.5, atol=0.5 / 240))]
    average = at.error_percent.mean()
    assert "| 0.5 |" in markdown and f"{average:.4g} |" in markdown
    rms_mm = 1000 * np.sqrt(np.nanmean((errors[errors.order == best].error_percent / 100) ** 2))
    assert rms_mm == pytest.approx(1000 * fits[best]["rms_m"], rel=1e-6)


def test_regenerating_gives_the_same_tables(results, tmp_path):
    out, _ = results
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    (copy / "errors.csv").unlink()
    run_report(ReportJob(copy), load_config(out.parent / "fast.toml"))
    assert (copy / "errors.csv").read_bytes() == (out / "errors.csv").read_bytes()
    assert (copy / "sweep.csv").read_bytes() == (out / "sweep.csv").read_bytes()
    assert (copy / "report.md").read_bytes() == (out / "report.md").read_bytes()


def test_sweep_csv_has_one_layout_whichever_command_wrote_it_last(results, tmp_path):
    out, _ = results
    copy = tmp_path / "layout"
    shutil.copytree(out, copy)
    config = str(out.parent / "fast.toml")
    assert main(["fit", str(copy), "--orders", "1,4", "--config", config]) == 0
    after_fit = pd.read_csv(copy / "sweep.csv")
    assert main(["report", str(copy), "--config", config]) == 0
    after_report = pd.read_csv(copy / "sweep.csv")
    assert list(after_fit.columns) == [c.name for c in SWEEP_COLUMNS] == list(after_report.columns)
    pd.testing.assert_frame_equal(after_fit, after_report)


def test_recording_holds_the_video_and_the_tracks(results):
    out, outcome = results
    tracks = pd.read_parquet(out / "tracks.parquet")
    chunks = {}
    for chunk in RrdReader(outcome.recording).stream():
        chunks.setdefault(chunk.entity_path, []).append(chunk)
    for entity in (
        "/video",
        "/video/tracked",
        "/world/observed",
        "/video/model/N4",
        "/errors/N4/average",
        "/report",
    ):
        assert entity in chunks, entity
    frames = tracks.frame.nunique()
    referenced = sum(c.num_rows for c in chunks["/video"] if not c.is_static)
    assert referenced == frames
    logged = []
    for chunk in chunks["/video/tracked"]:
        batch = chunk.to_record_batch()
        positions = batch.column(batch.schema.names.index("Points2D:positions")).to_pylist()
        logged.extend(np.asarray(p, float) for p in positions)
    expected = [
        group[["x_px", "y_px"]].dropna().to_numpy()
        for _, group in tracks.sort_values(["frame", "station"]).groupby("frame")
    ]
    assert len(logged) == len(expected)
    for got, want in zip(logged, expected, strict=True):
        np.testing.assert_allclose(got.reshape(-1, 2), want, atol=1e-3)  # float32 in the recording


def test_missing_input_names_the_file(results, tmp_path, capsys):
    out, _ = results
    copy = tmp_path / "broken"
    shutil.copytree(out, copy)
    (copy / "fits" / "N4.model.parquet").unlink()
    assert main(["report", str(copy)]) == 1
    err = capsys.readouterr().err
    assert "N4.model.parquet" in err and err.count("\n") == 1


def test_view_without_a_display_says_how(results, monkeypatch, capsys):
    out, _ = results
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(out)]) == 0
    assert "rerun --web-viewer" in capsys.readouterr().out
    assert main(["view", str(out / "nowhere")]) == 1
