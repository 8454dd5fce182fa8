"""The damping-law study's section: which law the data prefer, and whether K_theta converges with N."""

from __future__ import annotations

import math

from pipeline.config import DAMPING_LAWS
from pipeline.records import DampingStudy
from pipeline.report.inputs import Table
from pipeline.report.style import Figure
from pipeline.report.words import _sci

CONVERGED_CHANGE = 0.05
"""K_theta has converged with N under a law when it changes by less than this share over the study's
last three orders (for the paper's orders 79R to 99R): less than the 95 % interval of a typical fit."""


def convergence(study: DampingStudy, law: str) -> tuple[bool, float, float]:
    """(converged, largest relative change over the last three orders, K_theta at the highest order)."""
    fits = [fit for fit in study.of(law) if fit.success]
    if len(fits) < 3:
        return False, math.nan, fits[-1].k_theta if fits else math.nan
    last = [fit.k_theta for fit in fits[-3:]]
    change = (max(last) - min(last)) / last[-1]
    return bool(change < CONVERGED_CHANGE), float(change), float(last[-1])


def finding(study: DampingStudy) -> str:
    """One sentence per law computed from the numbers, then the law the data prefer."""
    sentences = []
    for law in study.laws:
        fits = [fit for fit in study.of(law) if fit.success]
        if not fits:
            sentences.append(f"Under {law} no fit converged.")
            continue
        converged, change, last = convergence(study, law)
        first = fits[0]
        span = f"from {_sci(first.k_theta)} at {first.order}R to {_sci(last)} at {fits[-1].order}R"
        if math.isnan(change):
            verdict = f"K_theta goes {span} (too few orders to tell whether it converges)"
        elif converged:
            verdict = (
                f"K_theta converges with N, {span}, within {100 * change:.1f} % over the last three orders"
            )
        else:
            verdict = (
                f"K_theta does not converge with N: it goes {span} and still changes by "
                f"{100 * change:.0f} % over the last three orders"
            )
        sentences.append(f"Under {law}, {verdict}.")
    preferred = study.preferred_law
    if preferred:
        held = study.holdout_rms_m(preferred)
        others = ", ".join(
            f"{law} {1000 * study.holdout_rms_m(law):.2f} mm"
            for law in study.laws
            if law != preferred and math.isfinite(study.holdout_rms_m(law))
        )
        sentences.append(
            f"The data prefer {preferred}: its fits predict the last {study.holdout_s:g} s they did not see "
            f"to {1000 * held:.2f} mm RMS on average over the orders"
            + (f" (against {others})." if others else ".")
        )
    return " ".join(sentences)


def damping_study_blocks(study: DampingStudy | None, figure: Figure | None) -> list[tuple]:
    """The section: the finding, the figure, and a table of K_theta, damping and errors per law and order."""
    if study is None:
        return []
    blocks: list[tuple] = [("h2", "The damping-law study", "damping-study"), ("p", finding(study))]
    if figure is not None and not figure.empty:
        blocks.append(("figure", figure))
    columns = [
        ("law", False),
        ("order", False),
        ("K_theta", True),
        ("damping scale", True),
        ("95 % interval", True),
        ("RMS (mm)", True),
        ("held-out RMS (mm)", True),
        ("IPOPT", False),
    ]
    rows = []
    for law in study.laws:
        for fit in study.of(law):
            low, high = fit.damping_interval
            if math.isnan(low):
                interval = "fixed"
            elif not fit.damping_identifiable:
                interval = "unbounded (flagged)"
            else:
                interval = f"{low:.3g} to {high:.3g}"
            rows.append(
                (
                    law,
                    f"{fit.order}R",
                    _sci(fit.k_theta),
                    f"{fit.damping_scale:.3g}" if law != "off" else "-",
                    interval if law != "off" else "-",
                    f"{1000 * fit.rms_m:.2f}",
                    f"{1000 * fit.holdout_rms_m:.2f}" if math.isfinite(fit.holdout_rms_m) else "-",
                    fit.status if not fit.success else "ok",
                )
            )
    laws = "; ".join(f"{law}: {DAMPING_LAWS[law].summary}" for law in study.laws if law in DAMPING_LAWS)
    text = (
        f"Each law fitted to the same tracks over {study.window_s:g} s ({laws}). The damping scale is the "
        "law's printed coefficient (fixed) unless fit.fit_damping; Kelvin-Voigt's beta is always fitted. "
        f"Held-out RMS: the same law and order fitted without the last {study.holdout_s:g} s, scored on "
        "them. The law is chosen by held-out error rather than an information criterion because a video's "
        "residuals are correlated in time: the number of independent observations AIC or BIC would charge "
        "parameters against is unknown."
    )
    table = Table(
        key="damping_study",
        columns=tuple(name for name, _ in columns),
        rows=tuple(rows),
        numeric=tuple(numeric for _, numeric in columns),
    )
    return [*blocks, ("p", text), ("table", table)]
