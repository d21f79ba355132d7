"""The elastic simulated plant: equilibrium at every step, tensions in the log, the tension guard, bad input."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import orjson
import pytest
import yaml
from mcap.reader import make_reader
from scipy.optimize import minimize

from cdprctl.geometry import se3, statics
from cdprctl.geometry.statics import GRAVITY, pretension
from cdprctl.runner.experiment import run_experiment
from cdprctl.settings import config
from cdprctl.settings.profiles import shipped_dir
from cdprctl_adapters.sim.config import SimConfig
from cdprctl_adapters.sim.plant import SimPlant

ACROBOT = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())


def elastic_run(controller: str = "tracking", perturbation: str = "none", **sim: object) -> config.RunConfig:
    """A paper run on the elastic plant (and ``sim`` settings)."""
    cfg = config.build(controller=controller, perturbation=perturbation)
    return cfg.with_adapter_settings("sim", {"plant": "elastic", **sim})


def net_wrench(plant: SimPlant, tensions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Force and moment (about the centre of mass) on the platform, in F_b, written out cable by cable."""
    R, t = plant.bTp[:3, :3], plant.bTp[:3, 3]
    robot = plant.platform
    com = R @ robot.com + t
    force = np.array([0.0, 0.0, -robot.mass * GRAVITY])
    moment = np.zeros(3)
    for a, b, tau in zip(plant.cables.a, plant.cables.b, tensions, strict=True):
        anchor = R @ b + t
        f = tau * (a - anchor) / np.linalg.norm(a - anchor)  # a cable pulls its anchor towards its exit
        force += f
        moment += np.cross(anchor - com, f)
    return force, moment


def one_sided_tensions(plant: SimPlant) -> np.ndarray:
    """τᵢ = EA/Lᵢ·max(0, lᵢ − Lᵢ) from the true pose and the free lengths, independently of the plant."""
    geometric = np.linalg.norm(plant.cables.a - (plant.bTp[:3, :3] @ plant.cables.b.T).T - plant.bTp[:3, 3], axis=1)
    return plant.platform.ea / plant.lengths * np.maximum(0.0, geometric - plant.lengths)


@pytest.mark.filterwarnings("ignore:delta_grad == 0.0")
def test_pretension_is_the_least_norm_feasible_distribution():
    cfg = elastic_run()
    plant = SimPlant(cfg, SimConfig(plant="elastic"))
    taus = plant.platform.tensions
    assert taus is not None and taus.min() >= cfg.robot.cables.tension_min_n - 1e-9
    force, moment = net_wrench(plant, one_sided_tensions(plant))
    assert np.abs(force).max() < 1e-8 * 14.7 and np.abs(moment).max() < 1e-8
    # the same quadratic program by another method (trust-constr from the upper bound)
    A = plant.cables.jacobian(plant.bTp)
    gz = plant.bTp[2, :3]
    w = plant.platform.mass * GRAVITY * np.concatenate([gz, np.cross(plant.platform.com, gz)])
    ref = minimize(
        lambda x: 0.5 * x @ x,
        np.full(8, 10.0),
        jac=lambda x: x,
        hess=lambda x: np.eye(8),
        method="trust-constr",
        bounds=[(cfg.robot.cables.tension_min_n, None)] * 8,
        constraints=[{"type": "eq", "fun": lambda x: A.T @ x + w, "jac": lambda x: A.T}],
        options={"gtol": 1e-12, "xtol": 1e-12, "maxiter": 5000},
    )
    assert np.allclose(pretension(plant.cables, plant.bTp, 1.5, np.zeros(3), 0.5), ref.x, atol=1e-4)


def test_equilibrium_is_tracked_at_every_step():
    plant = SimPlant(elastic_run(), SimConfig(plant="elastic", lag=False))
    rng = np.random.default_rng(3)
    for k in range(1, 21):
        plant.cmd = rng.normal(0.0, 0.01, 8)  # whatever the cables do: slack ones, stretched ones
        plant.advance_to(0.05 * k)
        taus = one_sided_tensions(plant)
        assert np.allclose(plant.platform.tensions, taus, rtol=1e-9, atol=1e-9)
        force, moment = net_wrench(plant, taus)
        assert np.abs(force).max() < 1e-7 * 14.7 and np.abs(moment).max() < 1e-7
        assert (taus > 0).sum() >= 6


