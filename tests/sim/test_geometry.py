"""Box geometry against numbers worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from risk_plugin.sim.geometry import box_corners, box_distance, boxes_overlap, label_episode


def test_corners_of_rotated_box():
    # 4 x 2 box at (1, 2) turned 90°: its length now runs along y.
    c = box_corners((1.0, 2.0, math.pi / 2, 4.0, 2.0))
    np.testing.assert_allclose(sorted(map(tuple, c.round(9))), sorted([(0.0, 4.0), (0.0, 0.0), (2.0, 0.0), (2.0, 4.0)]),
                               atol=1e-9)


def test_touching_boxes_overlap_with_zero_distance():
    a, b = (0.0, 0.0, 0.0, 4.0, 2.0), (4.0, 0.0, 0.0, 4.0, 2.0)  # shared edge x = 2
    assert boxes_overlap(a, b)
    assert box_distance(a, b) == 0.0


def test_gap_along_heading():
    assert not boxes_overlap((0, 0, 0, 4, 2), (5, 0, 0, 4, 2))
    assert box_distance((0, 0, 0, 4, 2), (5, 0, 0, 4, 2)) == pytest.approx(1.0)


def test_corner_to_corner_near_miss():
    # corners (2, 1) and (3, 2): sqrt(2) apart
    assert box_distance((0, 0, 0, 4, 2), (5, 3, 0, 4, 2)) == pytest.approx(math.sqrt(2))


def test_rotated_square_corner_towards_edge():
    # A 2x2 square at 45° has its corner sqrt(2) ahead of its centre; A's front edge is at x = 2.
    a = (0.0, 0.0, 0.0, 4.0, 2.0)
    assert box_distance(a, (3.5, 0.0, math.pi / 4, 2.0, 2.0)) == pytest.approx(1.5 - math.sqrt(2))
    assert boxes_overlap(a, (3.4, 0.0, math.pi / 4, 2.0, 2.0))
    assert not boxes_overlap(a, (3.5, 0.0, math.pi / 4, 2.0, 2.0))


def test_rotated_boxes_whose_axis_aligned_bounds_overlap_do_not_collide():
    # Two diamonds: faces x+y = sqrt2 and x+y = 4 - sqrt2, so 2*sqrt2 - 2 apart.
    a, b = (0.0, 0.0, math.pi / 4, 2.0, 2.0), (2.0, 2.0, math.pi / 4, 2.0, 2.0)
    assert not boxes_overlap(a, b)
    assert box_distance(a, b) == pytest.approx(2 * math.sqrt(2) - 2)


def test_label_time_of_closest_approach():
    collided, event, dmin, tte = label_episode([0, 1, 2, 3], [5, 2, 1, 3], [False] * 4)
    assert (collided, event, dmin) == (False, 2.0, 1.0)
    np.testing.assert_allclose(tte, [2, 1, 0, -1])


def test_label_first_overlap_wins():
    collided, event, dmin, tte = label_episode([0, 1, 2, 3], [5, 0, 0, 3], [False, True, True, False])
    assert (collided, event, dmin) == (True, 1.0, 0.0)
    np.testing.assert_allclose(tte, [1, 0, -1, -2])


def test_label_rejects_empty_and_ragged():
    with pytest.raises(ValueError):
        label_episode([], [], [])
    with pytest.raises(ValueError):
        label_episode([0, 1], [1.0], [False, False])
