"""A believed robot profile: a true one with model errors like the paper's V2, for testing the calibration.

The simulated robot stays the true profile (``adapters.sim.truth``); the
profile written is what a lab would believe before calibrating.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..geometry import se3
from ..servo.model import controller_model
from ..settings.profiles import PerturbationProfile, RobotProfile, TaskProfile

__all__ = ["believed_robot", "lengths_set_at"]


def believed_robot(
    truth: RobotProfile,
    truth_name: str,
    perturbation: PerturbationProfile,
    task: TaskProfile,
    seed: int,
    sim_settings: dict[str, Any] | None = None,
) -> RobotProfile:
    """``truth`` with its exit and anchor points and hand-eye off as ``perturbation`` says (directions from
    ``seed``, as a run's controller model draws them), simulated as ``truth_name`` (``adapters.sim.truth`` and,
    where the profile has one, ``adapters.hil.truth``); ``sim_settings`` are merged into its ``adapters.sim``
    section (e.g. ``{"encoders": {"reads": "geometric"}}``)."""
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
    for section in data["adapters"].values():
        if section.get("kind") == "hil":
            section["truth"] = truth_name
    return RobotProfile.model_validate(data)


def lengths_set_at(believed: RobotProfile, truth: RobotProfile, bTp: np.ndarray) -> RobotProfile:
    """``believed`` whose simulated encoders read, at pose ``bTp``, the believed model's cable lengths there.

    What ``cdprctl hw set-lengths`` at a known pose does on the robot: the
    per-cable ``adapters.sim.encoders.offset_m`` become the believed minus the
    true length at ``bTp`` (on top of any offset already set), so that the
    lengths the encoders read fit ``bTp`` exactly with the believed geometry
    there — as an operator move (``hw goto``, the goto excitation) needs.
    """
    from ..runner.moves import cable_geometry

    data = believed.model_dump(mode="json")
    sim = data["adapters"]["sim"]
    enc = dict(sim.get("encoders") or {})
    m = len(believed.geometry.exit_points_m)
    old = enc.get("offset_m", 0.0)
    old = np.full(m, float(old)) if not isinstance(old, list) else np.array(old, dtype=float)
    offsets = old + cable_geometry(believed).lengths(bTp) - cable_geometry(truth).lengths(bTp)
    enc["offset_m"] = [float(v) for v in offsets]
    sim["encoders"] = enc
    return RobotProfile.model_validate(data)
