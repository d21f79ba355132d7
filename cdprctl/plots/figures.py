"""Per-run figures drawn from the log: feature error, gain, camera twist, cable velocities, tensions, trajectories.

Each ``plot_*`` function draws one PNG from a :class:`~cdprctl.plots.series.RunSeries`
and returns a :class:`Drawn`: the file and the data of every labelled line as
the Axes hold it when the figure is saved (so a test can check a figure
against the log, not only that a file exists). Units on the figures: px for
the image, mm for 3D deviations, the log's SI units (m/s, rad/s, N) for
velocities and tensions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..runner.metrics import distance_to_segment
from .output import save_figure
from .series import RunSeries

__all__ = ["FIGURES", "Drawn", "few_ticks", "lines_of", "log_scale", "plot_run", "pyplot"]

#: Names of the feature components of s = [c*t_c, x_o, y_o, θu_z] and their units.
FEATURES = ("t_x (m)", "t_y (m)", "t_z (m)", "x_o", "y_o", "θu_z (rad)")
TWIST = ("v_x", "v_y", "v_z", "ω_x", "ω_y", "ω_z")


@dataclass
class Drawn:
    """A figure written: its file and, per ``"panel/label"``, the arrays of the line drawn there."""

    path: Path
    title: str
    lines: dict[str, tuple[np.ndarray, ...]] = field(default_factory=dict)


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def lines_of(fig: Any) -> dict[str, tuple[np.ndarray, ...]]:
    """The labelled lines of every Axes of ``fig``: ``"panel title/label" -> (x, y[, z])`` as drawn."""
    out: dict[str, tuple[np.ndarray, ...]] = {}
    for ax in fig.get_axes():
        panel = ax.get_title() or ax.get_ylabel()
        for line in ax.get_lines():
            label = str(line.get_label())
            if label.startswith("_"):
                continue
            data = [np.asarray(line.get_xdata(), dtype=float), np.asarray(line.get_ydata(), dtype=float)]
            if hasattr(line, "get_data_3d"):
                data = [np.asarray(v, dtype=float) for v in line.get_data_3d()]
            out[f"{panel}/{label}"] = tuple(data)
    return out


def _finish(fig: Any, path: Path, title: str) -> Drawn:
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    drawn = Drawn(path, title, lines_of(fig))
    save_figure(fig, path)
    return drawn


def _cables(ax: Any, t: np.ndarray | None, values: np.ndarray | None, style: str = "-", suffix: str = "") -> None:
    assert t is not None and values is not None  # the callers draw only the series the log holds
    for i in range(values.shape[1]):
        ax.plot(t, values[:, i], style, color=f"C{i % 10}", linewidth=1.2, label=f"cable {i + 1}{suffix}")


def _time_axes(ax: Any, title: str, ylabel: str, *, from_zero: bool = False, grid: str = "major") -> None:
    """Title, labels and grid of a panel against time (s); ``from_zero``: the y axis starts at 0."""
    ax.set_title(title)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    if from_zero:
        ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3, which=grid)


def _cable_panels(
    panels: list[tuple[str, np.ndarray | None, np.ndarray | None]], quantity: str, ylabel: str, path: Path, run: str
) -> Drawn:
    """One panel per (what, time, per-cable values) series, side by side, titled "cable <quantity>, <what>"."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.5), dpi=100, squeeze=False)
    for ax, (what, t, v) in zip(axes[0], panels):
        _cables(ax, t, v)
        _time_axes(ax, f"cable {quantity}, {what}", ylabel)
        ax.legend(fontsize=7, ncol=2)
    return _finish(fig, path, f"{run}: cable {quantity}")


def log_scale(ax: Any, values: list[np.ndarray]) -> None:
    """A log y axis from 10⁻⁵ of the largest value (an error that starts at 0 does not stretch it to 10⁻¹²)."""
    top = max((float(np.nanmax(v)) for v in values if len(v)), default=1.0)
    ax.set_yscale("log")
    if top > 0:
        ax.set_ylim(bottom=top * 1e-5, top=top * 2)


def few_ticks(ax: Any) -> None:
    """At most four ticks per axis of a 3D Axes, so that their labels do not overlap."""
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))