def test_stiff_cables_follow_the_kinematic_plant():
    """Free lengths consistent with a rigid motion: as EA grows the elastic platform tends to the kinematic one."""

    def plant(kind: str, ea: float) -> SimPlant:
        cfg = elastic_run()
        cables = cfg.robot.cables.model_copy(update={"axial_stiffness_n": ea})
        run = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"cables": cables})})
        return SimPlant(run, SimConfig(plant=kind, lag=False))

    h = 0.002
    twist = np.array([0.05, -0.03, 0.02, 0.1, -0.05, 0.08])  # body twist of the reference motion
    gaps = []
    for ea in (1e4, 1e5, 1e6):
        kin, ela = plant("kinematic", ea), plant("elastic", ea)
        ref = kin.bTp
        gap = 0.0
        for k in range(1, 151):  # 0.3 s
            nxt = ref @ se3.exp_map(twist, h)
            v = (kin.cables.lengths(nxt) - kin.cables.lengths(ref)) / h  # the exact length change of the step
            kin.cmd = ela.cmd = v
            kin.advance_to(k * h)
            ela.advance_to(k * h)
            ref = nxt
            assert (ela.platform.tensions > 0).all()  # every cable taut all along
            gap = max(gap, float(np.linalg.norm(ela.bTp[:3, 3] - kin.bTp[:3, 3])))
        gaps.append(gap)
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[2] < 2e-5 and gaps[0] > 5 * gaps[2]


def _mcap_messages(path: Path, topic: str) -> tuple[list[dict], dict]:
    """Messages of ``topic`` and its JSON schema, read with the mcap library's own reader."""
    with open(path, "rb") as f:
        out, schema = [], {}
        for sch, _, message in make_reader(f).iter_messages(topics=[topic]):
            schema = json.loads(sch.data)
            out.append(orjson.loads(message.data))
    return out, schema


@pytest.mark.slow
def test_tensions_are_logged_and_read_back(tmp_path):
    outcome = run_experiment(elastic_run(), tmp_path / "run")
    truths, truth_schema = _mcap_messages(outcome.log_path, "/sim/truth")
    winches, winch_schema = _mcap_messages(outcome.log_path, "/cdpr/winches")
    assert "tensions" in truth_schema["required"] and "tensions" in winch_schema["properties"]
    ea = 7e4
    for m in truths:
        free, geo, taus = (np.array(m[k]) for k in ("free_lengths", "cable_lengths", "tensions"))
        assert np.allclose(taus, ea / free * np.maximum(0.0, geo - free), rtol=1e-9, atol=1e-9)
    by_t = {m["t"]: m["tensions"] for m in truths}
    assert all(np.allclose(m["tensions"], by_t[m["t"]]) for m in winches if m["t"] in by_t)
    metrics = outcome.metrics
    everything = np.array([m["tensions"] for m in truths])
    assert metrics["tension_n"] == {"min": everything.min(), "max": everything.max()}
    assert metrics["fewest_taut_cables"] == int((everything > 0).sum(axis=1).min()) == 6
    assert metrics["slack_fraction"] == pytest.approx(float((everything < 0.5).any(axis=1).mean()))
    slack = np.array([np.maximum(np.array(m["free_lengths"]) - m["cable_lengths"], 0.0) for m in truths])
    assert metrics["most_slack_cable"]["slack_m"] == pytest.approx(slack.max())
    assert metrics["most_slack_cable"]["cable"] == int(np.argmax(slack.max(axis=0))) + 1
    assert outcome.metrics["status"] == "converged"
    # and the report shows them
    from cdprctl.report import write_report

    text = write_report(outcome.out_dir).report_path.read_text()
    worst = metrics["most_slack_cable"]
    assert "| tension (N) | slack fraction | fewest taut | most slack |" in text
    assert f"| {everything.min():.2f}–{everything.max():.2f} | {metrics['slack_fraction']:.3f} | 6 |" in text
    assert f"cable {worst['cable']}: {worst['slack_m'] * 1000:.2f} mm" in text


