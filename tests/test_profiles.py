"""The shipped profiles, the profile models' checks, and the run config round trip."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic import BaseModel

from cdprctl.errors import ProfileError
from cdprctl.servo import controllers
from cdprctl.settings import profiles
from cdprctl.settings.config import RunConfig, build, load_run_config
from cdprctl.settings.profiles import (
    KINDS,
    PerturbationProfile,
    RobotProfile,
    TaskProfile,
    detect_kind,
    load,
    load_perturbation,
    load_robot,
    load_task,
    shipped_dir,
    shipped_names,
)


def shipped_data(kind: str, name: str) -> dict[str, Any]:
    return yaml.safe_load((shipped_dir(kind) / f"{name}.yaml").read_text(encoding="utf-8"))


def raises_profile_error(kind: str, data: Any, file: Path) -> ProfileError:
    with pytest.raises(ProfileError) as info:
        profiles.validate(kind, data, file=file)
    return info.value


# ------------------------------------------------------------------ shipped


def test_every_kind_ships_profiles():
    assert shipped_names("robot") == ["acrobot"]
    assert shipped_names("task") == ["paper"]
    assert shipped_names("perturbation") == ["V1", "V2", "V2x2", "none"]


@pytest.mark.parametrize("kind,name", [(k, n) for k in KINDS for n in shipped_names(k)])
def test_shipped_profile_loads(kind, name):
    profile = load(kind, name)
    assert profile.name == name
    assert profile.description
    assert detect_kind(shipped_data(kind, name)) in (kind, None)  # 'none' has no distinctive field


def test_kinds_are_the_models_bounds_included():
    assert KINDS == tuple(profiles.MODELS) == ("robot", "task", "perturbation", "bounds")
    assert shipped_names("bounds") == ["fig5b", "fig5c", "none"]


def test_load_by_path_equals_load_by_name():
    assert load_robot(shipped_dir("robot") / "acrobot.yaml") == load_robot("acrobot")


def test_acrobot_has_eight_cables():
    r = load_robot("acrobot")
    assert len(r.geometry.exit_points_m) == 8
    assert len(r.geometry.anchor_points_m) == 8
    assert all(len(p) == 3 for p in r.geometry.exit_points_m + r.geometry.anchor_points_m)


def _walk(node: Any, path: str) -> Any:
    for part in path.split("."):
        if isinstance(node, BaseModel):
            assert part in type(node).model_fields, f"{path}: no field '{part}'"
            node = getattr(node, part)
        else:
            assert isinstance(node, dict) and part in node, f"{path}: no key '{part}'"
            node = node[part]
    return node


def test_acrobot_assumptions_name_real_fields():
    r = load_robot("acrobot")
    assert r.assumptions, "the reconstruction must say what it assumes"
    for path, why in r.assumptions.items():
        _walk(r, path)
        assert why.strip()


def test_assumption_naming_no_field_is_rejected(tmp_path):
    data = shipped_data("robot", "acrobot")
    data["assumptions"]["cables.nosuch"] = "made up"
    err = raises_profile_error("robot", data, tmp_path / "r.yaml")
    assert "cables.nosuch" in str(err) and err.file == str(tmp_path / "r.yaml")


# ----------------------------------------------------- the paper's numbers


def test_paper_task_is_section_vi_d():
    t = load_task("paper")
    assert t.initial_platform_pose == [0.107, -0.026, 0.35, 20.0, -20.0, 0.0]
    assert t.goal_platform_pose == [0.30, 0.25, 0.12, 0.0, 0.0, 0.0]
    assert t.desired_tag_pose_camera == [0.0, 0.0, 0.09, -180.0, 0.0, -180.0]
    assert t.desired_center == (0.0, 0.0)
    assert (t.classic.lambda_0, t.classic.lambda_inf, t.classic.slope_0) == (2.0, 0.4, 30.0)
    assert t.classic.norm == "error_l2"  # x = ||e||_2, as the paper says
    assert t.tracking.gain == 2.0
    assert t.dt_s == 0.05


def test_v1_is_the_papers_set():
    p = load_perturbation("V1")
    assert p.initial_pose.translation_m == 0.19
    assert p.initial_pose.translation_axis == [0.56, 0.64, 0.52]
    assert p.initial_pose.rotation_deg == 8.4
    assert p.initial_pose.rotation_axis == [0.73, 0.67, -0.14]
    assert p.hand_eye.rotation_deg == 18.0
    assert p.hand_eye.rotation_axis == [0.61, -0.51, -0.61]
    assert p.hand_eye.translation_m == 0.0
    assert (p.geometry.exit_point_m, p.geometry.anchor_point_m) == (0.0, 0.0)


def test_v2_is_the_papers_set():
    p = load_perturbation("V2")
    assert p.initial_pose.translation_m == 0.13
    assert p.initial_pose.translation_axis == [-0.57, -0.52, 0.63]
    assert p.initial_pose.rotation_deg == 9.5
    assert p.initial_pose.rotation_axis == [-0.52, 0.85, -0.04]
    assert p.hand_eye.translation_m == 0.05
    assert p.hand_eye.translation_axis == [0.0, 1.0, 0.0]
    assert p.hand_eye.rotation_deg == 12.5
    assert p.hand_eye.rotation_axis == [0.78, -0.51, -0.35]
    assert (p.geometry.exit_point_m, p.geometry.anchor_point_m) == (0.005, 0.005)


def test_none_perturbs_nothing():
    p = load_perturbation("none")
    assert p.initial_pose.translation_m == p.initial_pose.rotation_deg == 0.0
    assert p.hand_eye.translation_m == p.hand_eye.rotation_deg == 0.0
    assert p.geometry.exit_point_m == p.geometry.anchor_point_m == 0.0


# ---------------------------------------------------------- rejected input


@pytest.mark.parametrize(
    "kind,name,where",
    [
        ("robot", "acrobot", ()),
        ("robot", "acrobot", ("cables",)),
        ("task", "paper", ()),
        ("task", "paper", ("stop",)),
        ("perturbation", "V1", ()),
        ("perturbation", "V1", ("hand_eye",)),
    ],
)
def test_unknown_field_is_rejected(tmp_path, kind, name, where):
    data = shipped_data(kind, name)
    node = data
    for key in where:
        node = node[key]
    node["bogus_field"] = 1
    err = raises_profile_error(kind, data, tmp_path / "p.yaml")
    assert err.field == ".".join((*where, "bogus_field"))
    assert err.file == str(tmp_path / "p.yaml")
    assert "unknown field" in str(err)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_pose_is_rejected(tmp_path, value):
    data = shipped_data("task", "paper")
    data["initial_platform_pose"][4] = value
    err = raises_profile_error("task", data, tmp_path / "t.yaml")
    assert err.field == "initial_platform_pose[4]"


@pytest.mark.parametrize("dt", [0, -0.05])
def test_non_positive_dt_is_rejected(tmp_path, dt):
    data = shipped_data("task", "paper")
    data["dt_s"] = dt
    assert raises_profile_error("task", data, tmp_path / "t.yaml").field == "dt_s"


def test_cable_count_mismatch_is_rejected(tmp_path):
    data = shipped_data("robot", "acrobot")
    data["geometry"]["exit_points_m"] = data["geometry"]["exit_points_m"][:7]
    err = raises_profile_error("robot", data, tmp_path / "r.yaml")
    assert err.field == "geometry" and "7 exit points for 8 anchor points" in str(err)


@pytest.mark.parametrize("axis", ["rotation_axis", "translation_axis"])
def test_zero_axis_is_rejected(tmp_path, axis):
    data = shipped_data("perturbation", "V2")
    data["hand_eye"][axis] = [0.0, 0.0, 0.0]
    err = raises_profile_error("perturbation", data, tmp_path / "p.yaml")
    assert err.field == f"hand_eye.{axis}" and "non-zero" in str(err)


def test_bad_adapter_section_names_its_field(tmp_path):
    data = shipped_data("robot", "acrobot")
    data["adapters"]["sim"]["substeps"] = 0
    assert raises_profile_error("robot", data, tmp_path / "r.yaml").field == "adapters.sim.substeps"


def test_unknown_name_lists_the_shipped_ones():
    with pytest.raises(ProfileError, match="shipped: acrobot"):
        load_robot("nosuch")


def test_malformed_yaml_names_file_and_line(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("name: x\ngeometry: [1, 2\n", encoding="utf-8")
    with pytest.raises(ProfileError) as info:
        load_robot(f)
    assert info.value.file == str(f) and "malformed YAML" in str(info.value) and "line" in str(info.value)


def test_directory_is_not_a_profile(tmp_path):
    with pytest.raises(ProfileError, match="directory"):
        load_task(tmp_path)


def test_models_forbid_extras_everywhere():
    for model in (RobotProfile, TaskProfile, PerturbationProfile, RunConfig):
        assert model.model_config.get("extra") == "forbid"


# ---------------------------------------------------------- run config


@pytest.mark.parametrize("controller", controllers.names())
@pytest.mark.parametrize("perturbation", shipped_names("perturbation"))
def test_run_config_round_trip(tmp_path, controller, perturbation):
    cfg = build(controller=controller, perturbation=perturbation, seed=7)
    path = tmp_path / "config.yaml"
    path.write_text(cfg.to_yaml(), encoding="utf-8")
    again = load_run_config(path)
    assert again == cfg.as_recorded()  # the cables' stiffness only where the plant is elastic
    assert again.to_yaml() == cfg.to_yaml()


def test_run_config_keeps_each_plants_fields_only_for_that_plant(tmp_path):
    cfg = build()
    assert cfg.robot.cables.axial_stiffness_n == 7e4
    assert "axial_stiffness_n" not in cfg.to_yaml() and cfg.as_recorded().robot.cables.axial_stiffness_n is None
    elastic = cfg.with_adapter_settings("sim", {"plant": "elastic"})
    recorded = elastic.as_recorded()
    assert recorded.robot.cables.axial_stiffness_n == 7e4
    # the dynamic plant's own fields stay out of an elastic run's record
    assert recorded.robot.platform.inertia_kg_m2 is None and recorded.robot.cables.axial_damping_n_s is None
    assert "platform.inertia_kg_m2" not in recorded.robot.assumptions
    path = tmp_path / "config.yaml"
    path.write_text(elastic.to_yaml(), encoding="utf-8")
    assert load_run_config(path) == recorded
    dynamic = cfg.with_adapter_settings("sim", {"plant": "dynamic"})
    assert dynamic.as_recorded() is dynamic  # every field the dynamic plant uses
    path.write_text(dynamic.to_yaml(), encoding="utf-8")
    assert load_run_config(path) == dynamic


def test_run_config_round_trip_keeps_awkward_floats(tmp_path):
    data = shipped_data("task", "paper")
    data["initial_platform_pose"] = [0.1 + 0.2, 1 / 3, 0.35, 20.000000000000004, -20.0, 1e-17]
    task = tmp_path / "task.yaml"
    task.write_text(yaml.safe_dump(data), encoding="utf-8")
    cfg = build(task=task)
    path = tmp_path / "config.yaml"
    path.write_text(cfg.to_yaml(), encoding="utf-8")
    assert load_run_config(path) == cfg.as_recorded()


def test_build_fills_in_the_adapter_config():
    cfg = build(adapter="sim")
    assert cfg.robot.adapters["sim"].kind == "sim"
    assert "noise" in cfg.robot.adapters["sim"].model_dump()


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"robot": "nosuch"}, "--robot"),
        ({"task": "nosuch"}, "--task"),
        ({"perturbation": "V3"}, "--perturbation"),
        ({"controller": "pid"}, "--controller"),
        ({"adapter": "nosuch"}, "--adapter"),
        ({"seed": -1}, "--seed"),
    ],
)
def test_build_errors_name_the_option(kwargs, field):
    with pytest.raises(ProfileError) as info:
        build(**kwargs)
    assert info.value.field == field


# ------------------------------------------------------------ bounds kind


def test_profiles_validate_calls_a_shipped_bounds_file_bounds(cli):
    code, out, _ = cli(
        "profiles", "validate", shipped_dir("bounds") / "none.yaml", shipped_dir("perturbation") / "none.yaml"
    )
    assert code == 0
    assert out.splitlines() == [
        f"{shipped_dir('bounds') / 'none.yaml'}: ok (bounds profile 'none')",
        f"{shipped_dir('perturbation') / 'none.yaml'}: ok (perturbation profile 'none')",
    ]


def test_a_file_valid_as_two_kinds_elsewhere_needs_kind(cli, tmp_path):
    path = tmp_path / "plain.yaml"
    path.write_text("name: plain\ndescription: fits two kinds\n", encoding="utf-8")
    code, _, err = cli("profiles", "validate", path)
    assert code == 2 and "perturbation" in err and "bounds" in err and "--kind" in err
    assert cli("profiles", "validate", path, "--kind", "bounds")[0] == 0


def test_profiles_show_finds_bounds_and_refuses_to_guess_between_kinds(cli):
    code, out, _ = cli("profiles", "show", "fig5b")
    assert code == 0 and out.startswith("# bounds profile 'fig5b'")
    code, out, err = cli("profiles", "show", "none")
    assert code == 2 and out == "" and "--kind" in err and "perturbation" in err and "bounds" in err
    code, _, err = cli("profiles", "show", "fig5b", "--kind", "perturbation")
    assert code == 2 and "--kind bounds" in err
