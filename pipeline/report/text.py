"""The summary: every sentence computed from the numbers it states."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.camera import Anchor, pivot_pixel, pixel_size_m
from pipeline.config import DAMPING_LAWS
from pipeline.gates import Check, Verdict
from pipeline.metrics import (
    PAPER_TIMES_S,
)
from pipeline.records import FitResult
from pipeline.report.comparison import TruthComparison
from pipeline.report.inputs import ReportInputs, instant_errors
from pipeline.report.paper import (
    PAPER_AVERAGE_ERROR_PERCENT,
    PAPER_MAX_ERROR_PERCENT,
    PAPER_PREFERRED_ORDER,
    PAPER_TAB2,
)
from pipeline.report.words import (
    _compare_both,
    _from_log10,
    _list_of_times,
    _sci,
)
from pipeline.stations import QUALITY_OK

# ---------------------------------------------------------------- the summary


def _summary(
    inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None, truth: TruthComparison | None
) -> list[tuple[str, str]]:
    """(lead, sentence) pairs, each sentence made from the numbers it states."""
    items = [("Filmed:", _filmed(inputs)), ("Found:", _found(inputs))]
    fit = next((f for f in inputs.fits if f.order == preferred), None)
    if fit is None:
        items.append(("Model:", "no fit in this results folder yet: run whip fit (or whip process)."))
    else:
        items.append(("Model:", _model(inputs, fit)))
        if not errors.empty:
            items.append(("Against the paper:", _against_paper(inputs, errors, fit)))
    if truth is not None:
        items.append(("Against the truth:", truth.sentence))
    items.append(("Gates:", _gates_sentence(inputs.verdict)))
    return items


def _video(inputs: ReportInputs) -> dict:
    return dict(inputs.track_info.get("video", {}))


def _filmed(inputs: ReportInputs) -> str:
    video, summary = _video(inputs), inputs.track_info.get("summary", {})
    fps = float(summary.get("fps") or video.get("fps") or math.nan)
    frames = int(summary.get("frames", inputs.tracks.n_times))
    camera = inputs.camera
    pixel_mm = 1000 * pixel_size_m(camera, pivot_pixel(camera, inputs.anchor))
    views = len(camera.views_used)
    uncertainty = None if camera.plane is None else camera.plane.uncertainty
    plane = (
        f"about {camera.rms_px * pixel_mm:.2f} mm in the swing plane at the pivot"
        if uncertainty is None
        else f"so that pixels map to the swing plane to {uncertainty.max_mm:.2f} mm at worst over the "
        f"{uncertainty.region} (1 sigma)"
    )
    return (
        f"{Path(str(video.get('path', '?'))).name}, {frames} frames at {fps:g} fps "
        f"({frames / fps:.2f} s, {video.get('width')}x{video.get('height')} px), through a camera "
        f"calibrated from {views} board views to {camera.rms_px:.2f} px RMS reprojection error, {plane}, "
        f"where a pixel spans {pixel_mm:.2f} mm at the pivot; {_pivot_phrase(inputs.anchor, pixel_mm)}."
    )


_PIVOT_SOURCES = {
    "board": "the pivot is where board.toml puts it",
    "silhouette": "the pivot was found as the whip's fixed end",
    "motion": "the pivot was found as the whip's centre of rotation",
}


def _pivot_phrase(anchor: Anchor, pixel_mm: float) -> str:
    phrase = _PIVOT_SOURCES.get(anchor.source, f"the pivot comes from the {anchor.source}")
    if anchor.pivot_sigma_px is not None:
        phrase += f" (to {anchor.pivot_sigma_px:.2f} px, {anchor.pivot_sigma_px * pixel_mm:.2f} mm)"
    return phrase


def _found(inputs: ReportInputs) -> str:
    summary = inputs.track_info.get("summary", {})
    tracks = inputs.tracks
    after = tracks.t_s >= 0
    quality = tracks.quality if tracks.quality is not None else np.full(tracks.n_times, QUALITY_OK)
    ok_after = int(np.sum(quality[after] == QUALITY_OK))
    others = {
        str(name): int(count)
        for name, count in zip(*np.unique(quality.astype(str), return_counts=True), strict=True)
    }
    others.pop(QUALITY_OK, None)
    flagged = (
        "; flagged in the whole video: "
        + ", ".join(f"{count} {name.replace('_', ' ')}" for name, count in others.items())
        if others
        else "; no frame flagged"
    )
    release_frame = summary.get("release_frame")
    release_s = float(summary.get("release_time_s", math.nan))
    return (
        f"the release at frame {release_frame}, {release_s:.3f} s into the video; after it, {ok_after} of "
        f"{int(after.sum())} frames ({100 * ok_after / max(int(after.sum()), 1):.0f} %) tracked whole, "
        f"the whip measuring a median {100 * float(summary.get('median_length_ratio', math.nan)):.1f} % of "
        f"its {inputs.length_m:g} m{flagged}."
    )


def _model(inputs: ReportInputs, fit: FitResult) -> str:
    length_m = inputs.length_m
    links = fit.order + 1
    rigidity = fit.k_n_m_per_rad * length_m / links  # Eq. 3: K = K_theta E I / (gamma L), gamma = 1/(N+1)
    low, high = (_from_log10(v) for v in fit.interval_log10)
    others = sorted((f for f in inputs.fits if f.order != fit.order), key=lambda f: f.order)
    rest = " (" + ", ".join(f"{f.order}R {1000 * f.rms_m:.1f} mm" for f in others) + ")" if others else ""
    damping = _damping_phrase(inputs)
    which = (
        "the converged order with the smallest RMS station error"
        if fit.success
        else "the order with the smallest RMS station error, FLAGGED: IPOPT did not converge for any order"
    )
    return (
        f"{fit.order}R, {which}, "
        f"{1000 * fit.rms_m:.1f} mm ({100 * fit.rms_m / length_m:.2f} % of L){rest}: "
        f"K_theta = {_sci(fit.k_theta)} (95 % interval {_sci(low)} to {_sci(high)}), a joint stiffness "
        f"K = {_sci(fit.k_n_m_per_rad)} N m/rad (Eq. 3) and an effective bending stiffness "
        f"K_theta E I = {_sci(rigidity)} N m²{damping}."
    )


def _damping_phrase(inputs: ReportInputs) -> str:
    if inputs.provenance is None:
        return ""
    law = str(inputs.provenance.config.get("simulation", {}).get("damping", "?"))
    summary = DAMPING_LAWS[law].summary if law in DAMPING_LAWS else law
    return f", simulated with damping law {law} ({summary})"


def _against_paper(inputs: ReportInputs, errors: pd.DataFrame, fit: FitResult) -> str:
    at = instant_errors(errors, fit.order)
    if not at.times_s:
        return "no model time falls on the paper's instants (0.1 to 0.9 s): the video ends too soon."
    instants = (
        "the paper's instants (" + _list_of_times(at.times_s) + " s)"
        if len(at.times_s) == len(PAPER_TIMES_S)
        else f"{len(at.times_s)} of the paper's 5 instants ({_list_of_times(at.times_s)} s; "
        "the video ends before the others)"
    )
    paper_best = min(PAPER_TAB2, key=lambda row: row.sum_of_squares)
    sums = {f.order: f.sum_of_squares for f in inputs.fits if np.isfinite(f.sum_of_squares)}
    ranking = ""
    if sums:
        here = min(sums, key=sums.__getitem__)
        ranking = (
            f" By Tab. 2's measure (the sum of squared average errors at those instants) the best order "
            f"here is {here}R ({sums[here]:.2f} %²), "
            + ("as in the paper" if here == paper_best.order else "where the paper found")
            + f" ({paper_best.order}R, {paper_best.sum_of_squares:g} %²)."
        )
    return (
        f"at {instants}, {fit.order}R's largest station error is {at.maximum_percent:.2f} % of L and its "
        f"average {at.average_percent:.2f} %: "
        + _compare_both(
            (at.maximum_percent, PAPER_MAX_ERROR_PERCENT), (at.average_percent, PAPER_AVERAGE_ERROR_PERCENT)
        )
        + f" for its {PAPER_PREFERRED_ORDER}R on its own footage.{ranking}"
    )


def _deciding(verdict: Verdict) -> list[Check]:
    return [c for c in verdict.checks if not c.advisory and c.order in (None, verdict.preferred_order)]


def _gates_sentence(verdict: Verdict) -> str:
    deciding = _deciding(verdict)
    failed = [c for c in deciding if not c.passed]
    scope = "the tracking" + (f" and the {verdict.preferred_order}R fit" if verdict.preferred_order else "")
    notes = f"; {len(verdict.notes)} note(s) above" if verdict.notes else ""
    if not failed:
        return f"all {len(deciding)} gates that decide the verdict passed ({scope}){notes}."
    names = ", ".join(c.name for c in failed)
    return f"{len(failed)} of the {len(deciding)} gates that decide the verdict failed ({names}){notes}."
