"""The batched elastic plant (cdprctl.batch.elastic) against the per-run one and independent truths.

The truths: the per-run equilibrium solver (cdprctl.geometry.statics) and its energy, wrench and
stiffness on the same poses and free lengths; ``scipy.optimize.minimize`` of the potential energy; the
per-run tension guard on the same readings; the per-run plant stepped with the same commands; and
runs of the batched engine replayed one by one with the run loop (``cdprctl run``); with and without
exit pulleys where they apply.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.optimize import minimize

from cdprctl import workspace
from cdprctl.adapter import WinchState
from cdprctl.batch import ABORTS, STATUSES, check_supported, elastic, kernels, run_config, simulate
from cdprctl.cli.app import run_app
from cdprctl.errors import ProfileError, SafetyStop
from cdprctl.geometry import kinematics, se3, statics
from cdprctl.geometry.statics import pretension
from cdprctl.runner.experiment import run_experiment
from cdprctl.runner.safety import TensionGuard
from cdprctl.settings.config import build
from cdprctl.settings.profiles import shipped_dir
from cdprctl.workspace import convergence
from cdprctl_adapters.sim.config import SimConfig
from cdprctl_adapters.sim.plant import SimPlant

NO_NOISE = {"noise": {"center_px": 0.0, "translation_rel": 0.0, "rotation_deg": 0.0}}
PULLEY = 0.03  # m, exit pulleys' radius (ACROBOT's closest exit points are 0.074 m apart)


def _robot():
    r = build(controller="classic").robot
    cables = kinematics.CableGeometry(np.array(r.geometry.exit_points_m), np.array(r.geometry.anchor_points_m))
    return cables, float(r.cables.axial_stiffness_n), r.platform.mass_kg, np.array(r.platform.center_of_mass_m)


def _problems(n: int, seed: int, spread: float = 3e-3):
    """``n`` random problems near the paper's start: true poses, free lengths off their geometric lengths by up to
    ``spread`` (relative: cables slack by millimetres, others stretched) or, every third, the ones that hold the
    pose with every cable taut; warm starts a few mm / mrad away."""
    cables, ea, mass, com = _robot()
    rng = np.random.default_rng(seed)
    p0 = np.array(build(controller="classic").task.initial_platform_pose)
    poses = np.array(
        [se3.pose_to_matrix(list(p0 + np.r_[rng.uniform(-0.1, 0.1, 3), rng.uniform(-10, 10, 3)])) for _ in range(n)]
    )
    lengths = cables.jacobians_and_lengths(poses)[1]
    L = lengths * (1.0 + rng.uniform(-spread, spread, lengths.shape))
    for i in range(0, n, 3):  # every third: the free lengths that hold the pose on eight taut cables, nudged
        taus = pretension(cables, poses[i], mass, com, 2.0)
        if taus is not None:
            L[i] = lengths[i] / (1.0 + taus / ea) * (1.0 + rng.uniform(-1e-6, 1e-6, 8))
    start = poses @ kernels.exp_maps(rng.normal(0.0, 0.005, (n, 6)), 1.0)
    return cables, ea, mass, com, L, start


@pytest.mark.parametrize("radius", [0.0, PULLEY])
def test_states_match_the_per_run_energy_wrench_and_stiffness(radius):
    cables, ea, mass, com, L, start = _problems(20, 1)
    p = elastic._Problem(cables, L, ea, mass, com, radius)
    st = elastic._States(p, np.arange(len(L)), start)
    c = p.const
    H = st.second_order(c.hessian_terms, p.k * (st.stretch > 0.0))
    D = st.second_order(c.derivative_terms, p.k * (st.stretch > 0.0))
    assert ((st.stretch > 0.0).sum(axis=1) < 8).any()  # slack cables among them
    for i in range(len(L)):
        args = (cables, start[i], L[i], ea, mass, com)
        ref = statics._Model(cables, L[i], ea, mass, com, radius).evaluate(start[i])
        assert st.energy[i] == pytest.approx(statics.potential(*args, pulley_radius=radius), rel=1e-12)
        wrench = statics.wrench(*args, pulley_radius=radius)
        assert np.allclose(-st.gradient[i], wrench, rtol=0, atol=1e-12 * np.abs(st.gradient[i]).max())
        stiffness = statics.stiffness(*args, pulley_radius=radius)
        assert np.allclose(-D[i], stiffness, rtol=0, atol=1e-12 * np.abs(D[i]).max())
        assert np.allclose(H[i], ref.hessian(), rtol=0, atol=1e-12 * np.abs(H[i]).max())
        assert st.residual(c)[i] == pytest.approx(ref.residual(), rel=1e-12)


@pytest.mark.parametrize("radius", [0.0, PULLEY])
def test_batched_equilibria_match_the_per_run_solver_including_slack_sets(radius):
    cables, ea, mass, com, L, start = _problems(60, 2)
    eq = elastic.solve(cables, L, ea, mass, com, start, pulley_radius=radius)
    assert not eq.failed.any()
    assert eq.handed.sum() < len(L) // 4  # the batched Newton solves most; the rest are the per-run solver's
    taut = (eq.tensions > 0.0).sum(axis=1)
    assert (taut < 8).sum() > len(L) // 2 and (taut == 8).any()  # slack sets of several sizes
    for i in range(len(L)):
        ref = statics.solve(cables, L[i], ea, mass, com, start[i], pulley_radius=radius)
        assert np.allclose(eq.bTp[i], ref.bTp, rtol=0, atol=1e-9)
        assert np.allclose(eq.tensions[i], ref.tensions, rtol=0, atol=1e-9 * mass * statics.GRAVITY)
        assert np.array_equal(eq.tensions[i] > 0.0, ref.taut)
        assert np.allclose(eq.jacobian[i], ref.jacobian, rtol=0, atol=1e-9)
        # balanced: the per-run residual at the batched pose
        model = statics._Model(cables, L[i], ea, mass, com, radius)
        assert model.evaluate(eq.bTp[i]).residual() <= 1e-9


@pytest.mark.slow
def test_batched_equilibria_are_the_minima_of_the_potential_energy():
    cables, ea, mass, com, L, start = _problems(4, 3)
    eq = elastic.solve(cables, L, ea, mass, com, start)
    for i in range(len(L)):

        def energy(x, i=i):
            # pose = start·exp(ξ), rotations in units of 0.1 rad (the platform's size: better conditioned)
            T = start[i] @ se3.exp_map(np.r_[x[:3], 0.1 * x[3:]], 1.0)
            return statics.potential(cables, T, L[i], ea, mass, com)

        res = minimize(energy, np.zeros(6), method="BFGS", jac="3-point", options={"gtol": 1e-12, "maxiter": 2000})
        T = start[i] @ se3.exp_map(np.r_[res.x[:3], 0.1 * res.x[3:]], 1.0)
        dR = eq.bTp[i][:3, :3].T @ T[:3, :3]
        assert np.linalg.norm(eq.bTp[i][:3, 3] - T[:3, 3]) < 1e-6
        assert np.linalg.norm(se3.theta_u(dR)) < 1e-6
        assert statics.potential(cables, eq.bTp[i], L[i], ea, mass, com) <= res.fun + 1e-9


def test_a_run_the_solver_cannot_hold_fails_as_the_per_run_solver_does():
    cables, ea, mass, com, L, start = _problems(3, 4)
    L[1] += 0.4  # every cable paid out 40 cm: the platform drops further than a solve may take it
    eq = elastic.solve(cables, L, ea, mass, com, start)
    with pytest.raises(statics.EquilibriumError) as exc:
        statics.solve(cables, L[1], ea, mass, com, start[1])
    assert eq.failed.tolist() == [False, True, False] and eq.reasons == {1: str(exc.value)}


def _elastic(controller: str = "classic", radius: float = 0.0, **sim: object):
    cfg = build(controller=controller)
    if radius > 0.0:
        geometry = cfg.robot.geometry.model_copy(update={"pulley_radius_m": radius})
        cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"geometry": geometry})})
    return cfg.with_adapter_settings("sim", {"plant": "elastic", **sim})


@pytest.mark.filterwarnings("ignore:delta_grad == 0.0")
def test_least_norm_tensions_are_the_pretension_where_they_hold_the_bounds():
    cables, ea, mass, com, L, start = _problems(40, 7)
    start[:, :3, 3] += np.random.default_rng(7).uniform(-0.25, 0.25, (40, 3))  # some near the frame: bounds active
    A = cables.jacobians_and_lengths(start)[0]
    taus, holds = elastic.least_norm_tensions(A, start, mass, com, 0.5)
    assert 0 < holds.sum() < len(L)
    for i in range(len(L)):
        ref = pretension(cables, start[i], mass, com, 0.5)
        if holds[i]:
            assert ref is not None and np.allclose(taus[i], ref, rtol=0, atol=1e-12)
        else:  # a bound is active, or none hold it: not the least-norm tensions
            assert ref is None or not np.allclose(taus[i], ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize("radius", [0.0, PULLEY])
def test_plant_steps_match_the_per_run_elastic_plant(radius):
    cfg = _elastic(radius=radius, lag=True)
    run = SimPlant(cfg, SimConfig(plant="elastic"))
    bTp0 = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    batch = elastic.elastic_plant(cfg, bTp0[None], lag=True)
    # both placed in equilibrium on the pretension's free lengths
    assert np.allclose(batch.bTp[0], run.bTp, rtol=0, atol=1e-12)
    assert np.allclose(batch.lengths[0], run.lengths, rtol=0, atol=1e-12)
    rng = np.random.default_rng(5)
    for k in range(30):
        cmd = rng.uniform(-0.02, 0.02, 8) if k < 25 else np.full(8, 0.01)  # then paid out: cables go slack
        run.cmd = cmd
        run.advance_to(run.t + 0.05)
        batch.command(cmd[None])
        batch.advance(0.05, 1)
        assert np.allclose(batch.bTp[0], run.bTp, rtol=0, atol=1e-9), k
        assert np.allclose(batch.tensions[0], run.platform.tensions, rtol=0, atol=1e-7), k
        assert np.allclose(batch.lengths[0], run.lengths, rtol=0, atol=1e-12), k
    assert (batch.tensions[0] == 0.0).any()  # the pay-out slackened cables


def test_a_plant_step_without_equilibrium_fails_that_run_alone():
    cfg = _elastic()
    run = SimPlant(cfg, SimConfig(plant="elastic"))
    bTp0 = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    batch = elastic.elastic_plant(cfg, np.array([bTp0, bTp0]), lag=True)
    run.lengths = run.lengths + 0.4
    batch.lengths[1] += 0.4
    with pytest.raises(SafetyStop, match="elastic plant"):
        run.advance_to(0.05)
    batch.command(np.zeros((2, 8)))
    batch.advance(0.05, 1)
    assert batch.failed.tolist() == [False, True] and batch.failure in ABORTS
    assert run.platform.failed is not None and batch.reasons[1] in run.platform.failed


def test_a_failed_solve_ends_the_run_at_the_run_loops_iteration(monkeypatch, tmp_path):
    # the solve after period K − 1 fails (injected: the first solve places the platform), in both engines
    base = _elastic("tracking", **NO_NOISE)
    spec = _specs(base, 1, 75)[0]
    K, calls = 40, [0]
    per_run, batched = statics.Solver.solve, elastic.solve  # the per-run plant keeps a Solver

    def failing(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == K + 1:
            raise statics.EquilibriumError("injected")
        return per_run(self, *args, **kwargs)

    def failing_batch(*args, **kwargs):
        calls[0] += 1
        eq = batched(*args, **kwargs)
        if calls[0] == K + 1:
            eq.failed[:] = True
            eq.reasons[0] = "injected"
        return eq

    monkeypatch.setattr(statics.Solver, "solve", failing)
    m = run_experiment(run_config(base, spec), tmp_path / "r").metrics
    monkeypatch.setattr(statics.Solver, "solve", per_run)
    calls[0] = 0
    monkeypatch.setattr(elastic, "solve", failing_batch)
    res = simulate(base, [spec])
    assert (m["status"], m["iterations"]) == ("aborted", K)
    assert (STATUSES[res.status[0]], ABORTS[res.abort[0]], res.iterations[0]) == ("aborted", "no equilibrium", K)
    assert res.image_deviation_px[0] == pytest.approx(m["image_deviation_px"]["max"], rel=1e-9)


def test_tension_guard_matches_the_run_loops():
    cfg = _elastic()
    safety, cab = cfg.task.safety, cfg.robot.cables
    model = kinematics.CableGeometry(cfg.robot.geometry.exit_points_m, cfg.robot.geometry.anchor_points_m)
    rng = np.random.default_rng(6)
    n = 6
    batch = elastic.TensionGuard(safety, cab.tension_max_n, n)
    guards = [TensionGuard(safety, cab, model) for _ in range(n)]
    stopped = np.full(n, -1)
    for k in range(40):
        taus = np.where(rng.random((n, 8)) < 0.15, 0.0, rng.uniform(0.0, 90.0, (n, 8)))
        paid = rng.uniform(1.0, 2.0, (n, 8))
        geometric = paid - rng.uniform(-0.06, 0.01, (n, 8))
        going = stopped < 0
        stops = batch.check(going, taus, paid, geometric)
        for i in np.flatnonzero(going):
            try:
                guards[i].check(0.05 * k, WinchState(0.0, paid[i], np.zeros(8), taus[i]), geometric[i])
                assert not stops[i]
            except SafetyStop:
                assert stops[i]
                stopped[i] = k
    assert (stopped >= 0).sum() >= 2


def test_the_engine_takes_the_elastic_plant_with_pulleys_not_the_kinematic():
    check_supported(_elastic())
    cfg = _elastic(radius=PULLEY)
    check_supported(cfg)
    with pytest.raises(ValueError, match="pulleys"):
        check_supported(cfg.with_adapter_settings("sim", {"plant": "kinematic"}))
    with pytest.raises(ValueError, match="encoders"):
        check_supported(_elastic(encoders={"noise_m": 1e-4}))


def test_an_initial_pose_the_cables_cannot_hold_ends_at_once():
    base = _elastic(**NO_NOISE)
    corner = [0.45, 0.45, 0.9, 0.0, 0.0, 0.0]  # high in a corner: no tensions of at least 0.5 N hold it
    b = workspace.load_bounds("fig5b")
    specs = [convergence.run_spec(b, base.task.initial_platform_pose, 1), convergence.run_spec(b, corner, 2)]
    with pytest.raises(ProfileError, match="cannot hold"):
        SimPlant(run_config(base, specs[1]), SimConfig(plant="elastic"))
    res = simulate(base, specs)
    assert ABORTS[res.abort[1]] == "no equilibrium" and res.iterations[1] == 0 and STATUSES[res.status[1]] == "aborted"
    assert STATUSES[res.status[0]] == "converged"


def _specs(base, n: int, seed0: int) -> list:
    rng = np.random.default_rng(seed0)
    b = workspace.load_bounds("fig5b")
    p0 = np.array(base.task.initial_platform_pose)
    return [
        convergence.run_spec(b, p0 + np.r_[rng.uniform(-0.04, 0.04, 3), rng.uniform(-4, 4, 3)], seed0 + j)
        for j in range(n)
    ]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "radius"), [("classic", 0.0), ("tracking", 0.0), ("smooth", 0.0), ("tracking", PULLEY)]
)
def test_noise_free_elastic_runs_replay_with_the_run_loop(name, radius, tmp_path):
    base = _elastic(name, radius, **NO_NOISE)
    specs = _specs(base, 4, 74)
    res = simulate(base, specs)
    for i, spec in enumerate(specs):
        m = run_experiment(run_config(base, spec), tmp_path / f"r{i}").metrics
        assert (m["status"], m["iterations"]) == (STATUSES[res.status[i]], res.iterations[i])
        for key, got in (
            ("image_deviation_px", res.image_deviation_px),
            ("camera_deviation_m", res.camera_deviation_m),
        ):
            assert got[i] == pytest.approx(m[key]["max"], rel=1e-9, abs=1e-12)
        if m["final_error_norm"] is not None:
            assert res.final_error_norm[i] == pytest.approx(m["final_error_norm"], rel=1e-9)
    assert (res.status == 0).sum() >= 2


@pytest.mark.slow
def test_noisy_elastic_runs_replay_and_a_tension_stop_too(tmp_path):
    # fig5c's larger draws: runs that converge and runs that the tension guard stops
    base = _elastic("tracking")
    rng = np.random.default_rng(11)
    b = workspace.load_bounds("fig5c")
    p0 = np.array(base.task.initial_platform_pose)
    specs = [
        convergence.run_spec(b, p0 + np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-20, 20, 3)], 300 + j)
        for j in range(8)
    ]
    res = simulate(base, specs)
    for i, spec in enumerate(specs):
        m = run_experiment(run_config(base, spec), tmp_path / f"r{i}").metrics
        assert (m["status"], m["iterations"]) == (STATUSES[res.status[i]], res.iterations[i])
        if m["image_deviation_px"]["max"] is not None:
            assert f"{res.image_deviation_px[i]:.4g}" == f"{m['image_deviation_px']['max']:.4g}"
    assert "tension guard" in [ABORTS[a] for a in res.abort]


@pytest.mark.slow
def test_cli_convergence_map_of_an_elastic_robot(tmp_path, capsys):
    robot = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    robot["name"] = "acrobot-elastic"
    robot.setdefault("adapters", {}).setdefault("sim", {})["plant"] = "elastic"
    path = tmp_path / "elastic.yaml"
    path.write_text(yaml.safe_dump(robot))
    out = tmp_path / "m"
    code = run_app(
        ["workspace", "map", "--kind", "convergence", "--robot", str(path), "--bounds", "fig5b",
         "--grid=-0.14:0.14:2,-0.02:0.02:2,0.77:0.9:2", "--runs-per-pose", "2", "--samples", "16", "--out", str(out)],
    )  # fmt: skip
    assert code == 0, capsys.readouterr()
    s = json.loads(Path(out / "summary.json").read_text())
    assert s["runs"] == 16 and sum(s["runs_by_status"].values()) == 16
    # the elastic plant's: runs that converge and runs its tension guard stops (none on the kinematic plant)
    assert s["runs_by_status"]["converged"] > 0 and s["aborted_by_reason"].get("tension guard", 0) > 0
