"""The units a person reads: px for image deviations, mm for 3D deviations, ratios as plain numbers.

metrics.json, summary.csv and aggregate.csv keep SI (m); these helpers only
format numbers for text a person reads (the run summary, report.md,
compare.md).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["MM_PER_M", "fmt", "fmt_mm", "fmt_px", "fmt_ratio", "ratio"]

MM_PER_M = 1000.0


def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def fmt(v: Any, digits: int) -> str:
    """``v`` with ``digits`` decimals; ``n/a`` for None or NaN."""
    return "n/a" if _missing(v) else f"{float(v):.{digits}f}"


def fmt_px(v_px: Any, digits: int = 3) -> str:
    """An image deviation in px."""
    return fmt(v_px, digits)


def fmt_mm(v_m: Any, digits: int = 3) -> str:
    """A 3D deviation given in m, written in mm."""
    return "n/a" if _missing(v_m) else fmt(float(v_m) * MM_PER_M, digits)


def ratio(a: Any, b: Any) -> float:
    """a / b; NaN when either is missing or b is 0."""
    if _missing(a) or _missing(b) or float(b) == 0.0:
        return math.nan
    return float(a) / float(b)


def fmt_ratio(r: Any, digits: int = 2) -> str:
    """A ratio (no unit), e.g. ``1.93×``."""
    return "n/a" if _missing(r) else f"{float(r):.{digits}f}×"
