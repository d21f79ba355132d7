"""A believed robot profile: a true one with model errors like the paper's V2, for testing the calibration.

The simulated robot stays the true profile (``adapters.sim.truth``); the
profile written is what a lab would believe before calibrating.
"""

from __future__ import annotations

from typing import Any

from ..geometry import se3
from ..servo.model import controller_model
from ..settings.profiles import PerturbationProfile, RobotProfile, TaskProfile

__all__ = ["believed_robot"]


def believed_robot(
    truth: RobotProfile,
    truth_name: str,
    perturbation: PerturbationProfile,
    task: TaskProfile,
    seed: int,
    sim_settings: dict[str, Any] | None = None,
) -> RobotProfile:
    """``truth`` with its exit and anchor points and hand-eye off as ``perturbation`` says (directions from
    ``seed``, as a run's controller model draws them), simulated as ``truth_name``; ``sim_settings`` are
    merged into its ``adapters.sim`` section (e.g. ``{"encoders": {"reads": "geometric"}}``)."""
    model = controller_model(truth, task, perturbation, seed)
    data = truth.model_dump(mode="json")
    data["name"] = f"{truth.name}-believed-{perturbation.name}-s{seed}"
    data["description"] = (
        f"{truth.name} with the model errors of perturbation {perturbation.name} (seed {seed}); "
        f"simulated as {truth_name}"
    )
    data["geometry"] = {"exit_points_m": model.exit_points.tolist(), "anchor_points_m": model.anchor_points.tolist()}
    data["camera"]["hand_eye"] = [float(v) for v in se3.matrix_to_pose(model.pTc)]
    sim = dict(data["adapters"].get("sim", {"kind": "sim"}))
    sim["truth"] = truth_name
    sim.update(sim_settings or {})
    data["adapters"]["sim"] = sim
    return RobotProfile.model_validate(data)
