"""The dynamic plant (MuJoCo) against the elastic plant's statics and against analytic pendulums."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from cdprctl.geometry import kinematics, se3, statics  # noqa: E402
from cdprctl.geometry.statics import pretension  # noqa: E402
from cdprctl.settings import config  # noqa: E402
from cdprctl_adapters.sim import dynamic  # noqa: E402


@pytest.fixture(scope="module")
def robot():
    return config.build().robot


@pytest.fixture(scope="module")
def body(robot):
    return dynamic.BodyModel(robot, "sim")


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    position = rng.uniform([-0.25, -0.25, 0.2], [0.25, 0.25, 0.6])
    angles = rng.uniform(-10, 10, 3)
    return se3.pose_to_matrix([*position, *angles])


def _free_lengths_with_slack(cables, bTp, body, rng, n_slack: int) -> np.ndarray:
    """Free lengths that hold the platform near ``bTp`` with ``n_slack`` cables paid out 2–5 cm too long."""
    taus = pretension(cables, bTp, body.mass, body.com, 0.5)
    assert taus is not None
    free = cables.lengths(bTp) / (1.0 + taus / body.ea)
    slack = rng.choice(len(free), size=n_slack, replace=False)
    free[slack] += rng.uniform(0.02, 0.05, n_slack)
    return free


def _settle(sim: dynamic.MujocoPlatform, seconds: float) -> None:
    L = sim.free_lengths.copy()
    sim.advance(L, np.zeros_like(L), seconds)


@pytest.mark.parametrize("poses", [pytest.param(20, marks=pytest.mark.slow), 4])
def test_heavily_damped_platform_settles_to_the_elastic_equilibrium(body, poses):
    """Random poses, random slack sets (0–2 cables long): MuJoCo settles where the statics solver says."""
    cables = kinematics.CableGeometry(body.exit_points, body.anchor_points)
    rng = np.random.default_rng(7)
    checked = 0
    for k in range(poses):
        bTp = _random_pose(rng)
        free = _free_lengths_with_slack(cables, bTp, body, rng, n_slack=k % 3)
        try:
            eq = statics.solve(cables, free, body.ea, body.mass, body.com, bTp)
        except statics.EquilibriumError:
            continue  # these cables cannot hold it: nothing to compare
        # start 5 mm and 1° away from the equilibrium, damp the body, wait
        start = eq.bTp.dot(se3.exp_map(np.array([0.005, -0.003, 0.002, 0.01, -0.01, 0.015]), 1.0))
        sim = dynamic.MujocoPlatform(body, free, start, extra_damping=20.0)
        _settle(sim, 8.0)
        got = sim.pose()
        d = se3.inverse(eq.bTp).dot(got)
        assert np.linalg.norm(d[:3, 3]) < 1e-4, k  # 0.1 mm
        assert math.degrees(np.linalg.norm(se3.theta_u(d[:3, :3]))) < 0.01, k
        taus = sim.tensions()
        big = eq.tensions > 0.1
        np.testing.assert_allclose(taus[big], eq.tensions[big], rtol=0.01)
        assert np.all(taus[~big] < 0.01 + 0.01 * eq.tensions.max())
        checked += 1
    assert checked >= 0.75 * poses


def test_small_oscillations_match_the_stiffness_and_mass_matrices(body):
    """MuJoCo's linearised dynamics (finite differences of its accelerations) vs eig(K, M) of the elastic model."""
    cables = kinematics.CableGeometry(body.exit_points, body.anchor_points)
    bTp0 = se3.pose_to_matrix([0.107, -0.026, 0.35, 0, 0, 0])
    taus = pretension(cables, bTp0, body.mass, body.com, 1.0)  # every cable taut
    assert taus is not None
    free = cables.lengths(bTp0) / (1.0 + taus / body.ea)
    eq = statics.solve(cables, free, body.ea, body.mass, body.com, bTp0)
    assert eq.taut.all()
    expected = dynamic.small_oscillation_frequencies(cables, eq.bTp, free, body.ea, body.mass, body.com, body.inertia)
    sim = dynamic.MujocoPlatform(body, free, eq.bTp)
    J = sim.acceleration_jacobian()
    got = np.sort(np.sqrt(np.maximum(np.linalg.eigvals(-J).real, 0.0))) / (2 * math.pi)
    np.testing.assert_allclose(got, expected, rtol=0.02)
    assert expected[-1] > 20.0  # the taut cables' modes: tens of Hz


