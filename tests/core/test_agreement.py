"""Krippendorff's α against Krippendorff's own worked example and a case computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from core.agreement import ANSWER_CODES, krippendorff_alpha

N = np.nan
#: "Computing Krippendorff's Alpha-Reliability" (Krippendorff 2011), the example with missing
#: values: 4 observers, 12 units; α = 0.743 nominal, 0.849 interval
EXAMPLE = np.array([[1, 2, 3, 3, 2, 1, 4, 1, 2, N, N, N],
                    [1, 2, 3, 3, 2, 2, 4, 1, 2, 5, N, 3],
                    [N, 3, 3, 3, 2, 3, 4, 2, 2, 5, 1, N],
                    [1, 2, 3, 3, 2, 4, 4, 1, 2, 5, 1, N]])


def test_krippendorffs_worked_example() -> None:
    assert krippendorff_alpha(EXAMPLE, "nominal") == pytest.approx(0.743, abs=5e-4)
    assert krippendorff_alpha(EXAMPLE, "interval") == pytest.approx(0.849, abs=5e-4)


def test_two_raters_with_a_tie_by_hand() -> None:
    """Rater 1 answers A, B, can't tell; rater 2 A, A, can't tell (A = 1, tie = ½, B = 0).
    Coincidences over the categories (0, ½, 1): o = [[0, 0, 1], [0, 2, 0], [1, 0, 2]], n_c =
    (1, 2, 3), n = 6. Nominal: D_o = 2/6, D_e = (36 − 14)/30, α = 1 − 10/22 = 6/11. Interval:
    D_o = 2·1/6, D_e = 2(1·3·1 + 1·2·¼ + 2·3·¼)/30 = 1/3, α = 0."""
    codes = [[ANSWER_CODES[c] for c in row] for row in (["A", "B", "equal"], ["A", "A", "equal"])]
    assert krippendorff_alpha(np.array(codes), "nominal") == pytest.approx(6 / 11, abs=1e-12)
    assert krippendorff_alpha(np.array(codes), "interval") == pytest.approx(0.0, abs=1e-12)


def test_perfect_agreement_missing_values_and_undefined_cases() -> None:
    same = np.array([[1.0, 0.0, 0.5], [1.0, 0.0, 0.5], [1.0, N, 0.5]])
    assert krippendorff_alpha(same) == 1.0 and krippendorff_alpha(same, "nominal") == 1.0
    assert krippendorff_alpha(np.array([[1.0, 0.0]])) is None  # one rater: nothing pairable
    assert krippendorff_alpha(np.array([[1.0, 1.0], [1.0, 1.0]])) is None  # no variation
    assert krippendorff_alpha(np.array([[1.0, N], [N, 0.0]])) is None
    with pytest.raises(ValueError, match="metric"):
        krippendorff_alpha(same, "ordinal")  # type: ignore[arg-type]
