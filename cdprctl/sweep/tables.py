"""Sweep tables: summary.csv (a row per run), aggregate.csv (statistics per group) and the ratio table.

Pure functions of :class:`~cdprctl.sweep.execute.RunRecord` lists and rows;
nothing here runs an experiment.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import InputError
from ..files import open_regular
from ..runner.experiment import atomic_write
from .paper import AGGREGATED, METRICS, PAPER_GROUPS, RATIO_PAIR
from .status import FAILED, PENDING

if TYPE_CHECKING:  # pragma: no cover - typing only
    from .execute import RunRecord, SweepResult

SUMMARY = "summary.csv"
#: A run stopped before it could converge or time out (safety stop, interruption, fault).
ABORTED = "aborted"
#: Statuses whose runs are shown apart and never averaged into a group's statistics.
NOT_AVERAGED = (ABORTED, FAILED, PENDING)
AGGREGATE = "aggregate.csv"


def _fmt(v: Any) -> str:
    """CSV text of a value: floats in their shortest exact form, NaN and None as empty."""
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def summary_row(rec: RunRecord, setting_columns: Sequence[str]) -> dict[str, Any]:
    """One summary.csv row (typed values) for a run record."""
    r, m = rec.run, rec.metrics or {}
    row: dict[str, Any] = {"run": r.name, "controller": r.controller, "perturbation": r.perturbation, "seed": r.seed}
    row.update({c: r.settings.get(c, "") for c in setting_columns})
    row["status"] = rec.status
    for col, (key, stat) in METRICS.items():
        row[col] = (m.get(key) or {}).get(stat)
    row["iterations"] = m.get("iterations")
    row["duration_s"] = m.get("duration_s")
    row["final_error_norm"] = m.get("final_error_norm")
    row["stop_reason"] = m.get("stop_reason", "")
    row["error"] = rec.error
    return row


def summary_columns(setting_columns: Sequence[str]) -> list[str]:
    """Column order of summary.csv (the columns the README lists first, then the settings, then the rest)."""
    return [
        "run",
        "controller",
        "perturbation",
        "seed",
        *setting_columns,
        "status",
        *METRICS,
        "iterations",
        "duration_s",
        "final_error_norm",
        "stop_reason",
        "error",
    ]


def _std(xs: list[float]) -> float:
    """Sample standard deviation (n − 1); NaN for fewer than two values."""
    if len(xs) < 2:
        return math.nan
    mu = sum(xs) / len(xs)
    return math.sqrt(sum((x - mu) ** 2 for x in xs) / (len(xs) - 1))


def aggregate(rows: Sequence[dict[str, Any]], setting_columns: Sequence[str]) -> list[dict[str, Any]]:
    """Aggregate summary rows by group (controller, perturbation, settings): mean, std, max over seeds.

    Only runs that ended as a run ends (``converged`` or ``timeout``) count in
    the statistics (``ok``); ``aborted`` (a safety stop, an interruption, a
    fault), ``failed`` and ``pending`` runs are counted apart and never
    averaged in. Groups keep the order of first
    appearance. ``group`` is the paper's Fig. 7 letter where one applies.
    """
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for row in rows:
        key = (str(row["controller"]), str(row["perturbation"]), *(str(row[c]) for c in setting_columns))
        groups.setdefault(key, []).append(row)
    out = []
    for key, members in groups.items():
        ok = [m for m in members if m["status"] not in NOT_AVERAGED]
        agg: dict[str, Any] = {
            "group": PAPER_GROUPS.get((key[0], key[1]), ""),
            "controller": key[0],
            "perturbation": key[1],
        }
        agg.update(dict(zip(setting_columns, key[2:])))
        agg.update(
            {
                "runs": len(members),
                "ok": len(ok),
                "converged": sum(m["status"] == "converged" for m in members),
                "aborted": sum(m["status"] == ABORTED for m in members),
                "failed": sum(m["status"] == FAILED for m in members),
                "pending": sum(m["status"] == PENDING for m in members),
            }
        )
        for col in AGGREGATED:
            xs = [float(m[col]) for m in ok if m[col] is not None and not math.isnan(float(m[col]))]
            agg[f"{col}_mean"] = sum(xs) / len(xs) if xs else math.nan
            agg[f"{col}_std"] = _std(xs)
            agg[f"{col}_max"] = max(xs) if xs else math.nan
        out.append(agg)
    return out


def aggregate_columns(setting_columns: Sequence[str]) -> list[str]:
    """Column order of aggregate.csv."""
    stats = [f"{c}_{s}" for c in AGGREGATED for s in ("mean", "std", "max")]
    return [
        "group",
        "controller",
        "perturbation",
        *setting_columns,
        "runs",
        "ok",
        "converged",
        "aborted",
        "failed",
        "pending",
        *stats,
    ]


def ratios(agg_rows: Sequence[dict[str, Any]], setting_columns: Sequence[str]) -> list[dict[str, Any]]:
    """Classic / tracking (:data:`~cdprctl.sweep.paper.RATIO_PAIR`) ratio of each deviation figure's mean over seeds, per perturbation and settings."""
    by_key = {(r["controller"], r["perturbation"], *(r[c] for c in setting_columns)): r for r in agg_rows}
    out = []
    for r in agg_rows:
        if r["controller"] != RATIO_PAIR[0]:
            continue
        rest = (r["perturbation"], *(r[c] for c in setting_columns))
        t = by_key.get((RATIO_PAIR[1], *rest))
        if t is None:
            continue
        row: dict[str, Any] = {"perturbation": r["perturbation"], **{c: r[c] for c in setting_columns}}
        for col in METRICS:
            a, b = r[f"{col}_mean"], t[f"{col}_mean"]
            row[col] = a / b if b and not (math.isnan(a) or math.isnan(b)) else math.nan
        out.append(row)
    return out


def _csv(columns: Sequence[str], rows: Iterable[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({c: _fmt(row.get(c)) for c in columns})
    return buf.getvalue()


def write_tables(result: SweepResult) -> None:
    """Write summary.csv and aggregate.csv of a sweep result."""
    cols = result.plan.setting_columns
    rows = [summary_row(r, cols) for r in result.records]
    atomic_write(result.summary_path, _csv(summary_columns(cols), rows))
    atomic_write(result.aggregate_path, _csv(aggregate_columns(cols), aggregate(rows, cols)))


def read_summary(path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Read a summary.csv back: typed rows and the swept-setting columns."""
    try:
        with io.TextIOWrapper(open_regular(path), encoding="utf-8", newline="") as f:
            reader = csv.DictReader(f)
            raw = list(reader)
            header = list(reader.fieldnames or [])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot read: {exc}", file=path) from None
    base = set(summary_columns([]))
    missing = [c for c in ("run", "controller", "perturbation", "seed", "status", *METRICS) if c not in header]
    if missing:
        raise InputError(f"not a sweep summary (missing columns: {', '.join(missing)})", file=path)
    settings = [c for c in header if c not in base]
    rows = []
    for i, r in enumerate(raw, start=2):
        row: dict[str, Any] = dict(r)
        try:
            row["seed"] = int(r["seed"])
            for col in (*METRICS, "duration_s", "final_error_norm"):
                row[col] = float(r[col]) if r.get(col) not in (None, "") else None
            row["iterations"] = int(r["iterations"]) if r.get("iterations") not in (None, "") else None
        except ValueError as exc:
            raise InputError(f"line {i}: {exc}", file=path) from None
        rows.append(row)
    return rows, settings
