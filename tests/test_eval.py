"""Evaluation metrics against hand-checked values."""

import numpy as np
import pytest

from hclsm.eval.decomposition import ari, mean_best_overlap


def test_ari_reference_values():
    a = np.array([0, 0, 1, 1, 2, 2])
    assert ari(a, a) == pytest.approx(1.0)
    assert ari(a, np.array([5, 5, 7, 7, 9, 9])) == pytest.approx(1.0)  # label names do not matter
    # the classic example: ARI([0,0,1,1],[0,0,1,2]) = 0.5714...
    assert ari(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 2])) == pytest.approx(4 / 7, abs=1e-6)
    assert ari(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])) == pytest.approx(-0.5)


def test_mean_best_overlap():
    t = np.array([1, 1, 2, 2, 0, 0])
    p = np.array([3, 3, 3, 4, 4, 4])
    # object 1: best IoU 2/3 (segment 3); object 2: IoU 1/4 with segment 4 and 1/4 with 3 -> 0.25
    assert mean_best_overlap(t, p, (1, 2)) == pytest.approx((2 / 3 + 0.25) / 2)
