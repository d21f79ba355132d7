"""Tests of cdprctl.geometry.statics against independent truths.

The truths: the net wrench summed cable by cable in the base frame, the potential energy minimised by
``scipy.optimize.minimize`` over (translation, rotation vector), finite differences of the potential
and of the wrench, a tension set from an LP that balances gravity, and the rigid pose as EA → ∞.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import linprog, minimize
from scipy.spatial.transform import Rotation
from truth import hat

from cdprctl.geometry import pulleys, statics
from cdprctl.geometry.kinematics import CableGeometry
from cdprctl.settings.profiles import load_robot

G = 9.81
MASS = 1.5


@pytest.fixture(scope="module")
def cables() -> CableGeometry:
    robot = load_robot("acrobot")
    return CableGeometry(np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m))


def _pose(t: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """4×4 pose from a translation and a rotation vector (Rodrigues, written out here)."""
    theta = float(np.sqrt(rotvec @ rotvec))
    K = np.array([[0.0, -rotvec[2], rotvec[1]], [rotvec[2], 0.0, -rotvec[0]], [-rotvec[1], rotvec[0], 0.0]])
    a, b = (np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta**2) if theta > 1e-8 else (1.0, 0.5)
    T = np.eye(4)
    T[:3, :3] += a * K + b * (K @ K)
    T[:3, 3] = t
    return T


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    """A pose in the middle of ACROBOT's static workspace, tilted up to 15°."""
    axis = rng.normal(size=3)
    axis *= np.radians(rng.uniform(0.0, 15.0)) / np.linalg.norm(axis)
    return _pose(np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.25, 0.6)]), axis)


def _lengths(cables: CableGeometry, T: np.ndarray) -> np.ndarray:
    """Exit→anchor distances from the anchors' base-frame positions (not through CableGeometry)."""
    p = cables.b @ T[:3, :3].T + T[:3, 3]
    return np.linalg.norm(p - cables.a, axis=1)


def _potential(cables, T, L, ea, com) -> float:
    stretch = np.maximum(_lengths(cables, T) - L, 0.0)
    return float(np.sum(0.5 * (ea / L) * stretch**2) + MASS * G * (T[:3, :3] @ com + T[:3, 3])[2])


def _net_wrench_base(cables, T, tensions, com) -> tuple[np.ndarray, np.ndarray]:
    """Net force and moment about the platform origin, base frame, summed cable by cable."""
    p = cables.b @ T[:3, :3].T + T[:3, 3]
    origin = T[:3, 3]
    force, moment = np.zeros(3), np.zeros(3)
    for a_i, p_i, t_i in zip(cables.a, p, tensions):
        f = t_i * (a_i - p_i) / np.linalg.norm(a_i - p_i)  # a cable pulls its anchor toward its exit
        force += f
        moment += np.cross(p_i - origin, f)
    weight = np.array([0.0, 0.0, -MASS * G])
    force += weight
    moment += np.cross(T[:3, :3] @ com, weight)
    return force, moment


def _relative_residual(cables, eq, com) -> float:
    force, moment = _net_wrench_base(cables, eq.bTp, eq.tensions, com)
    scale = max(np.linalg.norm(cables.b, axis=1).max(), np.linalg.norm(com))
    return float(np.hypot(np.linalg.norm(force), np.linalg.norm(moment) / scale) / (MASS * G))


def _scipy_minimum(cables, L, ea, com, T0) -> np.ndarray:
    """The potential's minimum near ``T0`` by BFGS over x = (translation, rotation vector · 0.1 m)."""
    t0, r0 = T0[:3, 3], Rotation.from_matrix(T0[:3, :3]).as_rotvec()
    scale = 0.1  # rotation in units of 0.1 rad ≈ the platform's size: a better-conditioned problem

    def energy(x: np.ndarray) -> float:
        return _potential(cables, _pose(t0 + x[:3], r0 + x[3:] * scale), L, ea, com)

    res = minimize(energy, np.zeros(6), method="BFGS", jac="3-point", options={"gtol": 1e-12, "maxiter": 2000})
    return _pose(t0 + res.x[:3], r0 + res.x[3:] * scale)


