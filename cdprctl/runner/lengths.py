"""Cable lengths and poses for the operator's commands: forward kinematics and the drives' length offsets.

The CAN winches turn encoder counts into cable lengths with each drive's
``length_offset_m`` (``adapters.NAME.drives[i]``, see
:class:`cdprctl_adapters.canopen.config.DriveConfig`): ``l = length_offset_m
+ direction · counts · m_per_count``. ``hw set-lengths`` puts the platform at a
known pose, reads the lengths the drives give with the current offsets and
moves each offset by the difference to the length the geometry gives at that
pose (:func:`length_offsets`); :func:`write_profile_with_offsets` writes the
result as a new robot profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import InputError
from ..geometry import forward, kinematics
from ..settings.profiles import RobotProfile
from ..settings.yamlio import SafeDumper

#: Solver iterations of :func:`forward_kinematics` at most.
FK_ITERATIONS = 50


@dataclass
class FkResult:
    """The pose whose cable lengths best fit measured ones, and how well they fit."""

    bTp: np.ndarray
    residual_m: float  #: largest |l(bTp) − l_measured| over the cables
    iterations: int


def forward_kinematics(
    cables: kinematics.CableGeometry, lengths: np.ndarray, guess: np.ndarray, tol_m: float = 1e-10
) -> FkResult:
    """The platform pose whose cable lengths are closest (least squares) to ``lengths``, from ``guess``.

    :func:`cdprctl.geometry.forward.solve` (Levenberg–Marquardt on SE(3)), stopped when a step is below
    ``tol_m``; the residual reported is the largest over the cables.
    """
    target = np.asarray(lengths, dtype=float)
    sol = forward.solve(cables, target, guess, max_iterations=FK_ITERATIONS, step_tolerance=tol_m)
    ok = bool(np.isfinite(sol.bTp).all())
    residual = float(np.abs(cables.lengths(sol.bTp) - target).max()) if ok else math.inf
    return FkResult(sol.bTp, residual, sol.iterations)


@dataclass
class Location:
    """Where cable lengths put the platform: the fit of every cable and, when some are slack, of the taut ones.

    A slack cable's paid-out length is longer than the geometric one: with
    elastic cables the lengths then fit no rigid pose, while the taut cables
    (six or more) still fit the pose the platform hangs at.
    """

    fit: FkResult  #: all cables
    taut_fit: FkResult | None  #: the taut cables only (None: none slack, tensions unknown, or fewer than six taut)
    slack: list[int]  #: 0-based indices of the slack cables (tensions known; empty otherwise)
    slack_m: list[float]  #: how much longer each slack cable's length is than the geometric one at ``taut_fit``
    tensions: np.ndarray | None

    def fits(self, tol_m: float) -> bool:
        """Whether all the lengths fit one pose within ``tol_m``."""
        return self.fit.residual_m <= tol_m

    def taut_fits(self, tol_m: float) -> bool:
        """Whether some cables are slack and the taut ones fit one pose within ``tol_m``."""
        return self.taut_fit is not None and self.taut_fit.residual_m <= tol_m

    def slack_text(self) -> str:
        """``cables 3 (0.00 N, 12.3 mm), 7 (…)``: the slack cables with their tensions and slack."""
        if not self.slack:
            return "no cable slack"
        parts = []
        for i, extra in zip(self.slack, self.slack_m or [math.nan] * len(self.slack)):
            tau = f"{self.tensions[i]:.2f} N" if self.tensions is not None else "?"
            parts.append(f"{i + 1} ({tau}" + (f", {extra * 1000:.1f} mm slack)" if math.isfinite(extra) else ")"))
        return ("cable " if len(parts) == 1 else "cables ") + ", ".join(parts)


def locate(
    cables: kinematics.CableGeometry,
    lengths: np.ndarray,
    tensions: np.ndarray | None,
    guess: np.ndarray,
    taut_above_n: float = 0.0,
) -> Location:
    """The pose ``lengths`` fit (:func:`forward_kinematics`) and, where ``tensions`` say that some cables are slack
    (at or below ``taut_above_n``), the pose the six or more taut ones fit, with each slack cable's slack there."""
    lengths = np.asarray(lengths, dtype=float)
    fit = forward_kinematics(cables, lengths, guess)
    if tensions is None or not np.isfinite(tensions).all():
        return Location(fit, None, [], [], None)
    slack = [int(i) for i in np.flatnonzero(tensions <= taut_above_n)]
    taut = np.setdiff1d(np.arange(cables.m), slack)
    if not slack or len(taut) < 6:
        return Location(fit, None, slack, [], tensions)
    sub = kinematics.CableGeometry(cables.a[taut], cables.b[taut])
    taut_fit = forward_kinematics(sub, lengths[taut], fit.bTp)
    geometric = cables.lengths(taut_fit.bTp)
    return Location(fit, taut_fit, slack, [float(lengths[i] - geometric[i]) for i in slack], tensions)