def test_parallel_four_cable_pendulum_swings_with_the_analytic_period(robot):
    """Four parallel vertical cables of length ℓ: the platform translates on a circle, T = 2π√(ℓ_eff/g).

    Taut cables stretch by mg/(4k) under the weight; ℓ is the stretched length.
    """
    half = 0.05
    corners = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
    ell = 0.6
    exits = np.column_stack([corners, np.full(4, 1.0)])
    anchors = np.column_stack([corners, np.zeros(4)])
    bTp = np.eye(4)
    bTp[2, 3] = 1.0 - ell
    cables = kinematics.CableGeometry(exits, anchors)
    ea = 7e4
    mass = float(robot.platform.mass_kg)
    body = dynamic.BodyModel.__new__(dynamic.BodyModel)
    body.exit_points, body.anchor_points = exits, anchors
    body.ea, body.axial_damping, body.mass = ea, 0.0, mass
    body.com, body.inertia = np.zeros(3), np.array(robot.platform.inertia_kg_m2, dtype=float)
    tau = mass * statics.GRAVITY / 4
    free = np.full(4, ell / (1.0 + tau / ea))
    eq = statics.solve(cables, free, ea, mass, np.zeros(3), bTp)
    stretched = float(eq.lengths.mean())
    # a small swing: 5 mm sideways, then count the zero crossings of x over 10 s
    start = eq.bTp.copy()
    start[0, 3] += 0.005
    sim = dynamic.MujocoPlatform(body, free, start, rate_hz=2000.0)
    xs, ts, t, h = [], [], 0.0, 0.005
    for _ in range(2000):
        sim.advance(free, np.zeros(4), h)
        t += h
        xs.append(sim.pose()[0, 3] - eq.bTp[0, 3])
        ts.append(t)
    xs_a, ts_a = np.array(xs), np.array(ts)
    up = np.where((xs_a[:-1] < 0) & (xs_a[1:] >= 0))[0]
    crossings = ts_a[up] - xs_a[up] * (ts_a[up + 1] - ts_a[up]) / (xs_a[up + 1] - xs_a[up])
    period = float(np.mean(np.diff(crossings)))
    analytic = 2 * math.pi * math.sqrt(stretched / statics.GRAVITY)
    assert period == pytest.approx(analytic, rel=0.01)


def test_the_acrobot_platform_on_fewer_than_six_cables_swings_at_the_statics_frequencies(body):
    """Four ACROBOT cables far too long: the platform hangs on fewer than six and its soft (pendulum) modes,
    from gravity's share of the stiffness, are MuJoCo's."""
    cables = kinematics.CableGeometry(body.exit_points, body.anchor_points)
    bTp0 = se3.pose_to_matrix([0.0, 0.0, 0.4, 0, 0, 0])
    taus = pretension(cables, bTp0, body.mass, body.com, 0.5)
    assert taus is not None
    free = cables.lengths(bTp0) / (1.0 + taus / body.ea)
    free[[1, 3, 5, 7]] += 0.3  # far too long: they stay slack whatever the platform does
    eq = statics.solve(cables, free, body.ea, body.mass, body.com, bTp0)
    assert 3 <= int(eq.taut.sum()) < 6
    expected = dynamic.small_oscillation_frequencies(cables, eq.bTp, free, body.ea, body.mass, body.com, body.inertia)
    sim = dynamic.MujocoPlatform(body, free, eq.bTp)
    J = sim.acceleration_jacobian()
    got = np.sort(np.sqrt(np.maximum(np.linalg.eigvals(-J).real, 0.0))) / (2 * math.pi)
    np.testing.assert_allclose(got, expected, rtol=0.02)
    assert expected[0] < 2.0  # a pendulum mode: around 0.5–1 Hz, not a cable mode


