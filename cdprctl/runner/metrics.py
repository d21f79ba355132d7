"""Deviation metrics: how far the tag centre and the camera strayed from straight lines.

Image deviation (px): distance of the tag centre ``(u, v)`` at each step from
the segment between its first position and the desired one. 3D deviation (m):
distance of the camera position in F_b from the segment between its first
position and the goal ``bTc* = bTo · (c*To)⁻¹``. Both as max and mean over the
run, from ground truth where the backend has it (``metric_source``).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def distance_to_segment(points: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Euclidean distance of each row of ``points`` to the segment [p0, p1]."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    p0 = np.asarray(p0, dtype=float)
    d = np.asarray(p1, dtype=float) - p0
    dd = float(d @ d)
    if dd == 0.0:
        out: np.ndarray = np.linalg.norm(points - p0, axis=1)
        return out
    s = np.clip((points - p0) @ d / dd, 0.0, 1.0)
    out = np.linalg.norm(points - (p0 + s[:, None] * d), axis=1)
    return out


#: The deviation entries of metrics.json, each ``{max, mean}``: of the tag centre in the image (px), of the camera (m).
DEVIATIONS: tuple[str, str] = ("image_deviation_px", "camera_deviation_m")


def deviation(points: np.ndarray, start: np.ndarray, goal: np.ndarray) -> dict[str, float]:
    """``{max, mean}`` distance of a trajectory to the segment from ``start`` to ``goal``."""
    d = distance_to_segment(points, start, goal)
    return {"max": float(d.max()), "mean": float(d.mean())}


def run_metrics(
    *,
    status: str,
    stop_reason: str,
    controller: str,
    perturbation: str,
    seed: int,
    adapter: str,
    iterations: int,
    duration_s: float,
    final_error_norm: float,
    tag_center_px: np.ndarray | list[np.ndarray],
    desired_center_px: np.ndarray,
    camera_position: np.ndarray | list[np.ndarray],
    goal_camera_position: np.ndarray,
    metric_source: str,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``metrics.json`` document of a run (its keys are listed in the README, *What a run is*)."""
    tag_center_px = np.asarray(tag_center_px, dtype=float)
    camera_position = np.asarray(camera_position, dtype=float)
    if len(tag_center_px) >= 2:  # one sample (a run aborted at its first iteration) deviates from nothing
        img = deviation(tag_center_px, tag_center_px[0], desired_center_px)
        cam = deviation(camera_position, camera_position[0], goal_camera_position)
    else:
        img = cam = {"max": float("nan"), "mean": float("nan")}
    doc: dict[str, Any] = {
        "status": status,
        "stop_reason": stop_reason,
        "controller": controller,
        "perturbation": perturbation,
        "seed": seed,
        "adapter": adapter,
        "iterations": iterations,
        "duration_s": duration_s,
        "final_error_norm": final_error_norm,
        **dict(zip(DEVIATIONS, (img, cam))),
        "metric_source": metric_source,
    }
    if extra:
        doc.update(extra)
    return doc


def tension_metrics(
    tensions: list[np.ndarray], slack_m: list[np.ndarray] | np.ndarray, tension_min: float
) -> dict[str, Any]:
    """The tension entries of ``metrics.json`` from per-iteration cable tensions (N) and slack lengths (m).

    ``tension_n {min, max}`` over every cable and iteration; ``slack_fraction``: the share of iterations
    with any cable below ``tension_min``; ``fewest_taut_cables``: the fewest cables under tension (above
    0 N) at any iteration; ``most_slack_cable``: the cable (1-based) whose slack ``max(0, L − l)`` was the
    largest, with that slack (m); ``slack_m`` one row per iteration. Nothing without samples.
    """
    if not tensions:
        return {}
    taus = np.asarray(tensions, dtype=float)
    slack = np.asarray(slack_m, dtype=float)
    worst = np.unravel_index(int(np.argmax(slack)), slack.shape)
    return {
        "tension_n": {"min": float(taus.min()), "max": float(taus.max())},
        "slack_fraction": float((taus < tension_min).any(axis=1).mean()),
        "fewest_taut_cables": int((taus > 0.0).sum(axis=1).min()),
        "most_slack_cable": {"cable": int(worst[1]) + 1, "slack_m": float(slack[worst])},
    }


def _quaternion_angle(q1: dict[str, float], q2: dict[str, float]) -> float:
    """The angle (rad) of the rotation between two unit quaternions given as ``{x, y, z, w}``."""
    dot = abs(q1["x"] * q2["x"] + q1["y"] * q2["y"] + q1["z"] * q2["z"] + q1["w"] * q2["w"])
    return 2.0 * float(np.arccos(min(1.0, dot)))


def estimate_errors(estimates: list[dict[str, Any]], truths: list[dict[str, Any]]) -> np.ndarray:
    """Rows ``(t, position error m, rotation error rad)`` of ``/cdpr/estimate`` against ``/sim/truth`` messages.

    Samples are paired by their time stamp ``t``; a time found in only one of them is skipped.
    """
    truth_at = {m["t"]: m["platform_pose"] for m in truths}
    rows = []
    for m in estimates:
        true = truth_at.get(m["t"])
        if true is None:
            continue
        est = m["platform_pose"]
        p, q = est["position"], true["position"]
        rows.append(
            (
                m["t"],
                float(np.linalg.norm([p["x"] - q["x"], p["y"] - q["y"], p["z"] - q["z"]])),
                _quaternion_angle(est["orientation"], true["orientation"]),
            )
        )
    return np.array(rows).reshape(-1, 3)
