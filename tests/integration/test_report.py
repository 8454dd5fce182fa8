"""Reports and recordings from a results folder of the bundled sample."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from pipeline import report
from pipeline.cli import main
from pipeline.jobs.common import load_config
from pipeline.jobs.fit import FitJob, run_fit
from pipeline.jobs.layout import ResultsDir
from pipeline.jobs.report import ReportJob, report_inputs, run_report
from pipeline.jobs.track import TrackJob, run_track
from pipeline.metrics import PAPER_TIMES_S
from pipeline.records import StationTracks
from pipeline.report.style import power_of_ten
from pipeline.rerun_log import MASK_CLASS, QUALITY_CLASSES, TRUTH_CLASS, model_class
from pipeline.tables import SWEEP_COLUMNS
from tests.report_html import html_tables, markdown_tables, row, summary_items

REPO = Path(__file__).resolve().parents[2]
FAST = """
[simulation]
damping = "off"
[fit]
window_s = 1.0
[execution]
workers = 1
[recording]
mask = true
"""
ORDERS = (1, 4)
# A number printed to n significant figures is within half a unit of its last digit of the true value.
THREE_FIGURES = 5e-3  # relative
TWO_DECIMALS = 0.005 + 1e-9
ONE_DECIMAL = 0.05 + 1e-9
CSV_DIGITS = 1e-8  # errors.csv is written with 9 significant digits: rounding is at most 5e-9, relative
INSTANT_TOLERANCE_S = 0.5 / 240  # half a frame of the sample: the model time that stands for an instant


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "sample"
    config_file = out.parent / "fast.toml"
    config_file.write_text(FAST)
    config = load_config(config_file)
    run_track(
        TrackJob(REPO / "videos" / "sample.mp4", REPO / "calibration" / "sample", results_dir=out), config
    )
    run_fit(FitJob(out, orders=ORDERS), config)
    steps: list[tuple[int, int | None]] = []
    outcome = run_report(
        ReportJob(out, recording=True), config, progress=lambda done, total: steps.append((done, total))
    )
    return out, outcome, steps


def test_the_report_says_its_progress_step_by_step_to_the_end(results):
    *_, steps = results
    # Read, built, written, recorded: four steps in order, the last the total.
    assert [done for done, _ in steps] == [0, 1, 2, 3, 4] and {total for _, total in steps} == {4}


@pytest.fixture(scope="module")
def built(results):
    """The report built again in memory, to see what each figure drew."""
    out, _, _ = results
    config = load_config(out.parent / "fast.toml")
    inputs = report_inputs(ResultsDir(out), config)
    return inputs, report.build_report(inputs)


def _tables(out: Path):
    tracks = pd.read_parquet(out / "tracks.parquet")
    errors = pd.read_csv(out / "errors.csv")
    fits = {o: json.loads((out / "fits" / f"N{o}.json").read_text()) for o in ORDERS}
    models = {o: pd.read_parquet(out / "fits" / f"N{o}.model.parquet") for o in ORDERS}
    return tracks, errors, fits, models


def _nearest(times: np.ndarray, time: float) -> float:
    return float(times[np.argmin(np.abs(times - time))])


def test_every_figure_draws_its_data(results, built):
    """Each figure drew the points its data has: counted from what matplotlib drew, against the files."""
    out, outcome, _ = results
    _, rebuilt = built
    tracks, errors, fits, models = _tables(out)
    best = min(fits.values(), key=lambda f: f["rms_m"])["order"]
    drawn = {name: figure.drawn for name, figure in rebuilt.figures.items()}
    model_t = np.sort(models[best].t_s.unique())
    for time in PAPER_TIMES_S:
        frame_t = _nearest(tracks.t_s.unique(), _nearest(model_t, time))
        valid = int(tracks[np.isclose(tracks.t_s, frame_t, atol=1e-9)].valid.sum())
        assert valid >= 8, time  # the sample's whip is seen whole at the paper's instants
        assert drawn["fig4_observed_vs_model.png"][f"observed {time:.1f} s"] == valid
        assert drawn["fig4_observed_vs_model.png"][f"model {time:.1f} s"] == 11
        assert drawn["fig5_station_errors.png"][f"{time:.1f} s"] == valid
    instants = np.arange(0.0, model_t[-1] + 1e-9, 0.1)
    assert drawn["fig3_model_positions.png"] == {f"t = {t:.1f} s": 11 for t in instants}
    for order, fit in fits.items():
        for point in fit["grid"]:
            positive = sum(1 for v in point["station_mean_percent"] if np.isfinite(v) and v > 0)
            label = power_of_ten(point["log10_k_theta"])
            assert drawn[f"fig6_7_grid_N{order}.png"][label] == positive == 10  # all but the pivot
        finite = sum(1 for g in fit["grid"] if np.isfinite(g["objective"]) and g["objective"] > 0)
        assert drawn["objective.png"][f"{order}R grid"] == finite == len(fit["grid"])
        assert drawn["objective.png"][f"{order}R optimum"] == 1
        assert drawn["fig8_orders.png"][f"{order}R"] == 11
        seen = errors[errors.order == order].groupby("t_s").error_percent.count().gt(0).sum()
        assert drawn["fig9_error_over_time.png"][f"{order}R maximum"] == seen
        assert drawn["fig9_error_over_time.png"][f"{order}R average"] == seen
    frames_seen = tracks[tracks.valid].frame.nunique()
    assert drawn["tracked_vs_truth.png"]["mean"] == frames_seen
    assert drawn["model_vs_reference.png"]["mean"] == model_t.size
    assert {p.name for p in outcome.figures} == set(rebuilt.figures)
    for path in outcome.figures:
        image = cv2.imread(str(path))
        assert image is not None and image.shape[1] == report.FIGURE_WIDTH_IN * report.PNG_DPI, path.name
    html = outcome.html.read_text()
    assert html.count("data:image/svg+xml;base64,") == len(outcome.figures)  # self-contained, sharp
    assert html.count("<figcaption>") == len(outcome.figures)


def test_each_order_has_one_colour_in_every_figure(built):
    _, rebuilt = built
    figures = rebuilt.figures
    for order in ORDERS:
        colours = {
            figures["fig8_orders.png"].colours[f"{order}R"],
            figures["fig9_error_over_time.png"].colours[f"{order}R maximum"],
            figures["fig9_error_over_time.png"].colours[f"{order}R average"],
            figures["objective.png"].colours[f"{order}R grid"],
            figures["objective.png"].colours[f"{order}R optimum"],
        }
        assert colours == {report.order_colours(ORDERS)[order]}, order
    assert report.order_colours(ORDERS)[1] != report.order_colours(ORDERS)[4]
    # The paper's orders keep their colour whatever else is fitted; others take free ones.
    assert report.order_colours([4, 7, 9])[4] == report.order_colours(ORDERS)[4]
    assert len(set(report.order_colours(range(1, 200)).values())) == 199  # every order its own


def test_the_pivots_uncertainty_is_said_when_tracking_gives_it(built):
    inputs, rebuilt = built
    assert inputs.anchor.pivot_sigma_px is None and " px, " not in rebuilt.summary[0]
    sigma = replace(inputs, anchor=replace(inputs.anchor, pivot_sigma_px=0.4))
    filmed = report.build_report(sigma, figures=False).summary[0]
    pixel_mm = float(re.search(r"where a pixel spans ([\d.]+) mm", filmed)[1])
    assert f"(to 0.40 px, {0.4 * pixel_mm:.2f} mm)" in filmed


def test_a_figure_with_nothing_to_draw_is_left_out_and_said(built):
    """Models that stop before the paper's first instant: Figs. 4 and 5 have nothing to draw."""
    inputs, _ = built
    early = {
        order: StationTracks(
            t_s=model.t_s[model.t_s < 0.05],
            station_s_m=model.station_s_m,
            stations_m=model.stations_m[model.t_s < 0.05],
        )
        for order, model in inputs.models.items()
    }
    rebuilt = report.build_report(replace(inputs, models=early))
    assert "fig4_observed_vs_model.png" not in rebuilt.figures
    assert "fig5_station_errors.png" not in rebuilt.figures
    assert "fig9_error_over_time.png" in rebuilt.figures  # it still has the first 50 ms
    assert "Fig. 4: the observed whip and the fitted 4R model at the paper's instants is not shown" in (
        rebuilt.markdown
    )
    assert "no model time falls on the paper's instants" in rebuilt.markdown
    blank = report.figure_observed_vs_model(
        np.array([0.1, 0.3]), np.full((2, 11, 2), np.nan), np.full((2, 11, 2), np.nan), 4
    )
    assert blank.empty and set(blank.drawn) == {
        "observed 0.1 s",
        "model 0.1 s",
        "observed 0.3 s",
        "model 0.3 s",
    }


