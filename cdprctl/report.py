"""Reports of run folders and sweep folders: ``report.md`` with tables and PNG figures.

- Fig. 6-like (``fig6_trajectories*.png``): tag-centre trajectories in the
  image with the ideal straight line, pixel deviation over time, camera
  trajectories in 3D with the ideal line, 3D deviation over time — one run per
  group (the lowest seed whose log reads), one figure per combination of swept
  settings.
- Fig. 7-like (``fig7_deviations.png``, sweeps only): max and mean deviations
  per group, mean over seeds with the standard deviation as error bars.

Tables come from ``summary.csv`` for a sweep folder (so they agree with it),
from each run's ``metrics.json`` otherwise; the figures of trajectories come
from the logs. A damaged or missing log or metrics file is listed under
"Problems" and the other runs are still reported. A folder with no runs is an
:class:`~cdprctl.errors.InputError`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .outputs import check_file_target
from .plots.figures import Drawn, plot_run
from .plots.output import save_figure, write_text
from .plots.series import load_series
from .plots.units import fmt_mm, fmt_px, fmt_ratio
from .runner.experiment import sanitize
from .runner.metrics import distance_to_segment
from .runner.runcheck import check_log, check_run, is_run_folder
from .settings.dotted import MISSING, differing, read_flat
from .sweep.paper import METRICS, PAPER_GROUPS
from .sweep.status import FAILED, PENDING
from .sweep.tables import NOT_AVERAGED, SUMMARY, aggregate, ratios, read_summary

REPORT = "report.md"
FIG7 = "fig7_deviations.png"
MOVE_JSON = "move.json"


@dataclass
class Trajectory:
    """What the Fig. 6 panels need from one run's log, with the ideal straight lines."""

    t: np.ndarray
    tag_px: np.ndarray  # (n, 2) u, v
    desired_px: np.ndarray  # (2,)
    camera: np.ndarray | None  # (n, 3) in F_b, None without ground truth
    goal: np.ndarray | None  # (3,)
    image_size: tuple[int, int]  # width, height px

    @property
    def image_deviation(self) -> np.ndarray:
        """Pixel distance of each sample to the segment from the first sample to the desired centre."""
        return distance_to_segment(self.tag_px, self.tag_px[0], self.desired_px)

    @property
    def camera_deviation(self) -> np.ndarray | None:
        """Distance (m) of each camera position to the segment from the first one to the goal."""
        if self.camera is None or self.goal is None:
            return None
        return distance_to_segment(self.camera, self.camera[0], self.goal)


@dataclass
class Report:
    """What :func:`write_report` wrote and what it found wrong."""

    report_path: Path
    figures: list[Path]
    runs: int  #: run and move folders reported
    problems: dict[str, str] = field(default_factory=dict)  # run name -> what is wrong
    moves: int = 0  #: of which operator moves (move folders)
    pages: list[Path] = field(default_factory=list)  #: with ``per_run``: each run's own report.md


# ------------------------------------------------------------------- reading


def load_trajectory(run_dir: Path) -> Trajectory:
    """Read a run's log and config into a :class:`Trajectory`; raises ValueError if unusable."""
    from .geometry import se3
    from .runlog import read_messages
    from .settings.config import load_run_config

    try:
        cfg = load_run_config(run_dir / "config.yaml")
    except InputError as exc:
        raise ValueError(f"config.yaml: {exc.detail}") from None
    try:
        msgs = read_messages(run_dir / "log.mcap")
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"log.mcap is damaged ({type(exc).__name__}: {' '.join(str(exc).split())})") from None
    k = cfg.robot.camera.intrinsics
    x, y = cfg.task.desired_center
    desired = np.array([k.fx * x + k.cx, k.fy * y + k.cy])
    truth = msgs.get("/sim/truth") or []
    if truth:
        t = np.array([m["t"] for m in truth])
        px = np.array([m["tag_center_px"] for m in truth], dtype=float)
        cam = np.array([m["camera_position_base"] for m in truth], dtype=float)
        goal = (
            se3.pose_to_matrix(cfg.task.tag_pose_base)
            @ se3.inverse(se3.pose_to_matrix(cfg.task.desired_tag_pose_camera))
        )[:3, 3]
    else:  # hardware: the measured tag centre only
        ctl = msgs.get("/cdpr/control") or []
        if not ctl:
            raise ValueError("log.mcap holds no samples")
        t = np.array([m["t"] for m in ctl])
        px = np.array([m["tag_center_px"] for m in ctl], dtype=float)
        cam, goal = None, None
    if len(t) == 0:
        raise ValueError("log.mcap holds no samples")
    return Trajectory(t, px, desired, cam, goal, (k.width_px, k.height_px))


