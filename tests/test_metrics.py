"""Step-response metrics against analytic second-order responses."""

from __future__ import annotations

import numpy as np
import pytest

from cobot.metrics import axis_convergence, overshoot, rms, settling_time


def second_order(t, wn, zeta):
    # Free response from e(0)=1, de/dt(0)=0.
    wd = wn * np.sqrt(1 - zeta**2)
    return np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))


def test_settling_first_order_exact():
    t = np.linspace(0, 10, 100001)
    e = np.exp(-t)
    assert settling_time(t, e) == pytest.approx(np.log(50), abs=2e-4)


def test_overshoot_underdamped_exact():
    t = np.linspace(0, 20, 200001)
    zeta = 0.3
    e = second_order(t, 2.0, zeta)
    assert overshoot(e) == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=1e-4)


def test_never_settles_is_inf():
    t = np.linspace(0, 1, 11)
    assert settling_time(t, np.ones(11)) == float("inf")


def test_rms_constant():
    assert rms(np.full((10, 3), 2.0 / np.sqrt(3))) == pytest.approx(2.0)


def test_axis_convergence_equal_and_unequal():
    t = np.linspace(0, 10, 10001)
    s = second_order(t, 2.0, 0.9)
    same = np.stack([1 * s, 2 * s, -3 * s], axis=1)
    c = axis_convergence(t, same)
    assert c.spread == pytest.approx(0.0, abs=1e-9) and c.max_curve_gap < 1e-12
    diff = np.stack([second_order(t, 2.0, 0.9), second_order(t, 2.4, 0.9)], axis=1)
    c2 = axis_convergence(t, diff)
    assert c2.spread == pytest.approx((1 - 1 / 1.2) / ((1 + 1 / 1.2) / 2), rel=1e-2)
