"""The report's sections after the summary.

The fitted orders, the paper beside the run, the gates, the calibration, the configuration and provenance.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import pandas as pd

from pipeline.camera import CameraModel, pivot_pixel, pixel_size_m
from pipeline.config import DAMPING_LAWS
from pipeline.gates import Check, Verdict
from pipeline.metrics import (
    PAPER_TIMES_S,
    average_error_percent,
    maximum_error_percent,
)
from pipeline.records import FitResult
from pipeline.report.inputs import ReportInputs, Table, instant_errors
from pipeline.report.paper import (
    PAPER_AVERAGE_ERROR_PERCENT,
    PAPER_MAX_ERROR_PERCENT,
    PAPER_NOTE,
    PAPER_PREFERRED_ORDER,
    PAPER_TAB2,
)
from pipeline.report.style import Figure
from pipeline.report.text import _pivot_phrase
from pipeline.report.words import _fixed, _from_log10, _printed, _sci

# ---------------------------------------------------------------- the tables


def _table(key: str, columns: Sequence[tuple[str, bool]], rows: Iterable[Sequence[str]]) -> tuple:
    return (
        "table",
        Table(
            key=key,
            columns=tuple(name for name, _ in columns),
            rows=tuple(tuple(row) for row in rows),
            numeric=tuple(numeric for _, numeric in columns),
        ),
    )


def _status(fit: FitResult) -> str:
    if fit.success:
        return f"converged, {fit.iterations} iterations"
    return f"FLAGGED: not converged ({fit.status})"


def _fits_blocks(inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None) -> list[tuple]:
    if not inputs.fits:
        return [("h2", "Fitted orders", "fitted-orders"), ("p", "No fit yet: run whip fit on this folder.")]
    columns = [
        ("order", False),
        ("K_theta", True),
        ("95 % interval", True),
        ("K (N m/rad)", True),
        ("RMS (mm)", True),
        ("average (% of L)", True),
        ("maximum (% of L)", True),
        ("Tab. 2 sum of squares (%²)", True),
        ("IPOPT", False),
    ]
    rows = []
    for fit in sorted(inputs.fits, key=lambda f: f.order):
        low, high = (_from_log10(v) for v in fit.interval_log10)
        rows.append(
            (
                f"{fit.order}R" + (" (preferred)" if fit.order == preferred else ""),
                _sci(fit.k_theta),
                f"{_sci(low)} to {_sci(high)}",
                _sci(fit.k_n_m_per_rad),
                _fixed(1000 * fit.rms_m, 1),
                _fixed(fit.mean_average_percent),
                _fixed(fit.max_maximum_percent),
                _fixed(fit.sum_of_squares),
                _status(fit),
            )
        )
    window = ""
    if inputs.provenance is not None:
        fit_params = inputs.provenance.config.get("fit", {})
        window = f" from release to {fit_params.get('window_s', '?')} s"
    text = (
        f"Each order's K_theta fitted by least squares over every valid station of every frame{window}; "
        "the errors are over the same frames (average: the mean over stations at a time, then over time; "
        "maximum: the largest station error at any time). All rows of sweep.csv, and every station at "
        "every time in errors.csv."
    )
    blocks = [("h2", "Fitted orders", "fitted-orders"), ("p", text), _table("fits", columns, rows)]
    blocks += _start_blocks(inputs.fits, inputs.drive) + _damping_blocks(inputs.fits)
    if preferred is not None and not errors.empty and preferred in set(errors.order):
        at = instant_errors(errors, preferred).by_time
        stations = at.shape[1]
        columns = [
            ("t (s)", True),
            *[(f"s{k}", True) for k in range(stations)],
            ("average", True),
            ("maximum", True),
        ]
        instant_rows = [
            (
                f"{time:.1f}",
                *[_fixed(v) for v in row],
                _fixed(float(average_error_percent(row[None])[0])),
                _fixed(float(maximum_error_percent(row[None])[0])),
            )
            for time, row in zip(PAPER_TIMES_S, at, strict=True)
        ]
        blocks += [
            (
                "h3",
                f"The {preferred}R model's error at the paper's instants "
                "(% of L, station s0 = pivot to s10 = tip)",
            ),
            _table("instants", columns, instant_rows),
        ]
    return blocks


_START_WORDS = {
    "observed": "the shape tracked at release (link angles fitted to the stations, rates when it was moving)",
    "ideal": "the paper's ideal start (straight, horizontal, at rest)",
    "fitted": "straight and at rest at a fitted release angle",
}


DRIVE_TARGET_DEG = 0.5
"""A driven base's standard uncertainty above which the report warns, degrees: the accuracy the project
asks of a base angle measured from the footage (issue 18)."""


def _drive_uncertainty_words(drive: dict) -> str:
    """The drive's standard uncertainty and the pivot's share (``drive_summary``), "" when not estimated."""
    sigma_deg, pivot_deg = drive.get("sigma_deg"), drive.get("pivot_sigma_deg")
    if sigma_deg is None:
        return ""
    words = f"; its standard uncertainty {sigma_deg:.2f}°"
    if pivot_deg is not None:
        words += f", of which {pivot_deg:.2f}° from where the pivot is (added in quadrature)"
    if sigma_deg > DRIVE_TARGET_DEG:
        words += (
            f". The drive is uncertain by more than {DRIVE_TARGET_DEG:g}°: the "
            "prescribed base angle may be wrong by more than that, and the fitted K_theta and damping with it"
        )
    return words


def _start_blocks(fits: Sequence[FitResult], drive: dict | None = None) -> list[tuple]:
    """How the models started, the base (with a driven base's uncertainty, ``drive`` being
    :func:`pipeline.jobs.drive.drive_summary`'s), and any note the fits carry (a start that fell back)."""
    starts = sorted({fit.start for fit in fits})
    angles = ", ".join(f"{fit.order}R {math.degrees(fit.release_angle_rad):+.2f}°" for fit in fits)
    bases = {fit.base for fit in fits}
    drives = sorted({fit.drive_source for fit in fits if fit.drive_source})
    driven = "driven (its measured angle prescribed" + (f", from {' / '.join(drives)})" if drives else ")")
    text = (
        f"Each model started from {' / '.join(_START_WORDS.get(start, start) for start in starts)}; "
        f"base link at release: {angles}. Base: "
        + (
            driven + _drive_uncertainty_words(drive or {})
            if bases == {"driven"}
            else "free to turn about the pivot"
        )
        + "."
    )
    notes = list(dict.fromkeys(note for fit in fits for note in fit.notes))
    return [("p", text)] + ([("notes", [("Note:", note) for note in notes])] if notes else [])


def _damping_blocks(fits: Sequence[FitResult]) -> list[tuple]:
    """The fitted damping scale per order, with its interval and correlation (when it was fitted)."""
    fitted = [fit for fit in sorted(fits, key=lambda f: f.order) if not math.isnan(fit.damping_interval[0])]
    if not fitted:
        return []
    columns = [
        ("order", False),
        ("law", False),
        ("scale", True),
        ("95 % interval", True),
        ("corr. with log10 K_theta", True),
    ]
    rows = []
    for fit in fitted:
        meaning = DAMPING_LAWS[fit.damping].scale_meaning if fit.damping in DAMPING_LAWS else ""
        low, high = fit.damping_interval
        interval = (
            "unbounded (flagged: not identifiable)"
            if not fit.damping_identifiable
            else f"{low:.3g} to {high:.3g}"
        )
        rows.append(
            (
                f"{fit.order}R",
                f"{fit.damping} ({meaning})",
                f"{fit.damping_scale:.3g}",
                interval,
                _fixed(fit.correlation),
            )
        )
    text = (
        "The damping scale fitted with K_theta: 95 % Gauss-Newton intervals (lower bounds: the residuals are "
        "correlated in time) and the correlation of the two estimates. An interval the data cannot bound is "
        "reported as unbounded, not as a number."
    )
    return [("h3", "Damping fitted with K_theta"), ("p", text), _table("damping", columns, rows)]


def _paper_blocks(inputs: ReportInputs, errors: pd.DataFrame, preferred: int | None) -> list[tuple]:
    paper = {row.order: row for row in PAPER_TAB2}
    ours = {fit.order: fit for fit in inputs.fits}
    columns = [
        ("order", False),
        ("K_theta, paper", True),
        ("K_theta, this run", True),
        ("K (N m/rad), paper", True),
        ("K (N m/rad), this run", True),
        ("sum of squares (%²), paper", True),
        ("sum of squares (%²), this run", True),
    ]
    rows = []
    for order in sorted(set(ours) | {PAPER_PREFERRED_ORDER}):
        row, fit = paper.get(order), ours.get(order)
        rows.append(
            (
                f"{order}R",
                _printed(row.k_theta) if row else "not in Tab. 2",
                _sci(fit.k_theta) if fit else "not fitted",
                _printed(row.k_n_m_per_rad) if row else "-",
                _sci(fit.k_n_m_per_rad) if fit else "-",
                f"{row.sum_of_squares:g}" if row else "-",
                _fixed(fit.sum_of_squares) if fit else "-",
            )
        )
    unfitted = [o for o in paper if o not in ours and o != PAPER_PREFERRED_ORDER]
    more = (
        f" Tab. 2 also lists {', '.join(f'{o}R' for o in unfitted)}: fit them with --orders paper."
        if unfitted
        else ""
    )
    blocks = [
        ("h2", "Beside the paper", "beside-the-paper"),
        (
            "p",
            "The paper's Tab. 2 (its optimal K_theta on the decade grid, the K it gives and its sum of "
            "squares of the average relative error at 0.1, 0.3, 0.5, 0.7 and 0.9 s) next to this run's. "
            + PAPER_NOTE
            + more,
        ),
        _table("tab2", columns, rows),
    ]
    if preferred is not None and not errors.empty and preferred in set(errors.order):
        at = instant_errors(errors, preferred)
        blocks += [
            (
                "p",
                f"The paper's headline (Fig. 9, its {PAPER_PREFERRED_ORDER}R at K_theta = 1e-4): maximum "
                f"relative error {PAPER_MAX_ERROR_PERCENT:g} %, average {PAPER_AVERAGE_ERROR_PERCENT:g} %. "
                f"This run's {preferred}R at the same instants: maximum {at.maximum_percent:.2f} %, average "
                f"{at.average_percent:.2f} %.",
            )
        ]
    return blocks


_STAGE_NAMES = {"footage": "footage", "track": "tracking", "fit": "fit"}


def _gate_result(check: Check, verdict: Verdict) -> str:
    if check.passed:
        return "passed"
    if check.advisory:
        return "note"
    if check.order not in (None, verdict.preferred_order):
        return "failed (not the preferred order)"
    return "FAILED"


def _gates_blocks(verdict: Verdict) -> list[tuple]:
    columns = [
        ("gate", False),
        ("applies to", False),
        ("result", False),
        ("limit", False),
        ("what was found", False),
    ]
    rows = [
        (
            check.name.replace("_", " "),
            f"{check.order}R fit" if check.order is not None else _STAGE_NAMES.get(check.stage, check.stage),
            _gate_result(check, verdict),
            check.limit,
            check.message,
        )
        for check in verdict.checks
    ]
    text = (
        "Every check of the footage, the tracking and each order's fit. The verdict is decided by the "
        "tracking's gates and the preferred order's; notes are said, never deciding. The thresholds are in "
        "[gates] and the README says why."
    )
    return [("h2", "Quality gates", "quality-gates"), ("p", text), _table("gates", columns, rows)]


# ---------------------------------------------------------------- calibration and provenance


def _board_phrase(camera: CameraModel) -> str:
    board = camera.board
    size, unit_mm = f"{board.columns}x{board.rows}", 1000 * board.square_m
    if board.pattern == "chessboard":
        return f"chessboard ({size} inner corners, {unit_mm:g} mm squares)"
    return f"{board.pattern} board ({size} points, {unit_mm:g} mm spacing unit)"


def _calibration_blocks(inputs: ReportInputs, figure: Figure | None) -> list[tuple]:
    camera = inputs.camera
    pixel_mm = 1000 * pixel_size_m(camera, pivot_pixel(camera, inputs.anchor))
    worst = max(camera.per_view_rms_px.items(), key=lambda item: item[1], default=None)
    lines = [
        f"Intrinsics and distortion from {len(camera.views_used)} views of a {_board_phrase(camera)} "
        f"at {camera.rms_px:.3f} px RMS reprojection error"
        + (f" (worst view {worst[0]}, {worst[1]:.3f} px)" if worst else "")
        + ".",
    ]
    if camera.views_rejected:
        lines.append(
            "Rejected views: " + "; ".join(f"{name} ({why})" for name, why in camera.views_rejected) + "."
        )
    if camera.plane is not None:
        lines.append(
            f"Swing plane from the board lying in it, at {camera.plane.plane_rms_px:.3f} px RMS "
            f"({camera.plane.plane_rms_px * pixel_mm:.2f} mm at the pivot, where a pixel spans "
            f"{pixel_mm:.2f} mm)."
        )
    uncertainty = None if camera.plane is None else camera.plane.uncertainty
    if uncertainty is not None:
        tip = (
            ""
            if not math.isfinite(uncertainty.tip_mm)
            else f", {uncertainty.tip_mm:.2f} mm along the tip's path"
        )
        lines.append(
            f"Pixels map to the swing plane to {uncertainty.median_mm:.2f} mm (median) and "
            f"{uncertainty.max_mm:.2f} mm (worst) over the {uncertainty.region}{tip}, 1 sigma, from the "
            "intrinsics' covariance and the plane view's corner noise."
        )
    if camera.uncertainty is not None:
        sigma = 3.0 * camera.uncertainty.sigma_matrix_px
        k = camera.camera_matrix
        lines.append(
            f"Focal lengths fx {k[0, 0]:.2f} +- {sigma[0]:.2f} px, fy {k[1, 1]:.2f} +- {sigma[1]:.2f} px; "
            f"principal point ({k[0, 2]:.2f} +- {sigma[2]:.2f}, {k[1, 2]:.2f} +- {sigma[3]:.2f}) px "
            "(3 sigma); "
            f"distortion model {camera.distortion_model or 'k1k2p1p2k3'}."
        )
    lines.append(_pivot_phrase(inputs.anchor, pixel_mm).capitalize() + ".")
    blocks: list[tuple] = [("h2", "Calibration", "calibration"), *[("p", line) for line in lines]]
    return blocks + ([("figure", figure)] if figure is not None and not figure.empty else [])


def _flatten(mapping: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    items = []
    for key, value in mapping.items():
        if isinstance(value, dict):
            items += _flatten(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", value))
    return items


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _provenance_blocks(inputs: ReportInputs) -> list[tuple]:
    provenance = inputs.provenance
    if provenance is None:
        return [
            ("h2", "Configuration and provenance", "configuration-and-provenance"),
            ("p", "Not given to this report."),
        ]
    config = provenance.config
    law = str(config.get("simulation", {}).get("damping", "?"))
    value = {key: _toml_value(v) for key, v in _flatten(config)}
    revision = provenance.git_revision or "unknown (not a git checkout)"
    lines = [
        f"Damping law: {law} ({DAMPING_LAWS[law].summary if law in DAMPING_LAWS else 'unknown'}).",
        f"Simulation: CVODES rtol {value['simulation.rtol']}, atol {value['simulation.atol']}, "
        f"at most {value['simulation.max_num_steps']} steps between outputs.",
        f"Fit: orders {value['fit.orders']} over 0 to {value['fit.window_s']} s; log10 K_theta in "
        f"[{value['fit.lower_log10']}, {value['fit.upper_log10']}], decade grid {value['fit.grid_log10']}; "
        f"damping scale fitted: {value['fit.fit_damping']}; release offset fitted: "
        f"{value['fit.fit_release_offset']}; IPOPT tol {value['fit.tol']}, at most {value['fit.max_iter']} "
        "iterations.",
        f"whip-pipeline {provenance.version}, git revision {revision}.",
    ]
    hashes = _table(
        "inputs",
        [("file", False), ("SHA-256", False)],
        sorted(provenance.inputs_sha256.items()),
    )
    settings = _table(
        "config",
        [("option", False), ("value", False)],
        [(key, _toml_value(v)) for key, v in _flatten(config)],
    )
    inner = [
        *[("p", line) for line in lines],
        ("p", "Input files:"),
        hashes,
        ("p", "Every option:"),
        settings,
    ]
    return [
        ("h2", "Configuration and provenance", "configuration-and-provenance"),
        ("details", "Show the configuration", inner),
    ]
