"""The run loop's safety monitor: what makes the robot hold still or stop.

One object per run holds the state the checks need (since when the tag is
lost, when the camera's timestamp last advanced, the last accepted
features, the best error norm so far, whether commands are being clipped)
and logs each change of state once. A check that must end the run raises
:class:`~cdprctl.errors.SafetyStop`; the loop turns it into a safe stop.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from typing import Any

import numpy as np

from ..adapter import Truth, WinchState
from ..errors import SafetyStop
from ..geometry.kinematics import CableGeometry
from ..runlog import RunLog
from ..settings.profiles import Cables, SafetySettings, WorkspaceBox


class SafetyMonitor:
    """Hold, stale, outlier, divergence, clipping, workspace and tension checks of one run.

    ``t`` is the loop's time since the first period (s), ``tl`` the log time
    of the same instant (the hardware clock's time base).
    """

    def __init__(
        self,
        settings: SafetySettings,
        box: WorkspaceBox | None,
        tag_id: int,
        log: RunLog,
        cables: Cables | None = None,
        model: CableGeometry | None = None,
    ):
        self.settings = settings
        self.tension_guard = TensionGuard(settings, cables, model) if cables is not None and model is not None else None
        self.box = box
        self.tag_id = tag_id
        self.log = log
        self.lost_since: float | None = None  # start of the current hold, None while the tag is seen
        self.last_meas_t = -math.inf  # newest camera timestamp seen ...
        self.fresh_at = 0.0  # ... and the loop time it first appeared
        self.last_s: list[float] | None = None  # features of the last accepted measurement
        self.best_norm = math.inf
        self.above_since: float | None = None
        self.clipping = False

    @property
    def holding(self) -> bool:
        """True while the robot holds still for want of a valid measurement."""
        return self.lost_since is not None

    def check_workspace(self, position: dict[str, float]) -> None:
        """Stop when the pose estimate's position ``{x, y, z}`` left the workspace box."""
        box = self.box
        if box is None:
            return
        lo, hi = box.min_m, box.max_m
        x, y, z = position["x"], position["y"], position["z"]
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            raise SafetyStop(f"platform pose estimate ({x:.3f}, {y:.3f}, {z:.3f}) m left the workspace box")

    def fresh(self, t: float, tl: float, meas: Any) -> bool:
        """Whether a measurement (with a timestamp ``meas.t``) is recent enough to use.

        Stale: its timestamp has not advanced for ``max_measurement_age_s``
        (a frozen camera). Logged once per hold.
        """
        if meas.t > self.last_meas_t:
            self.last_meas_t, self.fresh_at = meas.t, t
        age = t - self.fresh_at
        if age >= self.settings.max_measurement_age_s:
            if self.lost_since is None:
                self.log.log(tl, "WARNING", f"stale measurement: the camera's newest frame is {age:.2f} s old")
            return False
        return True

    def plausible(self, tl: float, s: list[float]) -> bool:
        """Whether features ``s`` are within ``max_feature_jump`` (max-norm) of the last accepted ones."""
        last = self.last_s
        if last is None:
            return True
        # on floats: cheaper than numpy on 6 entries
        jump = max(map(abs, map(operator.sub, s, last)))
        if jump > self.settings.max_feature_jump:
            self.log.log(
                tl,
                "WARNING",
                f"measurement rejected: features jumped {jump:.3g} (limit {self.settings.max_feature_jump:g})",
            )
            return False
        return True

    def hold(self, t: float, tl: float) -> None:
        """No valid measurement at ``t``: start or continue a hold; stop after ``tag_loss_timeout_s``."""
        if self.lost_since is None:
            self.lost_since = t
            self.log.log(tl, "WARNING", "no valid tag measurement: holding still")
        held = t - self.lost_since
        if held >= self.settings.tag_loss_timeout_s:
            raise SafetyStop(
                f"tag {self.tag_id} not detected for {held:.2f} s (limit {self.settings.tag_loss_timeout_s:g} s)"
            )

    def accept(self, t: float, tl: float, s: list[float]) -> None:
        """Features ``s`` are used at ``t``: end a hold and remember them for the outlier test."""
        if self.lost_since is not None:
            self.log.log(tl, "INFO", f"tag measurement back after {t - self.lost_since:.2f} s")
            self.lost_since = None
        self.last_s = s

    def check_progress(self, t: float, err_norm: float) -> None:
        """Stop when ``‖s − s*_fin‖`` stays ``divergence_margin`` above its best for ``divergence_time_s``."""
        if err_norm < self.best_norm:
            self.best_norm, self.above_since = err_norm, None
        elif err_norm > self.best_norm + self.settings.divergence_margin:
            if self.above_since is None:
                self.above_since = t
            if t - self.above_since >= self.settings.divergence_time_s:
                raise SafetyStop(
                    f"diverging: ||s - s*_fin|| = {err_norm:.3g}, above its best {self.best_norm:.3g} "
                    f"by more than {self.settings.divergence_margin:g} for {t - self.above_since:.2f} s"
                )
        else:
            self.above_since = None

    def note_clipping(self, tl: float, clipped: bool) -> bool:
        """Record whether the last command was clipped to the speed limit; log each change. Returns it."""
        if clipped != self.clipping:
            self.clipping = clipped
            self.log.log(
                tl,
                "WARNING" if clipped else "INFO",
                "cable velocity command clipped to the speed limit"
                if clipped
                else "cable velocities within limits again",
            )
        return clipped

    def check_tensions(
        self,
        t: float,
        reading: WinchState,
        truth: Truth | None,
        bTp_hat: np.ndarray,
        lengths_hat: np.ndarray | None = None,
    ) -> None:
        """The :class:`TensionGuard` on the period's winch reading (nothing where tensions are unknown).

        The cables' geometric lengths are the truth's where the backend has it (``sim``, ``hil``), else the
        model's at the pose estimate ``bTp_hat``: ``lengths_hat`` where the caller already has them at that
        pose (the control step's ``jacobian_and_lengths``), computed here otherwise (a hold).
        """
        guard = self.tension_guard
        if reading.tensions is None or guard is None:
            return
        if truth is not None:
            geometric = truth.cable_lengths
        else:
            geometric = guard.model.lengths(bTp_hat) if lengths_hat is None else lengths_hat
        guard.check(t, reading, geometric)


class TensionGuard:
    """Stops a run whose cables no longer hold the platform as they should, from the winches' tensions.

    Three conditions, each a safety stop once it has held for
    ``tension_periods`` control periods in a row: fewer than
    ``min_taut_cables`` cables taut (tension above ``taut_above_n``: with
    fewer than six the platform is not fully constrained and can swing), a
    tension above ``cables.tension_max_n``, a slack cable whose paid-out length
    (the winch reading) exceeds its geometric length by more than
    ``max_slack_m``.

    Tensions say that a cable is slack, not by how much: the slack length
    needs the geometric length, which a simulation knows (its truth) and
    hardware does not. There the model's length at the pose estimate stands
    in, so the slack test is only as good as model and estimate (a
    perturbation of the model by centimetres moves it by as much); the
    taut-cable and overload tests need the tensions only. Not the
    controller's own prediction of the length (the integral of its commands),
    which agrees with the reading by construction, whatever the slack.

    The simulations keep the truth's lengths on purpose. With the model's at
    the pose estimate instead, on the elastic plant (EA = 7e4 N) the paper's
    six perturbed runs (classic, tracking, smooth × V1, V2) stop within
    their first 0.4 s on 62–130 mm of apparent slack, which is the
    perturbation's length error, not slack; measured from each cable's
    offset at its first taut reading instead, the test sees no slack where
    the truth has 37 mm (V1), because the paper's ``integrate`` estimate
    moves the model's lengths by the very commands the winches integrate, and
    a stuck winch 2 ends on tag loss instead of on its 50 mm slack cable 4.
    """

    def __init__(self, settings: SafetySettings, cables: Cables, model: CableGeometry):
        self.min_taut = settings.min_taut_cables
        self.max_slack = settings.max_slack_m
        self.periods = settings.tension_periods
        self.taut_above, self.tension_max = settings.taut_above_n, cables.tension_max_n
        self.model = model
        self.slack_m = [0.0] * model.m  # each slack cable's slack length (m) at the last check (0 while taut)
        self.count = {"taut": 0, "over": 0, "slack": 0}  # periods in a row each condition has held

    def check(self, t: float, reading: WinchState, geometric: np.ndarray) -> None:
        """Update the conditions with the reading of the period at ``t`` and the cables' geometric lengths
        then; raise SafetyStop once one has persisted."""
        taus_a = reading.tensions
        assert taus_a is not None
        # one pass on lists of floats: a quarter of the cost of numpy's calls on eight entries, every period
        taus = taus_a.tolist()
        above, tension_max, max_slack = self.taut_above, self.tension_max, self.max_slack
        slack_m = []
        n_slack, over, long = 0, False, False
        for tau, paid, geo in zip(taus, reading.lengths.tolist(), geometric.tolist()):
            if tau > tension_max:
                over = True
            if tau <= above:  # (an unknown, NaN, tension counts as taut, as it is not at or below)
                n_slack += 1
                if paid > geo:
                    slack = paid - geo
                    slack_m.append(slack)
                    if slack > max_slack:
                        long = True
                    continue
            slack_m.append(0.0)
        self.slack_m = slack_m
        n_taut = len(taus) - n_slack
        count = self.count
        if n_taut < self.min_taut:
            self._persist("taut", t, self._too_few, n_taut, taus, slack_m)
        elif count["taut"]:
            count["taut"] = 0
        if over:
            self._persist("over", t, self._overload, n_taut, taus, slack_m)
        elif count["over"]:
            count["over"] = 0
        if long:
            self._persist("slack", t, self._too_slack, n_taut, taus, slack_m)
        elif count["slack"]:
            count["slack"] = 0

    def _persist(
        self,
        name: str,
        t: float,
        reason: Callable[[int, list[float], list[float]], str],
        n_taut: int,
        taus: list[float],
        slack_m: list[float],
    ) -> None:
        """Condition ``name`` holds this period: count it, and stop once it has held ``tension_periods``."""
        self.count[name] = n = self.count[name] + 1
        if n >= self.periods:
            raise SafetyStop(f"tension guard at t = {t:.3f} s: {reason(n_taut, taus, slack_m)} for {n} periods")

    def _too_few(self, n_taut: int, taus: list[float], slack_m: list[float]) -> str:
        slack = [i for i, tau in enumerate(taus) if tau <= self.taut_above]
        return f"{n_taut} cables taut (fewer than {self.min_taut}); slack: {_cables(slack, taus)}"

    def _overload(self, n_taut: int, taus: list[float], slack_m: list[float]) -> str:
        over = [i for i, tau in enumerate(taus) if tau > self.tension_max]
        return f"tension above {self.tension_max:g} N: {_cables(over, taus)}"

    def _too_slack(self, n_taut: int, taus: list[float], slack_m: list[float]) -> str:
        return f"slack by more than {self.max_slack * 1000:g} mm: " + ", ".join(
            f"cable {i + 1} {s * 1000:.1f} mm ({taus[i]:.2f} N)" for i, s in enumerate(slack_m) if s > self.max_slack
        )


def _cables(indices: list[int], taus: list[float]) -> str:
    """``cable 2 (0.00 N), cable 5 (0.31 N)``: cables named 1-based with their tensions."""
    return ", ".join(f"cable {i + 1} ({taus[i]:.2f} N)" for i in indices)
