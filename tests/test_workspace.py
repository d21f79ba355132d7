"""SFW (against HiGHS), CSW maps, bounds profiles and the ``workspace`` commands."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from cdprctl import workspace as ws
from cdprctl.geometry import kinematics, se3
from cdprctl.settings import config, profiles
from cdprctl.workspace import pointsets

BOUNDARY_TOL_N = 1e-6  # fast and LP may disagree only where the tension slack is within this of 0


@pytest.fixture(scope="module")
def robot_model():
    r, t = profiles.load_robot("acrobot"), profiles.load_task("paper")
    return ws.RobotModel.from_profiles(r, t)


def random_poses(rng, n):
    t = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(0.0, 1.1, n)]
    R = pointsets.axis_angle_batch(pointsets.fibonacci_sphere(n)[rng.permutation(n)], np.radians(rng.uniform(0, 40, n)))
    return R, t


def test_fast_sfw_agrees_with_linprog_on_1000_random_poses(robot_model):
    m = robot_model
    R, t = random_poses(np.random.default_rng(0), 1000)
    A = kinematics.jacobians(m.exit_points, m.anchor_points, R, t)
    wg = ws.gravity_wrench(R, m.mass, m.com)
    fast = ws.sfw_feasible(A, wg, m.tension_min, m.tension_max)
    slack = ws.sfw_slack(A, wg, m.tension_min, m.tension_max)
    lp = np.array([ws.sfw_lp(A[k], wg[k], m.tension_min, m.tension_max) for k in range(len(A))])
    assert 0.2 < lp.mean() < 0.8  # both outcomes are well represented
    disagree = fast != lp
    assert np.all(np.abs(slack[disagree]) < BOUNDARY_TOL_N)
    assert disagree.sum() <= 2
    # the slack's sign is the feasibility, away from the boundary
    clear = np.abs(slack) > BOUNDARY_TOL_N
    assert np.array_equal(slack[clear] > 0, fast[clear])
    # the slack itself against the slack LP
    for k in range(0, 1000, 5):
        assert slack[k] == pytest.approx(ws.sfw_slack_lp(A[k], wg[k], m.tension_min, m.tension_max), abs=1e-6)
    # the maps' SFW (taken from the slack) against the LP too
    in_map = ws.evaluate(m, t, R, kinds=("sfw",)).sfw
    assert (in_map != lp).sum() <= 2 and np.all(np.abs(slack[in_map != lp]) < BOUNDARY_TOL_N)


def test_gravity_wrench_balances_with_forces_computed_in_the_base_frame(robot_model):
    """Independent of W = −Aᵀ: the LP's tensions, as forces along the cables in F_b, cancel the weight and its moment."""
    m = robot_model
    T = se3.pose_to_matrix([0.1, -0.05, 0.4, 10.0, -5.0, 20.0])
    A = kinematics.jacobians(m.exit_points, m.anchor_points, T[None, :3, :3], T[None, :3, 3])[0]
    wg = ws.gravity_wrench(T[None, :3, :3], m.mass, m.com)[0]
    res = linprog(np.zeros(8), A_eq=A.T, b_eq=wg, bounds=[(m.tension_min, m.tension_max)] * 8, method="highs")
    assert res.status == 0
    anchors_b = (T[:3, :3] @ m.anchor_points.T).T + T[:3, 3]
    dirs = m.exit_points - anchors_b
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    forces = res.x[:, None] * dirs  # cables pull the anchors toward the exits
    weight = np.array([0.0, 0.0, -m.mass * ws.GRAVITY])
    com_b = T[:3, :3] @ m.com + T[:3, 3]
    assert np.allclose(forces.sum(0) + weight, 0, atol=1e-8)
    moment = np.cross(anchors_b - com_b, forces).sum(0)
    assert np.allclose(moment, 0, atol=1e-8)


def test_tension_bounds_shrink_the_sfw(robot_model):
    m = robot_model
    R, t = random_poses(np.random.default_rng(1), 400)
    A = kinematics.jacobians(m.exit_points, m.anchor_points, R, t)
    wg = ws.gravity_wrench(R, m.mass, m.com)
    loose = ws.sfw_feasible(A, wg, 0.5, 80.0)
    tight = ws.sfw_feasible(A, wg, 5.0, 80.0)
    assert tight.sum() < loose.sum() and not np.any(tight & ~loose)


SMALL = "-0.35:0.35:5,-0.35:0.35:5,0.1:0.9:5"


