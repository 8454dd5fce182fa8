"""The report of the README's default run, as a reader meets it: in a real browser, and in the README."""

from __future__ import annotations

import io
import json
import re
import shutil
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.config import Config
from pipeline.fit import SUCCESS_STATUSES
from tests.browser import check_page, chromium
from tests.files import all_files_whole, snapshot
from tests.report_html import summary_items

REPO = Path(__file__).resolve().parents[2]
README_FIGURE = REPO / "videos" / "sample.fig4.png"
# The committed figure against one regenerated here: the same picture gives 0; a different fit (4R with
# damping off, lines a few pixels away) gives a mean difference of 7.4 grey levels and 3.9 % of the pixels
# changed by more than a quarter of the range. A matplotlib or FreeType release that renders text a little
# differently changes far less than that.
MAX_MEAN_GREY_DIFFERENCE = 2.0
MAX_CHANGED_SHARE = 0.01
CHANGED_GREY = 64
THREE_FIGURES = 5e-3  # relative rounding of a number printed to three significant figures
ONE_DECIMAL = 0.05 + 1e-9
TWO_DECIMALS = 0.005 + 1e-9


@pytest.fixture(scope="module")
def default_printed(tmp_path_factory):
    """``whip process`` with no options (the README's first command), into a temporary results folder:
    the folder, and what the run printed on stdout and stderr."""
    out = tmp_path_factory.mktemp("default") / "sample"
    printed, said = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as patch, redirect_stdout(printed), redirect_stderr(said):
        patch.chdir(REPO)  # the sample is found relative to the working directory, as in the README
        assert main(["process", "--out", str(out)]) == 0
    return out, printed.getvalue(), said.getvalue()


@pytest.fixture(scope="module")
def default_run(default_printed):
    return default_printed[0]


def _preferred_fit(out: Path) -> dict:
    verdict = json.loads((out / "verdict.json").read_text())
    return json.loads((out / "fits" / f"N{verdict['preferred_order']}.json").read_text())


@pytest.mark.slow
def test_the_first_screen_says_what_was_measured_how_well_and_against_the_paper(default_run):
    items = summary_items((default_run / "report.html").read_text())
    leads = [item.split(":")[0] for item in items]
    assert leads == ["Filmed", "Found", "Model", "Against the paper", "Against the truth", "Gates"]
    against = items[leads.index("Against the paper")]
    assert "11.08 %" in against and "5.25 %" in against
    if chromium() is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium); .ci/run installs it")
    # On a laptop's screen, the verdict and the whole summary are there without scrolling.
    problems = check_page(default_run / "report.html", first_screen=("h1", "div.verdict", "ul.summary"))
    assert problems == []


@pytest.mark.slow
def test_report_html_in_a_real_browser(default_run, tmp_path):
    """Every image loads, no table is wider than the page, no number wraps, nothing logged as an error."""
    if chromium() is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium); .ci/run installs it")
    first, whole = tmp_path / "first_screen.png", tmp_path / "whole_page.png"
    for width_px in (1280, 800):  # a laptop, and half a wide screen
        assert (
            check_page(default_run / "report.html", width_px=width_px, screenshot=first, full_page=whole)
            == []
        )
    shot = cv2.imread(str(first))
    assert shot.shape[:2] == (800, 800)
    assert shot.std() > 10  # the page drew something (a blank screenshot has no spread)
    assert cv2.imread(str(whole)).shape[0] > 5 * 800  # the whole report, its figures included


def test_the_browser_check_finds_what_is_broken(tmp_path):
    """The check itself: a broken image, a table wider than the page and a console error are all reported."""
    if chromium() is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium); .ci/run installs it")
    page = tmp_path / "broken.html"
    cells = "".join(f"<td class=num>{'1234567890' * 3}</td>" for _ in range(8))
    page.write_text(
        "<!DOCTYPE html><html><head><meta charset='utf-8'></head><body style='max-width:600px'>"
        "<img alt='missing figure' src='nowhere.png'>"
        f"<table id='wide'><tr>{cells}</tr></table>"
        "<table id='narrow'><tr><td class=num style='width:3em;white-space:normal'>12 345 678</td></tr>"
        "</table>"
        "<script>console.error('something failed')</script></body></html>"
    )
    problems = check_page(page, first_screen=("#absent",))
    assert any("image not loaded: missing figure" in p for p in problems), problems
    assert any("table #wide overflows the page" in p for p in problems), problems
    assert any('a number wraps onto two lines in #narrow: "12 345 678"' in p for p in problems), problems
    assert any("console error" in p and "something failed" in p for p in problems), problems
    assert any("'#absent'" in p for p in problems), problems


@pytest.mark.slow
def test_the_readme_headline_is_the_default_run(default_run):
    """The README's caption names the default run and states its numbers; its figure is that run's Fig. 4."""
    readme = (REPO / "README.md").read_text()
    caption = re.search(r"!\[[^\]]*\]\(videos/sample\.fig4\.png\)\s*\n\s*\n\*(.*?)\*\n", readme, re.S)
    assert caption is not None
    text = " ".join(caption[1].split())
    defaults = Config()
    orders = ", ".join(str(o) for o in defaults.fit.orders[:-1]) + f" and {defaults.fit.orders[-1]}"
    assert "`whip process` with no options" in text and f"orders {orders}" in text
    assert defaults.simulation.damping == "eq12" and "Eq. 12 damping" in text
    fit = _preferred_fit(default_run)
    numbers = re.search(
        rf"preferred {fit['order']}R model .*?K_theta = (\S+), RMS ([\d.]+) mm \(([\d.]+) % of L\)", text
    )
    assert numbers is not None, text
    assert float(numbers[1]) == pytest.approx(fit["k_theta"], rel=THREE_FIGURES)
    assert float(numbers[2]) == pytest.approx(1000 * fit["rms_m"], abs=ONE_DECIMAL)
    assert float(numbers[3]) == pytest.approx(100 * fit["rms_m"] / defaults.whip.length_m, abs=TWO_DECIMALS)
    committed = cv2.imread(str(README_FIGURE), cv2.IMREAD_GRAYSCALE)
    regenerated = cv2.imread(
        str(default_run / "figures" / "fig4_observed_vs_model.png"), cv2.IMREAD_GRAYSCALE
    )
    refresh = "refresh it as the README's caption says"
    assert committed.shape == regenerated.shape, refresh
    difference = np.abs(committed.astype(float) - regenerated.astype(float))
    assert difference.mean() <= MAX_MEAN_GREY_DIFFERENCE, refresh
    assert np.mean(difference > CHANGED_GREY) <= MAX_CHANGED_SHARE, refresh


