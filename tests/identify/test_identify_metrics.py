"""PARIS-style joint metrics against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from kpservo.identify.metrics import axis_angle_error_deg, line_distance


def test_axis_angle_error_ignores_sign_and_length():
    assert axis_angle_error_deg([1, 0, 0], [-3, 0, 0]) == pytest.approx(0.0, abs=1e-6)
    assert axis_angle_error_deg([1, 0, 0], [1, 1, 0]) == pytest.approx(45.0)
    assert axis_angle_error_deg([1, 0, 0], [-1, 1, 0]) == pytest.approx(45.0)
    assert axis_angle_error_deg([0, 0, 2], [1, 0, 0]) == pytest.approx(90.0)
    assert axis_angle_error_deg([1, 0, 0], [np.cos(0.1), np.sin(0.1), 0]) == pytest.approx(
        np.degrees(0.1)
    )
    with pytest.raises(ValueError):
        axis_angle_error_deg([0, 0, 0], [1, 0, 0])


def test_line_distance_hand_worked():
    # parallel (opposite directions): x-axis and the line through (0, 3, 4) along −x: 5
    assert line_distance([0, 0, 0], [1, 0, 0], [7, 3, 4], [-2, 0, 0]) == pytest.approx(5.0)
    # skew: x-axis and the line through (0, 0, 2) along y: 2 (the common normal is z)
    assert line_distance([0, 0, 0], [1, 0, 0], [5, -1, 2], [0, 1, 0]) == pytest.approx(2.0)
    # skew at 45°: x-axis and the line through (0, 0, 1.5) along (1, 1, 0): 1.5
    assert line_distance([3, 0, 0], [1, 0, 0], [0, 0, 1.5], [1, 1, 0]) == pytest.approx(1.5)
    # intersecting at (1, 0, 0)
    assert line_distance([0, 0, 0], [1, 0, 0], [1, 2, 2], [0, 1, 1]) == pytest.approx(0.0)
    # the same line given twice
    assert line_distance([0, 1, 0], [0, 0, 1], [0, 1, 5], [0, 0, -1]) == pytest.approx(0.0)
    # symmetric in its two lines
    rng = np.random.default_rng(0)
    p1, d1, p2, d2 = rng.normal(size=(4, 3))
    assert line_distance(p1, d1, p2, d2) == pytest.approx(line_distance(p2, d2, p1, d1))