def _row_from_run(run_dir: Path, name: str) -> tuple[dict[str, Any], str | None]:
    """A summary-like row from a run folder (and what is wrong with it, if anything).

    The run's files are checked as a sweep's resume checks them
    (:func:`cdprctl.runner.runcheck.check_run`); controller, perturbation and seed
    come from config.yaml when metrics.json does not hold them (a killed run).
    """
    row: dict[str, Any] = {
        "run": name,
        "controller": "?",
        "perturbation": "?",
        "seed": -1,
        "status": FAILED,
        **{c: None for c in METRICS},
        "iterations": None,
        "duration_s": None,
        "final_error_norm": None,
        "stop_reason": "",
        "error": "",
    }
    check = check_run(run_dir)
    if check.config is not None:
        cfg = check.config
        row.update(controller=cfg.controller, perturbation=cfg.perturbation.name, seed=cfg.seed)
    m = check.metrics
    if m is not None:
        row.update(
            controller=m["controller"],
            perturbation=m["perturbation"],
            seed=m["seed"],
            status=m["status"],
            iterations=m["iterations"],
            duration_s=m["duration_s"],
            final_error_norm=m["final_error_norm"],
            stop_reason=m["stop_reason"],
        )
        for col, (key, stat) in METRICS.items():
            row[col] = m[key][stat]
        for key in TENSION_METRICS:  # elastic cables only
            if key in m:
                row[key] = m[key]
    return row, check.problem


def is_move_folder(path: Path) -> bool:
    """Whether ``path`` holds an operator move (``hw goto --out``, ``identify --excite``): a ``move.json``."""
    return (path / MOVE_JSON).is_file()