def test_numbers_are_in_their_cells(results):
    """Each number looked up in its own table cell (by table, row and column), HTML and markdown alike."""
    out, outcome, _ = results
    _, errors, fits, _ = _tables(out)
    tables = html_tables(outcome.html.read_text())
    for order, fit in fits.items():
        cells = row(tables["fits"], "order", f"{order}R")
        assert float(cells["K_theta"]) == pytest.approx(fit["k_theta"], rel=THREE_FIGURES)
        low, high = (float(v) for v in cells["95 % interval"].split(" to "))
        assert np.log10([low, high]) == pytest.approx(
            [fit["interval_log10"][0], fit["interval_log10"][1]], abs=np.log10(1 + THREE_FIGURES)
        )
        assert float(cells["K (N m/rad)"]) == pytest.approx(fit["k_n_m_per_rad"], rel=THREE_FIGURES)
        assert float(cells["RMS (mm)"]) == pytest.approx(1000 * fit["rms_m"], abs=ONE_DECIMAL)
        assert float(cells["average (% of L)"]) == pytest.approx(
            fit["mean_average_percent"], abs=TWO_DECIMALS
        )
        assert float(cells["maximum (% of L)"]) == pytest.approx(fit["max_maximum_percent"], abs=TWO_DECIMALS)
        assert float(cells["Tab. 2 sum of squares (%²)"]) == pytest.approx(
            fit["sum_of_squares"], abs=TWO_DECIMALS
        )
        assert cells["IPOPT"].startswith("converged")
    best = min(fits.values(), key=lambda f: f["rms_m"])["order"]
    assert row(tables["fits"], "order", f"{best}R")["order"] == f"{best}R (preferred)"
    subset = errors[errors.order == best]
    for time in PAPER_TIMES_S:
        at = subset[np.isclose(subset.t_s, _nearest(subset.t_s.unique(), time), atol=1e-12)]
        assert abs(at.t_s.iloc[0] - time) <= INSTANT_TOLERANCE_S
        cells = row(tables["instants"], "t (s)", f"{time:.1f}")
        assert float(cells["average"]) == pytest.approx(at.error_percent.mean(), abs=TWO_DECIMALS)
        assert float(cells["maximum"]) == pytest.approx(at.error_percent.max(), abs=TWO_DECIMALS)
        tip = at[at.station == 10].error_percent.iloc[0]
        assert float(cells["s10"]) == pytest.approx(tip, abs=TWO_DECIMALS)
    paper = row(tables["tab2"], "order", "4R")
    assert float(paper["K_theta, paper"]) == 1e-4 and float(paper["sum of squares (%²), paper"]) == 106.65
    assert float(paper["K_theta, this run"]) == pytest.approx(fits[4]["k_theta"], rel=THREE_FIGURES)
    # The markdown report prints the same tables, cell for cell.
    markdown = markdown_tables(outcome.markdown.read_text())
    assert markdown[: len(tables)] == list(tables.values())


