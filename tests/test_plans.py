"""Plan shapes: σ and σ̇ against finite differences, endpoints, and the trajectories built on them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from cdprctl.servo import plans

SHAPES = [
    plans.Linear(),
    plans.Quintic(),
    plans.Trapezoid(0.25),
    plans.Trapezoid(0.5),
    plans.Trapezoid(0.1),
    plans.DepthAware(math.log(0.449 / 0.09)),
    plans.DepthAware(-0.7),
    plans.DepthAware(0.0),
]
IDS = ["linear", "quintic", "trap0.25", "trap0.5", "trap0.1", "depth-paper", "depth-neg", "depth0"]
TAUS = np.linspace(0.013, 0.987, 57)


@pytest.mark.parametrize("shape", SHAPES, ids=IDS)
def test_rate_is_the_derivative_of_sigma(shape):
    h = 1e-6
    for tau in TAUS:
        fd = (shape.sigma(tau + h) - shape.sigma(tau - h)) / (2 * h)
        assert shape.rate(tau) == pytest.approx(fd, rel=1e-6, abs=1e-7), tau


@pytest.mark.parametrize("shape", SHAPES, ids=IDS)
def test_endpoints_monotone_and_the_rate_integrates_to_one(shape):
    assert shape.sigma(0.0) == 0.0 and shape.sigma(1.0) == 1.0
    assert shape.sigma(-0.5) == 0.0 and shape.sigma(1.5) == 1.0
    assert shape.rate(-0.1) == 0.0 and shape.rate(1.0) == 0.0
    assert shape.sigma(1e-12) == pytest.approx(0.0, abs=1e-9)
    assert shape.sigma(1 - 1e-12) == pytest.approx(1.0, abs=1e-9)
    sig = [shape.sigma(t) for t in np.linspace(0, 1, 401)]
    assert np.all(np.diff(sig) >= -1e-15)
    # an independent truth: σ(1) − σ(0) = ∫ σ̇ (scipy quadrature)
    assert quad(shape.rate, 0.0, 1.0, points=[0.1, 0.25, 0.5, 0.75, 0.9], limit=200)[0] == pytest.approx(1.0, abs=1e-9)


def test_rest_to_rest_shapes_start_and_end_at_zero_speed():
    for shape in (plans.Quintic(), plans.DepthAware(1.6)):
        assert shape.rate(1e-9) == pytest.approx(0.0, abs=1e-12)
        assert shape.rate(1 - 1e-9) == pytest.approx(0.0, abs=1e-12)
    trap = plans.Trapezoid(0.2)
    assert trap.rate(0.5) == pytest.approx(1 / 0.8)  # cruise
    assert trap.rate(0.1) == pytest.approx(0.5 / 0.8)  # half way up the ramp


def test_quintic_formula_and_depth_limits():
    q = plans.Quintic()
    for tau in TAUS:
        assert q.sigma(tau) == pytest.approx(10 * tau**3 - 15 * tau**4 + 6 * tau**5, rel=1e-13)
    # k → 0: the depth shape becomes the quintic
    d0, d_small = plans.DepthAware(0.0), plans.DepthAware(1e-7)
    for tau in TAUS:
        assert d0.sigma(tau) == q.sigma(tau)
        assert d_small.sigma(tau) == pytest.approx(q.sigma(tau), abs=1e-6)


def test_depth_shape_speed_follows_the_depth():
    """With k = ln(Z_init/Z*), Z(σ) = Z_init + (Z* − Z_init)σ and dσ/dq ∝ Z(σ)/Z_init: the pixel lag stays even."""
    z0, z1 = 0.449, 0.09
    d = plans.DepthAware.for_depths(z0, z1)
    assert d.k == pytest.approx(math.log(z0 / z1))
    q = plans.Quintic()
    ratios = []
    for tau in TAUS:
        dsig_dq = d.rate(tau) / q.rate(tau)
        z = z0 + (z1 - z0) * d.sigma(tau)
        ratios.append(dsig_dq / z)
    # Z linear in σ makes Z = Z0·e^{−kq}, and dσ/dq = k·e^{−kq}/(1 − e^{−k}) is proportional to it
    assert np.ptp(ratios) / np.mean(ratios) < 1e-9
    with pytest.raises(ValueError):
        plans.DepthAware.for_depths(0.0, 0.09)


def test_trapezoid_rejects_bad_fractions():
    for a in (0.0, 0.6, -0.1):
        with pytest.raises(ValueError):
            plans.Trapezoid(a)


@pytest.mark.parametrize("shape", SHAPES[1:6], ids=IDS[1:6])
def test_shaped_trajectory_velocity_matches_finite_differences(shape):
    rng = np.random.default_rng(3)
    s0, s1 = rng.normal(size=6), rng.normal(size=6)
    traj = plans.trajectory(s0, s1, 7.0, shape)
    assert isinstance(traj, plans.ShapedFeatureTrajectory)
    np.testing.assert_array_equal(traj.at(0.0)[0], s0)
    np.testing.assert_array_equal(traj.at(7.0)[0], s1)
    np.testing.assert_array_equal(traj.at(9.0)[1], np.zeros(6))
    h = 1e-6
    for t in (0.3, 2.0, 3.5, 6.6):
        fd = (traj.at(t + h)[0] - traj.at(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(traj.at(t)[1], fd, rtol=1e-6, atol=1e-8)
        # every point lies on the straight segment between s0 and s1
        p = traj.at(t)[0]
        frac = (p - s0) / (s1 - s0)
        assert np.ptp(frac) < 1e-12


def test_linear_shape_is_the_papers_arithmetic_bit_for_bit():
    rng = np.random.default_rng(0)
    s0, s1 = rng.normal(size=6), rng.normal(size=6)
    traj = plans.trajectory(s0, s1, 9.0, plans.Linear())
    assert isinstance(traj, plans.LinearFeatureTrajectory)
    c = (s1 - s0) / 9.0
    for t in (0.05, 1.0, 4.45):
        np.testing.assert_array_equal(traj.at(t)[0], s0 + t * c)
        np.testing.assert_array_equal(traj.at(t)[1], c)


def test_the_profile_accepts_exactly_the_shipped_shapes():
    from typing import get_args

    from cdprctl.settings.profiles import SmoothSettings

    assert set(get_args(SmoothSettings.model_fields["shape"].annotation)) == set(plans.SHAPES)