def test_none_bounds_give_the_whole_grid_as_csw(robot_model):
    g = ws.parse_grid(SMALL)
    b = ws.load_bounds("none")
    wm = ws.compute_map(robot_model, g, ws.parse_orientations("30:6"), b, "fc")
    s = wm.summary()["workspaces"]
    assert s["csw"]["fraction"] == 1.0
    assert np.allclose(wm.results.csw_margin, 1.0, atol=1e-12)
    assert s["fc"]["positions"] == s["sfw"]["positions"]


@pytest.mark.slow
def test_fig5c_csw_is_smaller_than_fig5b(robot_model):
    g = ws.parse_grid(SMALL)
    out = {}
    for name in ("fig5b", "fig5c"):
        b = ws.load_bounds(name)
        out[name] = ws.compute_map(robot_model, g, b.orientations, b, "csw", samples=64).summary()["workspaces"]["csw"]
    assert out["fig5c"]["positions"] < out["fig5b"]["positions"]
    assert out["fig5b"]["fraction"] > 0.5 and out["fig5c"]["fraction"] > 0.0


@pytest.mark.slow
def test_csw_converges_as_sampling_gets_denser(robot_model):
    """Nested Halton samples: the CSW can only shrink with more samples, and it settles."""
    g = ws.parse_grid("-0.45:0.45:7,-0.45:0.45:7,0.05:1.05:7")
    b = ws.load_bounds("fig5c").model_copy(update={"orientations": ws.OrientationSet()})
    counts = {}
    prev_margin = None
    for n in (8, 32, 128, 512, 1024):
        wm = ws.compute_map(robot_model, g, b.orientations, b, "csw", samples=n, refine=False)
        counts[n] = int(wm.results.csw.sum())
        if prev_margin is not None:
            assert np.all(wm.results.csw_margin <= prev_margin + 1e-12)
        prev_margin = wm.results.csw_margin
    assert counts[8] >= counts[32] >= counts[128] >= counts[512] >= counts[1024]
    assert counts[8] > counts[1024]  # sparse sampling does overestimate
    assert counts[512] - counts[1024] < counts[128] - counts[512]  # the changes shrink
    assert counts[512] - counts[1024] <= 0.025 * 343  # to 2.5 % of the grid by 512 → 1024


def test_refined_csw_is_inside_the_sampled_one(robot_model):
    """Refinement only lowers margins, only of poses inside the sampled CSW, and it does remove some at 64 samples."""
    g = ws.parse_grid("-0.45:0.45:4,-0.45:0.45:4,0.05:1.05:4")
    b = ws.load_bounds("fig5c").model_copy(update={"orientations": ws.OrientationSet()})
    sampled = ws.compute_map(robot_model, g, b.orientations, b, "csw", samples=64, refine=False).results
    refined = ws.compute_map(robot_model, g, b.orientations, b, "csw", samples=64).results
    assert np.all(refined.csw_margin <= sampled.csw_margin)
    assert np.array_equal(refined.csw_margin[~sampled.csw], sampled.csw_margin[~sampled.csw])
    assert not np.any(refined.csw & ~sampled.csw) and refined.csw.sum() < sampled.csw.sum()


def test_orientation_set_covers_plus_minus_theta():
    Rs = ws.orientation_set(ws.OrientationSet(max_rotation_deg=30, axes=20, levels=2))
    assert len(Rs) == 81 and np.allclose(Rs[0], np.eye(3))
    angles = sorted({round(math.degrees(np.linalg.norm(se3.theta_u(R))), 6) for R in Rs})
    assert angles == [0.0, 15.0, 30.0]


@settings(max_examples=40, deadline=None)
@given(
    theta=st.floats(1.0, 180.0),
    axes=st.integers(1, 40),
    levels=st.integers(1, 3),
    base=st.lists(st.floats(-90.0, 90.0), min_size=3, max_size=3),
)
def test_orientation_set_is_antipodally_symmetric(theta, axes, levels, base):
    """R(u, θ)·R0 in the set ⇒ R(u, −θ)·R0 = (R·R0ᵀ)ᵀ·R0 in the set too."""
    Rs = ws.orientation_set(ws.OrientationSet(max_rotation_deg=theta, axes=axes, levels=levels, base_deg=base))
    R0 = Rs[0]
    mirrored = np.swapaxes(Rs @ R0.T, -1, -2) @ R0
    dist = np.linalg.norm(mirrored[:, None] - Rs[None], axis=(-2, -1)).min(axis=1)
    assert np.all(dist < 1e-9)


