"""The batched engine (cdprctl.batch) against the per-run code, replay with the run loop, the convergence map."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cdprctl import seeds, workspace
from cdprctl.batch import STATUSES, RunSpec, control, kernels, run_config, simulate
from cdprctl.batch.plant import KinematicPlant
from cdprctl.batch.sensor import TagSensor
from cdprctl.cli.app import run_app
from cdprctl.geometry import kinematics, se3
from cdprctl.runner.experiment import run_experiment
from cdprctl.servo import controllers, features, plans
from cdprctl.settings import profiles
from cdprctl.settings.config import build
from cdprctl.workspace import convergence
from cdprctl_adapters.sim.plant import SimPlant
from cdprctl_adapters.sim.sensor import TagSensor as RunSensor

TOL = 1e-12
rng = np.random.default_rng(7)


def _poses(n: int, angle: float = 0.6) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = np.array([se3.rotation_from_theta_u(v) for v in rng.uniform(-angle, angle, (n, 3))])
    T[:, :3, 3] = rng.uniform(-0.3, 0.3, (n, 3))
    return T


# ------------------------------------------------------------------ kernels


def test_exp_maps_match_the_per_run_exponential():
    tw = np.vstack([rng.normal(size=(20, 6)), np.zeros((1, 6)), [[0.1, 0.2, 0.3, 1e-10, 0, 0]]])
    out = kernels.exp_maps(tw, 0.05)
    for w, T in zip(tw, out):
        assert np.allclose(T, se3.exp_map(w, 0.05), rtol=0, atol=TOL)


def test_inverses_and_rotations_match_se3():
    T = _poses(20)
    assert np.allclose(kernels.inverses(T), [se3.inverse(t) for t in T], rtol=0, atol=TOL)
    tu = np.vstack([rng.uniform(-2, 2, (20, 3)), np.zeros((1, 3))])
    expected = [se3.rotation_rows_from_theta_u(*v) for v in tu.tolist()]
    assert np.allclose(kernels.rotations_from_theta_u(tu), expected, rtol=0, atol=TOL)


def test_theta_us_match_including_near_zero_and_near_pi():
    tu = np.vstack(
        [rng.uniform(-1.5, 1.5, (30, 3)), [[1e-8, 0, 0], [0, math.pi - 1e-6, 0], [0.0, 0.0, -(math.pi - 1e-5)]]]
    )
    R = np.array([se3.rotation_from_theta_u(v) for v in tu])
    expected = [se3.theta_u(r) for r in R]
    assert np.allclose(kernels.theta_us(R), expected, rtol=0, atol=1e-10)  # near π the axis is ill-conditioned
    assert np.allclose(kernels.theta_us(R[:30]), expected[:30], rtol=0, atol=TOL)


def test_servo_features_match_the_per_run_features():
    cdTo = se3.pose_to_matrix([0, 0, 0.09, -180, 0, -180])
    cTo = _poses(25, 0.4)
    cTo[:, 2, 3] = rng.uniform(0.1, 1.0, 25)
    cTo = np.vstack([cTo, cdTo[None]])  # at the goal: θu = 0
    xy = rng.uniform(-0.3, 0.3, (26, 2))
    s, L = kernels.servo_features(cTo, cdTo, xy)
    for i in range(26):
        s1, L1 = features.servo_features(cTo[i], cdTo, xy[i])
        assert np.allclose(s[i], s1, rtol=0, atol=TOL)
        assert np.allclose(L[i], L1, rtol=0, atol=TOL)


def test_platform_twists_and_solve6_match():
    robot = profiles.load_robot("acrobot")
    a, b = np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m)
    T = _poses(10, 0.3)
    T[:, 2, 3] += 0.5
    A = kinematics.jacobians(a, b, T[:, :3, :3], T[:, :3, 3])
    v = rng.normal(size=(10, 8)) * 0.1
    tw = kernels.platform_twists(A, v)
    L = rng.normal(size=(10, 6, 6)) + 3 * np.eye(6)
    r = rng.normal(size=(10, 6))
    x = kernels.solve6(L, r)
    for i in range(10):
        assert np.allclose(tw[i], kinematics.platform_twist(A[i], v[i]), rtol=0, atol=1e-10)
        assert np.allclose(x[i], controllers.solve6(L[i], r[i]), rtol=0, atol=TOL)
    assert kernels.singular(np.stack([L[0], np.zeros((6, 6)), np.full((6, 6), np.nan)])).tolist() == [False, True, True]
    x2, bad = kernels.solve6_checked(np.stack([L[0], np.zeros((6, 6))]), r[:2])
    assert bad.tolist() == [False, True] and np.isnan(x2[1]).all()
    assert np.allclose(x2[0], controllers.solve6(L[0], r[0]), rtol=0, atol=TOL)


def test_closed_form_interaction_solve_cholesky_and_stack_products_match_lapack_and_numpy():
    rng = np.random.default_rng(2)  # its own draws: the same matrices whatever ran before
    cdTo = se3.pose_to_matrix([0, 0, 0.09, -180, 0, -180])
    cTo = np.repeat(np.eye(4)[None], 30, axis=0)
    cTo[:, :3, :3] = np.array([se3.rotation_from_theta_u(v) for v in rng.uniform(-0.5, 0.5, (30, 3))])
    cTo[:, :3, 3] = rng.uniform(-0.3, 0.3, (30, 3))
    cTo[:, 2, 3] = rng.uniform(0.1, 1.0, 30)
    _, L = kernels.servo_features(cTo, cdTo, rng.uniform(-0.3, 0.3, (30, 2)))
    assert kernels.block_triangular(L)
    L[3, 3:, 3:] = 0.0  # a singular L_ω block: that run alone is singular
    r = rng.normal(size=(30, 6))
    x, bad = kernels.InteractionSolver(L).solve(r)
    assert bad.tolist() == [i == 3 for i in range(30)] and np.isnan(x[3]).all()
    for i in range(30):
        if i != 3:
            assert np.allclose(x[i], controllers.solve6(L[i], r[i]), rtol=TOL, atol=TOL)  # |x| up to 400
    A = rng.normal(size=(20, 8, 6))
    A[5, :, 2] = 0.0  # rank 5: a zero column, a zero pivot
    G = np.swapaxes(A, 1, 2) @ A
    y, failed = kernels.cholesky_solve6(G, r[:20])
    assert failed.tolist() == [i == 5 for i in range(20)] and np.isnan(y[5]).all()
    for i in range(20):
        if i != 5:
            assert np.allclose(y[i], np.linalg.solve(G[i], r[i]), rtol=1e-10, atol=1e-12)
    T, U = _poses(8)[:7], _poses(8)[7]
    assert np.allclose(kernels.rigid_products(T, U), T @ U, rtol=0, atol=TOL)
    assert np.allclose(kernels.rigid_products(U[:3], T), U[:3] @ T, rtol=0, atol=TOL)


def test_cable_geometry_at_many_poses_matches_one_pose_and_jacobians():
    robot = profiles.load_robot("acrobot")
    cg = kinematics.CableGeometry(robot.geometry.exit_points_m, robot.geometry.anchor_points_m)
    T = _poses(12, 0.4)
    T[:, 2, 3] += 0.5
    A, lengths = cg.jacobians_and_lengths(T)
    assert np.allclose(A, kinematics.jacobians(cg.a, cg.b, T[:, :3, :3], T[:, :3, 3]), rtol=0, atol=TOL)
    for i in range(12):
        A1, l1 = cg.jacobian_and_lengths(T[i])
        assert np.allclose(A[i], A1, rtol=0, atol=TOL) and np.allclose(lengths[i], l1, rtol=0, atol=TOL)


@pytest.mark.parametrize("shape", ["quintic", "trapezoid", "depth"])
def test_shape_progress_matches_the_plans(shape):
    tau = np.concatenate([[-0.1, 0.0, 1.0, 1.2], rng.uniform(0, 1, 30)])
    k = np.full(len(tau), 1.7)
    ctrl = controllers.build("smooth", profiles.load_task("paper"), np.zeros(6))
    ref = {"quintic": plans.Quintic(), "trapezoid": plans.Trapezoid(0.25), "depth": plans.DepthAware(1.7)}[shape]
    ctrl.accel_fraction = 0.25
    sigma, rate = control.shape_progress(shape, tau, k, ctrl)
    assert np.allclose(sigma, [ref.sigma(t) for t in tau], rtol=0, atol=TOL)
    assert np.allclose(rate, [ref.rate(t) for t in tau], rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ["classic", "tracking", "smooth"])
def test_control_law_matches_visual_servo_step(name):
    task = profiles.load_task("paper")
    s_fin = features.final_features(task.desired_center)
    n = 6
    s0 = s_fin + rng.normal(size=(n, 6)) * 0.05
    L = rng.normal(size=(n, 6, 6)) * 0.2 + np.eye(6)
    batch = control.BatchController(controllers.build(name, task, s_fin), n)
    rows = np.arange(n)
    batch.start(rows, s0)
    per_run = [controllers.build(name, task, s_fin) for _ in range(n)]
    for c, s in zip(per_run, s0):
        c.start(s)
    for t in (0.0, 1.3, 4.0, 12.0):
        s = s0 + rng.normal(size=(n, 6)) * 0.01
        v, lam, bad = batch.step(rows, np.full(n, t), s, L)
        assert not bad.any()
        for i, c in enumerate(per_run):
            out = c.step(t, s[i], L[i])
            assert np.allclose(v[i], out.camera_velocity, rtol=0, atol=TOL)
            assert lam[i] == pytest.approx(out.gain, abs=TOL)
        assert batch.finished(rows, np.full(n, t), np.full(n, 1e-3), 2e-3).tolist() == [
            c.finished(t, 1e-3, 2e-3) for c in per_run
        ]


@pytest.mark.parametrize("compiled", [False, True])
def test_plant_step_matches_sim_plant(compiled, monkeypatch):
    from cdprctl.batch import jit

    if compiled and jit.numba is None:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(jit, "ENABLED", compiled)
    cfg = build(controller="classic")
    sim = cfg.adapter_config()
    plants = []
    for _ in range(4):
        p = SimPlant(cfg, sim)
        p.bTp = p.bTp @ se3.exp_map(rng.normal(size=6) * 0.1, 1.0)
        p.cmd = rng.normal(size=8) * 0.15
        plants.append(p)
    r = cfg.robot
    bp = KinematicPlant(
        np.array(r.geometry.exit_points_m),
        np.array(r.geometry.anchor_points_m),
        np.stack([p.bTp for p in plants]),
        r.cables.winch_lag_s,
        r.cables.max_speed_m_s,
    )
    bp.command(np.stack([p.cmd for p in plants]))
    for _ in range(3):
        bp.advance(0.05, 1)
        for p in plants:
            p.advance_to(p.t + 0.05)
    for i, p in enumerate(plants):
        assert np.allclose(bp.bTp[i], p.bTp, rtol=0, atol=TOL)
        assert np.allclose(bp.velocities[i], p.velocities, rtol=0, atol=TOL)


def test_sensor_draws_the_per_run_noise_stream():
    cfg = build(controller="classic")
    sim = cfg.adapter_config()
    robot = cfg.robot
    k = robot.camera.intrinsics
    run_seeds = [3, 11]
    plants = [SimPlant(cfg, sim) for _ in run_seeds]
    sensors = [
        RunSensor(p, robot, sim.noise, seeds.generator(s, seeds.RunStream.MEASUREMENT_NOISE))
        for p, s in zip(plants, run_seeds)
    ]
    n = sim.noise
    sig = np.array([n.translation_rel] * 3 + [math.radians(n.rotation_deg)] * 3 + [n.center_px] * 2)
    bs = TagSensor(
        plants[0].pTc, plants[0].bTo, (k.fx, k.fy, k.cx, k.cy, k.width_px, k.height_px), 0.5 * robot.tag.size_m, sig,
        run_seeds,
    )  # fmt: skip
    bTp = np.stack([p.bTp for p in plants])
    for _ in range(140):  # past two blocks of 64 frames (one batched block of 128)
        cTo, center, _ = bs.views(bTp)
        seen = bs.sees(cTo)
        assert seen.all()
        m_cTo, xy = bs.measure(cTo, center, seen)
        for i, s in enumerate(sensors):
            m = s.measure()
            assert np.allclose(m_cTo[i], m.cTo, rtol=0, atol=TOL)
            assert np.allclose(xy[i], m.center_xy, rtol=0, atol=TOL)


# ------------------------------------------------------------------ replay


def _specs(base, n: int, bounds: str = "fig5b", seed0: int = 0) -> list[RunSpec]:
    b = workspace.load_bounds(bounds)
    p0 = np.array(base.task.initial_platform_pose)
    out = []
    for j in range(n):
        pose = p0 + np.r_[rng.uniform(-0.04, 0.04, 3), rng.uniform(-4, 4, 3)]
        out.append(convergence.run_spec(b, pose, seed0 + j))
    return out


def _replay(cfg, tmp: Path) -> dict:
    return run_experiment(cfg, tmp).metrics


@pytest.mark.parametrize("name", ["classic", "tracking"])
def test_noise_free_runs_replay_with_the_run_loop(name, tmp_path):
    base = build(controller=name).with_adapter_settings(
        "sim", {"noise": {"center_px": 0.0, "translation_rel": 0.0, "rotation_deg": 0.0}}
    )
    specs = _specs(base, 3, seed0=40)
    res = simulate(base, specs)
    for i, spec in enumerate(specs):
        m = _replay(run_config(base, spec), tmp_path / f"r{i}")
        assert m["status"] == STATUSES[res.status[i]]
        assert m["iterations"] == res.iterations[i]
        for key, got in (
            ("image_deviation_px", res.image_deviation_px),
            ("camera_deviation_m", res.camera_deviation_m),
        ):
            assert got[i] == pytest.approx(m[key]["max"], rel=1e-9, abs=1e-12)
        if m["final_error_norm"] is not None:
            assert res.final_error_norm[i] == pytest.approx(m["final_error_norm"], rel=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["classic", "tracking", "smooth"])
def test_noisy_random_cells_replay_with_cdprctl_run(name, tmp_path):
    # random cells of a convergence map (poses near the paper's start, fig5c draws), with the default noise
    base = build(controller=name)
    specs = _specs(base, 5, "fig5c", seed0=1000)
    res = simulate(base, specs)
    for i, spec in enumerate(specs):
        m = _replay(run_config(base, spec), tmp_path / f"r{i}")
        assert (m["status"], m["iterations"]) == (STATUSES[res.status[i]], res.iterations[i])
        assert f"{res.image_deviation_px[i]:.4g}" == f"{m['image_deviation_px']['max']:.4g}"


def test_a_small_d_box_converges_in_every_run():
    # fig5b's box shrunk 100×: a hand-eye error of 0.03° and 0.1 mm keeps Π = A_d⁻¹A⁺ÂÂ_d within 1e-3 of I
    base = build(controller="classic")
    b = convergence.scaled_bounds(workspace.load_bounds("fig5b"), 0.01)
    specs = [convergence.run_spec(b, base.task.initial_platform_pose, s) for s in range(16)]
    res = simulate(base, specs)
    assert (res.status == 0).all()


# ------------------------------------------------------------------ the map

GRID = "0.2:0.35:2,0.15:0.3:2,0.3:0.5:2"


@pytest.mark.slow
def test_convergence_map_is_the_same_in_processes_and_close_in_other_blocks(monkeypatch):
    b = workspace.load_bounds("fig5b")
    model = workspace.RobotModel.from_profiles(profiles.load_robot("acrobot"), profiles.load_task("paper"), b)
    base = build(controller="classic")
    g = workspace.parse_grid(GRID)
    one = convergence.compute(base, model, g, b.orientations, b, 3, samples=16)  # one block
    monkeypatch.setattr(convergence, "BLOCK_RUNS", 6)  # two poses a block: four blocks
    serial = convergence.compute(base, model, g, b.orientations, b, 3, samples=16)
    two = convergence.compute(base, model, g, b.orientations, b, 3, samples=16, runner=convergence.process_runner(2))
    for name in convergence.ConvergenceResults.__dataclass_fields__:
        a, c, d = getattr(serial.results, name), getattr(two.results, name), getattr(one.results, name)
        assert np.array_equal(a, c, equal_nan=True), name  # the same blocks: the same bits, however run
        # other blocks: the plant's matrix product may round a run differently in another batch
        assert np.allclose(a, d, rtol=1e-9, atol=1e-12, equal_nan=True), name
    assert one.summary()["runs"] == 24 and one.summary()["runs_by_status"] == serial.summary()["runs_by_status"]


@pytest.mark.slow
def test_cli_convergence_map(tmp_path, capsys):
    out = tmp_path / "m"
    code = run_app(
        ["workspace", "map", "--kind", "convergence", "--bounds", "fig5b", "--grid", GRID, "--runs-per-pose", "2",
         "--samples", "16", "--out", str(out)],
    )  # fmt: skip
    assert code == 0, capsys.readouterr()
    s = json.loads((out / "summary.json").read_text())
    lines = (out / "points.csv").read_text().splitlines()
    assert len(lines) == 9 and lines[0].split(",")[6] == "converged_fraction"
    assert s["runs"] == 16 and sum(s["runs_by_status"].values()) == 16
    assert sum(s["confusion"].values()) == s["poses_compared"]


@pytest.mark.parametrize(
    "args",
    [
        ["--runs-per-pose", "0"],
        ["--scale", "0"],
        ["--scale", "inf"],
        ["--scale", "1,-2"],
        ["--controller", "nosuch"],
        ["--bounds", "none"],
        ["--max-runs", "5"],
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_written(args, tmp_path, capsys):
    out = tmp_path / "m"
    code = run_app(["workspace", "map", "--kind", "convergence", "--grid", GRID, "--out", str(out), *args])
    err = capsys.readouterr()
    assert code == 2
    assert len((err.out + err.err).strip().splitlines()) == 1, err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_convergence_options_are_refused_for_other_maps(tmp_path, capsys):
    code = run_app(["workspace", "map", "--kind", "csw", "--runs-per-pose", "3", "--out", str(tmp_path / "m")])
    assert code == 2 and "--runs-per-pose" in capsys.readouterr().err


@pytest.mark.slow
def test_scale_curve_at_the_initial_pose(tmp_path, capsys):
    out = tmp_path / "c"
    code = run_app(
        ["workspace", "map", "--kind", "convergence", "--bounds", "fig5b", "--scale", "0.5,2", "--runs-per-pose",
         "2", "--samples", "16", "--out", str(out)],
    )  # fmt: skip
    assert code == 0, capsys.readouterr()
    rows = (out / "scales.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[1].startswith("0.5,")


def test_perturbation_draw_is_inside_the_box_and_seeded():
    b = workspace.load_bounds("fig5c")
    p = convergence.draw_perturbation(b, 5)
    assert p == convergence.draw_perturbation(b, 5) != convergence.draw_perturbation(b, 6)
    assert 0 <= p.initial_pose.translation_m <= 0.19 and 0 <= p.initial_pose.rotation_deg <= 8.5
    assert 0 <= p.hand_eye.rotation_deg <= 30.0 and p.hand_eye.translation_m == 0.0


@pytest.mark.parametrize(
    "changes",
    [{"plant": "dynamic"}, {"latency_s": 0.05}, {"faults": [{"kind": "tag_loss", "start_s": 1, "duration_s": 1}]}],
)
def test_what_the_engine_does_not_simulate_is_refused(changes):
    from cdprctl.batch import check_supported

    with pytest.raises(ValueError, match="does not simulate"):
        check_supported(build(controller="classic").with_adapter_settings("sim", changes))


def test_the_engine_and_the_sim_adapter_share_the_core_definitions():
    # the batched engine imports no adapter module: the lag, the noise σs and the settings it reads are the core's
    import ast

    import cdprctl_adapters.sim.plant as sim_plant
    import cdprctl_adapters.sim.sensor as sim_sensor
    from cdprctl import simulation
    from cdprctl_adapters.sim.config import SimConfig

    for path in Path(simulation.__file__).parent.joinpath("batch").glob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        imported = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in imported if m.startswith("cdprctl_adapters")], path
    assert sim_plant.lag_factors is simulation.lag_factors and sim_plant.lag_response is simulation.lag_response
    assert sim_sensor.noise_sigmas is simulation.noise_sigmas
    cfg = SimConfig(noise={"center_px": 0.2, "translation_rel": 0.01, "rotation_deg": 0.5})
    assert isinstance(cfg, simulation.SimSettings)
    assert simulation.noise_sigmas(cfg.noise).tolist() == [0.01] * 3 + [math.radians(0.5)] * 3 + [0.2] * 2
    decay, mean = simulation.lag_factors(0.05, 0.1)
    assert decay == pytest.approx(math.exp(-0.5)) and mean == pytest.approx(2.0 * (1.0 - math.exp(-0.5)))


def test_a_stop_request_ends_the_serial_runner_before_the_next_block():
    from cdprctl.runner.loop import StopRequest

    stop, calls = StopRequest(), []

    def block(*a):
        calls.append(a[3])
        stop.reason = "SIGTERM"  # a signal while the first block runs
        return a[3]

    run = convergence.serial_runner(None, stop)
    with pytest.raises(KeyboardInterrupt):
        run(block, [(None, None, None, [0, 1]), (None, None, None, [2, 3])])
    assert calls == [[0, 1]]
    assert convergence.serial_runner(None, StopRequest())(lambda *a: a[3], [(None, None, None, [5])]) == [[5]]


def test_the_models_of_a_batch_are_the_per_run_models():
    from cdprctl.batch import model
    from cdprctl.servo.model import controller_model_at

    base = build(controller="classic")
    specs = _specs(base, 12, "fig5c", seed0=70)
    poses = np.array([s.initial_pose for s in specs])
    a, b, pTc, bTp0 = model.controller_models(
        base.robot, poses, [s.perturbation for s in specs], [s.seed for s in specs]
    )
    T = model.poses_to_matrices(poses)
    for i, spec in enumerate(specs):
        m = controller_model_at(base.robot, spec.initial_pose, spec.perturbation, spec.seed)
        for got, ref in ((a[i], m.exit_points), (b[i], m.anchor_points), (pTc[i], m.pTc), (bTp0[i], m.bTp_initial)):
            assert np.allclose(got, ref, rtol=0, atol=TOL)
        assert np.allclose(T[i], se3.pose_to_matrix(list(spec.initial_pose)), rtol=0, atol=TOL)