def test_the_summary_says_what_the_numbers_say(results):
    """The summary's sentences, read back, state the numbers of the files they summarise."""
    out, outcome, _ = results
    tracks, errors, fits, _ = _tables(out)
    track_info = json.loads((out / "track.json").read_text())
    items = {item.split(":")[0]: item for item in summary_items(outcome.html.read_text())}
    assert list(items) == ["Filmed", "Found", "Model", "Against the paper", "Against the truth", "Gates"]
    assert f"release at frame {track_info['summary']['release_frame']}," in items["Found"]
    after = tracks.drop_duplicates("frame").query("t_s >= 0")
    ok = int((after.quality == "ok").sum())
    assert f"after it, {ok} of {len(after)} frames" in items["Found"]
    best = min(fits.values(), key=lambda f: f["rms_m"])
    model = re.search(
        r"^Model: (\d+)R, .*?, ([\d.]+) mm .*K_theta = (\S+) \(95 % interval (\S+) to (\S+)\)", items["Model"]
    )
    assert model is not None, items["Model"]
    assert int(model[1]) == best["order"]
    assert float(model[2]) == pytest.approx(1000 * best["rms_m"], abs=ONE_DECIMAL)
    assert float(model[3]) == pytest.approx(best["k_theta"], rel=THREE_FIGURES)
    assert np.log10(float(model[4])) == pytest.approx(
        best["interval_log10"][0], abs=np.log10(1 + THREE_FIGURES)
    )
    paper = re.search(
        r"largest station error is ([\d.]+) % of L and its average ([\d.]+) %", items["Against the paper"]
    )
    assert paper is not None, items["Against the paper"]
    subset = errors[errors.order == best["order"]]
    at = [subset[np.isclose(subset.t_s, _nearest(subset.t_s.unique(), t), atol=1e-12)] for t in PAPER_TIMES_S]
    assert float(paper[1]) == pytest.approx(max(a.error_percent.max() for a in at), abs=TWO_DECIMALS)
    assert float(paper[2]) == pytest.approx(np.mean([a.error_percent.mean() for a in at]), abs=TWO_DECIMALS)
    assert ("both below the paper's 11.08 % and 5.25 %" in items["Against the paper"]) == (
        float(paper[1]) < 0.95 * 11.08 and float(paper[2]) < 0.95 * 5.25
    )
    assert items["Gates"].startswith("Gates: all ") and "passed" in items["Gates"]


