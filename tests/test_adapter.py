"""Tests of cdprctl.adapter and cdprctl.settings.registry: the Winches and Camera base classes' safety, Backend.close, the registry."""

from __future__ import annotations

import contextlib
import sys
import types
from typing import Literal

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from cdprctl import adapter
from cdprctl.adapter import (
    AdapterSpec,
    Backend,
    Camera,
    Clock,
    TagMeasurement,
    Winches,
    WinchState,
)
from cdprctl.errors import AdapterError, ProfileError, SafetyStop
from cdprctl.settings import config, registry

# ------------------------------------------------------------------ fakes


class RecWinches(Winches):
    """Records every raw call; ``fail_send`` makes _send raise."""

    def __init__(self, limit=0.2, n=4, fail_send: bool = False):
        super().__init__(limit, n)
        self.events: list = []
        self.sent: list[np.ndarray] = []
        self.fail_send = fail_send

    def _enable(self):
        self.events.append("enable")

    def _send(self, v):
        if self.fail_send:
            self.events.append("send-failed")
            raise RuntimeError("bus off")
        self.sent.append(v)
        self.events.append(("send", np.array(v, copy=True)))

    def _read(self):
        return WinchState(0.0, np.zeros(self.n_cables), np.zeros(self.n_cables))

    def _disable(self):
        self.events.append("disable")


class FakeCamera(Camera):
    def __init__(self, m=None):
        self.m = m
        self.closed = 0

    def _measure(self):
        return self.m

    def close(self):
        self.closed += 1


class FakeClock(Clock):
    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    def wait_until(self, t):
        self.t = max(self.t, t)


def measurement(**over) -> TagMeasurement:
    kw = dict(t=0.0, tag_id=0, cTo=np.eye(4), center_xy=np.array([0.01, -0.02]), center_px=np.array([325.5, 227.5]))
    kw.update(over)
    return TagMeasurement(**kw)


# ----------------------------------------------------------- winches base


def test_command_before_enable_is_a_safety_stop():
    w = RecWinches()
    with pytest.raises(SafetyStop):
        w.command(np.zeros(4))
    assert w.sent == []


@pytest.mark.parametrize("cmd", [np.zeros(3), np.zeros(5), np.zeros((4, 1)), np.zeros((1, 4)), 0.0, np.zeros((2, 2))])
def test_command_of_the_wrong_shape_is_a_safety_stop(cmd):
    w = RecWinches()
    w.enable()
    with pytest.raises(SafetyStop):
        w.command(cmd)
    assert w.sent == []


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("others", [0.01, 5.0])  # within and above the limit
@pytest.mark.parametrize("where", [0, 2, 3])  # first, middle, last: a NaN must not hide behind max()
def test_non_finite_command_is_a_safety_stop_and_nothing_is_sent(bad, others, where):
    w = RecWinches()
    w.enable()
    cmd = np.full(4, others)
    cmd[where] = bad
    with pytest.raises(SafetyStop):
        w.command(cmd)
    assert w.sent == []
    assert w.clipped_count == 0


def test_command_within_the_limit_is_sent_unchanged():
    w = RecWinches(limit=0.2)
    w.enable()
    cmd = np.array([0.1, -0.2, 0.0, 0.19999])  # exactly at the limit is allowed
    out = w.command(cmd)
    np.testing.assert_array_equal(out, cmd)
    np.testing.assert_array_equal(w.sent[-1], cmd)
    assert w.last_clipped is False and w.clipped_count == 0


@pytest.mark.parametrize("cmd", [[0.1, -0.5, 0.3, 0.05], [0.0, 0.0, 0.0, 1e3], [-0.7, -0.7, 0.7, 0.7]])
def test_command_above_the_limit_is_scaled_uniformly(cmd):
    limit = 0.2
    w = RecWinches(limit=limit)
    w.enable()
    cmd = np.array(cmd)
    original = cmd.copy()
    out = w.command(cmd)
    np.testing.assert_array_equal(cmd, original)  # the caller's array is untouched
    assert len(w.sent) == 1
    np.testing.assert_array_equal(out, w.sent[0])  # returns exactly what was sent
    assert np.max(np.abs(out)) == pytest.approx(limit, rel=1e-15)
    np.testing.assert_allclose(out / np.linalg.norm(out), cmd / np.linalg.norm(cmd), atol=1e-15)
    np.testing.assert_allclose(out, cmd * (limit / np.max(np.abs(cmd))), rtol=1e-15)
    assert w.last_clipped is True and w.clipped_count == 1

    w.command(np.array([3.0, 0.0, 0.0, 0.0]))
    assert w.clipped_count == 2
    w.command(np.zeros(4))
    assert w.last_clipped is False and w.clipped_count == 2


