"""The paper's printed values (Kwok, Zhong & Du, CAD'18): Tab. 2 and the Fig. 9 headline, written once."""

from __future__ import annotations

from dataclasses import dataclass

# ---------------------------------------------------------------- the paper's printed values


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's Tab. 2, as printed.

    Attributes
    ----------
    order : int
    k_theta : float
        The optimal K_theta of the paper's decade grid.
    k_n_m_per_rad : float
        The joint stiffness K it gives (Eq. 3), N m/rad.
    sum_of_squares : float
        Sum of squares of the average relative error at 0.1, 0.3, ..., 0.9 s, %^2.
    """

    order: int
    k_theta: float
    k_n_m_per_rad: float
    sum_of_squares: float


# Kwok, Zhong & Du, CAD'18, Tab. 2 (from their own footage of their own whip, not this video).
PAPER_TAB2: tuple[PaperRow, ...] = (
    PaperRow(1, 1e-7, 2.07e-9, 137.23),
    PaperRow(4, 1e-4, 5.18e-6, 106.65),
    PaperRow(9, 1e-3, 1.04e-4, 111.92),
    PaperRow(19, 1e-2, 2.07e-3, 112.45),
    PaperRow(29, 1e-2, 3.11e-3, 115.18),
    PaperRow(39, 1e-2, 4.15e-3, 118.48),
    PaperRow(49, 1e-1, 0.05, 111.54),
    PaperRow(59, 1e-1, 0.06, 111.27),
    PaperRow(69, 1e-1, 0.07, 111.32),
    PaperRow(79, 1e-1, 0.08, 111.72),
    PaperRow(89, 1e-1, 0.09, 112.41),
    PaperRow(99, 1e-1, 0.10, 113.26),
)
# The same paper, Fig. 9 and its conclusions: the preferred 4R model (K_theta = 1e-4) on its footage.
PAPER_PREFERRED_ORDER = 4
PAPER_MAX_ERROR_PERCENT = 11.08
PAPER_AVERAGE_ERROR_PERCENT = 5.25
PAPER_NOTE = (
    "The paper's numbers come from its own footage of its own whip, not from this video: compare the "
    "trends (which order fits best, how K_theta grows with the order, the size of the errors), "
    "not the digits."
)