def test_the_readmes_damping_off_number_is_this_fit(results):
    """The README's caption says what 4R gives with damping off and nothing else changed: this run."""
    out, _, _ = results
    readme = (REPO / "README.md").read_text()
    claim = re.search(
        r'damping = "off"` and nothing else changed, the 4R model fits\s+to RMS ([\d.]+) mm', readme
    )
    assert claim is not None
    rms_mm = 1000 * json.loads((out / "fits" / "N4.json").read_text())["rms_m"]
    assert float(claim[1]) == pytest.approx(rms_mm, abs=ONE_DECIMAL)


def test_the_report_states_its_configuration_and_provenance(results):
    out, outcome, _ = results
    tables = html_tables(outcome.html.read_text())
    config = {r["option"]: r["value"] for r in tables["config"]}
    assert config["simulation.damping"] == '"off"' and config["fit.window_s"] == "1"
    assert config["recording.mask"] == "true" and config["track.stations.length_tolerance"] == "[0.97, 1.02]"
    hashes = {r["file"]: r["SHA-256"] for r in tables["inputs"]}
    video = json.loads((out / "track.json").read_text())["video"]
    assert hashes[video["path"]] == video["sha256"]
    assert set(hashes) >= {"camera.json", "anchor.json", "tracks.parquet", "fits/N1.json", "fits/N4.json"}
    markdown = outcome.markdown.read_text()
    assert "Damping law: off (no damping)." in markdown and "<details><summary>" in markdown


