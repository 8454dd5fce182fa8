"""Numbers as text, as the report writes them: significant digits, lists, comparisons."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# ---------------------------------------------------------------- numbers as text


def _sci(value: float, digits: int = 3) -> str:
    """``digits`` significant figures in compact scientific form, e.g. 2.16e-3 (NaN: a dash)."""
    if value is None or not np.isfinite(value):
        return "-"
    if value == 0:
        return "0"
    mantissa, exponent = f"{value:.{digits - 1}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _printed(value: float) -> str:
    """A value as the paper printed it: its significant digits only (1e-7, 5.18e-6, 0.05)."""
    if 1e-2 <= abs(value) < 1e3:
        return f"{value:g}"
    mantissa, exponent = f"{value:.2e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def _from_log10(value: float) -> float:
    """10 ** value, inf beyond the float range (an unconstrained interval can span hundreds of decades)."""
    with np.errstate(over="ignore"):
        return float(np.power(10.0, value))


def _fixed(value: float, decimals: int = 2) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{decimals}f}"


def _argmax_2d(values: np.ndarray) -> tuple[int, int] | None:
    if not np.isfinite(values).any():
        return None
    index = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(values), values, -np.inf))), values.shape)
    return int(index[0]), int(index[1])


def _list_of_times(times: Sequence[float]) -> str:
    if not times:
        return "none of the paper's instants"
    texts = [f"{t:.1f}" for t in times]
    return texts[0] if len(texts) == 1 else ", ".join(texts[:-1]) + " and " + texts[-1]


def _order_list(values: dict[int, float], *, lowest: bool) -> str:
    """'4R is lowest (1.2 %), then 9R (1.4 %), ...' from order -> value in %."""
    ranked = sorted(values.items(), key=lambda item: item[1], reverse=not lowest)
    first, *rest = ranked
    text = f"{first[0]}R is {'lowest' if lowest else 'highest'} ({first[1]:.2f} %)"
    return text + (", then " + ", ".join(f"{o}R ({v:.2f} %)" for o, v in rest) if rest else "")


def _compare(value: float, reference: float) -> str:
    if not np.isfinite(value):
        return "not measured against"
    if abs(value - reference) <= 0.05 * reference:
        return "about the same as"
    return "below" if value < reference else "above"


def _compare_both(maximum: tuple[float, float], average: tuple[float, float]) -> str:
    """'both below the paper's 11.08 % and 5.25 %', or each said when they differ."""
    first, second = _compare(*maximum), _compare(*average)
    if first == second:
        both = "both " if first in ("below", "above") else ""
        return f"{both}{first} the paper's {maximum[1]:g} % and {average[1]:g} %"
    return f"{first} the paper's {maximum[1]:g} % maximum and {second} its {average[1]:g} % average"
