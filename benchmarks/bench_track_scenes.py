"""Tracking accuracy per scene type on rendered footage with truth, beside the targets.

Run from the repository root: ``python benchmarks/bench_track_scenes.py [--scenes 4] [--seed N]``.

Renders ``--scenes`` random scenes of each of two types with the project's
renderer (``pipeline.synthetic``) and tracks them with ``run_track``, then the
bundled sample:

(a) 1 ms exposure, a hub at the pivot twice the whip's width, rounded tip, a
    smooth or a photographed wall, CRF 18-24, no ``pivot_mm`` (the pivot from
    the motion);
(b) 1/240 s exposure at 240 fps (phone slow motion), a photographed wall,
    CRF 28, a flat or rounded tip (``pivot_mm`` given, as a user of such
    footage would);
(c) ``videos/sample.mp4`` through ``calibration/sample`` against
    ``videos/sample.truth.parquet``, as shipped (``pivot_mm`` given), and again
    with ``pivot_mm`` removed from its camera.json.

Each scene's wall, whip colour, texture scale and seed are drawn as the
integration tests draw theirs (``draw_scene`` in tests/integration/
test_track.py), and its numbers are the tests' ``scene_accuracy``: post-release
frames flagged ok, their valid stations 0-10, pixel distance to the rendered truth;
"tip valid" is the share of those frames whose tip station is valid (a tip whose
position cannot be told is kept out of the fit), and beside it how many tips were kept out and how
many of those were within the row's tip p95 target of the truth all the same. Unlike
the tests, the release falls at a random instant within its frame. Pivot error:
the centre of rotation fitted from the motion vs the true pivot pixel (even
where ``pivot_mm`` overrides it). Release error: the median over frames of
(tracked - true) time from release, in frames. The targets are the issue's,
written here rather than read from the tests, so a loosened test cannot move
them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's pipeline and tests, not an installed copy

from pipeline import storage  # noqa: E402
from pipeline.camera_json import camera_to_json  # noqa: E402
from pipeline.config import Config, VideoParams, WhipSpec  # noqa: E402
from pipeline.errors import PipelineError  # noqa: E402
from pipeline.jobs.calibrate import CalibrateJob, run_calibrate  # noqa: E402
from pipeline.jobs.track import TrackJob, TrackOutcome, run_track  # noqa: E402
from pipeline.reference import ReferenceMotion, motion_from_arrays  # noqa: E402
from pipeline.stations import QUALITY_OK  # noqa: E402
from pipeline.synthetic import SceneParams, render_whip_video, scene_camera, truth_table  # noqa: E402
from pipeline.tables import station_table  # noqa: E402
from pipeline.video import write_video  # noqa: E402
from tests.integration.test_track import draw_scene, joined, scene_accuracy  # noqa: E402

REFERENCE_NPZ = REPO / "tests" / "data" / "reference" / "rod_0p6s.npz"
SAMPLE = REPO / "videos" / "sample.mp4"
SAMPLE_TRUTH = REPO / "videos" / "sample.truth.parquet"
SAMPLE_CALIBRATION = REPO / "calibration" / "sample"
DURATION_S = 0.5  # 120 frames after release at 240 fps: the base swings through over 90 degrees
DEFAULT_SEED = 2026  # not the tests' seed: scenes the tracker was not tuned on

# The targets (upper bounds, except "ok", a lower bound). None: the issue sets none.
Targets = dict[str, float | None]
HUB_TARGETS: Targets = {"mean": 0.5, "p95": 1.5, "tip_p95": 2.0, "ok": 0.95, "pivot": 0.5, "release": 1.0}
BLUR_TARGETS: Targets = {"mean": 0.8, "p95": 2.0, "tip_p95": 3.0, "ok": 0.90, "pivot": None, "release": 1.0}
# The bundled sample "at least as well as today"; today's numbers are over every visible station of
# every frame (the sample's test's definition), shown in the sample's own row beside these.
SAMPLE_TARGETS: Targets = {
    "mean": 0.25,
    "p95": 0.74,
    "tip_p95": 1.18,
    "ok": None,
    "pivot": None,
    "release": 1.0,
}
METRICS = ("mean", "p95", "tip_p95", "ok", "pivot", "release")


@dataclass
class Row:
    """One tracked video: what it shows, its numbers, and which targets it misses."""

    kind: str
    label: str
    wall: str = "-"
    whip: str = "-"
    tip: str = "-"
    crf: str = "-"
    numbers: dict[str, float] = field(default_factory=dict)
    pivot_sigma_px: float = float("nan")
    pivot_source: str = "-"
    seconds: float = 0.0
    error: str | None = None
    errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tip_errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ok_frames: tuple[int, int] = (0, 0)
    flags: str = ""  # how the post-release frames not flagged ok are flagged, with their counts
    # Tips of ok frames kept out as not valid, and how many of them were within the row's tip p95 target
    # of the truth anyway (accurate tips a flag rejected).
    rejected_tips: tuple[int, int] = (0, 0)


def load_reference() -> ReferenceMotion:
    """0.6 s of the Cosserat rod released from horizontal (the tests' reference motion)."""
    with np.load(REFERENCE_NPZ) as arrays:
        return motion_from_arrays(arrays)


def without_pivot(camera_path: Path, out: Path) -> Path:
    """A copy of a camera.json as if board.toml gave no pivot_mm."""
    document = json.loads(camera_path.read_text())
    document["board"]["pivot_board_m"] = None
    storage.write_json(out, document)
    return out


def measure(row: Row, outcome: TrackOutcome, truth: pd.DataFrame, fps: float) -> Row:
    """Fill a row's numbers from a tracking outcome and its truth table."""
    both = joined(station_table(outcome.tracks.stations), truth)
    row.numbers = scene_accuracy(both)
    post = both[both.t_s_true >= 0]
    tips = post[(post.quality == QUALITY_OK) & (post.station == 10)]
    rejected = tips[~tips.valid]
    bound_px = TARGETS[row.kind]["tip_p95"]
    within = int((rejected.error_px <= bound_px).sum()) if bound_px is not None else 0
    row.rejected_tips = (len(rejected), within)
    ok = post[(post.quality == QUALITY_OK) & post.valid]
    row.errors_px = ok.error_px.to_numpy()
    row.tip_errors_px = ok[ok.station == 10].error_px.to_numpy()
    frames = post.drop_duplicates("frame")
    row.ok_frames = (int((frames.quality == QUALITY_OK).sum()), len(frames))
    flagged = frames[frames.quality != QUALITY_OK].quality.value_counts()
    row.flags = ", ".join(f"{flag} {count}" for flag, count in flagged.items())
    per_frame = both.drop_duplicates("frame")
    row.numbers["release"] = float(np.median(per_frame.t_s - per_frame.t_s_true) * fps)
    true_pivot_px = truth[truth.station == 0][["x_px", "y_px"]].to_numpy()[0]  # s = 0 is the pivot
    pivot = outcome.tracks.pivot
    row.pivot_source = pivot.source
    if pivot.motion is not None:
        row.numbers["pivot"] = float(np.hypot(*(pivot.motion.pivot_px - true_pivot_px)))
        row.pivot_sigma_px = float(pivot.motion.sigma_px)
    else:
        row.numbers["pivot"] = float("nan")
    return row


def track_scene(
    kind: str, index: int, rng: np.random.Generator, reference: ReferenceMotion, folder: Path
) -> Row:
    """Render one random scene of type ``kind`` ("a" or "b"), track it, and measure it."""
    start = time.perf_counter()
    if kind == "a":
        spec = WhipSpec(tip_shape="rounded")
        scene = draw_scene(rng, photo_only=False)
        crf = int(rng.integers(18, 25))
        extra = {"hub_radius_m": 2 * spec.radius_m, "hub_bgr": tuple(int(v) for v in rng.uniform(60, 200, 3))}
        video_params = VideoParams()
    else:
        spec = WhipSpec(tip_shape=str(rng.choice(["flat", "rounded"])))
        scene = draw_scene(rng, photo_only=True)
        crf = 28
        extra = {"exposure_s": 1 / 240}
        video_params = VideoParams(exposure_s=1 / 240)
    params = SceneParams(release_phase=float(rng.uniform(0.0, 1.0)), **extra, **scene)
    dark = np.mean(scene["whip_bgr"]) < np.mean(scene["wall_range"])
    row = Row(
        kind, f"{kind}{index + 1}", scene["wall"], "dark" if dark else "light", spec.tip_shape, str(crf)
    )
    camera = scene_camera()
    video = folder / f"{row.label}.mp4"
    write_video(video, render_whip_video(camera, spec, reference, params, DURATION_S), params.fps, crf=crf)
    camera_path = folder / f"{row.label}.camera.json"
    storage.write_json(camera_path, camera_to_json(camera))
    if kind == "a":
        camera_path = without_pivot(camera_path, camera_path)
    truth = truth_table(camera, spec, reference, params, DURATION_S)
    try:
        job = TrackJob(video, camera_path, results_dir=folder / row.label)
        outcome = run_track(job, Config(whip=spec, video=video_params))
        measure(row, outcome, truth, params.fps)
    except PipelineError as error:
        row.error = str(error)
    row.seconds = time.perf_counter() - start
    return row


def track_sample(folder: Path) -> list[Row]:
    """The bundled sample as shipped (pivot_mm given), and with pivot_mm removed."""
    camera_path = folder / "sample.camera.json"
    run_calibrate(CalibrateJob(SAMPLE_CALIBRATION, out=camera_path), Config())
    truth = pd.read_parquet(SAMPLE_TRUTH)
    rows = []
    for label, calibration in (
        ("sample", camera_path),
        ("sample, no pivot_mm", without_pivot(camera_path, folder / "bare.camera.json")),
    ):
        start = time.perf_counter()
        row = Row("c", label, "smooth", "dark", WhipSpec().tip_shape, "20")  # whip synth's defaults
        try:
            outcome = run_track(TrackJob(SAMPLE, calibration, results_dir=folder / label), Config())
            measure(row, outcome, truth, outcome.tracks.fps)
            # Today's sample numbers are over every visible station of every frame (as its test measures).
            both = joined(station_table(outcome.tracks.stations), truth)
            seen = both[both.valid]
            row.numbers["all_valid"] = float(seen.error_px.mean())
            row.numbers["all_valid_p95"] = float(np.percentile(seen.error_px, 95))
            row.numbers["all_valid_tip_p95"] = float(np.percentile(seen[seen.station == 10].error_px, 95))
        except PipelineError as error:
            row.error = str(error)
        row.seconds = time.perf_counter() - start
        rows.append(row)
    return rows


def misses(numbers: dict[str, float], targets: Targets) -> list[str]:
    """The targets a set of numbers misses (a missing number misses its target)."""
    missed = []
    for key in METRICS:
        bound = targets[key]
        if bound is None:
            continue
        value = numbers.get(key, float("nan"))
        if key == "release":
            value = abs(value)
        good = value >= bound if key == "ok" else value <= bound
        if not good:  # NaN compares false: not measured is not met
            missed.append(key)
    return missed


def cell(key: str, value: float) -> str:
    if not np.isfinite(value):
        return "n/a"
    if key == "ok":
        return f"{value:.1%}"
    if key == "release":
        return f"{value:+.2f}"
    return f"{value:.2f}"


def target_cell(key: str, targets: Targets) -> str:
    bound = targets[key]
    if bound is None:
        return "-"
    if key == "ok":
        return f">= {bound:.0%}"
    if key == "release":
        return f"<= {bound:g} (abs)"
    return f"<= {bound:g}"


TARGETS = {"a": HUB_TARGETS, "b": BLUR_TARGETS, "c": SAMPLE_TARGETS}
TYPE_NAMES = {
    "a": "(a) 1 ms, hub 2x width, rounded tip, smooth/photo wall, CRF 18-24, pivot from motion",
    "b": "(b) 1/240 s at 240 fps, photo wall, CRF 28, flat/rounded tip",
    "c": "(c) bundled sample (videos/sample.mp4, calibration/sample)",
}


def print_scenes(rows: list[Row]) -> None:
    print(
        "| scene | wall | whip | tip | CRF | mean px | p95 px | tip p95 px | tip valid | frames ok "
        "| pivot px (sigma) | pivot used | release frames | s | verdict |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        if row.error is not None:
            print(
                f"| {row.label} | {row.wall} | {row.whip} | {row.tip} | {row.crf} "
                f"| error: {row.error} | | | | | | | | {row.seconds:.0f} | FAIL |"
            )
            continue
        n = row.numbers
        out, within = row.rejected_tips
        missed = misses(n, TARGETS[row.kind])
        pivot = cell("pivot", n["pivot"])
        if np.isfinite(row.pivot_sigma_px):
            pivot += f" ({row.pivot_sigma_px:.2f})"
        print(
            f"| {row.label} | {row.wall} | {row.whip} | {row.tip} | {row.crf} "
            + "".join(f"| {cell(key, n[key])} " for key in ("mean", "p95", "tip_p95"))
            + f"| {cell('ok', n['tip_valid'])} ({out} out, {within} within target) "
            + f"| {cell('ok', n['ok'])}{f' ({row.flags})' if row.flags else ''} "
            + f"| {pivot} | {row.pivot_source} | {cell('release', n['release'])} | {row.seconds:.0f} "
            f"| {'pass' if not missed else 'FAIL: ' + ', '.join(missed)} |"
        )
        if "all_valid" in n:
            print(
                f"| {row.label}, every visible station of every frame (the sample's test) | | | | "
                f"| {n['all_valid']:.2f} | {n['all_valid_p95']:.2f} | {n['all_valid_tip_p95']:.2f} "
                f"| | | | | | | {'pass' if misses(_as_all_valid(n), SAMPLE_TARGETS) == [] else 'FAIL'} |"
            )


def _as_all_valid(numbers: dict[str, float]) -> dict[str, float]:
    return {
        **numbers,
        "mean": numbers["all_valid"],
        "p95": numbers["all_valid_p95"],
        "tip_p95": numbers["all_valid_tip_p95"],
    }


def pooled(rows: list[Row]) -> dict[str, float]:
    """A type's numbers over all its scenes' stations pooled; pivot and release: the worst scene."""
    measured = [row for row in rows if row.error is None]
    if not measured:
        return {key: float("nan") for key in METRICS}
    errors = np.concatenate([row.errors_px for row in measured])
    tips = np.concatenate([row.tip_errors_px for row in measured])
    ok, frames = np.sum([row.ok_frames for row in measured], axis=0)
    pivots = [row.numbers["pivot"] for row in measured]
    releases = [row.numbers["release"] for row in measured]
    return {
        "mean": float(errors.mean()),
        "p95": float(np.percentile(errors, 95)),
        "tip_p95": float(np.percentile(tips, 95)),
        "ok": ok / frames,
        "pivot": float(np.max(pivots)) if np.all(np.isfinite(pivots)) else float("nan"),
        "release": float(max(releases, key=abs)),
    }


def print_types(rows: list[Row]) -> None:
    print(
        "| type | scenes passing | mean px | p95 px | tip p95 px | frames ok | worst pivot px "
        "| worst release frames | verdict |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in ("a", "b", "c"):
        of_kind = [row for row in rows if row.kind == kind]
        if kind == "c":
            of_kind = of_kind[:1]  # the sample as shipped; its no-pivot_mm run is shown per scene
        if not of_kind:
            continue
        targets = TARGETS[kind]
        numbers = pooled(of_kind)
        passing = sum(row.error is None and not misses(row.numbers, targets) for row in of_kind)
        missed = misses(numbers, targets)
        failed = sum(row.error is not None for row in of_kind)
        print(
            f"| {TYPE_NAMES[kind]} | {passing}/{len(of_kind)}"
            + (f" ({failed} not tracked)" if failed else "")
            + " "
            + "".join(f"| {cell(key, numbers[key])} " for key in METRICS)
            + f"| {'pass' if not missed and passing == len(of_kind) else 'FAIL'} |"
        )
        print("| target | all | " + "".join(f"| {target_cell(key, targets)} " for key in METRICS)[2:] + "| |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="random scenes of each rendered type")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the scenes' draws")
    args = parser.parse_args()
    reference = load_reference()
    start = time.perf_counter()
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        for kind_number, kind in enumerate(("a", "b")):
            rng = np.random.default_rng([args.seed, kind_number])
            for index in range(args.scenes):
                rows.append(track_scene(kind, index, rng, reference, folder))
                print(f"{rows[-1].label}: {rows[-1].seconds:.0f} s", file=sys.stderr, flush=True)
        rows.extend(track_sample(folder))
    print(f"seed {args.seed}, {args.scenes} scenes per rendered type, {DURATION_S} s after release each\n")
    print_scenes(rows)
    print()
    print_types(rows)
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
