"""Association helpers: ambiguity rejection."""

import numpy as np

from lmsim_zenoh.filters.association import drop_ambiguous, greedy_assign


def test_lone_detection_between_two_close_landmarks_is_dropped():
    d2 = np.array([[1.0, 2.5]])  # both inside the gate, nearly equally likely
    a = greedy_assign(d2, 9.21)
    assert a.tolist() == [0]
    assert drop_ambiguous(d2, a, 9.21, 6.0).tolist() == [-1]


def test_two_detections_of_two_close_landmarks_are_kept():
    d2 = np.array([[1.0, 2.5], [2.0, 0.5]])  # mutual exclusion resolves it
    a = greedy_assign(d2, 9.21)
    assert a.tolist() == [0, 1]
    assert drop_ambiguous(d2, a, 9.21, 6.0).tolist() == [0, 1]


def test_clear_winner_is_kept():
    d2 = np.array([[0.5, 8.0, 40.0]])
    assert drop_ambiguous(d2, greedy_assign(d2, 9.21), 9.21, 6.0).tolist() == [0]