def sections(markdown: str) -> dict[str, str]:
    """A report.md's sections by heading (the text before the first heading under "")."""
    head, *rest = markdown.split("\n## ")
    return {"": head, **{part.split("\n", 1)[0]: part for part in rest}}


def test_without_figures_the_same_report_then_regenerating_gives_the_same_files(results, tmp_path, capsys):
    out, _, _ = results
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    (copy / "errors.csv").unlink()
    config = out.parent / "fast.toml"
    assert main(["report", str(copy), "--no-figures", "--config", str(config)]) == 0
    assert "figures         0 in" in capsys.readouterr().out
    assert not list((copy / "figures").glob("*.png"))  # the earlier figures are set aside, not left stale
    for name in ("errors.csv", "sweep.csv", "verdict.json"):
        assert (copy / name).read_bytes() == (out / name).read_bytes(), name
    lean, full = sections((copy / "report.md").read_text()), sections((out / "report.md").read_text())
    assert lean.keys() == full.keys()
    for heading in lean.keys() - {"Figures", "Calibration"}:
        assert lean[heading] == full[heading], heading
    assert "Not drawn" in lean["Figures"] and "whip report" in lean["Figures"] and "![" not in lean["Figures"]
    assert full["Calibration"].startswith(lean["Calibration"].rstrip()) and "![" not in lean["Calibration"]

    run_report(ReportJob(copy), load_config(config))
    for name in ("errors.csv", "sweep.csv", "report.md", "report.html", "figures/fig4_observed_vs_model.png"):
        assert (copy / name).read_bytes() == (out / name).read_bytes(), name


def test_sweep_csv_has_one_layout_whichever_command_wrote_it_last(results, tmp_path):
    out, _, _ = results
    copy = tmp_path / "layout"
    shutil.copytree(out, copy)
    config = str(out.parent / "fast.toml")
    assert main(["fit", str(copy), "--orders", "1,4", "--config", config]) == 0
    after_fit = pd.read_csv(copy / "sweep.csv")
    assert main(["report", str(copy), "--no-figures", "--config", config]) == 0
    after_report = pd.read_csv(copy / "sweep.csv")
    assert list(after_fit.columns) == [c.name for c in SWEEP_COLUMNS] == list(after_report.columns)
    pd.testing.assert_frame_equal(after_fit, after_report)


# ---------------------------------------------------------------- the recording, read back


def _entities(path: Path, store=None) -> dict[str, list]:
    chunks: dict[str, list] = {}
    reader = RrdReader(path)
    for chunk in reader.stream(store=store):
        chunks.setdefault(chunk.entity_path, []).append(chunk)
    return chunks


def _column(chunks: list, name: str, *, static: bool = False) -> tuple[list, list]:
    """The values of one component over the chunks of an entity, with their ``frame`` (None when static)."""
    values, frames = [], []
    for chunk in chunks:
        if chunk.is_static != static:
            continue
        batch = chunk.to_record_batch()
        if name not in batch.schema.names:
            continue
        values += batch.column(batch.schema.names.index(name)).to_pylist()
        frames += (
            batch.column(batch.schema.names.index("frame")).to_pylist()
            if not static
            else [None] * batch.num_rows
        )
    return values, frames


def _component_type(chunks: list, name: str) -> str:
    for chunk in chunks:
        schema = chunk.to_record_batch().schema
        if name in schema.names:
            return schema.field(name).metadata[b"rerun:component_type"].decode()
    raise AssertionError(f"no {name}")