def _move_row(move_dir: Path, name: str) -> tuple[dict[str, Any], str | None]:
    """A row of the Moves table from a move folder's move.json (and what is wrong, if anything)."""
    row: dict[str, Any] = {"run": name}
    try:
        doc = json.loads((move_dir / MOVE_JSON).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return row, f"{MOVE_JSON} is damaged ({' '.join(str(exc).split())})"
    if not isinstance(doc, dict):
        return row, f"{MOVE_JSON} is damaged (not a JSON object)"
    row.update(doc)
    problem = check_log(move_dir / "log.mcap")
    return row, problem


#: Resolved-config keys that never make groups: the seed (averaged over) and when a run started.
_NOT_GROUPING = ("seed", "start_time_unix_ns")


def plant_of(flat: dict[str, Any]) -> str:
    """What moved the platform in a run, from its flattened config: the backend's plant, or its kind.

    ``adapters.NAME.plant`` (or ``.plant.kind``) when the backend names one;
    else ``kinematic`` for the simulated robot, ``emulated drives`` for hil,
    ``robot`` for real hardware.
    """
    adapter = flat.get("adapter", "?")
    section = f"robot.adapters.{adapter}"
    for key in (f"{section}.plant.kind", f"{section}.plant"):
        v = flat.get(key)
        if isinstance(v, str):
            return v
    kind = flat.get(f"{section}.kind", "?")
    return {"sim": "kinematic", "hil": "emulated drives", "canopen": "robot"}.get(str(kind), str(kind))


def _group_settings(rows: list[dict[str, Any]], flats: dict[str, dict[str, Any]]) -> list[str]:
    """Columns that make groups in a folder of runs: adapter, plant and every other differing config key.

    A differing key whose value is already fixed by controller × perturbation
    × adapter × plant splits no group and is left out of the table.
    """
    present = [flats[r["run"]] for r in rows if flats.get(r["run"])]
    useful = []
    for k in differing(present, ignore=_NOT_GROUPING):
        by_main: dict[tuple[str, ...], set[str]] = {}
        for r in rows:
            f = flats.get(r["run"]) or {}
            main = (str(r["controller"]), str(r["perturbation"]), str(r["adapter"]), str(r["plant"]))
            by_main.setdefault(main, set()).add(repr(f.get(k, MISSING)))
        if any(len(v) > 1 for v in by_main.values()):
            useful.append(k)
    return ["adapter", "plant", *useful]


def _setting_text(v: Any) -> str:
    """A config value as the text groups are told apart by (whole: two values never share a text)."""
    if v is MISSING or v == MISSING:
        return MISSING
    return v if isinstance(v, str) else json.dumps(v)


def _cell(v: Any, width: int = 40) -> str:
    """A setting's value in a table cell (or a tick label): at most ``width`` characters."""
    text = str(v)
    return text if len(text) <= width else text[: width - 1] + "…"


def collect(path: Path) -> tuple[str, list[dict[str, Any]], list[str], dict[str, str]]:
    """Find the runs under ``path``: (kind, rows, setting columns, problems by run name).

    ``kind`` is ``run`` for a run folder, ``move`` for a move folder
    (move.json), ``sweep`` for a folder with a summary.csv, ``runs`` for a
    folder of run folders. Every run folder gets the same check
    (:func:`cdprctl.runner.runcheck.check_run`), whatever the kind. In a
    folder of runs the setting columns are ``adapter``, ``plant`` and every
    config.yaml key (dotted) that differs between the runs and splits a
    controller × perturbation × adapter × plant group; move folders there are
    returned as rows with ``kind: move``.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("no such folder", file=path)
    if not path.is_dir():
        raise InputError("is not a folder (give a run folder or a sweep folder)", file=path)
    problems: dict[str, str] = {}
    if is_move_folder(path):
        row, problem = _move_row(path, path.name)
        if problem:
            problems[path.name] = problem
        return "move", [row], [], problems
    if is_run_folder(path):
        row, problem = _row_from_run(path, path.name)
        if problem:
            problems[path.name] = problem
        return "run", [row], [], problems
    if (path / SUMMARY).is_file():
        rows, settings = read_summary(path / SUMMARY)
        kind = "sweep"
        for row in rows:
            if row["status"] == FAILED:
                problems[row["run"]] = f"the run failed: {row.get('error') or 'no metrics'}"
            elif row["status"] == PENDING:
                problems[row["run"]] = "not run yet (interrupted sweep)"
            else:
                problem = check_run(path / row["run"]).problem
                if problem:
                    problems[row["run"]] = problem
    else:
        rows, settings, kind = [], [], "runs"
        flats: dict[str, dict[str, Any]] = {}
        for sub in sorted(p for p in path.iterdir() if is_run_folder(p)):
            if is_move_folder(sub):
                row, problem = _move_row(sub, sub.name)
                row["kind"] = "move"
            else:
                row, problem = _row_from_run(sub, sub.name)
            rows.append(row)
            if problem:
                problems[sub.name] = problem
            try:
                flats[sub.name] = read_flat(sub / "config.yaml")
            except InputError:
                flats[sub.name] = {}
        runs = [r for r in rows if r.get("kind") != "move"]
        for r in runs:
            f = flats[r["run"]]
            r["adapter"] = str(f.get("adapter", "?"))
            r["plant"] = plant_of(f) if f else "?"
        settings = _group_settings(runs, flats) if runs else []
        for r in runs:
            for k in settings[2:]:
                r[k] = _setting_text((flats[r["run"]] or {}).get(k, MISSING))
    if not rows:
        raise InputError(
            "no runs here (neither a run folder, nor a sweep folder with summary.csv, nor a folder of run folders)",
            file=path,
        )
    return kind, rows, settings, problems


# ------------------------------------------------------------------- figures

_PERTURBATION_COLORS = {"none": "#1f77b4", "V1": "#d62728", "V2": "#2ca02c"}
_OTHER_COLORS = ["#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f"]


@dataclass(frozen=True)
class _Look:
    """How one controller's runs are drawn: trajectory line style and width, bar shade and hatch."""

    linestyle: str
    linewidth: float
    shade: float
    hatch: str | None
    words: str  # the line style in the legend's title


#: A look per shipped controller; any other registered controller gets ``_DEFAULT_LOOK``.
_LOOKS = {
    "classic": _Look("--", 1.6, 0.55, "//", "dashed"),
    "tracking": _Look("-", 2.0, 1.0, None, "solid"),
    "smooth": _Look(":", 2.2, 0.8, "..", "dotted"),
}
_DEFAULT_LOOK = _Look("-.", 1.6, 0.8, None, "dash-dot")


def _look(controller: str) -> _Look:
    return _LOOKS.get(controller, _DEFAULT_LOOK)


def _colors(perturbations: Sequence[str]) -> dict[str, str]:
    out, extra = {}, iter(_OTHER_COLORS * 10)
    for p in perturbations:
        out[p] = _PERTURBATION_COLORS.get(p) or next(extra)
    return out


def _label(row: dict[str, Any]) -> str:
    letter = PAPER_GROUPS.get((row["controller"], row["perturbation"]))
    name = f"{row['controller']}, {row['perturbation']}"
    return f"{letter}: {name}" if letter else name


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(runs: Sequence[tuple[dict[str, Any], Trajectory]], path: Path, title: str) -> None:
    """Fig. 6-like figure of a few runs (one line per run) written as a PNG."""
    plt = _pyplot()
    colors = _colors(list(dict.fromkeys(r["perturbation"] for r, _ in runs)))
    fig = plt.figure(figsize=(14, 11.5), dpi=100)
    ax_img = fig.add_subplot(2, 2, 1)
    ax_dimg = fig.add_subplot(2, 2, 2)
    ax_3d = fig.add_subplot(2, 2, 3, projection="3d")
    ax_d3d = fig.add_subplot(2, 2, 4)

    w, h = runs[0][1].image_size
    ax_img.add_patch(plt.Rectangle((0, 0), w, h, fill=False, edgecolor="0.3", linewidth=1.5))
    ideal_drawn = False
    for row, tr in runs:
        look = _look(row["controller"])
        style = dict(color=colors[row["perturbation"]], linestyle=look.linestyle, linewidth=look.linewidth)
        label = _label(row)
        ideal = dict(color="black", linestyle=":", linewidth=1.8, zorder=5)
        ax_img.plot(
            [tr.tag_px[0, 0], tr.desired_px[0]],
            [tr.tag_px[0, 1], tr.desired_px[1]],
            label=None if ideal_drawn else "ideal straight line",
            **ideal,
        )
        ax_img.plot(tr.tag_px[:, 0], tr.tag_px[:, 1], **style)
        ax_dimg.plot(tr.t, tr.image_deviation, label=label, **style)
        deviation_3d = tr.camera_deviation
        if tr.camera is not None and tr.goal is not None and deviation_3d is not None:
            ax_3d.plot(
                [tr.camera[0, 0], tr.goal[0]],
                [tr.camera[0, 1], tr.goal[1]],
                [tr.camera[0, 2], tr.goal[2]],
                label=None if ideal_drawn else "ideal straight line",
                **ideal,
            )
            ax_3d.plot(tr.camera[:, 0], tr.camera[:, 1], tr.camera[:, 2], **style)
            ax_d3d.plot(tr.t, deviation_3d * 1e3, label=label, **style)
        ideal_drawn = True
    tr0 = runs[0][1]
    marks = dict(color="black", linestyle="none")
    ax_img.plot(*tr0.tag_px[0], "o", markersize=7, label="start", **marks)
    ax_img.plot(*tr0.desired_px, "X", markersize=10, label="desired o*", **marks)
    ax_img.set_xlim(-0.03 * w, 1.03 * w)
    ax_img.set_ylim(1.03 * h, -0.03 * h)  # v grows downwards, as in the image
    ax_img.set_aspect("equal")
    ax_img.xaxis.set_ticks_position("top")
    ax_img.xaxis.set_label_position("top")
    ax_img.set_xlabel("u (px)")
    ax_img.set_ylabel("v (px)")
    ax_img.set_title(f"a) tag centre in the image (the {w}×{h} px frame, zoom inset)", pad=10)
    ax_img.legend(fontsize=8, loc="upper left")
    _zoom_inset(ax_img, runs, w, h)

    ax_dimg.set_title("b) image deviation from the ideal straight line")
    ax_dimg.set_xlabel("time (s)")
    ax_dimg.set_ylabel("deviation (px)")
    ax_dimg.set_ylim(bottom=0)
    ax_dimg.grid(alpha=0.3)

    if tr0.camera is not None and tr0.goal is not None:
        ax_3d.plot(*[[v] for v in tr0.camera[0]], "o", markersize=6, label="start", **marks)
        ax_3d.plot(*[[v] for v in tr0.goal], "X", markersize=9, label="goal bTc*", **marks)
        ax_3d.set_aspect("equal")  # straight lines look straight, distances compare
    ax_3d.set_title("c) camera trajectory in the base frame F_b")
    ax_3d.set_xlabel("x (m)")
    ax_3d.set_ylabel("y (m)")
    ax_3d.set_zlabel("z (m)")
    ax_3d.legend(fontsize=8, loc="upper left")
    ax_3d.view_init(elev=22, azim=-60)
    from matplotlib.ticker import MaxNLocator

    for axis in (ax_3d.xaxis, ax_3d.yaxis, ax_3d.zaxis):
        axis.set_major_locator(MaxNLocator(4))

    ax_d3d.set_title("d) 3D deviation from the ideal straight line")
    ax_d3d.set_xlabel("time (s)")
    ax_d3d.set_ylabel("deviation (mm)")
    ax_d3d.set_ylim(bottom=0)
    ax_d3d.grid(alpha=0.3)
    if tr0.camera is None:
        ax_3d.text2D(0.5, 0.5, "no ground truth in this log", transform=ax_3d.transAxes, ha="center")
        ax_d3d.text(0.5, 0.5, "no ground truth in this log", transform=ax_d3d.transAxes, ha="center")
    # one legend of the runs for all four panels (same colours and styles everywhere)
    handles, labels = ax_dimg.get_legend_handles_labels()
    shown = sorted({row["controller"] for row, _ in runs})
    styles = ", ".join(f"{_look(c).words}: {c}" for c in shown)
    fig.legend(
        handles,
        labels,
        loc="lower center",
        ncol=min(len(labels), 6),
        fontsize=10,
        title=f"run (colour: perturbation; {styles})",
        title_fontsize=10,
    )
    fig.suptitle(title, fontsize=13)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    save_figure(fig, path)


def _zoom_inset(ax: Any, runs: Sequence[tuple[dict[str, Any], Trajectory]], w: int, h: int) -> None:
    """A magnified view of the trajectories in the empty half of the image panel."""
    pts = np.vstack([np.vstack([tr.tag_px, tr.desired_px]) for _, tr in runs])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = max(float((hi - lo).max()), 20.0) * 1.15
    mid = (lo + hi) / 2
    if span > 0.6 * min(w, h):
        return  # the trajectories fill the frame: no zoom needed
    right = mid[0] < w / 2  # put the inset where the trajectories are not
    inset = ax.inset_axes([0.56, 0.05, 0.42, 0.6] if right else [0.02, 0.05, 0.42, 0.6])
    for line in ax.get_lines():
        inset.plot(
            line.get_xdata(),
            line.get_ydata(),
            color=line.get_color(),
            linestyle=line.get_linestyle(),
            linewidth=line.get_linewidth(),
            marker=line.get_marker(),
            markersize=line.get_markersize(),
        )
    inset.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    inset.set_ylim(mid[1] + span / 2, mid[1] - span / 2)
    inset.set_aspect("equal")
    inset.tick_params(labelsize=7)
    inset.grid(alpha=0.3)
    inset.set_title("zoom (px)", fontsize=8)
    ax.indicate_inset_zoom(inset, edgecolor="0.4")


def plot_deviations(agg: Sequence[dict[str, Any]], settings: Sequence[str], path: Path, title: str) -> None:
    """Fig. 7-like bar chart: per group, the mean over seeds of each deviation figure, std as error bars."""
    plt = _pyplot()
    controllers = list(dict.fromkeys(a["controller"] for a in agg))
    cats = list(dict.fromkeys((a["perturbation"], *(a[c] for c in settings)) for a in agg))
    colors = _colors(list(dict.fromkeys(a["perturbation"] for a in agg)))
    by_key = {(a["controller"], a["perturbation"], *(a[c] for c in settings)): a for a in agg}
    panels = [
        ("image_dev_max_px", "max image deviation", "px", 1.0),
        ("image_dev_mean_px", "mean image deviation", "px", 1.0),
        ("camera_dev_max_m", "max 3D deviation", "mm", 1e3),
        ("camera_dev_mean_m", "mean 3D deviation", "mm", 1e3),
    ]
    width = 0.8 / max(len(controllers), 1)
    if len(cats) <= 4:
        fig, axes = plt.subplots(2, 2, figsize=(max(11, 1.1 * len(cats) * len(controllers) + 3), 9), dpi=100)
    else:  # many groups: one panel per row, so that bars and labels keep their size
        fig, axes = plt.subplots(4, 1, figsize=(min(22, max(12, 0.55 * len(cats) * len(controllers) + 2)), 15), dpi=100)
    for ax, (col, name, unit, scale) in zip(axes.flat, panels):
        for j, c in enumerate(controllers):
            xs, ys, es, cs = [], [], [], []
            for i, cat in enumerate(cats):
                a = by_key.get((c, *cat))
                if a is None:
                    continue
                xs.append(i + (j - (len(controllers) - 1) / 2) * width)
                ys.append(a[f"{col}_mean"] * scale)
                std = a[f"{col}_std"]
                es.append(0.0 if std is None or math.isnan(std) else std * scale)
                cs.append(colors[cat[0]])
            ax.bar(
                xs,
                ys,
                width * 0.92,
                yerr=es,
                capsize=4,
                color=cs,
                alpha=_look(c).shade,
                edgecolor="black",
                linewidth=0.6,
                hatch=_look(c).hatch,
                label=c,
            )
            for x, y, e, cat in zip(xs, ys, es, [cat for cat in cats if (c, *cat) in by_key]):
                letter = by_key[(c, *cat)]["group"]
                text = f"{letter}\n{y:.3g}" if letter else f"{y:.3g}"
                ax.annotate(
                    text, (x, y + e), xytext=(0, 2), textcoords="offset points", ha="center", va="bottom", fontsize=7.5
                )
        ax.set_xticks(range(len(cats)))
        ax.set_xticklabels([_cat_label(cat, settings) for cat in cats], fontsize=9)
        ax.set_xlabel("perturbation" + "".join(f", {c.split('.')[-1]}" for c in settings))
        ax.set_ylabel(f"{name} ({unit})")
        ax.set_title(name)
        ax.set_ylim(0, ax.get_ylim()[1] * 1.18)  # room for the labels above the bars
        ax.grid(axis="y", alpha=0.3)
        ax.legend(title="controller", fontsize=8, title_fontsize=8, loc="upper left")
    fig.suptitle(title, fontsize=13)
    fig.tight_layout()
    save_figure(fig, path)


def _cat_label(cat: tuple[str, ...], settings: Sequence[str]) -> str:
    parts = [cat[0]] + [f"{s.split('.')[-1]}={_cell(v, 16)}" for s, v in zip(settings, cat[1:])]
    return "\n".join(parts)


# -------------------------------------------------------------------- report


def _n(v: Any, digits: int) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.{digits}f}"


