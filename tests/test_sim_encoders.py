"""Tests of the simulated winches' encoder readings (adapters/sim/encoders.py, ``adapters.sim.encoders``)."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim import NOISE_OFF

from cdprctl.adapter import create
from cdprctl.errors import ProfileError
from cdprctl.settings import config


def backend(encoders=None, seed=0, noise=None):
    cfg = config.build(controller="classic", seed=seed)
    changes = {"noise": dict(NOISE_OFF if noise is None else noise)}
    if encoders is not None:
        changes["encoders"] = encoders
    return create(cfg.with_adapter_settings("sim", changes))


def moved(be, t=0.3):
    be.winches.enable()
    be.winches.command(np.linspace(-0.02, 0.02, 8))
    be.clock.wait_until(t)
    return be.winches.plant.lengths.copy()


def test_without_encoder_settings_the_winches_report_the_cable_paid_out():
    be = backend()
    paid_out = moved(be)
    np.testing.assert_array_equal(be.winches.read().lengths, paid_out)
    assert "encoders" not in config.build().robot.adapters["sim"].model_dump(
        mode="json"
    )  # and the run's config.yaml is unchanged


@pytest.mark.parametrize("offset", [0.0123, [0.001 * i - 0.003 for i in range(8)]])
def test_an_encoder_offset_is_added_to_every_reading(offset):
    be = backend({"offset_m": offset})
    paid_out = moved(be)
    np.testing.assert_allclose(be.winches.read().lengths - paid_out, np.broadcast_to(offset, (8,)), atol=1e-15)


def test_encoder_noise_has_its_sigma_is_drawn_per_reading_and_repeats_with_the_seed():
    sigma, n = 1e-4, 4000
    be = backend({"offset_m": 0.01, "noise_m": sigma}, seed=2)
    paid_out = moved(be)
    r = np.array([be.winches.read().lengths for _ in range(n)]) - paid_out
    np.testing.assert_allclose(r.std(axis=0, ddof=1), sigma, rtol=0.08)
    assert np.all(np.abs(r.mean(axis=0) - 0.01) < 4 * sigma / np.sqrt(n))
    again = backend({"offset_m": 0.01, "noise_m": sigma}, seed=2)
    moved(again)
    np.testing.assert_array_equal(np.array([again.winches.read().lengths for _ in range(5)]) - paid_out, r[:5])


def test_encoder_noise_leaves_the_plant_and_the_camera_noise_alone():
    noise = {"center_px": 0.3, "translation_rel": 0.002, "rotation_deg": 0.1}
    a, b = backend(seed=1, noise=noise), backend({"noise_m": 1e-3}, seed=1, noise=noise)
    la, lb = moved(a), moved(b)
    for _ in range(3):
        b.winches.read()
    np.testing.assert_array_equal(la, lb)
    ma, mb = a.camera.measure(), b.camera.measure()
    np.testing.assert_array_equal(ma.cTo, mb.cTo)


def test_one_offset_per_cable_or_one_for_all():
    with pytest.raises(ProfileError) as ei:
        backend({"offset_m": [0.0, 0.1]})
    assert ei.value.field == "adapters.sim.encoders.offset_m"
    with pytest.raises(ProfileError) as ei:
        backend({"noise_m": -1.0})
    assert ei.value.field == "adapters.sim.encoders.noise_m"


def test_encoder_settings_are_in_the_resolved_config_when_set():
    cfg = config.build()
    cfg = cfg.with_adapter_settings("sim", {"encoders": {"offset_m": 0.002, "noise_m": 0.0}})

    dumped = cfg.robot.adapters["sim"].model_dump(mode="json")
    assert dumped["encoders"] == {"reads": "paid_out", "offset_m": 0.002, "noise_m": 0.0}
