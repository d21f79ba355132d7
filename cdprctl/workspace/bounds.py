"""The perturbation bounds of the workspace maps: bounds profiles by name, from a perturbation profile, and sampled."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..settings.config import load_option
from ..settings.profiles import BoundsProfile, GeometryBounds, Magnitudes, load, shipped_names
from . import stability


def shipped_bounds() -> list[str]:
    """Names of the shipped bounds profiles."""
    return shipped_names("bounds")


def load_bounds(name_or_path: str | Path) -> BoundsProfile:
    """A bounds profile by shipped name (``none``, ``fig5b``, ``fig5c``) or path; errors name file and field."""
    return load_option(lambda name: load("bounds", name), name_or_path, "--bounds")


def bounds_from_perturbation(perturbation: Any, criterion: str = "camera") -> BoundsProfile:
    """Bounds with the magnitudes of a perturbation profile, in any direction, at constant orientation."""
    p = perturbation
    return BoundsProfile(
        name=f"from-{p.name}",
        pose_estimate=Magnitudes(
            translation_m=p.initial_pose.translation_m, rotation_deg=abs(p.initial_pose.rotation_deg)
        ),
        hand_eye=Magnitudes(translation_m=p.hand_eye.translation_m, rotation_deg=abs(p.hand_eye.rotation_deg)),
        geometry=GeometryBounds(exit_point_m=p.geometry.exit_point_m, anchor_point_m=p.geometry.anchor_point_m),
        criterion=criterion,
    )


def perturbation_bounds(bounds: BoundsProfile, m: int) -> stability.PerturbationBounds:
    """The perturbation bounds D of a bounds profile (magnitudes in m and rad)."""
    return stability.PerturbationBounds(
        (
            bounds.pose_estimate.translation_m,
            math.radians(bounds.pose_estimate.rotation_deg),
            bounds.hand_eye.translation_m,
            math.radians(bounds.hand_eye.rotation_deg),
        ),
        exit_point_m=bounds.geometry.exit_point_m,
        anchor_point_m=bounds.geometry.anchor_point_m,
        m=m,
        seed=bounds.seed,
    )


def perturbations_for(bounds: BoundsProfile, m: int, samples: int | None = None) -> stability.Perturbations:
    """The sampled perturbation set of a bounds profile."""
    return perturbation_bounds(bounds, m).sample(samples or bounds.samples)
