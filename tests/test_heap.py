"""The heap frozen during a control loop (runner.heap)."""

from __future__ import annotations

import gc

from cdprctl.runner import experiment
from cdprctl.runner.heap import frozen_heap
from cdprctl.settings import config


def test_the_heap_is_frozen_inside_and_unfrozen_after_even_when_nested_or_raising():
    assert gc.get_freeze_count() == 0
    before = len(gc.get_objects())
    with frozen_heap():
        frozen = gc.get_freeze_count()
        assert frozen >= before - 100  # what existed when the block began is out of the collector's sight
        with frozen_heap():  # a move inside a run: the inner block leaves the heap frozen
            pass
        assert gc.get_freeze_count() == frozen
    assert gc.get_freeze_count() == 0
    try:
        with frozen_heap():
            raise RuntimeError("a fault in the loop")
    except RuntimeError:
        pass
    assert gc.get_freeze_count() == 0


def test_a_run_loop_runs_with_the_heap_frozen(tmp_path):
    counts: list[int] = []
    cfg = config.build()
    cfg.task.stop.timeout_s = 0.2
    experiment.run_experiment(cfg, tmp_path / "run", on_step=lambda p: counts.append(gc.get_freeze_count()))
    assert counts and min(counts) > 0
    assert gc.get_freeze_count() == 0