def test_recording_annotation_context_describes_every_class(results):
    _, outcome, _ = results
    chunks = _entities(outcome.recording)
    ((context,),), _ = _column(chunks["/"], "AnnotationContext:context", static=True)
    classes = {c["class_id"]: c for c in context}
    expected = {0, MASK_CLASS, TRUTH_CLASS, *QUALITY_CLASSES.values(), *(model_class(o) for o in ORDERS)}
    assert set(classes) == expected
    chain = [{"keypoint0": k, "keypoint1": k + 1} for k in range(10)]
    for class_id in (*QUALITY_CLASSES.values(), TRUTH_CLASS, *(model_class(o) for o in ORDERS)):
        description = classes[class_id]["class_description"]
        assert description["keypoint_connections"] == chain
        assert [a["id"] for a in description["keypoint_annotations"]] == list(range(11))
        assert description["info"]["label"] and description["info"]["color"] is not None
    assert classes[QUALITY_CLASSES["occluded"]]["class_description"]["info"]["label"] == "tracked: occluded"
    assert classes[model_class(4)]["class_description"]["info"]["label"] == "4R model"


def test_recording_holds_the_video_tracks_models_truth_and_errors(results):
    out, outcome, _ = results
    tracks, errors, _, models = _tables(out)
    chunks = _entities(outcome.recording)
    frames = tracks.frame.nunique()
    referenced, _ = _column(chunks["/video"], "VideoFrameReference:timestamp")
    assert len(referenced) == frames
    assert _component_type(chunks["/video/tracked"], "Points2D:class_ids") == "rerun.components.ClassId"
    assert _component_type(chunks["/video/tracked"], "Points2D:keypoint_ids") == "rerun.components.KeypointId"
    positions, logged_frames = _column(chunks["/video/tracked"], "Points2D:positions")
    class_ids, _ = _column(chunks["/video/tracked"], "Points2D:class_ids")
    keypoints, _ = _column(chunks["/video/tracked"], "Points2D:keypoint_ids")
    assert sorted(logged_frames) == sorted(tracks.frame.unique())
    by_frame = {frame: group for frame, group in tracks.groupby("frame")}
    for frame, points, classes, ids in zip(logged_frames, positions, class_ids, keypoints, strict=True):
        seen = by_frame[frame].dropna(subset=["x_px", "y_px"]).sort_values("station")
        assert ids == seen.station.tolist()  # one keypoint per seen station, numbered by station
        assert set(classes) <= {QUALITY_CLASSES[by_frame[frame].quality.iloc[0]]}
        np.testing.assert_allclose(
            np.asarray(points, float).reshape(-1, 2), seen[["x_px", "y_px"]].to_numpy(), atol=1e-3
        )  # float32 in the recording
    for order in ORDERS:
        n_t = models[order].t_s.nunique()
        for entity, name in ((f"/video/model/N{order}", "Points2D"), (f"/world/model/N{order}", "Points3D")):
            points, _ = _column(chunks[entity], f"{name}:positions")
            classes, _ = _column(chunks[entity], f"{name}:class_ids")
            assert len(points) == n_t and all(len(p) == 11 for p in points), entity
            assert all(set(c) == {model_class(order)} for c in classes), entity
        world, _ = _column(chunks[f"/world/model/N{order}"], "Points3D:positions")
        model = models[order].sort_values(["t_s", "station"])
        np.testing.assert_allclose(
            np.asarray(world, float).reshape(-1, 3)[:, :2], model[["x_m", "y_m"]].to_numpy(), atol=1e-6
        )
        tip, _ = _column(chunks[f"/errors/N{order}/station/10"], "Scalars:scalars")
        expected = errors[(errors.order == order) & (errors.station == 10)].sort_values("t_s").error_percent
        # errors.csv keeps 9 significant digits; the recording logs the full float64.
        np.testing.assert_allclose(np.concatenate(tip), expected.to_numpy(), rtol=CSV_DIGITS)
        for series in ("average", "maximum", *[f"station/{k}" for k in range(11)]):
            assert f"/errors/N{order}/{series}" in chunks
    truth, _ = _column(chunks["/video/truth"], "Points2D:positions")
    truth_classes, _ = _column(chunks["/video/truth"], "Points2D:class_ids")
    assert len(truth) == frames and all(len(p) == 11 for p in truth)  # the truth is known, hidden or not
    assert all(set(c) == {TRUTH_CLASS} for c in truth_classes)
    assert "/world/truth" in chunks and "/report" in chunks


