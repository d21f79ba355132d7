"""Comparing runs: metrics side by side with ratios, trajectories overlaid, what changed in their configuration.

:func:`compare_runs` writes ``compare.md`` and ``compare_trajectories.png``
(image trajectories, 3D camera paths and feature error norms of every run
overlaid) for two or more run folders. Ratios are each run's value divided
by the first run's (the reference). The configuration difference lists the
dotted keys of ``config.yaml`` whose values are not the same in every run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..runner.runcheck import check_run, is_run_folder
from ..settings.dotted import MISSING, differing, read_flat
from .figures import Drawn, few_ticks, lines_of, log_scale, pyplot
from .output import save_figure, write_text
from .series import RunSeries, load_series
from .units import fmt, fmt_mm, fmt_px, fmt_ratio, ratio

__all__ = ["COMPARED", "Comparison", "compare_runs", "default_compare_dir"]

COMPARE_MD = "compare.md"
COMPARE_PNG = "compare_trajectories.png"

#: The metrics compared: label, metrics.json path (key, statistic or None), formatter of the value.
COMPARED: list[tuple[str, tuple[str, str | None], Any]] = [
    ("image max (px)", ("image_deviation_px", "max"), fmt_px),
    ("image mean (px)", ("image_deviation_px", "mean"), fmt_px),
    ("3D max (mm)", ("camera_deviation_m", "max"), fmt_mm),
    ("3D mean (mm)", ("camera_deviation_m", "mean"), fmt_mm),
    ("time (s)", ("duration_s", None), lambda v: fmt(v, 2)),
    ("iterations", ("iterations", None), lambda v: fmt(v, 0)),
    ("final ‖e‖", ("final_error_norm", None), lambda v: "n/a" if v is None else f"{v:.3g}"),
]

#: config.yaml keys never reported as a difference (when a run started says nothing about what it ran).
IGNORED = ("start_time_unix_ns",)


@dataclass
class Comparison:
    """What :func:`compare_runs` wrote and read."""

    report_path: Path
    figure: Drawn | None
    names: list[str]
    metrics: list[dict[str, Any] | None]
    changed: dict[str, list[Any]] = field(default_factory=dict)  #: dotted key -> value per run
    problems: dict[str, str] = field(default_factory=dict)


def _value(m: dict[str, Any] | None, key: tuple[str, str | None]) -> Any:
    if m is None:
        return None
    v = m.get(key[0])
    if key[1] is not None:
        v = v.get(key[1]) if isinstance(v, dict) else None
    return v


def default_compare_dir(paths: list[Path]) -> Path:
    """``compare-A-vs-B…`` beside the first run (names shortened when there are many)."""
    names = [p.resolve().name for p in paths]
    label = "-vs-".join(names) if len(names) <= 3 else f"{names[0]}-vs-{len(names) - 1}-more"
    return paths[0].resolve().parent / f"compare-{label}"


def _short(v: Any) -> str:
    if v is MISSING or v == MISSING:
        return MISSING
    text = json.dumps(v) if not isinstance(v, str) else v
    return text if len(text) <= 60 else text[:57] + "…"


def compare_runs(paths: list[Path], out: Path | None = None) -> Comparison:
    """Write compare.md and the overlaid trajectories of the run folders ``paths`` (two or more) into ``out``."""
    if len(paths) < 2:
        raise InputError("give two or more run folders to compare", field="PATH")
    for p in paths:
        if not is_run_folder(p):
            raise InputError("is not a run folder (no config.yaml, metrics.json or log.mcap)", file=p)
    names = [p.resolve().name for p in paths]
    if len(set(names)) != len(names):
        names = [str(p) for p in paths]
    out_dir = out if out is not None else default_compare_dir(paths)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", file=out_dir, field="--out")
    problems: dict[str, str] = {}
    metrics: list[dict[str, Any] | None] = []
    flats: list[dict[str, Any]] = []
    series: list[tuple[str, RunSeries]] = []
    for name, p in zip(names, paths):
        check = check_run(p)
        metrics.append(check.metrics)
        if check.problem:
            problems[name] = check.problem
        try:
            flats.append(read_flat(p / "config.yaml"))
        except InputError as exc:
            problems.setdefault(name, str(exc))
            flats.append({})
        try:
            series.append((name, load_series(p)))
        except InputError as exc:
            problems.setdefault(name, str(exc))
    keys = differing([f for f in flats if f], ignore=IGNORED)
    changed = {k: [f.get(k, MISSING) if f else MISSING for f in flats] for k in keys}
    out_dir.mkdir(parents=True, exist_ok=True)
    figure = _plot_overlay(series, out_dir / COMPARE_PNG) if series else None

    letters = [chr(ord("A") + i) if i < 26 else str(i + 1) for i in range(len(paths))]
    lines = [f"# cdprctl compare: {', '.join(names)}", ""]
    lines += [f"- **{letter}**: `{p}`" for letter, p in zip(letters, paths)] + [""]
    lines += [
        "## Metrics",
        "",
        "Image deviations in px, 3D deviations in mm (metrics.json keeps m). "
        f"Ratios are each run's value divided by {letters[0]}'s (no unit).",
        "",
    ]
    head = ["metric", *letters, *[f"ratio {x}/{letters[0]}" for x in letters[1:]]]
    body = [
        ["status", *[(m or {}).get("status", "n/a") for m in metrics], *["" for _ in letters[1:]]],
        ["metric source", *[(m or {}).get("metric_source", "n/a") for m in metrics], *["" for _ in letters[1:]]],
    ]
    for label, key, f in COMPARED:
        values = [_value(m, key) for m in metrics]
        body.append([label, *[f(v) for v in values], *[fmt_ratio(ratio(v, values[0])) for v in values[1:]]])
    lines += _table(head, body) + [""]
    sources = {(m or {}).get("metric_source") for m in metrics} - {None}
    if len(sources) > 1:
        lines += [
            "**Note:** the deviations come from different sources (ground truth and measurements): "
            "their ratios compare a simulation's truth with what a camera measured.",
            "",
        ]
    lines += ["## Configuration", ""]
    if changed:
        lines += ["What differs between the runs' config.yaml (dotted keys):", ""]
        lines += _table(["key", *letters], [[f"`{k}`", *[_short(v) for v in vs]] for k, vs in changed.items()])
    else:
        lines += ["The runs' config.yaml are the same (but for when they started)."]
    lines += [""]
    lines += ["## Trajectories", ""]
    if figure is not None:
        lines += [f"![overlaid trajectories]({figure.path.name})", ""]
    else:
        lines += ["No figure: no run has a readable log.", ""]
    if problems:
        lines += ["## Problems", ""] + [f"- `{n}`: {w}" for n, w in problems.items()] + [""]
    report_path = write_text(out_dir / COMPARE_MD, "\n".join(lines))
    return Comparison(report_path, figure, names, metrics, changed, problems)


def _table(head: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    return out + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def _plot_overlay(series: list[tuple[str, RunSeries]], path: Path) -> Drawn:
    """Image trajectories, 3D camera paths and feature error norms of several runs, one colour per run."""
    plt = pyplot()
    fig = plt.figure(figsize=(18, 5.8), dpi=100)
    ax_img = fig.add_subplot(1, 3, 1)
    ax_3d = fig.add_subplot(1, 3, 2, projection="3d")
    ax_e = fig.add_subplot(1, 3, 3)
    w, h = series[0][1].image_size
    norms: list[np.ndarray] = []
    ax_img.add_patch(plt.Rectangle((0, 0), w, h, fill=False, edgecolor="0.3", linewidth=1.2))
    for i, (name, s) in enumerate(series):
        color = f"C{i % 10}"
        tag = s.tag_px
        if tag is not None:
            px = tag[1]
            ax_img.plot(px[:, 0], px[:, 1], "-", color=color, linewidth=1.6, label=name)
            if s.desired_px is not None:
                ax_img.plot([px[0, 0], s.desired_px[0]], [px[0, 1], s.desired_px[1]], ":", color=color, linewidth=1.0)
        if s.camera_position is not None and len(s.camera_position):
            cam = s.camera_position
            ax_3d.plot(cam[:, 0], cam[:, 1], cam[:, 2], "-", color=color, linewidth=1.6, label=name)
            if s.goal is not None:
                ax_3d.plot(*np.vstack([cam[0], s.goal]).T, ":", color=color, linewidth=1.0)
        norm = s.goal_error_norm
        if norm is not None and s.t_control is not None:
            ax_e.plot(s.t_control, norm, color=color, label=name)
            norms.append(norm)
    ax_img.set_xlim(-0.03 * w, 1.03 * w)
    ax_img.set_ylim(1.03 * h, -0.03 * h)
    ax_img.set_aspect("equal")
    ax_img.set_xlabel("u (px)")
    ax_img.set_ylabel("v (px)")
    ax_img.set_title("tag centre in the image (dotted: straight segments)")
    ax_img.legend(fontsize=8, loc="upper left")
    ax_3d.set_title("camera path in F_b (dotted: straight segments)")
    ax_3d.set_xlabel("x (m)")
    ax_3d.set_ylabel("y (m)")
    ax_3d.set_zlabel("z (m)")
    ax_3d.legend(fontsize=8, loc="upper left")
    few_ticks(ax_3d)
    log_scale(ax_e, norms)
    ax_e.set_title("distance to the goal ‖s − s*_fin‖")
    ax_e.set_xlabel("time (s)")
    ax_e.set_ylabel("‖s − s*_fin‖ (mixed units)")
    ax_e.grid(alpha=0.3, which="both")
    ax_e.legend(fontsize=8)
    fig.suptitle("Runs compared", fontsize=12)
    fig.tight_layout()
    drawn = Drawn(path, "Runs compared", lines_of(fig))
    save_figure(fig, path)
    return drawn