def test_a_kinematic_run_logs_no_tensions(tmp_path):
    cfg = config.build(controller="tracking")
    stop = cfg.task.stop.model_copy(update={"timeout_s": 0.3})
    cfg = cfg.model_copy(update={"task": cfg.task.model_copy(update={"stop": stop})})
    outcome = run_experiment(cfg, tmp_path / "run")
    truths, schema = _mcap_messages(outcome.log_path, "/sim/truth")
    assert "tensions" not in schema["properties"] and "tensions" not in truths[0]
    assert "tension_n" not in outcome.metrics
    assert "axial_stiffness_n" not in (tmp_path / "run" / "config.yaml").read_text()


def _stopped_within(outcome, periods: int) -> float:
    """The time the true platform first lost its full constraint (fewer than six taut cables), checking that
    the run stopped within ``periods`` control periods of it."""
    truths, _ = _mcap_messages(outcome.log_path, "/sim/truth")
    lost = next(m["t"] for m in truths if sum(t > 0 for t in m["tensions"]) < 6)
    assert outcome.result.duration_s <= lost + periods * 0.05 + 1e-9
    return lost


@pytest.mark.slow
def test_a_stuck_winch_ends_in_the_tension_stop(tmp_path):
    cfg = elastic_run(faults=[{"kind": "winch_stuck", "cable": 3, "start_s": 1.0}])
    outcome = run_experiment(cfg, tmp_path / "run")
    reason = outcome.metrics["stop_reason"]
    assert outcome.metrics["status"] == "aborted"
    assert reason.startswith("safety stop: tension guard") and "5 cables taut" in reason, reason
    assert "cable 1 (0.00 N)" in reason  # the slack cables named with their tensions
    lost = _stopped_within(outcome, cfg.task.safety.tension_periods)
    assert lost > 1.0


@pytest.mark.slow
def test_a_stuck_winch_that_keeps_six_cables_taut_stops_on_slack(tmp_path):
    cfg = elastic_run(faults=[{"kind": "winch_stuck", "cable": 2, "start_s": 1.0}])
    outcome = run_experiment(cfg, tmp_path / "run")
    reason = outcome.metrics["stop_reason"]
    assert "tension guard" in reason and "slack by more than 50 mm: cable 4" in reason, reason


@pytest.mark.slow
@pytest.mark.parametrize("perturbation", ["none", "V1", "V2"])
@pytest.mark.parametrize("controller", ["classic", "tracking", "smooth"])
def test_paper_runs_pass_the_tension_guard(tmp_path, controller, perturbation):
    outcome = run_experiment(elastic_run(controller, perturbation), tmp_path / "run")
    assert outcome.metrics["status"] == "converged", outcome.metrics["stop_reason"]
    assert outcome.metrics["fewest_taut_cables"] == 6


def test_a_failed_equilibrium_is_a_safety_stop_naming_plant_and_time(monkeypatch):
    from cdprctl.errors import SafetyStop
    from cdprctl.geometry import statics

    plant = SimPlant(elastic_run(), SimConfig(plant="elastic"))

    def fail(*args, **kwargs):
        raise statics.EquilibriumError("the cables cannot hold the platform")

    monkeypatch.setattr(statics.Solver, "solve", fail)  # the plant's solver, kept from step to step
    before = plant.bTp
    with pytest.raises(SafetyStop, match=r"elastic plant at t = 0\.050 s: the cables cannot hold"):
        plant.advance_to(0.05)
    assert plant.bTp is before  # no jump
    plant.advance_to(0.1)  # the stop goes on without raising again


# ------------------------------------------------------------------ bad input


def _robot(tmp_path: Path, change) -> Path:
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    change(data)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _exits_below(data: dict) -> None:
    data["adapters"]["sim"]["plant"] = "elastic"
    for p in data["geometry"]["exit_points_m"]:
        p[2] = 0.0


def _no_stiffness(data: dict) -> None:
    data["adapters"]["sim"]["plant"] = "elastic"
    del data["cables"]["axial_stiffness_n"]
    del data["assumptions"]["cables.axial_stiffness_n"]