def test_check_run_poses_paper_task(tmp_path):
    assert ws.check_run_poses(config.build(perturbation="none")) == []
    cfg = config.build(perturbation="none")
    cfg.task.goal_platform_pose = [0.45, 0.45, 0.05, 0.0, 0.0, 0.0]  # a floor corner: not feasible
    warnings = ws.check_run_poses(cfg)
    assert len(warnings) == 1 and "goal" in warnings[0] and "static feasible" in warnings[0]


# ------------------------------------------------------------------ CLI


@pytest.mark.slow
def test_map_writes_everything(cli, tmp_path):
    code, out, err = cli(
        "workspace",
        "map",
        "--kind",
        "fc",
        "--bounds",
        "fig5b",
        "--grid",
        "-0.3:0.3:3,-0.3:0.3:3,0.2:0.8:4",
        "--samples",
        "16",
        "--out",
        tmp_path,
    )
    assert code == 0, err
    # not on a terminal: a line per tenth of the poses on stderr, the last at 100 %
    steps = [ln for ln in err.splitlines() if ln.startswith("workspace map:")]
    assert steps and steps[-1].startswith("workspace map: 100 %") and len(steps) <= 10
    assert [int(ln.split()[2]) for ln in steps] == sorted({int(ln.split()[2]) for ln in steps})
    for f in (
        "points.csv",
        "summary.json",
        "workspace.ply",
        "workspace_3d.png",
        "slices_sfw_slack.png",
        "slices_csw_margin.png",
    ):
        assert (tmp_path / f).stat().st_size > 0
    rows = list(csv.DictReader((tmp_path / "points.csv").open()))
    assert list(rows[0])[:9] == ["x", "y", "z", "rx_deg", "ry_deg", "rz_deg", "sfw", "csw", "fc"]
    assert len(rows) == 36 and {r["fc"] for r in rows} <= {"0", "1"}
    assert all(int(r["fc"]) == int(r["sfw"]) * int(r["csw"]) for r in rows)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["workspaces"]["fc"]["positions"] == sum(int(r["fc"]) for r in rows)
    assert "fc" in out and "% of the grid" in out
    ply = (tmp_path / "workspace.ply").read_text().splitlines()
    assert ply[0] == "ply" and f"element vertex {s['workspaces']['fc']['positions']}" in ply


def test_check_one_pose(cli):
    code, out, err = cli("workspace", "check", "--pose", "0.3,0.25,0.12,0,0,0", "--bounds", "fig5b", "--json")
    assert code == 0, err
    r = json.loads(out)
    assert r["sfw"] and r["csw"] and r["fc"] and r["stability_margin"] > 0


@pytest.mark.parametrize(
    "grid, needle",
    [
        ("0:1:0,0:1:2,0:1:2", "x: empty range"),
        ("0:1:2,0.5:0.1:3,0:1:2", "y: inverted range"),
        ("0:1:2,0:1:2,0.3:0.3:4", "z: empty range"),
        ("0:1:2,0:1:2", "three ranges"),
    ],
)
def test_bad_grid_exits_2(cli, grid, needle):
    code, out, err = cli("workspace", "map", "--grid", grid)
    assert code == 2
    assert err.count("\n") == 1 and "--grid" in err and needle in err and "Traceback" not in err


def test_negative_tension_exits_2(cli, tmp_path):
    code, _, err = cli("workspace", "check", "--pose", "0,0,0.5,0,0,0", "--tension", "-1:80")
    assert code == 2 and "--tension" in err and "negative" in err and err.count("\n") == 1
    f = tmp_path / "neg.yaml"
    f.write_text(yaml.safe_dump({"name": "neg", "tension_min_n": -2.0}))
    code, _, err = cli("workspace", "check", "--pose", "0,0,0.5,0,0,0", "--bounds", f)
    assert code == 2 and str(f) in err and "tension_min_n" in err and err.count("\n") == 1


def test_bounds_file_with_unknown_field_exits_2(cli, tmp_path):
    f = tmp_path / "b.yaml"
    f.write_text(yaml.safe_dump({"name": "x", "hand_eye": {"rotation_deg": 3, "rotaton_axis": [1, 0, 0]}}))
    code, _, err = cli("workspace", "map", "--bounds", f, "--out", tmp_path / "o")
    assert code == 2
    assert err.strip() == f"cdprctl: error: {f}: hand_eye.rotaton_axis: unknown field"
    assert not (tmp_path / "o").exists()


def test_unknown_bounds_name_and_kind_exit_2(cli):
    code, _, err = cli("workspace", "map", "--bounds", "fig9")
    assert code == 2 and "--bounds" in err and "fig5b" in err
    code, _, err = cli("workspace", "map", "--kind", "xyz")
    assert code == 2 and "--kind" in err