def _pose_error(T1: np.ndarray, T2: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two poses."""
    dR = T1[:3, :3].T @ T2[:3, :3]
    return float(np.linalg.norm(T1[:3, 3] - T2[:3, 3])), float(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec()))


def _feasible_tensions(cables: CableGeometry, T: np.ndarray, com: np.ndarray, t_min: float = 1.0) -> np.ndarray:
    """Tensions ≥ t_min that balance gravity at T, from an LP (least total tension)."""
    p = cables.b @ T[:3, :3].T + T[:3, 3]
    u = (cables.a - p) / np.linalg.norm(cables.a - p, axis=1)[:, None]
    r = p - T[:3, 3]
    W = np.vstack([u.T, np.cross(r, u).T])  # base-frame wrench matrix about the platform origin
    weight = np.array([0.0, 0.0, -MASS * G])
    w_g = np.concatenate([weight, np.cross(T[:3, :3] @ com, weight)])
    res = linprog(np.ones(len(u)), A_eq=W, b_eq=-w_g, bounds=[(t_min, None)] * len(u), method="highs")
    assert res.status == 0, res.message
    return res.x


def _free_lengths_for(cables, T, tensions, ea) -> np.ndarray:
    """Free lengths with ``τ = (EA/L)(l − L)`` at T: ``L = l / (1 + τ/EA)``."""
    return _lengths(cables, T) / (1.0 + tensions / ea)


@pytest.mark.parametrize("com", [np.zeros(3), np.array([0.01, -0.005, -0.02])])
def test_consistent_free_lengths_give_back_the_pose_and_tensions(cables, com):
    rng = np.random.default_rng(1)
    ea = 1.0e5
    for _ in range(3):
        T = _random_pose(rng)
        tau = _feasible_tensions(cables, T, com)
        L = _free_lengths_for(cables, T, tau, ea)
        start = T @ expm(hat(np.concatenate([rng.normal(0, 0.003, 3), rng.normal(0, 0.02, 3)])))
        eq = statics.solve(cables, L, ea, MASS, com, start)
        assert eq.residual <= 1e-9
        assert _relative_residual(cables, eq, com) <= 1e-9
        dt, dr = _pose_error(eq.bTp, T)
        assert dt < 1e-9 and dr < 1e-8
        np.testing.assert_allclose(eq.tensions, tau, atol=1e-5)
        assert eq.taut.all()
        np.testing.assert_allclose(eq.lengths, _lengths(cables, eq.bTp), rtol=1e-12)


def test_same_minimum_as_scipy_including_slack_cables(cables):
    """Random poses and free lengths, some cables paid out long: the minimum scipy finds."""
    rng = np.random.default_rng(7)
    com = np.array([0.005, 0.0, -0.01])
    ea = 2000.0  # a soft cable keeps the scipy problem well conditioned
    taut_counts = []
    for n_long in (0, 1, 3):
        T0 = _random_pose(rng)
        if n_long == 0:  # free lengths for tensions ≥ 1 N at T0: all taut there
            L = _free_lengths_for(cables, T0, _feasible_tensions(cables, T0, com), ea)
        else:  # the others random, and cables 0.3 m long that stay slack
            L = _lengths(cables, T0) * (1.0 - rng.uniform(0.001, 0.004, 8))
            L[rng.choice(8, size=n_long, replace=False)] += 0.3
        start = T0 @ expm(hat(np.r_[rng.normal(0, 0.003, 3), rng.normal(0, 0.02, 3)]))
        eq = statics.solve(cables, L, ea, MASS, com, start, max_travel=1.0)
        assert _relative_residual(cables, eq, com) <= 1e-9
        ref = _scipy_minimum(cables, L, ea, com, eq.bTp @ expm(hat(np.r_[0.002, -0.002, 0.001, 0.01, 0.0, -0.01])))
        dt, dr = _pose_error(eq.bTp, ref)
        assert dt < 1e-6 and dr < 1e-6, (n_long, dt, dr)
        assert _potential(cables, eq.bTp, L, ea, com) <= _potential(cables, ref, L, ea, com) + 1e-9
        taut_counts.append(int(eq.taut.sum()))
    # the cases cover all taut, some slack and fewer than six taut
    assert taut_counts[0] == 8 and 6 <= taut_counts[1] <= 7 and taut_counts[2] <= 5, taut_counts


def test_one_taut_cable_hangs_the_platform_below_it(cables):
    """With one cable holding it, the cable is vertical and its line goes through the centre of mass."""
    T0 = _pose(np.array([-0.4, 0.4, 0.5]), np.array([0.1, 0.05, 0.0]))  # about below exit 3
    L = _lengths(cables, T0) + 0.3
    L[2] -= 0.3 + 0.002
    com = np.zeros(3)
    eq = statics.solve(cables, L, 1e4, MASS, com, T0)
    assert eq.taut.tolist() == [i == 2 for i in range(8)]
    assert _relative_residual(cables, eq, com) <= 1e-9
    anchor = eq.bTp[:3, :3] @ cables.b[2] + eq.bTp[:3, 3]
    direction = (cables.a[2] - anchor) / np.linalg.norm(cables.a[2] - anchor)
    np.testing.assert_allclose(direction, [0.0, 0.0, 1.0], atol=1e-9)
    to_com = eq.bTp[:3, 3] - anchor  # the centre of mass is the platform origin here
    np.testing.assert_allclose(np.cross(direction, to_com), 0.0, atol=1e-9)
    assert eq.tensions[2] == pytest.approx(MASS * G, rel=1e-9)


def test_platform_drops_onto_its_cables_when_all_are_slack(cables):
    """All cables 2 mm long at the start: it falls until they take its weight, then hangs."""
    rng = np.random.default_rng(3)
    T = _random_pose(rng)
    com = np.zeros(3)
    ea = 1e5
    L = _free_lengths_for(cables, T, _feasible_tensions(cables, T, com), ea)
    eq = statics.solve(cables, L + 0.002, ea, MASS, com, T)
    assert _relative_residual(cables, eq, com) <= 1e-9
    assert eq.bTp[2, 3] < T[2, 3] - 0.001
    ref = _scipy_minimum(cables, L + 0.002, ea, com, eq.bTp @ expm(hat(np.r_[0.001, 0.0, 0.001, 0.0, 0.01, 0.0])))
    dt, dr = _pose_error(eq.bTp, ref)
    assert dt < 1e-6 and dr < 1e-6


def test_wrench_is_minus_the_gradient_of_the_potential(cables):
    rng = np.random.default_rng(5)
    com = np.array([0.01, 0.02, -0.015])
    for _ in range(3):
        T = _random_pose(rng)
        L = _lengths(cables, T) * (1.0 - rng.uniform(-0.002, 0.003, 8))  # some slack, some taut
        ea = rng.uniform(1e4, 1e5, 8)
        h = 1e-6
        grad = np.empty(6)
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            up = _potential(cables, T @ expm(hat(e)), L, ea, com)
            down = _potential(cables, T @ expm(hat(-e)), L, ea, com)
            grad[j] = (up - down) / (2 * h)
        w = statics.wrench(cables, T, L, ea, MASS, com)
        np.testing.assert_allclose(w, -grad, rtol=1e-6, atol=1e-6 * np.abs(grad).max())
        # and it is the net wrench summed cable by cable, expressed in the platform frame
        force, moment = _net_wrench_base(cables, T, statics.tensions(cables, T, L, ea), com)
        np.testing.assert_allclose(w, np.concatenate([T[:3, :3].T @ force, T[:3, :3].T @ moment]), atol=1e-9)
        assert statics.potential(cables, T, L, ea, MASS, com) == pytest.approx(_potential(cables, T, L, ea, com))


@pytest.mark.parametrize("at_equilibrium", [False, True])
def test_stiffness_is_the_derivative_of_the_wrench(cables, at_equilibrium):
    rng = np.random.default_rng(11)
    com = np.array([-0.01, 0.005, -0.02])
    ea = 5e4
    for _ in range(3):
        T = _random_pose(rng)
        L = _lengths(cables, T) * (1.0 - rng.uniform(-0.001, 0.002, 8))
        if at_equilibrium:
            T = statics.solve(cables, L, ea, MASS, com, T).bTp
        K = statics.stiffness(cables, T, L, ea, MASS, com)
        h = 1e-7
        fd = np.empty((6, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            up = statics.wrench(cables, T @ expm(hat(e)), L, ea, MASS, com)
            down = statics.wrench(cables, T @ expm(hat(-e)), L, ea, MASS, com)
            fd[:, j] = (up - down) / (2 * h)
        np.testing.assert_allclose(K, fd, atol=1e-6 * np.abs(fd).max())
        if at_equilibrium:  # minus the Hessian of the potential: symmetric, negative definite at a minimum
            np.testing.assert_allclose(K, K.T, atol=1e-9 * np.abs(K).max())
            assert np.linalg.eigvalsh(0.5 * (K + K.T)).max() < 0.0


def test_rigid_limit(cables):
    """Free lengths equal to the rigid lengths at x*: the equilibrium tends to x* as EA → ∞, like 1/EA."""
    T = _pose(np.array([0.107, -0.026, 0.35]), np.radians([15.0, -15.0, 0.0]))
    com = np.zeros(3)
    L = _lengths(cables, T)
    errors = []
    for ea in (1e3, 1e4, 1e5, 1e6):
        eq = statics.solve(cables, L, ea, MASS, com, T)
        assert _relative_residual(cables, eq, com) <= 1e-9
        errors.append(sum(_pose_error(eq.bTp, T)))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 8.0) & (ratios < 12.0)), errors  # ∝ 1/EA
    assert errors[-1] < 1e-5
    # stiffer than any cable: the tolerance falls back to the rounding of the tensions, still converged
    eq = statics.solve(cables, L, 1e9, MASS, com, T)
    assert eq.residual <= 2e-16 * 8 * (1e9 / L.min()) * L.max() / (MASS * G)
    assert sum(_pose_error(eq.bTp, T)) < 1e-8


def test_scalar_and_per_cable_stiffness_agree(cables):
    T = _pose(np.array([0.0, 0.1, 0.4]), np.zeros(3))
    L = _lengths(cables, T) - 1e-4
    a = statics.solve(cables, L, 3e4, MASS, np.zeros(3), T)
    b = statics.solve(cables, L, np.full(8, 3e4), MASS, np.zeros(3), T)
    np.testing.assert_array_equal(a.bTp, b.bTp)


def test_warm_start_converges_in_few_steps(cables):
    """The plant's use: the free lengths follow a motion, the solve starts from the pose extrapolated
    from the last two equilibria; and free lengths jumping at random by up to 1 mm per cable (100 N)
    still converge."""
    rng = np.random.default_rng(2)
    T = _random_pose(rng)
    com = np.zeros(3)
    ea = 1e5
    tau = _feasible_tensions(cables, T, com)
    eq = statics.solve(cables, _free_lengths_for(cables, T, tau, ea), ea, MASS, com, T)
    twist = np.array([0.05, -0.08, 0.03, 0.1, -0.05, 0.08])  # m/s, rad/s
    for noise, most in ((0.0, 1), (1e-5, 2)):
        previous, iterations = eq.bTp, []
        for _ in range(10):
            T = T @ expm(hat(twist * 0.05))
            L = _free_lengths_for(cables, T, tau, ea) + rng.uniform(-noise, noise, 8)
            start = statics.extrapolated_start(previous, eq.bTp)
            previous = eq.bTp
            eq = statics.solve(cables, L, ea, MASS, com, start)
            assert _relative_residual(cables, eq, com) <= 1e-9
            iterations.append(eq.iterations)
        assert max(iterations[1:]) <= most, (noise, iterations)
    for _ in range(20):
        L = L + rng.uniform(-1e-3, 1e-3, 8)
        eq = statics.solve(cables, L, ea, MASS, com, eq.bTp)
        assert _relative_residual(cables, eq, com) <= 1e-9
        assert eq.iterations <= 10


@pytest.mark.parametrize("radius", [0.0, 0.03])
def test_a_kept_solver_solves_as_solve_does_to_the_bit(cables, radius):
    """statics.Solver (the plant's: one problem object kept from step to step) against a fresh solve() per
    call, along a motion whose free lengths slacken and retighten cables (chord steps, taut-set changes)."""
    rng = np.random.default_rng(4)
    T = _random_pose(rng)
    com = np.array([0.01, -0.005, -0.02])
    ea = 7e4
    L = _free_lengths_for(cables, T, _feasible_tensions(cables, T, com), ea)
    solver = statics.Solver(cables, ea, MASS, com, pulley_radius=radius)
    start = T
    for k in range(30):
        L = L + rng.uniform(-2e-3 if k % 7 == 3 else -2e-4, 2e-4, 8)
        kept = solver.solve(L, start)
        fresh = statics.solve(cables, L, ea, MASS, com, start, pulley_radius=radius)
        for field in ("bTp", "tensions", "lengths", "taut", "jacobian", "displacement"):
            np.testing.assert_array_equal(getattr(kept, field), getattr(fresh, field), err_msg=field)
        assert (kept.iterations, kept.residual) == (fresh.iterations, fresh.residual)
        start = kept.bTp
    with pytest.raises(ValueError, match="free lengths must be positive"):
        solver.solve(-L, start)


def test_cables_that_cannot_hold_the_platform_raise(cables):
    T = _pose(np.array([0.0, 0.0, 0.5]), np.zeros(3))
    L = _lengths(cables, T) + 0.5  # every cable half a metre too long: it would fall far out of reach
    with pytest.raises(statics.EquilibriumError, match="cannot hold the platform") as err:
        statics.solve(cables, L, 1e5, MASS, np.zeros(3), T)
    assert "\n" not in str(err.value)


def test_no_convergence_in_max_iter_raises(cables):
    T = _pose(np.array([0.0, 0.0, 0.5]), np.zeros(3))
    L = _lengths(cables, T) - 0.01
    with pytest.raises(statics.EquilibriumError, match="did not converge in 1 Newton steps"):
        statics.solve(cables, L, 1e5, MASS, np.zeros(3), T, max_iter=1)


def test_pose_helper_is_scipy_rotation():
    rv = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(_pose(np.zeros(3), rv)[:3, :3], Rotation.from_rotvec(rv).as_matrix(), atol=1e-15)


# -- over swivelling pulleys (cdprctl.geometry.pulleys, tested against a brute-force wrap in test_pulleys.py)

PULLEY = 0.03


def _pulley_lengths(cables, T):
    return pulleys.pulley_lengths(cables.a, PULLEY, cables.b @ T[:3, :3].T + T[:3, 3])[0]


def _pulley_potential(cables, T, L, ea, com) -> float:
    stretch = np.maximum(_pulley_lengths(cables, T) - L, 0.0)
    return float(np.sum(0.5 * (ea / L) * stretch**2) + MASS * G * (T[:3, :3] @ com + T[:3, 3])[2])


def _pulley_residual(cables, eq, com) -> float:
    """Net wrench cable by cable, each pulling its anchor toward its tangent point on the pulley."""
    T = eq.bTp
    p = cables.b @ T[:3, :3].T + T[:3, 3]
    _, tangent, _ = pulleys.pulley_lengths(cables.a, PULLEY, p)
    f = eq.tensions[:, None] * (tangent - p) / np.linalg.norm(tangent - p, axis=1)[:, None]
    weight = np.array([0.0, 0.0, -MASS * G])
    force = f.sum(axis=0) + weight
    moment = np.cross(p - T[:3, 3], f).sum(axis=0) + np.cross(T[:3, :3] @ com, weight)
    scale = max(np.linalg.norm(cables.b, axis=1).max(), np.linalg.norm(com))
    return float(np.hypot(np.linalg.norm(force), np.linalg.norm(moment) / scale) / (MASS * G))


def test_pulleys_wrench_and_stiffness_by_finite_differences(cables):
    rng = np.random.default_rng(13)
    com = np.array([0.01, -0.01, -0.02])
    opts = {"pulley_radius": PULLEY}
    for _ in range(2):
        T = _random_pose(rng)
        L = _pulley_lengths(cables, T) * (1.0 - rng.uniform(-0.002, 0.003, 8))
        ea = 3e4
        w = statics.wrench(cables, T, L, ea, MASS, com, **opts)
        K = statics.stiffness(cables, T, L, ea, MASS, com, **opts)
        grad, fd = np.empty(6), np.empty((6, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = 1e-6
            up, down = T @ expm(hat(e)), T @ expm(hat(-e))
            grad[j] = (_pulley_potential(cables, up, L, ea, com) - _pulley_potential(cables, down, L, ea, com)) / 2e-6
            fd[:, j] = (
                statics.wrench(cables, up, L, ea, MASS, com, **opts)
                - statics.wrench(cables, down, L, ea, MASS, com, **opts)
            ) / 2e-6
        np.testing.assert_allclose(w, -grad, atol=1e-6 * np.abs(grad).max())
        np.testing.assert_allclose(K, fd, atol=1e-6 * np.abs(fd).max())
        assert statics.potential(cables, T, L, ea, MASS, com, **opts) == pytest.approx(
            _pulley_potential(cables, T, L, ea, com)
        )
        np.testing.assert_allclose(
            statics.tensions(cables, T, L, ea, **opts), (ea / L) * np.maximum(_pulley_lengths(cables, T) - L, 0.0)
        )


def test_pulleys_same_minimum_as_scipy(cables):
    rng = np.random.default_rng(17)
    com = np.zeros(3)
    ea = 2000.0
    taut = []
    for n_long in (0, 4):
        T0 = _random_pose(rng)
        L = _pulley_lengths(cables, T0) * (1.0 - rng.uniform(0.0, 0.004, 8))
        L[rng.choice(8, size=n_long, replace=False)] += 0.03
        eq = statics.solve(cables, L, ea, MASS, com, T0, pulley_radius=PULLEY)
        assert _pulley_residual(cables, eq, com) <= 1e-9
        t0, r0 = eq.bTp[:3, 3], Rotation.from_matrix(eq.bTp[:3, :3]).as_rotvec()

        def energy(x, t0=t0, r0=r0, L=L):
            return _pulley_potential(cables, _pose(t0 + x[:3], r0 + 0.1 * x[3:]), L, ea, com)

        x0 = np.r_[0.002, -0.002, 0.001, 0.1, 0.0, -0.1]
        res = minimize(energy, x0, method="BFGS", jac="3-point", options={"gtol": 1e-12, "maxiter": 2000})
        dt, dr = _pose_error(eq.bTp, _pose(t0 + res.x[:3], r0 + 0.1 * res.x[3:]))
        assert dt < 1e-6 and dr < 1e-6, (n_long, dt, dr)
        taut.append(int(eq.taut.sum()))
    assert taut[0] == 8 and min(taut) < 8, taut
    # the pulleys move the equilibrium: the same free lengths without them give another pose
    plain = statics.solve(cables, L, ea, MASS, com, T0)
    assert sum(_pose_error(plain.bTp, eq.bTp)) > 1e-3


def test_extrapolated_start_repeats_the_last_step_and_stays_rigid():
    D = expm(hat(np.r_[0.004, -0.002, 0.001, 0.01, 0.02, -0.015]))
    previous = _pose(np.array([0.1, 0.0, 0.4]), np.array([0.2, -0.1, 0.05]))
    current = previous @ D
    np.testing.assert_allclose(statics.extrapolated_start(previous, current), current @ D, atol=1e-14)
    for _ in range(300):  # the plant's use, step after step
        previous, current = current, statics.extrapolated_start(previous, current)
    R = current[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)


def test_pulleys_drop_onto_slack_cables_and_refuse_what_they_cannot_hold(cables):
    T = _pose(np.array([0.05, -0.05, 0.45]), np.array([0.05, 0.0, -0.05]))
    com = np.zeros(3)
    L = _pulley_lengths(cables, T) + 0.002  # every cable slack at the start
    eq = statics.solve(cables, L, 1e5, MASS, com, T, pulley_radius=PULLEY)
    assert _pulley_residual(cables, eq, com) <= 1e-9
    assert eq.bTp[2, 3] < T[2, 3] - 0.001 and eq.taut.sum() >= 1
    with pytest.raises(statics.EquilibriumError, match="cannot hold the platform"):
        statics.solve(cables, L + 0.5, 1e5, MASS, com, T, pulley_radius=PULLEY)


def test_bad_parameters_are_refused(cables):
    T = _pose(np.array([0.0, 0.0, 0.5]), np.zeros(3))
    L = _lengths(cables, T)
    with pytest.raises(ValueError, match="must be positive"):
        statics.solve(cables, L, -1.0, MASS, np.zeros(3), T)
    bad = L.copy()
    bad[3] = 0.0
    with pytest.raises(ValueError, match="must be positive"):
        statics.solve(cables, bad, 1e5, MASS, np.zeros(3), T)
    with pytest.raises(ValueError, match="mass must be positive"):
        statics.solve(cables, L, 1e5, 0.0, np.zeros(3), T)
    with pytest.raises(ValueError, match="pulley radius"):
        statics.solve(cables, L, 1e5, MASS, np.zeros(3), T, pulley_radius=-0.01)


def test_an_equilibriums_jacobian_over_pulleys_is_its_lengths_derivative(cables):
    """``Equilibrium.jacobian`` over pulleys (what the elastic plant hands on as the true ``A``) against finite
    differences of the wrapped lengths along body twists, and the lengths it holds against the wrap's."""
    rng = np.random.default_rng(23)
    T0 = _random_pose(rng)
    L = _pulley_lengths(cables, T0) * (1.0 - rng.uniform(0.0, 0.003, 8))
    eq = statics.solve(cables, L, 3e4, MASS, np.zeros(3), T0, pulley_radius=PULLEY)
    fd = np.empty((8, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1e-6
        fd[:, j] = (
            _pulley_lengths(cables, eq.bTp @ expm(hat(e))) - _pulley_lengths(cables, eq.bTp @ expm(hat(-e)))
        ) / 2e-6
    np.testing.assert_allclose(eq.jacobian, fd, atol=1e-7)
    np.testing.assert_allclose(eq.lengths, _pulley_lengths(cables, eq.bTp), atol=1e-12)