@pytest.mark.parametrize(
    "change, field, needle",
    [
        (lambda d: d["cables"].update(axial_stiffness_n=0), "cables.axial_stiffness_n", "greater than 0"),
        (lambda d: d["cables"].update(axial_stiffness_n=-7e4), "cables.axial_stiffness_n", "greater than 0"),
        (
            lambda d: d["adapters"]["sim"].update(faults=[{"kind": "winch_stuck", "cable": 9, "start_s": 1}]),
            "adapters.sim.faults[0].cable",
            "cable 9 does not exist",
        ),
        (
            lambda d: d["adapters"]["hil"].update(faults=[{"kind": "winch_stuck", "node_id": 12, "at_s": 1}]),
            "adapters.hil",
            "node id 12",
        ),
        (_no_stiffness, "cables.axial_stiffness_n", "needs the cables' axial stiffness"),
        (_exits_below, "adapters.sim.plant", "cannot hold the platform at the initial pose"),
    ],
    ids=["zero_stiffness", "negative_stiffness", "stuck_cable_9", "hil_stuck_node_12", "no_stiffness", "exits_below"],
)
def test_bad_elastic_input_exits_2_with_one_line(cli, tmp_path, change, field, needle):
    robot = _robot(tmp_path, change)
    out = tmp_path / "out"
    code, stdout, err = cli("run", "--robot", robot, "--out", out)
    assert code == 2, err
    lines = err.strip().splitlines()
    # the workspace check may warn first (a pose the cables cannot hold is outside the feasible workspace)
    assert all(" warning: " in line for line in lines[:-1]), err
    assert str(robot) in lines[-1] and field in lines[-1] and needle in lines[-1], lines[-1]
    assert "Traceback" not in err and not out.exists() and stdout == ""


# ------------------------------------------------------------ hil: tensions through the drives (0x6077)


def _hil(**changes: object) -> config.RunConfig:
    return config.build(adapter="hil").with_adapter_settings("hil", changes)


@pytest.mark.slow
def test_hil_tensions_from_torque_actual_value_match_the_plant(tmp_path):
    outcome = run_experiment(_hil(), tmp_path / "run")
    assert outcome.metrics["status"] == "converged"
    truths, _ = _mcap_messages(outcome.log_path, "/sim/truth")
    winches, _ = _mcap_messages(outcome.log_path, "/cdpr/winches")
    truth_at = {round(m["t"], 6): np.array(m["tensions"]) for m in truths}
    compared = 0
    for m in winches:
        true = truth_at[round(m["stamp"], 6)]  # the TPDO's sample: the plant's state at its SYNC
        read = np.array(m["tensions"])
        taut = true >= 1.0
        assert np.all(np.abs(read[taut] - true[taut]) <= 0.01 * true[taut]), (m["t"], read, true)
        assert np.all(np.abs(read[~taut] - true[~taut]) <= 0.01)  # 0.01 N: one per mille of the rated torque
        compared += 1
    assert compared == len(winches) > 150


@pytest.mark.slow
def test_hil_drives_without_torque_in_a_pdo_report_tensions_as_unknown(tmp_path):
    fixed = [{"kind": "fixed_mapping", "node_id": 3}, {"kind": "no_torque", "node_id": 5}]
    outcome = run_experiment(_hil(faults=fixed), tmp_path / "run")
    assert outcome.metrics["status"] == "converged"
    winches, _ = _mcap_messages(outcome.log_path, "/cdpr/winches")
    assert not any("tensions" in m for m in winches)


@pytest.mark.slow
def test_hil_stuck_winch_ends_in_the_tension_stop(tmp_path):
    cfg = _hil(faults=[{"kind": "winch_stuck", "node_id": 3, "at_s": 1.0}])
    outcome = run_experiment(cfg, tmp_path / "run")
    reason = outcome.metrics["stop_reason"]
    assert outcome.metrics["status"] == "aborted" and "tension guard" in reason and "5 cables taut" in reason, reason
    # the guard reads the drives' tensions: one period later than the plant (a TPDO answers the SYNC before)
    _stopped_within(outcome, cfg.task.safety.tension_periods + 1)