def test_per_cable_limits_scale_by_the_worst_ratio():
    w = RecWinches(limit=np.array([0.1, 0.2, 0.3, 0.4]))
    w.enable()
    out = w.command(np.array([0.15, 0.1, 0.6, 0.0]))  # ratios 1.5, 0.5, 2.0, 0 → halve everything
    np.testing.assert_allclose(out, [0.075, 0.05, 0.3, 0.0], rtol=1e-15)
    assert w.last_clipped


def test_stop_sends_zero_then_disables_and_is_idempotent():
    w = RecWinches()
    w.enable()
    w.command(np.full(4, 0.1))
    w.stop()
    assert w.enabled is False
    kinds = [e if isinstance(e, str) else e[0] for e in w.events]
    assert kinds == ["enable", "send", "send", "disable"]
    np.testing.assert_array_equal(w.events[2][1], np.zeros(4))
    w.stop()  # again: no error, no further velocity command
    assert [e for e in w.events[4:] if not isinstance(e, str)] == []
    assert w.enabled is False
    with pytest.raises(SafetyStop):
        w.command(np.zeros(4))


def test_stop_before_enable_sends_nothing():
    w = RecWinches()
    w.stop()
    assert w.sent == [] and w.enabled is False


def test_stop_still_disables_when_send_raises():
    w = RecWinches()
    w.enable()
    w.fail_send = True
    with contextlib.suppress(RuntimeError):  # propagating the error is allowed, skipping the disable is not
        w.stop()
    assert w.enabled is False
    assert w.events[-2:] == ["send-failed", "disable"]


def test_sim_winches_apply_the_same_safety():
    cfg = config.build(controller="classic", perturbation="none", seed=0)
    be = adapter.create(cfg)
    with pytest.raises(SafetyStop):
        be.winches.command(np.zeros(8))
    be.winches.enable()
    vmax = cfg.robot.cables.max_speed_m_s
    cmd = np.array([1.0, -0.5, 0, 0, 0, 0, 0, 0.25])
    out = be.winches.command(cmd)
    np.testing.assert_allclose(out, cmd * vmax, rtol=1e-15)
    np.testing.assert_array_equal(be.winches.plant.cmd, out)
    be.close()
    np.testing.assert_array_equal(be.winches.plant.cmd, np.zeros(8))
    assert be.winches.enabled is False


# ------------------------------------------------------------ camera base


def test_camera_passes_a_good_measurement_and_none():
    m = measurement()
    assert FakeCamera(m).measure() is m
    assert FakeCamera(None).measure() is None


