"""Calibration on the hil robot (elastic plant, paid-out encoders), before and after using the drives' tensions.

For each seed: ACROBOT believed off like V2 (as benchmarks/identify_targets.py),
simulated as ACROBOT (``adapters.hil.truth: acrobot``) and kept in a state
file; ``hw set-lengths --pose initial`` on it (the drives' offsets, written to
``lab.yaml``); one goto excitation on ``--adapter hil`` (24 poses, 2 s dwells);
then ``identify`` three ways against the truth: every reading taken as a
rigid cable's and nothing held (what identify did before tensions were used),
slack readings dropped and taut ones stretched but stated at the rigid
readings' σ (``--sigma-taut-length-m 2e-4``), and the default (taut readings
at 0.05 mm).

    python benchmarks/identify_hil.py [--seeds 0-2] [--out DIR]

Prints one table row per seed and way (docs/identify.md, "Results on hil").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import yaml

from cdprctl.identify.believed import believed_robot
from cdprctl.identify.excite import run_excitation
from cdprctl.identify.logdata import load_log
from cdprctl.identify.output import truth_errors
from cdprctl.identify.problem import Weights
from cdprctl.identify.solve import identify
from cdprctl.runner import session
from cdprctl.settings.config import build
from cdprctl.settings.profiles import RobotProfile, load_perturbation, load_robot, load_task


def one_seed(seed: int, out: Path) -> list[str]:
    truth, task = load_robot("acrobot"), load_task("paper")
    d = out / f"s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    data = believed_robot(truth, "acrobot", load_perturbation("V2"), task, seed).model_dump(mode="json")
    data["adapters"]["hil"]["state_file"] = str(d / "hil-state.json")
    (d / "hil-state.json").unlink(missing_ok=True)  # a fresh robot at the home
    (d / "believed.yaml").write_text(yaml.safe_dump(RobotProfile.model_validate(data).model_dump(mode="json")))
    session.set_lengths(build(robot=str(d / "believed.yaml"), adapter="hil"), "initial", d / "lab.yaml", True)
    lab = load_robot(str(d / "lab.yaml"))
    run_excitation(lab, task, 24, d / "excite", by="goto", adapter="hil", seed=seed)
    move = json.loads((d / "excite" / "excitation.json").read_text())["runs"][0]
    g = load_log(d / "excite" / "excite", lab)
    rows = []
    ways = (
        (
            "main (rigid readings)",
            dataclasses.replace(g, tensions=None, tensions_low=None),
            {"hold_undetermined": False},
        ),
        ("`--sigma-taut-length-m 2e-4`", g, {"weights": Weights(taut_length_m=2e-4)}),
        ("default", g, {}),
    )
    for name, log, kw in ways:
        res = identify([log], lab, **kw)
        e = truth_errors(res, lab, truth)
        dropped = " ".join(map(str, res.solver["slack_samples"])) if log.tensions is not None else "—"
        rows.append(
            f"| {seed} | {move['duration_s']:.1f} s ({move['status']}) | {g.n} | {name} | "
            f"{e['exit_rms_mm_after']:.2f} | {e['anchor_rms_mm_after']:.2f} | {e['hand_eye_mm_after']:.2f}, "
            f"{e['hand_eye_deg_after']:.3f} | {len(res.held)} | {dropped} |"
        )
    return rows


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-2")
    ap.add_argument("--out", type=Path, default=Path("runs/identify-hil"))
    args = ap.parse_args()
    print(
        "| seed | excitation | samples | identify | exit RMS (mm) | anchor RMS (mm) | hand-eye (mm, deg) | held | "
        "readings dropped per cable |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for seed in _seeds(args.seeds):
        for row in one_seed(seed, args.out):
            print(row, flush=True)


if __name__ == "__main__":
    main()
