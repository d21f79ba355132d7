"""Is a run folder whole? The one check that sweep resume and ``report`` both use.

A run is done only when all its files are whole and agree: ``config.yaml``
reads as a run config, ``metrics.json`` is a JSON object of the right types
whose controller, perturbation and seed are the config's, and ``log.mcap``
has its summary and footer with one ground-truth sample per iteration (see
:func:`check_log`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..files import NotRegular, open_regular, read_regular_text
from ..runlog.writer import MAGIC as MCAP_MAGIC
from .experiment import RUN_FILES
from .loop import STATUSES as LOOP_STATUSES
from .metrics import DEVIATIONS


@dataclass
class RunCheck:
    """What :func:`check_run` found: the metrics and config when they read, and the first problem."""

    metrics: dict[str, Any] | None
    config: Any | None  # a RunConfig when config.yaml reads
    problem: str | None

    @property
    def ok(self) -> bool:
        """Whether the run is whole."""
        return self.problem is None


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` looks like a run folder (holds any of config.yaml, metrics.json, log.mcap)."""
    return path.is_dir() and any((path / f).exists() for f in RUN_FILES)


def was_interrupted(metrics: dict[str, Any]) -> bool:
    """Whether a run was cut short by Ctrl-C or a signal (it is run again on resume)."""
    return metrics.get("status") == "aborted" and str(metrics.get("stop_reason", "")).startswith("interrupted")


def check_log(path: Path, iterations: int | None = None, aborted: bool = False) -> str | None:
    """A cheap integrity check of a run's log: None when it looks whole, else what is wrong.

    Reads the footer and the summary only (no messages): a truncated file has
    neither. Each iteration logs its ``/sim/truth`` sample before deciding to
    stop, so a finished run has iterations + 1 of them; an ``aborted`` run
    (interrupted, or stopped by an error before its sample) may have
    iterations.
    """
    from mcap.reader import make_reader

    if not path.is_file():
        return "log.mcap is missing"
    try:
        with open_regular(path) as f:
            f.seek(0, 2)
            size = f.tell()
            if size < 2 * len(MCAP_MAGIC):
                return f"log.mcap is damaged ({size} bytes, too short for an MCAP file)"
            f.seek(size - len(MCAP_MAGIC))
            if f.read() != MCAP_MAGIC:
                return "log.mcap is damaged (no MCAP end marker: truncated?)"
            f.seek(0)
            summary = make_reader(f).get_summary()
    except Exception as exc:  # noqa: BLE001 - any reader failure means the file is unusable
        return f"log.mcap is damaged ({type(exc).__name__}: {' '.join(str(exc).split())})"
    if summary is None or summary.statistics is None:
        return "log.mcap is damaged (no summary section)"
    if iterations is not None:
        counts = summary.statistics.channel_message_counts
        truth = [cid for cid, ch in summary.channels.items() if ch.topic == "/sim/truth"]
        n = sum(counts.get(cid, 0) for cid in truth)
        expected = (iterations, iterations + 1) if aborted else (iterations + 1,)
        if truth and n and n not in expected:
            return f"log.mcap is incomplete ({n} truth samples for {iterations} iterations)"
    return None


def _number(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))


def metrics_problem(m: Any) -> str | None:
    """What is wrong with a parsed metrics.json document (types and ranges), or None."""
    if not isinstance(m, dict):
        return "not a JSON object"
    if m.get("status") not in LOOP_STATUSES:
        return f"status {m.get('status')!r} is not one of {', '.join(LOOP_STATUSES)}"
    for key in ("stop_reason", "controller", "perturbation"):
        if not isinstance(m.get(key), str):
            return f"{key} is not a string"
    for key in ("seed", "iterations"):
        v = m.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            return f"{key} is not a non-negative integer"
    for key in ("duration_s", "final_error_norm"):
        if not _number(m.get(key)):
            return f"{key} is not a number"
    for key in DEVIATIONS:
        d = m.get(key)
        if not isinstance(d, dict) or not all(_number(d.get(s)) for s in ("max", "mean")):
            return f"{key} is not {{max, mean}} numbers"
    return None


def read_metrics(path: Path) -> dict[str, Any]:
    """A run's metrics.json, checked by :func:`metrics_problem`; ValueError says what is wrong."""
    try:
        text = read_regular_text(path)
    except FileNotFoundError:
        raise ValueError("metrics.json is missing (the run did not finish)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"metrics.json cannot be read ({exc})") from None
    except NotRegular as exc:
        raise ValueError(f"metrics.json cannot be read ({exc.detail})") from None
    try:
        m = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"metrics.json is damaged ({exc})") from None
    problem = metrics_problem(m)
    if problem:
        raise ValueError(f"metrics.json is damaged ({problem})")
    return m


def read_config(path: Path) -> Any:
    """A run's config.yaml as a RunConfig; ValueError says what is wrong."""
    from ..settings.config import load_run_config

    if not path.is_file():
        raise ValueError("config.yaml is missing")
    try:
        return load_run_config(path)
    except InputError as exc:
        raise ValueError(f"config.yaml is damaged ({exc.field + ': ' if exc.field else ''}{exc.detail})") from None


def check_run(run_dir: Path, planned: Any | None = None) -> RunCheck:
    """Check a run folder's three files, each whole and all in agreement.

    With ``planned`` (the RunConfig a sweep plans for this folder),
    config.yaml must be exactly its YAML text; otherwise it must read as a
    run config.
    """
    metrics: dict[str, Any] | None = None
    cfg: Any = planned
    problem: str | None = None
    if planned is not None:
        try:
            text = read_regular_text(run_dir / "config.yaml")
        except (OSError, UnicodeDecodeError, NotRegular):
            return RunCheck(None, None, "config.yaml is missing or unreadable")
        if text != planned.to_yaml():
            return RunCheck(None, None, "config.yaml is not the planned run's")
    else:
        try:
            cfg = read_config(run_dir / "config.yaml")
        except ValueError as exc:
            problem = str(exc)
    try:  # read even when config.yaml is wrong: a report still shows what the run measured
        metrics = read_metrics(run_dir / "metrics.json")
    except ValueError as exc:
        problem = problem or str(exc)
    if problem is not None or metrics is None:
        return RunCheck(metrics, cfg, problem)
    want = {"controller": cfg.controller, "perturbation": cfg.perturbation.name, "seed": cfg.seed}
    for key, value in want.items():
        if metrics.get(key) != value:
            return RunCheck(
                metrics, cfg, f"metrics.json and config.yaml disagree on {key} ({metrics.get(key)!r} vs {value!r})"
            )
    problem = check_log(run_dir / "log.mcap", metrics["iterations"], aborted=metrics["status"] == "aborted")
    return RunCheck(metrics, cfg, problem)