@pytest.mark.parametrize("where", ["cTo", "center_xy", "center_px"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_camera_treats_a_non_finite_measurement_as_none(where, bad):
    m = measurement()
    arr = getattr(m, where).astype(float).copy()
    arr.flat[1] = bad
    setattr(m, where, arr)
    assert FakeCamera(m).measure() is None


# ---------------------------------------------------------------- backend


def test_backend_close_calls_everything_and_reraises_the_first_error():
    calls = []

    class W:
        def stop(self):
            calls.append("winches")
            raise ValueError("first")

    class C:
        def close(self):
            calls.append("camera")
            raise KeyError("second")

    def hook_ok():
        calls.append("hook1")

    def hook_bad():
        calls.append("hook2")
        raise OSError("third")

    def hook_last():
        calls.append("hook3")

    be = Backend("t", W(), C(), FakeClock(), close_hooks=[hook_ok, hook_bad, hook_last])
    with pytest.raises(ValueError, match="first"):
        be.close()
    assert calls == ["winches", "camera", "hook1", "hook2", "hook3"]


def test_backend_close_reraises_a_later_error_when_the_first_closes_succeed():
    cam = FakeCamera()
    seen = []

    def bad():
        raise OSError("hook")

    be = Backend("t", RecWinches(), cam, FakeClock(), close_hooks=[bad, lambda: seen.append(1)])
    be.winches.enable()
    with pytest.raises(OSError, match="hook"):
        be.close()
    assert cam.closed == 1 and seen == [1] and be.winches.enabled is False


def test_backend_close_is_idempotent():
    w, cam, hooked = RecWinches(), FakeCamera(), []
    be = Backend("t", w, cam, FakeClock(), close_hooks=[lambda: hooked.append(1)])
    w.enable()
    be.close()
    be.close()
    assert w.enabled is False
    assert len(w.sent) == 1  # one zero command, from the first close
    assert hooked == [1]


# --------------------------------------------------------------- registry


def test_sim_is_available_and_creates_a_backend():
    assert "sim" in adapter.available()
    assert adapter.spec("sim").kind == "sim"
    cfg = config.build(controller="classic", seed=0)
    be = adapter.create(cfg)
    assert be.name == "sim" and isinstance(be.winches, Winches) and isinstance(be.camera, Camera)
    assert be.truth is not None


def test_unknown_spec_lists_the_known_names():
    with pytest.raises(ProfileError) as ei:
        adapter.spec("nosuch")
    assert "nosuch" in str(ei.value) and "sim" in str(ei.value)


@pytest.mark.parametrize(
    "data, field",
    [
        ({"kind": "sim", "bogus": 1}, "adapters.sim.bogus"),
        ({"bogus": 1}, "adapters.sim.bogus"),
        ({"noise": {"bogus": 1}}, "adapters.sim.noise.bogus"),
        ({"substeps": 0}, "adapters.sim.substeps"),
        ({"kind": "nosuch"}, "adapters.sim.kind"),
    ],
)
def test_validate_config_names_the_field(data, field):
    with pytest.raises(ProfileError) as ei:
        adapter.validate_config("sim", data, file="robot.yaml")
    assert ei.value.field == field
    assert ei.value.file == "robot.yaml"
    assert str(ei.value).startswith(f"robot.yaml: {field}: ")


def test_validate_config_of_a_non_mapping():
    with pytest.raises(ProfileError) as ei:
        adapter.validate_config("sim", ["lag"])
    assert ei.value.field == "adapters.sim"


def test_resolve_config_gives_profile_values_or_the_kind_defaults():
    got = adapter.resolve_config(registry.validate_sections({"sim": {"substeps": 7, "lag": False}}), "sim")
    assert got.substeps == 7 and got.lag is False
    d = adapter.resolve_config({}, "sim")  # registered but absent from the profile
    assert d.kind == "sim" and d.lag is True and d.substeps == 1
    assert (d.noise.center_px, d.noise.translation_rel, d.noise.rotation_deg) == (0.1, 0.001, 0.03)
    with pytest.raises(ProfileError) as ei:
        adapter.resolve_config(registry.validate_sections({"mine": {"kind": "sim"}}), "nosuch")
    assert "mine" in str(ei.value) and "sim" in str(ei.value)


def test_resolve_config_of_a_profile_name_with_another_kind():
    got = adapter.resolve_config(registry.validate_sections({"fast": {"kind": "sim", "substeps": 3}}), "fast")
    assert got.kind == "sim" and got.substeps == 3


class FakeEntryPoint:
    def __init__(self, name, value, load):
        self.name, self.value, self.group = name, value, adapter.ENTRY_POINT_GROUP
        self._load = load
        self.loads = 0

    def load(self):
        self.loads += 1
        return self._load()


def _patch_entry_points(monkeypatch, eps):
    groups = []

    def fake(**kw):
        groups.append(kw.get("group"))
        return [e for e in eps if kw.get("group") == adapter.ENTRY_POINT_GROUP]

    monkeypatch.setattr(registry, "entry_points", fake)
    return groups


@pytest.fixture
def plugin(monkeypatch):
    """A third-party backend 'fake' published through the entry-point group."""
    mod = types.ModuleType("fake_cdpr_plugin")

    class FakeConfig(BaseModel):
        model_config = ConfigDict(extra="forbid")
        kind: Literal["fake"] = "fake"
        gain: float = 1.5

    created = []

    def create(run, cfg):
        created.append((run, cfg))
        return Backend("fake", RecWinches(n=len(run.robot.geometry.exit_points_m)), FakeCamera(), FakeClock())

    mod.FakeConfig, mod.create, mod.created = FakeConfig, create, created
    monkeypatch.setitem(sys.modules, "fake_cdpr_plugin", mod)
    spec = AdapterSpec(
        "fake", config="fake_cdpr_plugin:FakeConfig", factory="fake_cdpr_plugin:create", description="test"
    )
    groups = _patch_entry_points(monkeypatch, [FakeEntryPoint("fake", "fake_cdpr_plugin:SPEC", lambda: spec)])
    return types.SimpleNamespace(mod=mod, spec=spec, groups=groups)


def test_entry_point_backend_is_discovered_and_used(plugin):
    specs = adapter.available()
    assert "fake" in specs and "sim" in specs
    assert specs["fake"] is plugin.spec
    assert plugin.groups and set(plugin.groups) == {"cdprctl.adapters"}
    assert adapter.spec("fake") is plugin.spec
    assert adapter.config_model("fake") is plugin.mod.FakeConfig
    assert adapter.resolve_config({}, "fake").gain == 1.5
    with pytest.raises(ProfileError) as ei:
        adapter.validate_config("fake", {"gian": 2.0})
    assert ei.value.field == "adapters.fake.gian"

    cfg = config.build(controller="classic", seed=0, adapter="fake").with_adapter_settings("fake", {"gain": 4.0})
    be = adapter.create(cfg)
    assert be.name == "fake"
    run, acfg = plugin.mod.created[-1]
    assert run is cfg and isinstance(acfg, plugin.mod.FakeConfig) and acfg.gain == 4.0


def test_entry_point_that_fails_to_load_is_an_adapter_error(monkeypatch):
    def boom():
        raise ImportError("No module named 'cv3'")

    _patch_entry_points(monkeypatch, [FakeEntryPoint("broken", "broken_pkg:SPEC", boom)])
    with pytest.raises(AdapterError) as ei:
        adapter.available()
    assert "broken" in str(ei.value)
    with pytest.raises(AdapterError):
        adapter.spec("sim")


def test_entry_point_that_is_not_a_spec_is_an_adapter_error(monkeypatch):
    _patch_entry_points(monkeypatch, [FakeEntryPoint("odd", "odd_pkg:thing", lambda: object())])
    with pytest.raises(AdapterError) as ei:
        adapter.available()
    assert "odd" in str(ei.value)


def test_spec_whose_module_does_not_import_is_an_adapter_error(monkeypatch):
    spec = AdapterSpec("ghost", config="no_such_module_xyz:Config", factory="no_such_module_xyz:create")
    _patch_entry_points(monkeypatch, [FakeEntryPoint("ghost", "ghost:SPEC", lambda: spec)])
    assert "ghost" in adapter.available()
    with pytest.raises(AdapterError) as ei:
        adapter.config_model("ghost")
    assert "no_such_module_xyz" in str(ei.value)


def test_a_flagged_fault_stops_enable_before_any_drive_is_touched():
    w = RecWinches()
    w.flag_fault("drive 3: EMCY 0x2310")
    with pytest.raises(SafetyStop, match="EMCY 0x2310"):
        w.enable()
    assert not w.enabled and w.events == []
    w.stop()  # nothing was enabled: no command goes out
    assert w.events == ["disable"]


# ------------------------------------------------------- composed backends


class Part:
    """A device that records its close calls and may raise on the first one."""

    def __init__(self, log: list, name: str, fail: bool = False):
        self.log, self.name, self.fail = log, name, fail

    def stop(self):
        self.close()

    def close(self):
        self.log.append(self.name)
        if self.fail:
            self.fail = False
            raise RuntimeError(f"{self.name} failed")


def composed(log: list, fail: str = "") -> tuple[Backend, Backend]:
    """A camera backend's camera paired with other winches, as the canopen factory pairs them."""
    cam = Backend(
        "v4l",
        Part(log, "v4l winches", fail == "v4l winches"),
        Part(log, "camera", fail == "camera"),
        FakeClock(),
        close_hooks=[lambda: log.append("camera hook")],
    )
    both = Backend("acrobot", Part(log, "can winches", fail == "can winches"), cam.camera, FakeClock(), parts=[cam])
    return both, cam


def test_backend_is_a_context_manager_that_closes_on_error():
    w, cam = RecWinches(), FakeCamera()
    with pytest.raises(KeyError):
        with Backend("t", w, cam, FakeClock()) as be:
            w.enable()
            raise KeyError("inside")
    assert be.closed and cam.closed == 1 and w.enabled is False and w.events[-1] == "disable"


def test_composed_backend_closes_every_part_once():
    log: list = []
    both, cam = composed(log)
    with both:
        pass
    assert log == ["can winches", "v4l winches", "camera", "camera hook"]  # the shared camera once, by its owner
    assert both.closed and cam.closed
    both.close()
    cam.close()
    assert len(log) == 4


@pytest.mark.parametrize("fail", ["can winches", "camera", "v4l winches"])
def test_composed_backend_closes_the_rest_when_a_part_raises(fail):
    log: list = []
    both, cam = composed(log, fail)
    with pytest.raises(RuntimeError, match=fail):
        both.close()
    assert sorted(log) == sorted(["can winches", "camera", "v4l winches", "camera hook"])
    both.close()  # idempotent: nothing is closed twice, the error is not raised again
    assert len(log) == 4


def test_a_part_closed_first_is_not_closed_again_by_the_whole():
    log: list = []
    both, cam = composed(log)
    cam.close()
    both.close()
    assert log == ["v4l winches", "camera", "camera hook", "can winches"]


# ----------------------------------------------------- configuration layers


def _imports(module: str) -> set[str]:
    """The cdprctl modules ``module`` imports anywhere in its file (functions too), but not for type checking."""
    import ast
    import importlib.util

    path = importlib.util.find_spec(module).origin
    tree = ast.parse(open(path, encoding="utf-8").read())
    typing_only = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING"
        for n in ast.walk(node)
    }
    package = module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    filter(None, [package.rsplit(".", node.level - 1)[0] if node.level > 1 else package, node.module])
                )
            found |= {base, *(f"{base}.{a.name}" for a in node.names)}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names}

    def is_module(name: str) -> bool:
        try:
            return importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:  # a name imported from a module, not a module
            return False

    return {m for m in found if m.startswith("cdprctl.") and is_module(m)} - {module}


