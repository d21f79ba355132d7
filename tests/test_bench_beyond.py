"""The per-seed comparison of benchmarks/bench_beyond.py, on hand-made metrics."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_beyond.py"
_spec = importlib.util.spec_from_file_location("bench_beyond", _PATH)
bench = importlib.util.module_from_spec(_spec)  # type: ignore[arg-type]
_spec.loader.exec_module(bench)  # type: ignore[union-attr]


def metrics(
    img_max: float,
    img_mean: float,
    cam_max: float,
    cam_mean: float,
    duration: float,
    status: str = "converged",
    clipped: int = 0,
) -> dict:
    """A metrics.json with the fields the comparison reads."""
    return {
        "status": status,
        "duration_s": duration,
        "clipped_commands": clipped,
        "image_deviation_px": {"max": img_max, "mean": img_mean},
        "camera_deviation_m": {"max": cam_max, "mean": cam_mean},
    }


def test_ratios_are_per_seed_and_the_worst_is_the_smallest():
    """Seed 0: ratios 10, 4, 5, 2; seed 1: 2, 8, 5, 6 — worst 2, 4, 5, 2 (the ratio of the means would differ)."""
    st = ("0.1", "0.2")
    res = {
        ("classic", "V1", st, 0): metrics(40.0, 20.0, 0.030, 0.010, 9.0),
        ("smooth", "V1", st, 0): metrics(4.0, 5.0, 0.006, 0.005, 7.0),
        ("classic", "V1", st, 1): metrics(10.0, 16.0, 0.020, 0.012, 8.0, clipped=3),
        ("smooth", "V1", st, 1): metrics(5.0, 2.0, 0.004, 0.002, 8.5),
        ("smooth", "V2", st, 0): metrics(1.0, 1.0, 0.001, 0.001, 60.0, status="timeout"),
    }
    c = bench.compare(res, "V1", st)
    assert c["worst"] == pytest.approx({"image max": 2.0, "image mean": 4.0, "3D max": 5.0, "3D mean": 2.0})
    assert c["mean"] == pytest.approx({"image max": 6.0, "image mean": 6.0, "3D max": 5.0, "3D mean": 4.0})
    assert (c["n"], c["converged"], c["ref_converged"], c["not_slower"]) == (2, 2, 2, 1)
    assert (c["slowest"], c["ref_slowest"], c["clipped_runs"]) == (8.5, 9.0, 1)
    assert c["worst_abs"]["image max"] == 5.0
    other = bench.compare(res, "V2", st)  # no classic run to divide by: no ratios, the status still counts
    assert (other["n"], other["converged"], other["not_slower"]) == (1, 0, 0)
    assert all(v != v for v in other["worst"].values())  # NaN