#: How report.md writes each figure: image deviations in px, 3D deviations (m in summary.csv) in mm.
_FORMAT: dict[str, Callable[[Any], str]] = {
    "image_dev_max_px": fmt_px,
    "image_dev_mean_px": fmt_px,
    "camera_dev_max_m": fmt_mm,
    "camera_dev_mean_m": fmt_mm,
    "duration_s": lambda v: _n(v, 2),
}
_HEAD = {
    "image_dev_max_px": "image max (px)",
    "image_dev_mean_px": "image mean (px)",
    "camera_dev_max_m": "3D max (mm)",
    "camera_dev_mean_m": "3D mean (mm)",
    "duration_s": "time (s)",
}
#: The ratio table's headers: the same figures, with no unit.
_RATIO_HEAD = {
    "image_dev_max_px": "image max ratio",
    "image_dev_mean_px": "image mean ratio",
    "camera_dev_max_m": "3D max ratio",
    "camera_dev_mean_m": "3D mean ratio",
}


def _pm(a: dict[str, Any], col: str) -> str:
    mean, std = a[f"{col}_mean"], a[f"{col}_std"]
    f = _FORMAT[col]
    if std is None or math.isnan(std):
        return f(mean)
    return f"{f(mean)} ± {f(std)}"


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def _representatives(
    rows: Sequence[dict[str, Any]], settings: Sequence[str], problems: dict[str, str], base: Path, kind: str
) -> dict[tuple[str, ...], list[tuple[dict[str, Any], Trajectory]]]:
    """Per settings combination, one readable run per (controller, perturbation): the lowest seed."""
    out: dict[tuple[str, ...], list[tuple[dict[str, Any], Trajectory]]] = {}
    chosen: set[tuple[str, ...]] = set()
    for row in sorted(rows, key=lambda r: r["seed"]):
        combo = tuple(str(row[c]) for c in settings)
        key = (row["controller"], row["perturbation"], *combo)
        if key in chosen or row["run"] in problems:
            continue
        run_dir = base if kind == "run" else base / row["run"]
        try:
            tr = load_trajectory(run_dir)
        except ValueError as exc:
            problems[row["run"]] = str(exc)
            continue
        chosen.add(key)
        out.setdefault(combo, []).append((row, tr))
    order = {(r["controller"], r["perturbation"]): i for i, r in enumerate(rows)}
    for combo in out:
        out[combo].sort(key=lambda rt: order.get((rt[0]["controller"], rt[0]["perturbation"]), 0))
    return out