def test_registry_is_a_leaf_and_the_configuration_layers_have_no_cycle():
    assert _imports("cdprctl.errors") == set()
    assert _imports("cdprctl.settings.registry") == {"cdprctl.errors"}
    assert "cdprctl.adapter" not in _imports("cdprctl.settings.profiles") | _imports("cdprctl.settings.config")
    assert "cdprctl.settings.config" not in _imports("cdprctl.settings.profiles") | _imports(
        "cdprctl.settings.registry"
    )
    assert "cdprctl.settings.profiles" not in _imports("cdprctl.settings.registry") | _imports("cdprctl.adapter")


def test_profile_sections_are_the_typed_configs_of_their_kind():
    from cdprctl_adapters.canopen.config import CanopenConfig, HilConfig
    from cdprctl_adapters.sim.config import SimConfig
    from cdprctl_adapters.v4l.config import V4LConfig

    sections = config.build(adapter="hil").robot.adapters
    assert {n: type(s) for n, s in sections.items()} == {
        "sim": SimConfig,
        "acrobot": CanopenConfig,
        "v4l": V4LConfig,
        "hil": HilConfig,
    }
    assert sections["acrobot"].camera == "v4l" and sections["acrobot"].drives[7].direction == -1


def test_with_adapter_settings_validates_and_leaves_the_original_alone():
    cfg = config.build()
    lagless = cfg.with_adapter_settings("sim", {"lag": False})
    assert lagless.robot.adapters["sim"].lag is False and cfg.robot.adapters["sim"].lag is True
    with pytest.raises(ProfileError) as ei:
        cfg.with_adapter_settings("sim", {"substeps": 0})
    assert ei.value.field == "adapters.sim.substeps"


def test_a_kind_without_defaults_and_without_a_section_names_the_sections_of_that_kind():
    with pytest.raises(ProfileError) as ei:
        config.build(adapter="canopen")
    msg = str(ei.value)
    assert ei.value.field == "--adapter" and "interface" in msg and "--adapter acrobot" in msg
