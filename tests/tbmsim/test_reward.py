import numpy as np
import pytest

from tbmsim.config import SiteConfig
from tbmsim.reward import bearing_failure, reward

C = SiteConfig()
N = 41
W = np.linspace(1, 2, N)
CW = W.sum()


def life(n_broken=0):
    state = np.full(N, 0.7)
    state[:n_broken] = 0.0
    return state


def test_too_few_good_cutters_is_minus_one_whatever_else():
    # 7 broken -> 34 good < 34.85
    assert reward(life(7), [1, 2], [5], True, C) == -1.0


def test_six_broken_is_still_operable():
    assert reward(life(6), [], [], False, C) == pytest.approx(35 / 41)


def test_bearing_failure_branch_before_acting_branch():
    assert reward(life(1), [3], [], True, C) == 0.0
    penalised = SiteConfig(bearing_failure_penalty=-0.5)
    assert reward(life(1), [], [], True, penalised) == -0.5
    unchecked = SiteConfig(check_bearing_failure=False)
    assert reward(life(1), [], [], True, unchecked) == pytest.approx(40 / 41)


def test_no_action_is_good_fraction():
    assert reward(life(2), [], [], False, C) == pytest.approx(39 / 41)


def test_replacements_hand_computed():
    # replace cutters 0 and 40: C_rw = 1 + 2 = 3, d_c = 40
    expected = 1.0 - 0.1 * 3 / CW - 0.1 * (40 + 1) / 41 - 0.15
    assert reward(np.ones(N), [0, 40], [], False, C) == pytest.approx(expected)
    assert CW == pytest.approx(61.5)


def test_single_replacement_distance_term_counts_plus_one():
    expected = 1.0 - 0.1 * W[10] / CW - 0.1 * 1 / 41 - 0.15
    assert reward(np.ones(N), [10], [], False, C) == pytest.approx(expected)


def test_moves_weighted_at_source_and_span_over_all_acted():
    # replace 3, move from 30 (to anywhere): span 30 - 3 = 27
    expected = 40 / 41 - 0.1 * W[3] / CW - 0.65 * W[30] / CW - 0.1 * 28 / 41 - 0.15
    assert reward(life(1), [3], [30], False, C) == pytest.approx(expected)


def test_bearing_failure_detection():
    state = np.ones(N)
    state[[4, 9]] = 0.0
    assert bearing_failure(state, [9])
    assert not bearing_failure(state, [5])
    assert not bearing_failure(state, [])
