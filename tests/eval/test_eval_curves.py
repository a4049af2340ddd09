"""Interpolation on speed-accuracy curves against analytic power laws, the monotone envelope,
out-of-range behaviour, Pareto fronts and equal-quality speedups."""

import math

import numpy as np
import pytest

from dpm_core.eval import curves as C


def _law(a, b, costs):
    return a * np.asarray(costs, float) ** (-b)


def test_error_at_and_cost_to_reach_are_exact_on_a_power_law():
    costs = np.array([1e4, 1e5, 1e6, 1e7])
    err = _law(3.0, 0.5, costs)
    for c in (1e4, 3.3e4, 2e5, 9.9e6, 1e7):
        assert C.error_at(costs, err, c) == pytest.approx(3.0 * c ** -0.5, rel=1e-12)
    for e in (err[0], 0.01, 0.002, err[-1]):
        assert C.cost_to_reach(costs, err, e) == pytest.approx((3.0 / e) ** 2, rel=1e-10)


def test_a_piecewise_power_law_is_interpolated_piecewise():
    # slope -1 up to 1e5, then -1/3: interpolation follows each piece exactly.
    costs = np.array([1e3, 1e4, 1e5, 1e6, 1e7])
    err = np.where(costs <= 1e5, 1e2 / costs, 1e-3 * (costs / 1e5) ** (-1 / 3))
    assert C.error_at(costs, err, 3e4) == pytest.approx(1e2 / 3e4, rel=1e-12)
    assert C.error_at(costs, err, 3e6) == pytest.approx(1e-3 * 30 ** (-1 / 3), rel=1e-12)
    assert C.cost_to_reach(costs, err, 5e-4) == pytest.approx(1e5 * 8, rel=1e-10)


def test_outside_the_measured_range_is_nan_and_bounded():
    costs = np.array([1.0, 10.0, 100.0])
    err = _law(1.0, 1.0, costs)
    assert math.isnan(C.error_at(costs, err, 0.5)) and math.isnan(C.error_at(costs, err, 200.0))
    assert math.isnan(C.cost_to_reach(costs, err, 1e-3)) and math.isnan(C.cost_to_reach(costs, err, 2.0))
    assert C.cost_to_reach_bound(costs, err, 2.0) == ("<", 1.0)       # reached before the cheapest
    assert C.cost_to_reach_bound(costs, err, 1e-3) == (">", 100.0)    # never reached
    assert C.cost_to_reach_bound(costs, err, 0.1) == ("=", pytest.approx(10.0))
    assert C.cost_to_reach_bound([], [], 0.1)[0] == "?"


def test_noisy_curves_use_the_monotone_envelope():
    costs = [1.0, 2.0, 4.0, 8.0]
    err = [1.0, 0.5, 0.6, 0.25]                  # the 4.0 point is worse than the 2.0 one (noise)
    c, e = C.envelope(costs, err)
    np.testing.assert_array_equal(e, [1.0, 0.5, 0.5, 0.25])
    assert C.error_at(costs, err, 3.0) == pytest.approx(0.5)
    assert C.cost_to_reach(costs, err, 0.5) == pytest.approx(2.0)   # first cost that reached it
    # order of the input points does not matter; non-positive and NaN points are dropped
    assert C.error_at([8.0, 1.0, 4.0, 2.0, 0.0], [0.25, 1.0, 0.6, 0.5, 0.1], 3.0) == pytest.approx(0.5)


def test_pareto_front():
    cost = [1, 2, 3, 4, 5, 2]
    err = [5, 3, 4, 1, 2, 3]
    # (1,5), (2,3) and (4,1) are not dominated; (3,4), (5,2) are; the duplicate (2,3) counts once.
    assert [(cost[i], err[i]) for i in C.pareto_front(cost, err)] == [(1, 5), (2, 3), (4, 1)]


def test_speedups_of_two_power_laws():
    # A: e = 1/sqrt(c); B: e = 4/sqrt(c) needs 16x A's cost for any error.
    costs = np.logspace(2, 8, 7)
    curves = {"A": (costs, _law(1.0, 0.5, costs)), "B": (costs, _law(4.0, 0.5, costs))}
    out = C.speedups(curves, "A", [1e-2, 1e-4])
    assert out["A"][0] == ("=", pytest.approx(1e4), pytest.approx(1.0))
    bound, need, ratio = out["B"][0]
    assert bound == "=" and need == pytest.approx(16e4) and ratio == pytest.approx(16.0)
    assert out["A"][1][:2] == ("=", pytest.approx(1e8))   # at A's last measured point
    assert out["B"][1][0] == ">"                 # 1e-4 needs 1.6e9 > 1e8 for B: not measured
    assert out["B"][1][2] == pytest.approx(1.0)   # so more than 1x A's need (a bound, not 16x)
    a, slope = C.power_law_fit(costs, _law(4.0, 0.5, costs))
    assert a == pytest.approx(4.0) and slope == pytest.approx(-0.5)


def test_gt_convergence_on_known_radii_and_log():
    """Radii of exactly k pixel footprints give the known median and 90th percentile; the bound
    over the last doubling sums the logged changes after half the final path count."""
    from dpm_core.eval.summary import gt_convergence
    k = np.arange(1, 11, dtype=np.float64)
    c = gt_convergence(0.01 * k, np.full(10, 0.01), [1e6, 2e6, 4e6, 8e6, 1.6e7], [math.nan, 0.2, 0.1, 0.05, 0.03])
    assert c["radius_px_median"] == pytest.approx(5.5) and c["radius_px_p90"] == pytest.approx(9.1)
    assert c["change_bound_last_doubling"] == pytest.approx(0.03) and c["change_last_pass"] == pytest.approx(0.03)
    c = gt_convergence(np.ones(1), np.ones(1), [1e6, 1.2e7, 1.6e7], [math.nan, 0.1, 0.02])
    assert c["change_bound_last_doubling"] == pytest.approx(0.12)
    one = gt_convergence(np.ones(1), np.ones(1), [1e6], [math.nan])
    assert math.isnan(one["change_bound_last_doubling"]) and math.isnan(one["change_last_pass"])