def test_the_pose_history_follows_the_elastic_steps():
    """Delayed frames see the elastic platform: each recorded step ends at the next step's pose."""
    plant = SimPlant(elastic_run(), SimConfig(plant="elastic", lag=False))
    history = plant.keep_history(1.0)
    poses = {0.0: plant.bTp}
    rng = np.random.default_rng(5)
    for k in range(1, 9):
        plant.cmd = rng.normal(0.0, 0.01, 8)
        plant.advance_to(0.05 * k)
        poses[round(0.05 * k, 6)] = plant.bTp
    for t, bTp in poses.items():
        assert np.allclose(history.pose_at(t), bTp, atol=1e-12)
    # between two steps: on the screw motion joining them, half-way in rotation and translation here
    mid = history.pose_at(0.125)
    a, b = poses[0.1], poses[0.15]
    half = se3.log_map(se3.inverse(a) @ b) / 2
    assert np.allclose(mid, a @ se3.exp_map(half, 1.0), atol=1e-12)


@pytest.mark.slow
def test_hil_keeps_the_free_lengths_between_commands(tmp_path):
    from cdprctl import adapter
    from cdprctl_adapters.canopen.hil import load_state

    state = tmp_path / "state.json"
    cfg = _hil(state_file=str(state))
    stop = cfg.task.stop.model_copy(update={"timeout_s": 1.0})
    cfg = cfg.model_copy(update={"task": cfg.task.model_copy(update={"stop": stop})})
    run_experiment(cfg, tmp_path / "run")
    pose, _, free = load_state(state, 8)
    assert free is not None
    with adapter.create(cfg) as backend:  # the next command finds the cables as the last one left them
        truth = backend.truth()
        assert np.allclose(truth.free_lengths, free, atol=1e-12)
        assert np.allclose(truth.bTp, pose, atol=1e-9)  # already their equilibrium
        reading = backend.winches.read()
        assert np.allclose(reading.tensions, truth.tensions, atol=0.01)


# ------------------------------------------------------------------ the guard on its own


@functools.cache
def _default_config() -> config.RunConfig:
    return config.build()  # read, never changed: the guards below copy what they change


def _guard(**settings: object):
    from cdprctl.geometry.kinematics import CableGeometry
    from cdprctl.runner.safety import TensionGuard

    cfg = _default_config()
    geo = CableGeometry(cfg.robot.geometry.exit_points_m, cfg.robot.geometry.anchor_points_m)
    return TensionGuard(cfg.task.safety.model_copy(update=settings), cfg.robot.cables, geo)


def _reading(tensions, lengths=None):
    from cdprctl.adapter import WinchState

    return WinchState(
        0.0, np.full(8, 1.0) if lengths is None else np.asarray(lengths), np.zeros(8), np.asarray(tensions)
    )


@pytest.mark.parametrize(
    "tensions, lengths, needle",
    [
        (
            [0, 0, 0, 2, 2, 2, 2, 2],
            None,
            "5 cables taut (fewer than 6); slack: cable 1 (0.00 N), cable 2 (0.00 N), cable 3",
        ),
        ([2, 2, 2, 2, 2, 2, 2, 90.5], None, "tension above 80 N: cable 8 (90.50 N)"),
        (
            [2, 2, 0, 2, 2, 2, 2, 0],
            [1, 1, 1.06, 1, 1, 1, 1, 1.01],
            "slack by more than 50 mm: cable 3 60.0 mm (0.00 N)",
        ),
    ],
    ids=["too_few_taut", "overload", "slack_length"],
)
def test_each_guard_condition_stops_once_it_persisted(tensions, lengths, needle):
    from cdprctl.errors import SafetyStop

    guard = _guard()
    geometric = np.ones(8)
    ok = _reading([2.0] * 8)
    for _ in range(3):  # two periods of the condition, then fine again: no stop, the count starts over
        guard.check(0.0, _reading(tensions, lengths), geometric)
        guard.check(0.05, _reading(tensions, lengths), geometric)
        guard.check(0.1, ok, geometric)
    guard.check(0.15, _reading(tensions, lengths), geometric)
    guard.check(0.2, _reading(tensions, lengths), geometric)
    with pytest.raises(SafetyStop) as info:
        guard.check(0.25, _reading(tensions, lengths), geometric)
    assert info.value.reason.startswith(f"tension guard at t = 0.250 s: {needle}"), info.value.reason
    assert info.value.reason.endswith(" for 3 periods")


