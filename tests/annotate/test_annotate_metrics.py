"""A.5.3 metrics against hand-computed cases."""

import numpy as np
import pytest

from pointworld.annotate.metrics import f1_counts, f1_from_counts, reprojection_l1_sums


def test_reprojection_l1_hand_case():
    rendered = np.array([[0.0, 1.0, 1.0], [0.5, 2.5, 1.2]])
    observed = np.array([[1.0, 1.1, 0.2], [0.45, 2.4, 0.0]])
    # counted: (0,1): 0.1; (1,0): 0.05; not (0,0) no robot, (0,2) observed 0.2 < 0.3, (1,1) 2.4 > 2.0,
    # (1,2) no observed depth
    s, n = reprojection_l1_sums(rendered, observed)
    assert n == 2 and s == pytest.approx(0.15)


def test_f1_hand_case():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    b = np.array([[0.003, 0, 0], [1.03, 0, 0]])
    assert f1_counts(a, b, 0.005) == (1, 3, 1, 2)
    assert f1_counts(a, b, 0.02) == (1, 3, 1, 2)
    assert f1_counts(a, b, 0.05) == (2, 3, 2, 2)
    r = f1_from_counts(1, 3, 1, 2)
    assert r["precision"] == pytest.approx(1 / 3) and r["recall"] == pytest.approx(0.5)
    assert r["f1"] == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5))
    assert f1_counts(a, np.zeros((0, 3)), 0.01) == (0, 3, 0, 0)