def length_offsets(current_offsets: np.ndarray, read_lengths: np.ndarray, pose_lengths: np.ndarray) -> np.ndarray:
    """New ``length_offset_m`` per drive so that the drives read ``pose_lengths`` where they now read ``read_lengths``.

    A length read is ``offset + direction · counts · m_per_count``: keeping
    the counts, the offset moves by exactly the length's error.
    """
    return np.asarray(current_offsets, dtype=float) + (np.asarray(pose_lengths) - np.asarray(read_lengths))


def check_profile_target(path: Path, force: bool) -> None:
    """Refuse to write a robot profile over a shipped one, over a file cdprctl did not write, over an existing
    file without ``force``, or where it cannot be made (:func:`cdprctl.outputs.check_file_target`).

    A missing folder is fine: the writers create it (:func:`write_profile`).
    """
    from ..outputs import check_file_target

    check_file_target(path, force=force, field="--write", make_folder=True)


def profile_with_offsets(robot: RobotProfile, adapter: str, offsets: np.ndarray) -> RobotProfile:
    """``robot`` with the drives of ``adapters.<adapter>`` given these length offsets (validated again).

    For the simulated robot (kind ``sim``) the offsets are its encoders' ``encoders.offset_m``, one per cable.
    """
    data: dict[str, Any] = robot.model_dump(mode="json")
    section = data["adapters"].get(adapter)
    if section is not None and section.get("kind") == "sim":
        # the simulated encoders read l + offset_m: the offset homing sets on the robot's drives
        section["encoders"] = {**(section.get("encoders") or {}), "offset_m": [float(v) for v in offsets]}
        return RobotProfile.model_validate(data)
    if section is None or "drives" not in section:
        raise InputError(f"adapter '{adapter}' has no drives in the robot profile", field="--adapter")
    for drive, offset in zip(section["drives"], offsets.tolist()):
        drive["length_offset_m"] = float(offset)
    return RobotProfile.model_validate(data)


def write_profile_with_offsets(
    path: Path, robot: RobotProfile, adapter: str, offsets: np.ndarray, header: str, force: bool = False
) -> RobotProfile:
    """Write ``robot`` with the new offsets to ``path`` (atomically) as a full robot profile; returns it."""
    new = profile_with_offsets(robot, adapter, offsets)
    write_profile(path, new.model_dump(mode="json"), header, force=force)
    return new


def write_profile(path: Path, data: dict[str, Any], header: str, force: bool = False) -> None:
    """Write profile ``data`` as YAML to ``path`` (atomically, its folder created), ``header`` as comments.

    Without ``force`` nothing is replaced, not even a file another process
    wrote meanwhile (:func:`cdprctl.outputs.write_file`).
    """
    from ..outputs import write_file

    text = yaml.dump(data, Dumper=SafeDumper, sort_keys=False, allow_unicode=True)
    comment = "".join(f"# {line}\n" for line in header.splitlines())
    path.parent.mkdir(parents=True, exist_ok=True)
    write_file(path, comment + text, force=force, field="--write")