def test_a_taut_threshold_counts_barely_stretched_cables_as_slack():
    from cdprctl.errors import SafetyStop

    guard = _guard(taut_above_n=0.5, tension_periods=1)
    guard.check(0.0, _reading([0.6, 0.6, 0.6, 0.6, 0.6, 0.6, 0.0, 0.0]), np.ones(8))  # six above 0.5 N: fine
    with pytest.raises(SafetyStop, match="5 cables taut"):
        guard.check(0.05, _reading([0.6, 0.6, 0.6, 0.6, 0.6, 0.4, 0.0, 0.0]), np.ones(8))


def _numpy_guard_reference(reading, geometric, taut_above):
    """The guard's slack lengths and taut count written with numpy, as the guard had them before."""
    slack = reading.tensions <= taut_above
    return np.where(slack, np.maximum(reading.lengths - geometric, 0.0), 0.0), int((~slack).sum())


def test_the_guard_decides_as_its_numpy_formulas_do():
    """Random readings (slack cables, overloads, unknown NaN tensions and lengths, ties at the thresholds):
    the guard's slack lengths and taut count are the numpy formulas', and it stops exactly when they say."""
    from cdprctl.errors import SafetyStop

    rng = np.random.default_rng(11)
    for _ in range(400):
        taus = np.where(rng.random(8) < 0.3, 0.0, rng.uniform(0.0, 100.0, 8))
        taus[rng.random(8) < 0.05] = np.nan
        taus[rng.random(8) < 0.05] = 80.0  # at the maximum: not above it
        geometric = rng.uniform(0.8, 1.6, 8)
        lengths = geometric + rng.uniform(-0.02, 0.07, 8)
        lengths[rng.random(8) < 0.05] = np.nan
        reading = _reading(taus, lengths)
        guard = _guard(tension_periods=1, taut_above_n=float(rng.choice([0.0, 0.5])))
        slack_ref, n_taut = _numpy_guard_reference(reading, geometric, guard.taut_above)
        expect = (
            n_taut < 6 or bool((taus > 80.0).any()) or bool((np.nan_to_num(slack_ref, nan=0.0) > guard.max_slack).any())
        )
        try:
            guard.check(0.0, reading, geometric)
            stopped = False
        except SafetyStop:
            stopped = True
        np.testing.assert_allclose(guard.slack_m, np.nan_to_num(slack_ref, nan=0.0), rtol=0, atol=0)
        assert stopped == expect, (taus, lengths, geometric)


def test_the_guard_on_hardware_reuses_the_control_steps_lengths_with_the_same_verdict():
    """Without a truth (hardware) the slack test takes the model's lengths at the pose estimate: the control
    step's jacobian_and_lengths there gives the slack lengths and the stops that a recomputation gives."""
    from cdprctl.errors import SafetyStop
    from cdprctl.geometry.kinematics import CableGeometry
    from cdprctl.runner.safety import SafetyMonitor

    cfg = config.build()
    model = CableGeometry(cfg.robot.geometry.exit_points_m, cfg.robot.geometry.anchor_points_m)

    class Log:
        def log(self, *args):
            pass

    def monitor():
        return SafetyMonitor(cfg.task.safety, None, 0, Log(), cfg.robot.cables, model)

    reused, recomputed = monitor(), monitor()
    rng = np.random.default_rng(5)
    bTp0 = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    stops = 0
    for k in range(300):
        bTp = bTp0.dot(se3.exp_map(rng.normal(0.0, 0.05, 6), 1.0))
        A, lengths_hat = model.jacobian_and_lengths(bTp)  # as ServoPeriod.control has them
        taus = np.where(rng.random(8) < 0.25, 0.0, rng.uniform(0.5, 6.0, 8))
        paid = model.lengths(bTp) + rng.uniform(-1e-3, 0.08, 8)
        reading = _reading(taus, paid)
        verdicts = []
        for mon, hat in ((reused, lengths_hat), (recomputed, None)):
            try:
                mon.check_tensions(0.05 * k, reading, None, bTp, hat)
                verdicts.append(None)
            except SafetyStop as stop:
                verdicts.append(stop.reason)
        assert verdicts[0] == verdicts[1], verdicts
        np.testing.assert_allclose(reused.tension_guard.slack_m, recomputed.tension_guard.slack_m, atol=1e-12)
        stops += verdicts[0] is not None
    assert 10 < stops < 290  # both ways of deciding were exercised


