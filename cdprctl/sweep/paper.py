"""The paper's experiment matrix and the figures a sweep reports (Zake et al. 2020, §VI-D, Fig. 7)."""

from __future__ import annotations

#: Controllers, perturbations and repetitions of the paper's matrix (§VI-D, Fig. 7).
DEFAULT_CONTROLLERS: tuple[str, ...] = ("classic", "tracking")
DEFAULT_PERTURBATIONS: tuple[str, ...] = ("none", "V1", "V2")
DEFAULT_REPEAT = 15

#: The paper's Fig. 7 group letters by (controller, perturbation name).
PAPER_GROUPS: dict[tuple[str, str], str] = {
    ("classic", "none"): "A",
    ("tracking", "none"): "B",
    ("classic", "V1"): "C",
    ("tracking", "V1"): "D",
    ("classic", "V2"): "E",
    ("tracking", "V2"): "F",
}

#: The controllers whose deviations the ratio table compares: (numerator, denominator).
RATIO_PAIR: tuple[str, str] = ("classic", "tracking")

#: The four deviation figures: summary.csv column -> (metrics.json key, statistic).
METRICS: dict[str, tuple[str, str]] = {
    "image_dev_max_px": ("image_deviation_px", "max"),
    "image_dev_mean_px": ("image_deviation_px", "mean"),
    "camera_dev_max_m": ("camera_deviation_m", "max"),
    "camera_dev_mean_m": ("camera_deviation_m", "mean"),
}
#: Columns aggregated over seeds in aggregate.csv.
AGGREGATED: tuple[str, ...] = (*METRICS, "duration_s")