def test_shipped_bounds_profiles_load():
    assert set(ws.shipped_bounds()) >= {"none", "fig5b", "fig5c"}
    b, c = ws.load_bounds("fig5b"), ws.load_bounds("fig5c")
    assert (
        b.pose_estimate.translation_m,
        b.pose_estimate.rotation_deg,
        b.hand_eye.translation_m,
        b.hand_eye.rotation_deg,
    ) == (0.05, 10, 0.01, 3)
    assert (
        c.pose_estimate.translation_m,
        c.pose_estimate.rotation_deg,
        c.hand_eye.rotation_deg,
        c.orientations.max_rotation_deg,
    ) == (0.19, 8.5, 30, 30)
    assert b.orientations.max_rotation_deg == 0


def test_bounds_profiles_go_through_the_profiles_commands(cli, tmp_path):
    """validate detects a bounds file by its fields, show --kind bounds prints one, a bad field exits 2 naming it."""
    from cdprctl.settings.profiles import shipped_dir

    for name in ("fig5b", "fig5c"):
        code, out, _ = cli("profiles", "validate", shipped_dir("bounds") / f"{name}.yaml")
        assert code == 0 and f"bounds profile '{name}'" in out
    # a file of defaults only (name, description) fits several kinds: --kind says which
    code, out, _ = cli("profiles", "validate", "--kind", "bounds", shipped_dir("bounds") / "none.yaml")
    assert code == 0 and "bounds profile 'none'" in out
    code, out, _ = cli("profiles", "show", "--kind", "bounds", "fig5c")
    assert code == 0 and "max_rotation_deg: 30.0" in out
    bad = tmp_path / "b.yaml"
    bad.write_text("name: b\npose_estimate: {translation_m: -1}\n")
    code, _, err = cli("profiles", "validate", bad)
    assert code == 2 and "pose_estimate.translation_m" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "args, needle",
    [
        (["check", "--pose", "0,0,0.5,0,0,0", "--tension", "nan:inf"], "--tension"),
        (["check", "--pose", "0,0,0.5,0,0,0", "--tension", "1:inf"], "--tension"),
        (["check", "--pose", "1e308,0,0.5,0,0,0"], "--pose"),
        (["check", "--pose", "0,0,0.5,1e300,0,0"], "--pose"),
        (["map", "--grid", "1e300:1e300:1,0:1:2,0:1:2"], "--grid"),
        (["map", "--grid", "0:1:10000,0:1:100,0:1:100"], "--max-checks"),
        (["check", "--pose", "0,0,0.5,0,0,0", "--bounds", "fig5b", "--samples", "1000000000"], "--max-checks"),
    ],
)
def test_non_finite_huge_or_oversized_input_is_one_line_exit_2(cli, tmp_path, args, needle):
    code, _, err = cli(
        "workspace", *args, "--out" if args[0] == "map" else "--json", *([tmp_path / "m"] if args[0] == "map" else [])
    )
    assert code == 2 and needle in err and err.count("\n") == 1 and "Warning" not in err, err
    assert not (tmp_path / "m").exists()


def test_oversized_map_names_the_estimate_and_the_limit(cli, tmp_path):
    code, _, err = cli("workspace", "map", "--grid", "0:1:1000,0:1:1000,0:1:100", "--out", tmp_path / "m")
    assert code == 2 and "100000000 positions" in err and "2.56e+10 checks" in err and "limit 1e+09" in err


SMALL_MAP = ["workspace", "map", "--kind", "sfw", "--grid", "-0.2:0.2:2,-0.2:0.2:2,0.3:0.5:2"]


def test_an_existing_map_is_refused_without_force_and_replaced_with_it(cli, tmp_path):
    out = tmp_path / "m"
    assert cli(*SMALL_MAP, "--out", out)[0] == 0
    first = (out / "summary.json").read_text()
    code, _, err = cli(*SMALL_MAP, "--out", out)
    assert code == 2 and str(out) in err and "--force" in err and (out / "summary.json").read_text() == first
    code, _, err = cli(*SMALL_MAP, "--grid", "-0.2:0.2:3,-0.2:0.2:2,0.3:0.5:2", "--out", out, "--force")
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["positions"] == 12
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no staging folder left
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("x")
    code, _, err = cli(*SMALL_MAP, "--out", other, "--force")
    assert code == 2 and "mine.txt" in err and "cdprctl did not write" in err and (other / "mine.txt").exists()