@pytest.mark.slow
def test_the_default_recording_has_no_mask(default_run):
    """``[recording] mask`` is off by default: no segmentation is recomputed or stored."""
    from rerun.chunk import RrdReader

    entities = {chunk.entity_path for chunk in RrdReader(default_run / "recording.rrd").stream()}
    assert "/video/mask" not in entities and "/video/tracked" in entities


@pytest.mark.slow
def test_the_default_run_says_the_data_reject_eq12s_held_coefficient(default_run):
    """The sample is an undamped rod: Eq. 12 at its own coefficient is rejected, in the model's section."""
    document = (default_run / "report.html").read_text()
    notes = re.findall(r"<ul class='notes'>(.*?)</ul>", document, re.S)
    assert any("reject the eq12 law" in block and "score test" in block for block in notes)
    assert not any("score test" in item for item in summary_items(document))  # not in the summary's list


@pytest.mark.slow
def test_the_default_run_is_right_against_the_rendered_truth_then_cached_then_refit_only(
    default_printed, tmp_path, monkeypatch
):
    """The README's default run: reliable, and right where it can be; run again, it is all cache hits and
    rewrites nothing; with only ``[fit]`` changed, it re-fits without tracking again (on a copy of the
    folder, which keeps its cache, so the other tests read the first run)."""
    first_run, out, err = default_printed
    assert "verdict         reliable" in out
    assert "report.html" in out and any(status in out for status in SUCCESS_STATUSES)
    for stage in ("calibrate", "track", "fit", "report"):
        assert f"whip: {stage}" in err  # a plain line per stage when not on a terminal
    written = ("report.html", "report.md", "recording.rrd", "tracks.parquet", "fits/N4.json", "verdict.json")
    for name in written:
        assert (first_run / name).is_file(), name
    first = json.loads((first_run / "manifest.json").read_text())
    assert not any(first["cache_hits"].values()) and first["verdict"]["reliable"] is True
    assert "videos/sample.mp4" in first["inputs_sha256"]
    folder = tmp_path / "sample"
    shutil.copytree(first_run, folder)
    monkeypatch.chdir(REPO)
    truth = pd.read_parquet(REPO / "videos" / "sample.truth.parquet")
    tracks = pd.read_parquet(folder / "tracks.parquet")
    both = tracks.merge(truth, on=["frame", "station"], suffixes=("", "_true"))
    seen = both[both.valid]
    # The tracker on the sample: mean 0.25 px, p95 0.74 px; held to the accuracy targets of rendered footage.
    assert np.hypot(seen.x_px - seen.x_px_true, seen.y_px - seen.y_px_true).mean() <= 0.5
    orders = json.loads((folder / "fits" / "index.json").read_text())["orders"]
    assert orders == [1, 4, 9, 19]
    for order in orders:
        fit = json.loads((folder / "fits" / f"N{order}.json").read_text())
        model = pd.read_parquet(folder / "fits" / f"N{order}.model.parquet")
        frames = (
            tracks.drop_duplicates("frame").set_index(np.round(tracks.drop_duplicates("frame").t_s, 9)).frame
        )
        model = model.assign(frame=frames.loc[np.round(model.t_s, 9)].to_numpy())
        paired = model.merge(truth, on=["frame", "station"], suffixes=("", "_true"))
        truth_rms = np.sqrt(
            np.mean((paired.x_m - paired.x_m_true) ** 2 + (paired.y_m - paired.y_m_true) ** 2)
        )
        # The tracks are within about 1 mm of the truth, so the model's distance from the truth is its
        # distance from the tracks to within that: the fit is what it says it is.
        assert abs(truth_rms - fit["rms_m"]) < 0.002, (order, truth_rms, fit["rms_m"])
        assert fit["success"] and fit["rms_m"] < 0.05  # the gate, from the numbers themselves
    before = snapshot(folder)

    assert main(["process", "--out", str(folder)]) == 0
    second = json.loads((folder / "manifest.json").read_text())
    assert all(second["cache_hits"].values())
    after = snapshot(folder)
    assert {k: v for k, v in after.items() if k != "manifest.json"} == {
        k: v for k, v in before.items() if k != "manifest.json"
    }  # a cached run rewrites nothing but its manifest

    refit = tmp_path / "refit.toml"
    refit.write_text("[fit]\norders = [4]\n")
    assert main(["process", "--out", str(folder), "--config", str(refit)]) == 0
    third = json.loads((folder / "manifest.json").read_text())
    assert third["cache_hits"] == {"calibrate": True, "track": True, "fit": False, "report": False}
    assert str(refit) in third["inputs_sha256"]
    assert json.loads((folder / "fits" / "index.json").read_text())["orders"] == [4]
    assert all_files_whole(folder)