def test_in_simulation_the_guard_measures_slack_against_the_truth():
    """With a truth (sim, hil) its geometric lengths are the slack test's, not the model's at the estimate."""
    from types import SimpleNamespace

    from cdprctl.errors import SafetyStop
    from cdprctl.geometry.kinematics import CableGeometry
    from cdprctl.runner.safety import SafetyMonitor

    cfg = config.build()
    model = CableGeometry(cfg.robot.geometry.exit_points_m, cfg.robot.geometry.anchor_points_m)
    settings = cfg.task.safety.model_copy(update={"tension_periods": 1})
    log = SimpleNamespace(log=lambda *a: None)
    mon = SafetyMonitor(settings, None, 0, log, cfg.robot.cables, model)
    bTp = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    taus = np.array([0.0, 2, 2, 2, 2, 2, 2, 2])
    paid = model.lengths(bTp) + np.array([0.06, 0, 0, 0, 0, 0, 0, 0])  # 60 mm beyond the model's length
    truth = SimpleNamespace(cable_lengths=paid - np.array([0.01, 0, 0, 0, 0, 0, 0, 0]))  # 10 mm beyond the truth's
    mon.check_tensions(0.0, _reading(taus, paid), truth, bTp, model.lengths(bTp))
    assert mon.tension_guard.slack_m[0] == pytest.approx(0.01)
    with pytest.raises(SafetyStop, match="cable 1 60.0 mm"):
        mon.check_tensions(0.05, _reading(taus, paid), None, bTp, model.lengths(bTp))


@pytest.mark.parametrize("radius", [0.0, 0.03])
def test_the_predicted_start_changes_the_path_not_the_equilibrium(radius):
    """Each plant step's equilibrium, reached from the predicted start, is the one a solve from the last pose finds."""
    cfg = elastic_run()
    if radius:
        geometry = cfg.robot.geometry.model_copy(update={"pulley_radius_m": radius})
        cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"geometry": geometry})})
    plant = SimPlant(cfg, SimConfig(plant="elastic"))
    platform = plant.platform
    pulley = {"pulley_radius": radius} if radius else {}
    rng = np.random.default_rng(3)
    v = np.array([0.02, 0.02, 0.01, 0.01, -0.003, 0.0, 0.015, 0.015])
    for k in range(1, 31):
        before = plant.bTp
        plant.cmd = v + rng.normal(0.0, 0.002, 8)  # a command that changes every period, as a controller's does
        plant.advance_to(k * cfg.task.dt_s)
        plain = statics.solve(plant.cables, plant.lengths, platform.ea, platform.mass, platform.com, before, **pulley)
        np.testing.assert_allclose(plant.bTp, plain.bTp, rtol=0, atol=1e-12)
        np.testing.assert_allclose(plant.platform.tensions, plain.tensions, rtol=0, atol=1e-7)
        np.testing.assert_allclose(plant.kinematics()[1], plain.lengths, rtol=0, atol=1e-12)


def test_the_plant_follows_its_equilibria_down_to_four_taut_cables():
    """Cables paid out until only four hold the platform (soft directions): every step's solve still converges."""
    cfg = elastic_run("tracking", "V2")
    plant = SimPlant(cfg, SimConfig(plant="elastic"))
    platform = plant.platform
    plant.cmd = np.array([0.02, 0.02, 0.01, 0.01, -0.003, 0.0, 0.015, 0.015])
    fewest = 8
    for k in range(1, 400):
        before = plant.bTp
        plant.advance_to(k * cfg.task.dt_s)
        assert platform.tensions is not None
        fewest = min(fewest, int((platform.tensions > 0.0).sum()))
    assert fewest == 4
    plain = statics.solve(plant.cables, plant.lengths, platform.ea, platform.mass, platform.com, before)
    np.testing.assert_allclose(plant.bTp, plain.bTp, rtol=0, atol=1e-9)