def plot_error(s: RunSeries, path: Path) -> Drawn | None:
    """Feature error over time: its norm (log scale) and its six components."""
    if s.error is None or s.t_control is None:
        return None
    plt = pyplot()
    fig, (ax_n, ax_c) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    norm, to_goal = s.error_norm, s.goal_error_norm
    assert norm is not None
    if to_goal is not None:
        ax_n.plot(s.t_control, to_goal, color="black", label="‖s − s*_fin‖ (to the goal)")
    ax_n.plot(s.t_control, norm, color="C3", linestyle="--", label="‖s − s*‖ (the controller's error)")
    log_scale(ax_n, [v for v in (norm, to_goal) if v is not None])
    _time_axes(ax_n, "feature error norm", "norm (mixed units)", grid="both")
    ax_n.legend(fontsize=8)
    for i, name in enumerate(FEATURES):
        ax_c.plot(s.t_control, s.error[:, i], color=f"C{i}", label=name)
    _time_axes(ax_c, "feature error components s − s*", "error (m, normalized, rad)")
    ax_c.legend(fontsize=8, ncol=2)
    return _finish(fig, path, f"{s.name}: feature error")


def plot_gain(s: RunSeries, path: Path) -> Drawn | None:
    """The control gain λ over time."""
    if s.gain is None or s.t_control is None:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(s.t_control, s.gain, color="black", label="λ")
    _time_axes(ax, "gain λ", "λ (1/s)", from_zero=True)
    return _finish(fig, path, f"{s.name}: control gain")


def plot_twist(s: RunSeries, path: Path) -> Drawn | None:
    """The commanded camera twist: translation (m/s) and rotation (rad/s) velocities."""
    if s.camera_twist is None or s.t_control is None:
        return None
    plt = pyplot()
    fig, (ax_v, ax_w) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    for i in range(3):
        ax_v.plot(s.t_control, s.camera_twist[:, i], color=f"C{i}", label=TWIST[i])
        ax_w.plot(s.t_control, s.camera_twist[:, 3 + i], color=f"C{i}", label=TWIST[3 + i])
    for ax, what, unit in ((ax_v, "translation velocity v", "m/s"), (ax_w, "rotation velocity ω", "rad/s")):
        _time_axes(ax, f"camera twist: {what}", f"{what.split()[-1]} ({unit})")
        ax.legend(fontsize=8)
    return _finish(fig, path, f"{s.name}: commanded camera twist (camera frame)")


def plot_cable_velocities(s: RunSeries, path: Path) -> Drawn | None:
    """Cable velocities: commanded (/cdpr/control or /cdpr/motion) and as the drives report them (/cdpr/winches)."""
    if s.cable_velocity_cmd is None and s.cable_velocity is None:
        return None
    panels = [
        p
        for p in (("commanded", s.t_control, s.cable_velocity_cmd), ("reported", s.t_winches, s.cable_velocity))
        if p[2] is not None
    ]
    return _cable_panels(panels, "velocities", "velocity (m/s)", path, s.name)


def plot_tensions(s: RunSeries, path: Path) -> Drawn | None:
    """Cable tensions, when /cdpr/winches or /sim/truth carry them."""
    panels = [
        p
        for p in (
            ("reported (/cdpr/winches)", s.t_winches, s.tensions),
            ("true (/sim/truth)", s.t_truth, s.truth_tensions),
        )
        if p[2] is not None
    ]
    if not panels:
        return None
    return _cable_panels(panels, "tensions", "tension (N)", path, s.name)


