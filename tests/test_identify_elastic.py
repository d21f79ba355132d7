"""Calibration on elastic cables: slack readings dropped, taut ones stretched, undetermined directions held.

The truth here is independent of the code under test: synthetic samples of
the true robot (exact geometry at known poses), a paid-out length made from
the geometric one by the stretch law ``L = l / (1 + τ/EA)`` and slack
readings made longer than the geometry by centimetres; finite differences
for the Jacobian.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml
from scipy.optimize._numdiff import approx_derivative
from test_identify import _believed, _random_problem, _synthetic_logs

from cdprctl.cli.app import run_app
from cdprctl.identify.logdata import _tensions_at
from cdprctl.identify.output import identified_profile, report_data, report_markdown, truth_errors
from cdprctl.identify.problem import Weights
from cdprctl.identify.solve import DETERMINED_SINGULAR_VALUE, cable_states, identify
from cdprctl.settings.profiles import load_robot

EA = 7e4


def test_the_jacobian_with_stretch_and_dropped_readings_matches_finite_differences():
    P0, rng = _random_problem(seed=4)
    stretch = 1.0 + rng.uniform(0.0, 6.0, P0.lengths.shape) / EA * 50  # exaggerated, so a wrong term shows
    weight = (rng.uniform(size=P0.lengths.shape) > 0.3).astype(float)
    sigma = rng.uniform(2e-5, 3e-4, P0.lengths.shape)
    P = dataclasses.replace(P0, stretch=stretch, cable_weight=weight, length_sigma=sigma)
    x = rng.normal(size=P.layout.n) * 0.2
    J = P.jacobian(x).toarray()
    J_fd = approx_derivative(P.residuals, x, method="3-point")
    assert np.abs(J - J_fd).max() < 1e-6 * max(1.0, np.abs(J_fd).max())
    cable_rows = P.row_kinds() == 0
    dropped = np.flatnonzero(weight.ravel() == 0)
    assert np.all(P.residuals(x)[cable_rows][dropped] == 0.0) and not J[cable_rows][dropped].any()


def test_tensions_at_the_samples_interpolate_and_the_low_one_is_the_smaller_neighbour():
    wt = np.array([0.0, 0.1, 0.2])
    winches = [{"tensions": [1.0, 0.0]}, {"tensions": [3.0, None]}, {"tensions": [2.0, 4.0]}]
    tau, low = _tensions_at(np.array([0.05, 0.1, 0.15]), wt, winches, 2)
    assert tau[:, 0] == pytest.approx([2.0, 3.0, 2.5]) and low[:, 0] == pytest.approx([1.0, 3.0, 2.0])
    assert np.isnan(tau[:, 1]).all() and np.isnan(low[:, 1]).all()  # a reading that does not know it
    assert _tensions_at(np.array([0.05]), wt, [{}, {}, {}], 2) == (None, None)


def _elastic_logs(bel, truth, n_poses=40, seed=0):
    """The synthetic logs as paid-out encoders on elastic cables read them: taut cables shorter than the
    geometry by their stretch, one cable slack per sample (its reading centimetres long; with two, six cables
    can fit a wrong pose exactly, as they do on the robot only where the believed model is far off)."""
    rng = np.random.default_rng(seed)
    log = _synthetic_logs(bel, truth, n_poses=n_poses, seed=seed)[0]
    geometric = log.lengths
    tau = rng.uniform(1.0, 6.0, geometric.shape)
    slack = np.zeros(geometric.shape, dtype=bool)
    for k in range(1, len(slack)):  # never at the known start
        slack[k, rng.integers(8)] = True
    tau[slack] = 0.0
    paid_out = geometric / (1.0 + tau / EA) + slack * rng.uniform(0.01, 0.04, geometric.shape)
    return dataclasses.replace(log, lengths=paid_out, tensions=tau, tensions_low=tau), slack


def test_slack_readings_are_dropped_and_taut_ones_stretched_so_the_truth_comes_back():
    truth = load_robot("acrobot")
    bel = _believed(truth)
    log, slack = _elastic_logs(bel, truth)
    stretch, taut = cable_states([log], bel, 0.5)
    assert np.array_equal(taut == 0, slack)
    assert stretch[~slack] == pytest.approx(1.0 + log.tensions[~slack] / EA)
    weak = Weights(exit_m=1.0, anchor_m=1.0, hand_eye_m=10.0, offset_m=1.0)
    res = identify([log], bel, weak)
    assert res.solver["slack_samples"] == slack.sum(axis=0).tolist()
    e = truth_errors(res, bel, truth)
    assert e["exit_rms_mm_after"] < 0.02 and e["anchor_rms_mm_after"] < 0.02 and e["hand_eye_mm_after"] < 0.02
    # the same log read as rigid cables (no tensions): the centimetres of slack in the fit
    rigid = identify([dataclasses.replace(log, tensions=None, tensions_low=None)], bel, weak)
    assert truth_errors(rigid, bel, truth)["exit_rms_mm_after"] > 1.0
    # the stretch alone is worth its tenth of a millimetre: without it (EA unknown) the fit is worse
    bel_rigid = bel.model_copy(update={"cables": bel.cables.model_copy(update={"axial_stiffness_n": None})})
    unstretched = identify([log], bel_rigid, weak)
    assert truth_errors(unstretched, bel_rigid, truth)["exit_rms_mm_after"] > 5 * e["exit_rms_mm_after"]


def test_the_report_says_how_many_readings_each_cable_lost():
    truth = load_robot("acrobot")
    bel = _believed(truth)
    log, slack = _elastic_logs(bel, truth, n_poses=30)
    res = identify([log], bel)
    data = report_data(res, bel, ["synthetic"], "today")
    assert data["cables"]["slack_samples"] == slack.sum(axis=0).tolist()
    md = report_markdown(data)
    assert "## Slack cables" in md
    for i, k in enumerate(slack.sum(axis=0)):
        assert f"| {i + 1} | {k} (" in md


def test_directions_the_data_does_not_determine_keep_their_believed_values():
    truth = load_robot("acrobot")
    bel = _believed(truth)
    log = _synthetic_logs(bel, truth, n_poses=40)[0]
    # one pose and a few close to it: most directions of the geometry undetermined
    idx = np.r_[0, 1, 2]
    few = dataclasses.replace(log, t=log.t[idx], lengths=log.lengths[idx], cTo=log.cTo[idx], truth=log.truth[idx])
    free = identify([few], bel, hold_undetermined=False)
    held = identify([few], bel)
    assert held.held and not free.held
    assert all(h["singular_value"] < DETERMINED_SINGULAR_VALUE for h in held.held)
    # along every held direction (computed at the free fit) the held solution has not moved from the believed
    # values, where the free fit had
    L, D = held.layout, held.problem.prior_sigmas
    sv, V = free.data_singular_values, free.data_directions
    weak = (sv < DETERMINED_SINGULAR_VALUE) & (free.gauge_in_weak < 0.5)
    W = V[:, weak]
    change_held = (held.x - held.x_before)[: L.n_global] / D
    change_free = (free.x - free.x_before)[: L.n_global] / D
    assert np.abs(W.T @ change_held).max() < 1e-6 < np.abs(W.T @ change_free).max()
    # a log that determines everything holds nothing: forty poses of exact lengths (stated as 20 µm)
    assert identify([log], bel, Weights(length_m=2e-5)).held == []


def test_identify_warns_about_held_directions_and_reports_them(tmp_path, capsys):
    from cdprctl.runlog import RunLog
    from cdprctl.settings import config

    cfg = config.build()
    path = tmp_path / "short.mcap"
    truth = load_robot("acrobot")
    log = _synthetic_logs(truth, truth, n_poses=3)[0]
    with RunLog(path, config_yaml=cfg.to_yaml()) as rl:
        for k in range(3):
            t = float(log.t[k])
            rl.winches(t, stamp=t, lengths=log.lengths[k].tolist(), velocities=[0.0] * 8)
            rl.tag(t, stamp=t, tag_id=0, cTo=log.cTo[k], center_xy=[0.0, 0.0], center_px=[320.0, 240.0])
    out = tmp_path / "id.yaml"
    assert run_app(["identify", str(path), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "the data does not determine" in err and "held at the believed values" in err
    assert "## Held at the believed values" in (tmp_path / "identify.md").read_text()


def test_an_identified_profile_keeps_its_simulated_robot_on_the_truth_it_was_identified_against():
    truth = load_robot("acrobot")
    log = _synthetic_logs(truth, truth, n_poses=30)[0]
    res = identify([log], truth)
    own = identified_profile(truth, res, ["x"], "today", "acrobot")
    assert own.adapters["sim"].truth == "acrobot" and own.adapters["hil"].truth == "acrobot"
    bel = _believed(truth)  # already simulated as another profile: that one stays
    other = identified_profile(bel, identify([log], bel), ["x"], "today", "/somewhere/believed.yaml")
    assert other.adapters["sim"].truth == "acrobot"


def test_a_sim_run_whose_truth_is_its_own_model_says_so(tmp_path, capsys):
    assert run_app(["run", "--out", str(tmp_path / "own")]) == 0
    assert "the simulated robot is its own model 'acrobot' (adapters.sim.truth unset)" in capsys.readouterr().out
    data = load_robot("acrobot").model_dump(mode="json")
    data["name"] = "acrobot-identified"
    data["adapters"]["sim"]["truth"] = "acrobot"
    profile = tmp_path / "identified.yaml"
    profile.write_text(yaml.safe_dump(data))
    assert run_app(["run", "--robot", str(profile), "--out", str(tmp_path / "other")]) == 0
    out = capsys.readouterr().out
    assert "the simulated robot is 'acrobot'" in out and "its own model" not in out


def test_the_identified_offsets_go_into_the_encoders_the_logs_read():
    truth = load_robot("acrobot")
    bel = _believed(truth)
    offsets = np.linspace(-0.004, 0.006, 8)
    log = _synthetic_logs(bel, truth, n_poses=60, offsets=offsets)[0]
    res = identify([log], bel, Weights(exit_m=1.0, anchor_m=1.0, hand_eye_m=10.0, offset_m=1.0))
    found = res.params()["offsets"]
    assert found == pytest.approx(offsets, abs=1e-4)
    hil = identified_profile(bel, res, ["x"], "today", encoders_of="hil")
    old = np.array([d.length_offset_m for d in bel.adapters["hil"].drives])
    new = np.array([d.length_offset_m for d in hil.adapters["hil"].drives])
    assert new == pytest.approx(old - found, abs=1e-12)  # a reading l + o now gives l
    assert "adapters.hil.drives" in hil.assumptions
    sim = identified_profile(bel, res, ["x"], "today", encoders_of="sim")
    assert np.array(sim.adapters["sim"].encoders.offset_m) == pytest.approx(-found, abs=1e-12)
    untouched = identified_profile(bel, res, ["x"], "today")
    assert untouched.adapters["hil"].drives == bel.adapters["hil"].drives
