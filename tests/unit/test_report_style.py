"""The report's plain-text notation."""

from __future__ import annotations

import pytest

from pipeline.report.style import power_of_ten


@pytest.mark.parametrize(
    ("exponent", "text"),
    [(-7, "10\u207b\u2077"), (0, "10\u2070"), (1, "10\u00b9"), (-10.0, "10\u207b\u00b9\u2070")],
)
def test_a_decade_is_written_with_superscripts(exponent, text):
    assert power_of_ten(exponent) == text


def test_a_decade_is_rounded_to_its_integer_exponent():
    assert power_of_ten(-2.9999999) == power_of_ten(-3) != power_of_ten(-2)
