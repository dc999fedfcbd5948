"""The scoring's shortcuts give what the plain computation gives, bit for bit: the comfort filters of several
signals at once (half-points settled by scipy's own arithmetic, away from the ends for all signals together) and
score_pair's shared EC."""

from __future__ import annotations

import numpy as np
import pytest
from metric_helpers import T, const_ego, straight_map
from scipy.signal import savgol_filter
from simdrive.metrics import EgoStates, FrameInputs, Objects, score_findings, score_frame, score_pair
from simdrive.metrics.comfort import _filter_each


def _scipy(values, window, order, deriv, dt):
    kwargs = {"deriv": deriv, "delta": dt} if deriv else {}
    w = min(window, values.shape[-1])
    return np.round(savgol_filter(values, window_length=w, polyorder=order, axis=-1, **kwargs), 8)


@pytest.mark.parametrize("seed", range(20))
@pytest.mark.parametrize("spec", [(8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2), (5, 2, 2)])
def test_filter_each_equals_scipy_on_each_signal_alone(seed, spec):
    """Signals of 8-decimal values (the filtered accelerations the jerk filter reads): their derivatives often land
    on a half-point of the 8 decimals, in the middle and at the ends; each signal's result is scipy's on it alone."""
    window, order, deriv = spec
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 60))
    signals = [np.round(np.cumsum(rng.normal(size=(rows, n)), axis=-1) * 0.3, 8) for rows in (1, 2, 1, 3)]
    signals.append(np.full((1, n), 2.3999999950000004))  # a constant on a half-point
    for got, values in zip(_filter_each(signals, window, order, deriv, 0.1), signals, strict=True):
        assert np.array_equal(got, _scipy(values, window, order, deriv, 0.1))


def test_filter_each_half_point_in_the_middle_only():
    """A step of 8-decimal values in the middle puts a jerk filter (15, 2, deriv 1) value (step 27)
    on a half-point, away from the ends: settled without scipy's edge fit, and still scipy's result."""
    y = np.zeros((1, 41))
    y[0, 20:] = 1.4e-8
    y[0, 21:] += 14e-8
    for spec in ((15, 2, 1), (8, 2, 0), (5, 3, 2)):
        assert np.array_equal(_filter_each([y, y[:, ::-1].copy()], *spec, 0.1)[0], _scipy(y, *spec, 0.1))


def _pair():
    world = straight_map()
    later_ego = const_ego(10.0)
    a = np.zeros(T)
    a[:5] = 3.0
    earlier_ego = EgoStates(x=later_ego.x - 5.0, y=later_ego.y, heading=later_ego.heading, v_lon=later_ego.v_lon,
                            a_lon=a)
    return (FrameInputs(ego=later_ego, objects=Objects.empty(T), map=world),
            FrameInputs(ego=earlier_ego, objects=Objects.empty(T), map=world))


@pytest.mark.parametrize("swap", [False, True])
def test_score_pair_equals_score_frame_of_each(swap):
    """score_pair reuses the later frame's EC numbers for the earlier one: the same scores and findings as scoring
    each frame alone with the other as its partner."""
    later, earlier = _pair()[::-1] if swap else _pair()
    a, b = score_pair(later, earlier)
    alone_a = score_frame(later, partner=earlier.ego, partner_is_earlier=True)
    alone_b = score_frame(earlier, partner=later.ego, partner_is_earlier=False)
    assert repr(a) == repr(alone_a) and repr(b) == repr(alone_b)
    assert [f.entry("s", "f", 0.1) for f in score_findings(b)] == [f.entry("s", "f", 0.1)
                                                                  for f in score_findings(alone_b)]
    assert a.two_frame_extended_comfort == b.two_frame_extended_comfort