def _run_figures(run_dir: Path, out_dir: Path, problems: dict[str, str], name: str) -> list[Drawn]:
    """The per-run figures of one run or move (:mod:`cdprctl.plots.figures`), or none when its log does not read."""
    try:
        series = load_series(run_dir)
    except InputError as exc:
        problems.setdefault(name, str(exc))
        return []
    return plot_run(series, out_dir)


def _figure_lines(drawn: Sequence[Drawn], base: Path) -> list[str]:
    out = []
    for d in drawn:
        out += [f"![{d.title}]({d.path.relative_to(base).as_posix()})", ""]
    return out


def _move_field(key: str, value: Any) -> tuple[str, str]:
    """A move.json field as a person reads it: lengths (``*_m``) in mm, numbers to four digits."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return key, str(value)
    if isinstance(value, (int, float)):
        if key.endswith("_m"):
            return key[: -len("_m")] + " (mm)", fmt_mm(value)
        return key, f"{value:.4g}" if isinstance(value, float) else str(value)
    if isinstance(value, list):
        return key, "[" + ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in value) + "]"
    if isinstance(value, dict):
        return key, ", ".join(": ".join(_move_field(k, v)) for k, v in value.items())
    return key, json.dumps(value)


def _move_report(path: Path, row: dict[str, Any], problems: dict[str, str], out_dir: Path, figures: bool) -> Report:
    """report.md of a move folder: its move.json as a table, and (``figures``) the figures its log holds."""
    lines = [f"# cdprctl report: {path.name}", "", f"move folder `{path}` (`{MOVE_JSON}`, an operator move).", ""]
    if problems:
        lines += [f"**Problem:** {problems[path.name]}", ""]
    body = [list(_move_field(key, value)) for key, value in row.items() if key != "run"]
    lines += ["## Move", ""] + _table(["field", "value"], body) + [""]
    if figures:
        drawn = _run_figures(path, out_dir, problems, path.name)
        lines += ["## Figures", ""] + (_figure_lines(drawn, out_dir) or ["No figure: the log does not read.", ""])
    else:
        drawn = []
        lines += ["## Figures", "", NO_FIGURES, ""]
    report_path = write_text(out_dir / REPORT, "\n".join(lines))
    return Report(report_path, [d.path for d in drawn], 1, problems, moves=1)


#: What report.md says in place of its figures when they are not drawn.
NO_FIGURES = "Figures not drawn (`--no-figures`)."


def write_report(
    path: str | Path, out: str | Path | None = None, *, per_run: bool = False, figures: bool = True
) -> Report:
    """Write ``report.md`` and its PNG figures for a run, move, sweep or runs folder (into ``out``, default ``path``).

    A run folder (or a move folder) gets its per-run figures drawn from its
    log (:func:`cdprctl.plots.figures.plot_run`); with ``per_run`` every run
    of a sweep or of a folder of runs gets them too, and its own report.md,
    in ``out/RUN/``. Without ``figures`` only the tables are written (no
    PNG is drawn: a large sweep's report in seconds); the tables are the same.
    """
    draw = figures
    path = Path(path)
    kind, rows, settings, problems = collect(path)
    out_dir = Path(out) if out is not None else path
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", file=out_dir, field="--out")
    check_file_target(
        out_dir / REPORT, force=True, make_folder=True
    )  # an earlier report of cdprctl's is replaced, nothing else
    out_dir.mkdir(parents=True, exist_ok=True)
    if kind == "move":
        return _move_report(path, rows[0], problems, out_dir, draw)
    moves = [r for r in rows if r.get("kind") == "move"]
    rows = [r for r in rows if r.get("kind") != "move"]
    pngs: list[Path] = []
    pages: list[Path] = []
    ok_rows = [r for r in rows if r["status"] not in NOT_AVERAGED]
    apart = [r for r in rows if r["status"] in NOT_AVERAGED]
    # a run whose controller or perturbation is unknown (no readable metrics or config) joins no group
    agg = aggregate([r for r in rows if "?" not in (r["controller"], r["perturbation"])], settings)
    seeds = sorted({r["seed"] for r in ok_rows})

    def col(setting: str) -> str:
        """A setting's column head: the whole dotted key in a folder of runs, its last part in a sweep."""
        return setting if kind == "runs" else setting.split(".")[-1]

    lines = [f"# cdprctl report: {path.name or path}", ""]
    statuses = {s: sum(r["status"] == s for r in rows) for s in dict.fromkeys(r["status"] for r in rows)}
    what = {"run": "run folder", "sweep": "sweep"}.get(kind, "folder of runs")
    counted = f"{len(rows)} run{'s' if len(rows) != 1 else ''} ({', '.join(f'{n} {s}' for s, n in statuses.items())})"
    lines += [
        f"{what} `{path}`: {counted if rows else 'no runs'}"
        + (f", {len(moves)} move{'s' if len(moves) != 1 else ''}" if moves else "")
        + (f"; swept settings: {', '.join(settings)}" if settings and kind == "sweep" else "")
        + ".",
        "",
    ]
    if kind == "run":
        r0 = rows[0]
        lines += [f"Status **{r0['status']}**" + (f" ({r0['stop_reason']})" if r0["stop_reason"] else "") + ".", ""]
    if kind == "runs" and rows:
        lines += [
            "Groups: controller × perturbation × "
            + " × ".join(settings)
            + " (the adapter, the plant that moved the platform, and every config.yaml key that differs "
            "between the runs within those); seeds are averaged over.",
            "",
        ]
    if problems:
        lines += [
            f"**{len(problems)} run{'s' if len(problems) != 1 else ''} with problems** "
            "(see [Problems](#problems)); the others are reported.",
            "",
        ]

    if kind != "run" and ok_rows:
        lines += [
            "## Deviations by group",
            "",
            "Mean ± sample standard deviation (n − 1) over seeds (n = runs that converged or timed out; aborted "
            f"and failed runs are counted apart and never averaged in), and the maximum over seeds. "
            f"Image deviations in px, 3D deviations in mm. Seeds: {_seed_text(seeds)}. Groups A–F as in the "
            "paper's Fig. 7 (by controller and perturbation: rows that differ in other settings share a letter).",
            "",
        ]
        head = [
            "group",
            "controller",
            "perturbation",
            *[col(s) for s in settings],
            "n",
            "converged",
            "aborted",
            "failed",
            *[_HEAD[c] for c in METRICS],
            *[f"max {_HEAD[c]}" for c in METRICS],
            "time (s)",
        ]
        body = [
            [
                a["group"] or "–",
                a["controller"],
                a["perturbation"],
                *[_cell(a[s]) for s in settings],
                a["ok"],
                a["converged"],
                a["aborted"],
                a["failed"] + a["pending"],
                *[_pm(a, c) for c in METRICS],
                *[_FORMAT[c](a[f"{c}_max"]) for c in METRICS],
                _pm(a, "duration_s"),
            ]
            for a in agg
        ]
        lines += _table(head, body) + [""]
        # a pair where one side has no averaged run gives no ratio: no row of n/a
        rat = [r for r in ratios(agg, settings) if any(not math.isnan(r[c]) for c in METRICS)]
        if rat:
            lines += [
                "## Classic / tracking",
                "",
                "Ratio (no unit) of the classic controller's mean deviation (over seeds) to the tracking "
                "controller's, per perturbation: above 1, tracking strays less.",
                "",
            ]
            head = ["perturbation", *[col(s) for s in settings], *[_RATIO_HEAD[c] for c in METRICS]]
            body = [
                [r["perturbation"], *[_cell(r[s]) for s in settings], *[fmt_ratio(r[c]) for c in METRICS]] for r in rat
            ]
            lines += _table(head, body) + [""]
    if apart and kind != "run":
        lines += [
            "## Not averaged",
            "",
            "Runs that were aborted (a safety stop, an interruption, a fault) or failed: shown here, in no "
            "group's statistics.",
            "",
        ]
        lines += _table(
            ["run", "controller", "perturbation", "seed", "status", "stop reason or error"],
            [
                [r["run"], r["controller"], r["perturbation"], r["seed"], r["status"], r["stop_reason"] or r["error"]]
                for r in apart
            ],
        ) + [""]

    lines += ["## Figures", ""]
    if not draw:
        lines += [NO_FIGURES, ""]
    if draw and kind != "run" and ok_rows:
        fig7 = out_dir / FIG7
        n = len(seeds)
        plot_deviations(
            agg,
            settings,
            fig7,
            f"Deviation from the ideal straight lines, per group (bars: mean over {n} seed"
            f"{'s' if n != 1 else ''}; error bars: ± 1 sample std)",
        )
        pngs.append(fig7)
        lines += [f"![Fig. 7-like: deviations per group]({fig7.name})", ""]
    # read even without figures: a trajectory that does not load is a problem the tables show
    reps = _representatives(ok_rows if kind != "run" else rows, settings, problems, path, kind)
    for i, (combo, runs) in enumerate(reps.items() if draw else ()):
        # a folder of runs numbers its figures (its settings are config keys of any length)
        suffix = f"-{i + 1}" if kind == "runs" else "".join(f"-{s.split('.')[-1]}{v}" for s, v in zip(settings, combo))
        fig6 = out_dir / f"fig6_trajectories{sanitize(suffix) if suffix else ''}.png"
        seed_note = ", ".join(f"{_label(r)} seed {r['seed']}" for r, _ in runs) if kind != "run" else ""
        where = ", ".join(f"{col(s)} = {_cell(v)}" for s, v in zip(settings, combo))
        title = (
            f"Trajectories ({runs[0][0]['run']})"
            if kind == "run"
            else "Trajectories, one run per group" + (f" ({where})" if where else "")
        )
        plot_trajectories(runs, fig6, title)
        pngs.append(fig6)
        lines += [f"![Fig. 6-like: trajectories{' ' + where if where else ''}]({fig6.name})", ""]
        if seed_note:
            lines += [f"Runs shown: {seed_note}.", ""]
    if kind == "run" and draw:
        drawn = _run_figures(path, out_dir, problems, path.name)
        pngs += [d.path for d in drawn]
        lines += _figure_lines(drawn, out_dir)
    elif per_run:
        for r in [*rows, *moves]:
            if r.get("status") in (FAILED, PENDING):
                continue
            pages.append(write_report(path / r["run"], out_dir / r["run"], figures=draw).report_path)
            r["page"] = f"[page]({r['run']}/{REPORT})"
    if draw and not pngs and not pages:
        lines += ["No figure: no run has readable metrics and log.", ""]

    lines += ["## Runs", ""]
    tensions = any("tension_n" in r for r in rows)  # columns of the elastic plant's runs
    if rows:
        head = [
            "run",
            "controller",
            "perturbation",
            "seed",
            *[col(s) for s in settings],
            "status",
            *[_HEAD[c] for c in METRICS],
            "iterations",
            "time (s)",
            *(["tension (N)", "slack fraction", "fewest taut", "most slack"] if tensions else []),
            "log",
            *(["figures"] if per_run and kind != "run" else []),
        ]
        body = [
            [
                r["run"],
                r["controller"],
                r["perturbation"],
                r["seed"],
                *[_cell(r[s]) for s in settings],
                r["status"],
                *[_FORMAT[c](r[c]) for c in METRICS],
                r["iterations"] if r["iterations"] is not None else "n/a",
                _n(r["duration_s"], 2),
                *(_tension_cells(r) if tensions else []),
                "**problem**" if r["run"] in problems else "ok",
                *([r.get("page", "–")] if per_run and kind != "run" else []),
            ]
            for r in rows
        ]
        lines += _table(head, body) + [""]
    else:
        lines += ["No runs (only moves).", ""]
    if moves:
        lines += ["## Moves", "", "Operator moves (`move.json`: `hw goto --out`, `identify --excite`), not runs.", ""]
        lines += _table(
            ["move", "command", "target", "status", "time (s)", "max tracking error (mm)", "log"],
            [
                [
                    m["run"],
                    m.get("command", "?"),
                    m.get("target", "?"),
                    m.get("status", "?"),
                    _n(m.get("duration_s"), 2),
                    fmt_mm(m.get("max_tracking_error_m")),
                    "**problem**" if m["run"] in problems else "ok",
                ]
                for m in moves
            ],
        ) + [""]
    if problems:
        lines += ["## Problems", ""]
        lines += [f"- `{name}`: {what}" for name, what in problems.items()] + [""]
    report_path = write_text(out_dir / REPORT, "\n".join(lines))
    return Report(report_path, pngs, len(rows) + len(moves), problems, moves=len(moves), pages=pages)


#: metrics.json entries of a run whose tensions are known (cdprctl.runner.metrics.tension_metrics)
TENSION_METRICS = ("tension_n", "slack_fraction", "fewest_taut_cables", "most_slack_cable")


def _tension_cells(r: dict[str, Any]) -> list[str]:
    """The tension columns of a row: range (N), slack fraction, fewest taut cables, the most slack cable."""
    if "tension_n" not in r:
        return ["n/a"] * 4
    worst = r["most_slack_cable"]
    return [
        f"{_n(r['tension_n']['min'], 2)}–{_n(r['tension_n']['max'], 2)}",
        _n(r["slack_fraction"], 3),
        str(r["fewest_taut_cables"]),
        f"cable {worst['cable']}: {_n(worst['slack_m'] * 1000, 2)} mm",
    ]


def _seed_text(seeds: Sequence[int]) -> str:
    if seeds and list(seeds) == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds)) or "none"


__all__ = [
    "Report",
    "Trajectory",
    "check_log",
    "collect",
    "is_move_folder",
    "is_run_folder",
    "plant_of",
    "load_trajectory",
    "plot_deviations",
    "plot_trajectories",
    "write_report",
]
