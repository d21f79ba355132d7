"""Tests of the simulated robot's faults (adapters/sim/faults.py) and of the camera that applies them."""

from __future__ import annotations

import numpy as np
import pytest

from cdprctl.adapter import TagMeasurement
from cdprctl_adapters.sim import faults
from cdprctl_adapters.sim.camera import SimCamera
from cdprctl_adapters.sim.config import FrozenCamera, Outlier, ReversedWinches, TagLoss


class FakeSensor:
    """A sensor whose frames are numbered: frame k has the tag at x = k."""

    def __init__(self):
        self.t = 0.0
        self.calls = 0

    def measure(self):
        self.calls += 1
        cTo = np.eye(4)
        cTo[0, 3] = float(self.calls)
        return TagMeasurement(self.t, 0, cTo, np.zeros(2), np.zeros(2))

    def attach_log(self, log):
        pass


def run_camera(fault_specs, times, dt=0.05):
    sensor = FakeSensor()
    cam = SimCamera(sensor, faults.camera_faults(fault_specs, dt))
    out = []
    for t in times:
        sensor.t = t
        m = cam.measure()
        out.append(None if m is None else m.cTo[0, 3])
    return out, sensor.calls


def test_tag_loss_delivers_nothing_in_its_window_and_does_not_measure():
    times = [0.0, 0.05, 0.1, 0.15, 0.2, 0.25]
    out, calls = run_camera([TagLoss(start_s=0.1, duration_s=0.1)], times)
    # [start, start + duration): 0.1 and 0.15 lost; the sensor is not asked then (no noise drawn)
    assert out == [1.0, 2.0, None, None, 3.0, 4.0]
    assert calls == 4


def test_tag_loss_window_tolerates_plant_times_that_are_sums_of_steps():
    f = faults.TagLossFault(TagLoss(start_s=0.3, duration_s=0.2))
    t = 0.1 + 0.1 + 0.1  # 0.30000000000000004
    assert f.replacement(t - 2e-16, None) == faults.Replaced(None)
    assert f.replacement(0.5 - 1e-12, None) is None  # the end is exclusive


def test_frozen_camera_repeats_the_last_frame_delivered():
    out, calls = run_camera([FrozenCamera(start_s=0.1)], [0.0, 0.05, 0.1, 0.15, 0.2])
    assert out == [1.0, 2.0, 2.0, 2.0, 2.0]
    assert calls == 2


def test_frozen_camera_before_any_frame_measures():
    out, calls = run_camera([FrozenCamera(start_s=0.0)], [0.0, 0.05])
    assert out == [1.0, 1.0] and calls == 1


def test_outlier_shifts_only_the_measurement_of_its_period():
    out, _ = run_camera([Outlier(at_s=0.1, translation_m=0.2)], [0.0, 0.05, 0.1, 0.15])
    assert out == [1.0, 2.0, pytest.approx(3.2), 4.0]


def test_outlier_does_not_touch_the_sensor_matrix():
    sensor = FakeSensor()
    kept = []
    orig = sensor.measure

    def measure():
        m = orig()
        kept.append(m.cTo)
        return m

    sensor.measure = measure
    cam = SimCamera(sensor, faults.camera_faults([Outlier(at_s=0.0, translation_m=0.5)], 0.05))
    m = cam.measure()
    assert m.cTo[0, 3] == 1.5 and kept[0][0, 3] == 1.0


def test_a_frozen_camera_repeats_an_outlier_it_froze_on():
    out, _ = run_camera([Outlier(at_s=0.05, translation_m=0.2), FrozenCamera(start_s=0.1)], [0.0, 0.05, 0.1])
    assert out == [1.0, pytest.approx(2.2), pytest.approx(2.2)]


def test_fault_order_decides_between_tag_loss_and_frozen_camera():
    both = [TagLoss(start_s=0.05, duration_s=1.0), FrozenCamera(start_s=0.05)]
    assert run_camera(both, [0.0, 0.05])[0] == [1.0, None]
    assert run_camera(both[::-1], [0.0, 0.05])[0] == [1.0, 1.0]


def test_camera_faults_keep_their_order_and_skip_the_winch_fault():
    specs = [
        Outlier(at_s=1.0),
        ReversedWinches(start_s=1.0),
        TagLoss(start_s=0.0, duration_s=1.0),
        FrozenCamera(start_s=2.0),
    ]
    kinds = [type(f) for f in faults.camera_faults(specs, 0.05)]
    assert kinds == [faults.OutlierFault, faults.TagLossFault, faults.FrozenCameraFault]


def test_reversal_starts_at_the_earliest_reversed_winches_fault():
    assert faults.reversal([TagLoss(start_s=0.0, duration_s=1.0)]) is None
    r = faults.reversal([ReversedWinches(start_s=2.0), ReversedWinches(start_s=1.0)])
    assert r is not None and not r.active(0.999) and r.active(1.0 - 1e-12) and r.active(5.0)
