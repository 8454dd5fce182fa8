"""Figures and reports; matplotlib is imported only inside this package (style and figures), lazily.

A report opens with its verdict and a summary whose every sentence is
computed from the numbers it states; then the fitted orders, the paper's
Tab. 2 beside them, the quality gates, the paper's Figs. 3-9 redrawn from
this run (each with a caption saying what to look for), the comparison with
the rendered truth on synthetic footage, the calibration, and the
configuration and provenance. It is built as a list of blocks rendered twice:
``report.md`` (PNG figures in ``figures/``) and a self-contained
``report.html`` (SVG figures inside, so they stay sharp at any zoom).

Every figure function returns a :class:`Figure` that says what it drew (the
finite data points of each series), so that an empty figure is caught by
the report, which says why it is missing, and by the tests.
"""

from __future__ import annotations

from pipeline.gates import Verdict
from pipeline.report.comparison import _figure_blocks, _figures, _truth_comparison
from pipeline.report.damping import damping_study_blocks
from pipeline.report.figures import (
    figure_against_truth,
    figure_calibration,
    figure_damping_study,
    figure_grid,
    figure_objective,
    figure_observed_vs_model,
    figure_orders,
    figure_over_time,
    figure_positions,
    figure_station_errors,
    model_positions_png,
)
from pipeline.report.inputs import (
    InstantErrors,
    Provenance,
    Report,
    ReportInputs,
    Table,
    best_order,
    error_table,
    instant_errors,
)
from pipeline.report.paper import PAPER_TAB2, PaperRow
from pipeline.report.render import _to_html, _to_markdown
from pipeline.report.sections import (
    _calibration_blocks,
    _fits_blocks,
    _gates_blocks,
    _paper_blocks,
    _provenance_blocks,
)
from pipeline.report.style import FIGURE_WIDTH_IN, PNG_DPI, Figure, order_colours, rgb
from pipeline.report.text import _summary
from pipeline.tables import sweep_table

__all__ = [
    "FIGURE_WIDTH_IN",
    "PAPER_TAB2",
    "PNG_DPI",
    "Figure",
    "InstantErrors",
    "PaperRow",
    "Provenance",
    "Report",
    "ReportInputs",
    "Table",
    "best_order",
    "build_report",
    "error_table",
    "figure_against_truth",
    "figure_calibration",
    "figure_grid",
    "figure_objective",
    "figure_observed_vs_model",
    "figure_orders",
    "figure_over_time",
    "figure_positions",
    "figure_station_errors",
    "instant_errors",
    "model_positions_png",
    "order_colours",
    "rgb",
    "verdict_blocks",
]


def build_report(inputs: ReportInputs, *, figures: bool = True) -> Report:
    """Tables, figures and the report text, from the saved results alone.

    With ``figures=False`` no figure is drawn (matplotlib's drawing is most of a report's time): the
    text, tables and verdict are the same, and the figures' section says how to draw them.
    """
    errors = error_table(inputs)
    sweep = sweep_table(inputs.fits)
    preferred = inputs.verdict.preferred_order or best_order(inputs.fits)
    colours = order_colours([fit.order for fit in inputs.fits] or [1])
    drawn, missing = _figures(inputs, errors, preferred, colours) if figures else (None, [])
    truth = _truth_comparison(inputs, preferred, draw=figures)
    summary = _summary(inputs, errors, preferred, truth)
    blocks: list[tuple] = [("h1", f"whip-pipeline report: {inputs.name}")]
    blocks += verdict_blocks(inputs.verdict)
    sections = _SECTIONS if inputs.damping_study is None else _with_study(_SECTIONS)
    blocks += [("h2", "Summary", "summary"), ("items", summary), ("nav", sections)]
    blocks += _fits_blocks(inputs, errors, preferred)
    blocks += _paper_blocks(inputs, errors, preferred)
    study = inputs.damping_study
    study_figure = None if study is None or not figures else figure_damping_study(study)
    blocks += damping_study_blocks(study, study_figure)
    blocks += _gates_blocks(inputs.verdict)
    blocks += _figure_blocks(drawn, missing, truth)
    calibration = figure_calibration(inputs.camera) if figures else None
    blocks += _calibration_blocks(inputs, calibration)
    blocks += _provenance_blocks(inputs)
    every_figure = {**(drawn or {}), **{f.name: f for f in (truth.figures if truth is not None else ())}}
    for extra in (calibration, study_figure):
        if extra is not None and not extra.empty:
            every_figure[extra.name] = extra
    return Report(
        markdown=_to_markdown(blocks),
        html=_to_html(blocks, inputs.name),
        figures=every_figure,
        errors=errors,
        sweep=sweep,
        summary=tuple(f"{lead} {text}" for lead, text in summary),
    )


_SECTIONS = (
    ("fitted-orders", "Fitted orders"),
    ("beside-the-paper", "Beside the paper"),
    ("quality-gates", "Quality gates"),
    ("figures", "Figures"),
    ("calibration", "Calibration"),
    ("configuration-and-provenance", "Configuration and provenance"),
)


def _with_study(sections: tuple) -> tuple:
    """The navigation with the damping study after "Beside the paper"."""
    at = [key for key, _ in sections].index("beside-the-paper") + 1
    return (*sections[:at], ("damping-study", "The damping-law study"), *sections[at:])


def verdict_blocks(verdict: Verdict) -> list[tuple]:
    """The report's first lines: reliable or not, and why."""
    notes = [f"Note: {check.message}." for check in verdict.notes]
    if verdict.reliable:
        order = verdict.preferred_order
        head = f"Result: reliable (every gate passed for the preferred order, {order}R)."
        return [("verdict", True, head, notes)]
    head = "RESULT UNRELIABLE: do not cite these numbers until the causes below are fixed."
    return [("verdict", False, head, [f"- {check.message}" for check in verdict.failed] + notes)]