def test_recording_overlays_the_trackers_mask(results):
    """With [recording] mask, each frame's segmentation is a class image in which the whip's stations lie."""
    out, outcome, _ = results
    tracks = pd.read_parquet(out / "tracks.parquet")
    chunks = _entities(outcome.recording)
    assert (
        _component_type(chunks["/video/mask"], "SegmentationImage:buffer") == "rerun.components.ImageBuffer"
    )
    buffers, logged = _column(chunks["/video/mask"], "SegmentationImage:buffer")
    formats, _ = _column(chunks["/video/mask"], "SegmentationImage:format")
    assert sorted(logged) == sorted(tracks.frame.unique())
    inside = []
    for frame, (buffer,), (image_format,) in zip(logged, buffers, formats, strict=True):
        mask = np.frombuffer(bytes(buffer), np.uint8).reshape(image_format["height"], image_format["width"])
        assert set(np.unique(mask)) <= {0, MASK_CLASS}
        seen = tracks[(tracks.frame == frame) & tracks.valid & tracks.station.between(1, 9)]
        columns, rows = np.round(seen.x_px).astype(int), np.round(seen.y_px).astype(int)
        inside += list(mask[rows, columns] == MASK_CLASS)
    # Interior stations sit on the ridge of the whip's contrast, inside its mask; rounding to a pixel can put
    # the odd one on the mask's edge (measured: all of them inside on the sample).
    assert np.mean(inside) >= 0.98 and len(inside) > 2000


def test_recording_blueprint_opens_on_the_video_and_the_error_plot(results):
    _, outcome, _ = results
    reader = RrdReader(outcome.recording)
    (store,) = reader.blueprints()
    chunks = _entities(outcome.recording, store)

    def value(entity: str, name: str):
        """The latest value of a blueprint component (blueprints are logged on their own timeline)."""
        for chunk in reversed(chunks[entity]):
            batch = chunk.to_record_batch()
            if name in batch.schema.names:
                return batch.column(batch.schema.names.index(name)).to_pylist()[-1]
        return None

    views = {
        path.removeprefix("/"): (
            value(path, "ViewBlueprint:class_identifier")[0],
            value(path, "ViewBlueprint:space_origin")[0],
        )
        for path in chunks
        if path.startswith("/view/") and "ViewContents" not in path
    }
    containers = {path.removeprefix("/"): path for path in chunks if path.startswith("/container/")}

    def contents(container: str) -> list[str]:
        return value(containers[container], "ContainerBlueprint:contents")

    root = next(c for c in containers if c not in {x for k in containers for x in contents(k)})
    top = contents(root)
    assert views[top[0]] == ("2D", "video")  # the video, first and always visible
    right = contents(top[1])
    assert views[right[0]] == ("TimeSeries", "errors")  # the error plot beside it, not behind a tab
    tabs = contents(right[1])
    assert views[tabs[0]] == ("TimeSeries", "errors/N4/station")
    assert {views[t] for t in tabs[1:]} == {("3D", "world"), ("TextDocument", "report")}


def test_missing_input_names_the_file(results, tmp_path, capsys):
    out, _, _ = results
    copy = tmp_path / "broken"
    shutil.copytree(out, copy)
    (copy / "fits" / "N4.model.parquet").unlink()
    assert main(["report", str(copy)]) == 1
    err = capsys.readouterr().err
    assert "N4.model.parquet" in err and err.count("\n") == 1


def test_view_without_a_display_says_how(results, monkeypatch, capsys):
    out, _, _ = results
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(out)]) == 0
    assert "rerun --web-viewer" in capsys.readouterr().out
    assert main(["view", str(out / "nowhere")]) == 1