def plot_image_trajectory(s: RunSeries, path: Path) -> Drawn | None:
    """Tag centre in the image against the straight segment initial → desired, and its distance to it (px)."""
    tag = s.tag_px
    if tag is None:
        return None
    t, px, source = tag
    plt = pyplot()
    two = s.desired_px is not None  # a move has no desired tag centre: no deviation panel
    fig, axes = plt.subplots(1, 2 if two else 1, figsize=(13 if two else 7, 5), dpi=100, squeeze=False)
    ax, ax_d = axes[0][0], axes[0][-1]
    w, h = s.image_size
    ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, edgecolor="0.3", linewidth=1.2))
    if s.desired_px is not None:
        ax.plot(
            [px[0, 0], s.desired_px[0]],
            [px[0, 1], s.desired_px[1]],
            ":",
            color="black",
            linewidth=1.8,
            label="straight segment",
        )
        ax.plot(*s.desired_px, "X", color="black", markersize=9, label="desired")
    ax.plot(px[:, 0], px[:, 1], "-", color="C0", linewidth=1.8, label=f"tag centre ({source})")
    if source == "truth" and s.tag_px_measured is not None and len(s.tag_px_measured):
        ax.plot(
            s.tag_px_measured[:, 0],
            s.tag_px_measured[:, 1],
            ".",
            color="C1",
            markersize=2,
            label="tag centre (measured)",
        )
    ax.plot(*px[0], "o", color="black", markersize=6, label="initial")
    ax.set_xlim(-0.03 * w, 1.03 * w)
    ax.set_ylim(1.03 * h, -0.03 * h)  # v grows downwards, as in the image
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(f"tag centre in the {w}×{h} px image")
    ax.legend(fontsize=8, loc="upper left")
    if s.desired_px is not None:
        ax_d.plot(t, distance_to_segment(px, px[0], s.desired_px), color="C0", label="distance to the segment")
        _time_axes(ax_d, "image deviation from the straight segment", "deviation (px)", from_zero=True)
    return _finish(fig, path, f"{s.name}: image trajectory")


def plot_camera_path(s: RunSeries, path: Path) -> Drawn | None:
    """Camera path in F_b (m) against the straight segment initial → goal, and its distance to it (mm)."""
    if s.camera_position is None or s.t_truth is None or not len(s.camera_position):
        return None
    plt = pyplot()
    cam = s.camera_position
    two = s.goal is not None  # a move's goal is a platform pose: no camera segment, no deviation panel
    fig = plt.figure(figsize=(13 if two else 7, 5.5), dpi=100)
    ax = fig.add_subplot(1, 2 if two else 1, 1, projection="3d")
    if s.goal is not None:
        seg = np.vstack([cam[0], s.goal])
        ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], ":", color="black", linewidth=1.8, label="straight segment")
        ax.plot([s.goal[0]], [s.goal[1]], [s.goal[2]], "X", color="black", markersize=9, label="goal")
    ax.plot(cam[:, 0], cam[:, 1], cam[:, 2], "-", color="C0", linewidth=1.8, label="camera (truth)")
    ax.plot([cam[0, 0]], [cam[0, 1]], [cam[0, 2]], "o", color="black", markersize=6, label="initial")
    ax.set_title("camera path in the base frame F_b")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_aspect("equal")
    few_ticks(ax)
    ax.legend(fontsize=8, loc="upper left")
    if s.goal is not None:
        ax_d = fig.add_subplot(1, 2, 2)
        ax_d.plot(
            s.t_truth, distance_to_segment(cam, cam[0], s.goal) * 1e3, color="C0", label="distance to the segment"
        )
        _time_axes(ax_d, "3D deviation from the straight segment", "deviation (mm)", from_zero=True)
    return _finish(fig, path, f"{s.name}: camera path (ground truth)")


def plot_tracking(s: RunSeries, path: Path) -> Drawn | None:
    """A move's tracking error: the largest distance of a cable from its planned length (mm)."""
    if s.tracking_error is None or s.t_motion is None:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(s.t_motion, s.tracking_error * 1e3, color="black", label="largest over the cables")
    _time_axes(ax, "tracking error of the planned cable lengths", "error (mm)", from_zero=True)
    return _finish(fig, path, f"{s.name}: move tracking error")


#: The per-run figures: file name -> what draws it (those whose data the log lacks are skipped).
FIGURES: dict[str, Callable[[RunSeries, Path], Drawn | None]] = {
    "fig_error.png": plot_error,
    "fig_gain.png": plot_gain,
    "fig_twist.png": plot_twist,
    "fig_cable_velocities.png": plot_cable_velocities,
    "fig_tensions.png": plot_tensions,
    "fig_image_trajectory.png": plot_image_trajectory,
    "fig_camera_path.png": plot_camera_path,
    "fig_tracking_error.png": plot_tracking,
}


def plot_run(s: RunSeries, out_dir: Path) -> list[Drawn]:
    """Every per-run figure whose data the log holds, written into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    drawn = []
    for name, draw in FIGURES.items():
        d = draw(s, out_dir / name)
        if d is not None:
            drawn.append(d)
    return drawn