def test_an_unwritable_out_is_one_line_and_leaves_nothing(cli, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = cli(*SMALL_MAP, "--out", f / "sub" / "m")
    assert code == 2 and str(f / "sub" / "m") in err and err.count("\n") == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_a_failed_map_leaves_no_folder(cli, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ws, "write_ply", boom)
    code, _, err = cli(*SMALL_MAP, "--out", tmp_path / "a" / "b" / "m")
    assert (
        code == 1 and "No space left" in err
    )  # a write that fails once the work is done: 1, not bad input and str(tmp_path / "a" / "b" / "m") in err
    assert list(tmp_path.iterdir()) == []


def test_map_without_out_writes_under_runs(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(*SMALL_MAP)[0] == 0 and cli(*SMALL_MAP)[0] == 0
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["workspace-sfw-none", "workspace-sfw-none-2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]


@pytest.mark.slow
def test_the_progress_evaluator_gives_the_map_evaluate_gives_at_once():
    m = ws.RobotModel.from_profiles(profiles.load_robot("acrobot"), profiles.load_task("paper"))
    grid = ws.parse_grid("-0.3:0.3:3,-0.3:0.3:3,0.4:0.8:3")
    o = ws.parse_orientations("20:4")
    b = ws.load_bounds("fig5c")
    seen = []
    whole = ws.compute_map(m, grid, o, b, "fc", samples=64)
    blocked = ws.compute_map(
        m,
        grid,
        o,
        b,
        "fc",
        samples=64,
        evaluator=ws.progress_evaluator(lambda done, total: seen.append((done, total)), 50),
    )
    n = len(whole.results.positions)
    assert seen[-1] == (n, n) and len(seen) == -(-n // 50)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    for name in ("sfw", "sfw_slack", "csw", "csw_margin"):
        np.testing.assert_array_equal(getattr(blocked.results, name), getattr(whole.results, name))


@pytest.mark.slow
def test_workspace_map_shows_progress_on_a_terminal_only(tmp_path):
    """stderr on a pseudo-terminal: a progress bar of the poses; on a pipe: plain lines per 10 % (no bar, no
    escape codes). The same points.csv."""
    import os
    import pty
    import subprocess
    import sys

    args = [
        sys.executable,
        "-m",
        "cdprctl",
        "workspace",
        "map",
        "--kind",
        "csw",
        "--bounds",
        "fig5b",  # one orientation: 18 poses, enough for ten progress steps
        "--grid",
        "-0.3:0.3:3,-0.3:0.3:3,0.4:0.8:2",
        "--samples",
        "64",
    ]
    master, slave = pty.openpty()
    p = subprocess.Popen(
        [*args, "--out", str(tmp_path / "tty")],
        stdout=subprocess.PIPE,
        stderr=slave,
        env={**os.environ, "COLUMNS": "120"},
    )
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    p.wait(timeout=120)
    os.close(master)
    assert p.returncode == 0
    assert b"workspace map" in seen and b"poses" in seen
    piped = subprocess.run([*args, "--out", str(tmp_path / "pipe")], capture_output=True, text=True, timeout=120)
    lines = piped.stderr.splitlines()
    assert piped.returncode == 0 and lines and all(ln.startswith("workspace map: ") for ln in lines)
    assert lines[-1].startswith("workspace map: 100 % (18 of 18 poses") and "\x1b" not in piped.stderr
    assert (tmp_path / "tty" / "points.csv").read_bytes() == (tmp_path / "pipe" / "points.csv").read_bytes()


def test_the_margin_colour_scale_shows_a_small_stable_region_next_to_large_negative_margins():
    """Each side of 0 gets its own range: margins of 0.01-0.02 map well into the green half, not near 0."""
    from cdprctl.workspace.writers import margin_norm

    rng = np.random.default_rng(1)
    vol = np.concatenate([rng.uniform(0.01, 0.02, 20), rng.uniform(-5.0, -1.0, 200), [np.nan]])
    norm, lo, hi = margin_norm(vol)
    assert norm(0.0) == pytest.approx(0.5)
    assert hi == pytest.approx(np.percentile(vol[vol > 0], 95)) and lo == pytest.approx(
        -np.percentile(-vol[vol < 0], 95)
    )
    assert norm(0.015) > 0.7 and norm(-3.0) < 0.3  # a symmetric ±5 scale would put 0.015 at 0.5015
    norm, lo, hi = margin_norm(np.array([-2.0, -1.0]))  # no stable cell: 0 stays the centre
    assert norm(0.0) == pytest.approx(0.5) and hi > 0
