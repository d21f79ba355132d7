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
from typing import Any

from ..errors import SafetyStop
from ..runlog import RunLog
from ..settings.profiles import SafetySettings, WorkspaceBox


class SafetyMonitor:
    """Hold, stale, outlier, divergence, clipping and workspace checks of one run.

    ``t`` is the loop's time since the first period (s), ``tl`` the log time
    of the same instant (the hardware clock's time base).
    """

    def __init__(self, settings: SafetySettings, box: WorkspaceBox | None, tag_id: int, log: RunLog):
        self.settings = settings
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
