"""The paper's comparison on the two plants, from two sweep folders (docs/elastic.md).

    cdprctl sweep --controller classic --controller tracking --controller smooth -j 2 --out runs/kinematic
    cdprctl sweep --controller classic --controller tracking --controller smooth \\
        --set robot.adapters.sim.plant=elastic -j 2 --out runs/elastic
    python benchmarks/elastic_compare.py runs/kinematic runs/elastic

Prints, per controller and perturbation, the mean over seeds of the image and
3D deviations (max and mean) on each plant, the deviation ratios of tracking
and smooth over classic, and, for the elastic plant, the tension range, the
slack fraction, the fewest taut cables and the largest slack (from each run's
metrics.json).
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

KEYS = ("image_dev_max_px", "image_dev_mean_px", "camera_dev_max_m", "camera_dev_mean_m")


def groups(folder: Path) -> dict[tuple[str, str], list[dict[str, str]]]:
    """summary.csv rows by (controller, perturbation)."""
    out: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    with open(folder / "summary.csv", newline="") as f:
        for row in csv.DictReader(f):
            out[(row["controller"], row["perturbation"])].append(row)
    return out


def means(rows: list[dict[str, str]]) -> np.ndarray:
    v = np.array([[float(r[k]) for k in KEYS] for r in rows])
    v[:, 2:] *= 1e3  # mm
    return v.mean(axis=0)


def main() -> None:
    kin, ela = Path(sys.argv[1]), Path(sys.argv[2])
    gk, ge = groups(kin), groups(ela)
    controllers = ("classic", "tracking", "smooth")
    perts = ("none", "V1", "V2")
    print(
        "| controller | perturbation | kinematic: image max / mean (px), 3D max / mean (mm) | elastic: same | runs converged (kin / ela) |"
    )
    print("|---|---|---|---|---|")
    for p in perts:
        for c in controllers:
            a, b = means(gk[(c, p)]), means(ge[(c, p)])
            nk = sum(r["status"] == "converged" for r in gk[(c, p)])
            ne = sum(r["status"] == "converged" for r in ge[(c, p)])
            print(
                f"| {c} | {p} | {a[0]:.2f} / {a[1]:.2f}, {a[2]:.2f} / {a[3]:.2f} | "
                f"{b[0]:.2f} / {b[1]:.2f}, {b[2]:.2f} / {b[3]:.2f} | {nk}/{len(gk[(c, p)])} / {ne}/{len(ge[(c, p)])} |"
            )
    print()
    print("| perturbation | ratio over classic | kinematic: image max, image mean, 3D max, 3D mean | elastic: same |")
    print("|---|---|---|---|")
    for p in perts:
        for c in ("tracking", "smooth"):
            rk = means(gk[("classic", p)]) / means(gk[(c, p)])
            re = means(ge[("classic", p)]) / means(ge[(c, p)])
            print(
                f"| {p} | classic / {c} | {', '.join(f'{v:.2f}' for v in rk)} | {', '.join(f'{v:.2f}' for v in re)} |"
            )
    print()
    print(
        "| controller | perturbation | tension min–max (N) | slack fraction (mean, max) | fewest taut cables | largest slack (mm), cable |"
    )
    print("|---|---|---|---|---|---|")
    for p in perts:
        for c in controllers:
            ms = [json.loads((ela / r["run"] / "metrics.json").read_text()) for r in ge[(c, p)]]
            tmin = min(m["tension_n"]["min"] for m in ms)
            tmax = max(m["tension_n"]["max"] for m in ms)
            sf = np.array([m["slack_fraction"] for m in ms])
            taut = min(m["fewest_taut_cables"] for m in ms)
            worst = max(ms, key=lambda m: m["most_slack_cable"]["slack_m"])["most_slack_cable"]
            print(
                f"| {c} | {p} | {tmin:.2f}–{tmax:.2f} | {sf.mean():.3f}, {sf.max():.3f} | {taut} | "
                f"{worst['slack_m'] * 1e3:.2f}, {worst['cable']} |"
            )


if __name__ == "__main__":
    main()