def test_mass_matrix_is_the_kinetic_energy_of_a_body_twist():
    """½ ξᵀ M ξ against the kinetic energy of sampled points of a box moving with that twist."""
    rng = np.random.default_rng(3)
    mass, c = 2.0, np.array([0.01, -0.02, 0.015])
    a, b, h = 0.1, 0.08, 0.06
    inertia = mass / 12 * np.array([b * b + h * h, a * a + h * h, a * a + b * b])
    pts = rng.uniform(-0.5, 0.5, (200_000, 3)) * [a, b, h] + c
    xi = rng.normal(size=6)
    vel = xi[:3] + np.cross(xi[3:], pts)
    energy = 0.5 * mass * float(np.mean(np.sum(vel * vel, axis=1)))
    M = dynamic.mass_matrix(mass, c, inertia)
    assert 0.5 * xi @ M @ xi == pytest.approx(energy, rel=0.01)


def test_a_blow_up_is_a_safety_stop_naming_the_plant_and_the_step(body):
    from cdprctl.errors import SafetyStop

    cables = kinematics.CableGeometry(body.exit_points, body.anchor_points)
    bTp = se3.pose_to_matrix([0.0, 0.0, 0.4, 0, 0, 0])
    free = cables.lengths(bTp) * 0.999
    stiff = dynamic.BodyModel.__new__(dynamic.BodyModel)
    stiff.__dict__.update(body.__dict__)
    stiff.ea = 1e9  # ω·Δt far above 2: explicit springs diverge
    sim = dynamic.MujocoPlatform(stiff, free, bTp)
    with pytest.raises(SafetyStop, match=r"dynamic plant: .* step \d+"):
        sim.advance(free, np.zeros(8), 1.0)


def test_a_push_changes_the_momenta_by_its_impulses_as_mujoco_reckons_them(body):
    """The push's velocity jump, checked on MuJoCo's own subtree momenta (linear, and angular about the centre of
    mass, both in the base frame) of a tilted, moving platform whose centre of mass is off its origin."""
    import mujoco

    from cdprctl_adapters.sim.config import Push

    off = dynamic.BodyModel.__new__(dynamic.BodyModel)
    off.__dict__.update(body.__dict__)  # a centre of mass off the origin (the lever arm) and unequal inertias
    off.com = np.array([0.01, -0.02, 0.03])
    off.inertia = np.array([0.004, 0.006, 0.009])
    body = off
    cables = kinematics.CableGeometry(body.exit_points, body.anchor_points)
    bTp = se3.pose_to_matrix([0.05, -0.03, 0.4, 12.0, -8.0, 20.0])
    free = cables.lengths(bTp) * 0.999
    sim = dynamic.MujocoPlatform(body, free, bTp)
    sim.advance(free, np.zeros(8), 0.03)  # it moves: momenta before the push are not zero

    def momenta() -> tuple[np.ndarray, np.ndarray]:
        mujoco.mj_forward(sim.model, sim.data)
        mujoco.mj_subtreeVel(sim.model, sim.data)
        return sim.data.subtree_linvel[1] * sim.model.body_subtreemass[1], sim.data.subtree_angmom[1].copy()

    p0, h0 = momenta()
    assert np.linalg.norm(p0) > 1e-4 and np.linalg.norm(h0) > 1e-7
    assert sim.model.body_subtreemass[1] == pytest.approx(body.mass, rel=1e-12)
    push = Push(at_s=0.0, impulse_n_s=[0.3, -0.2, 0.1], angular_impulse_n_m_s=[0.01, -0.02, 0.015])
    dynamic._struck(sim, push)
    p1, h1 = momenta()
    np.testing.assert_allclose(p1 - p0, push.impulse_n_s, atol=1e-10)
    np.testing.assert_allclose(h1 - h0, push.angular_impulse_n_m_s, atol=1e-10)
