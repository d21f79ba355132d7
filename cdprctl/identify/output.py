"""What ``cdprctl identify`` writes: the identified robot profile and the report (identify.md, identify.json)."""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..geometry import se3
from ..outputs import write_file
from ..settings.profiles import RobotProfile
from ..settings.yamlio import SafeDumper
from .solve import Identification

__all__ = ["identified_profile", "report_data", "report_markdown", "write_outputs"]

#: a data direction whose prior-scaled singular value is below this is seen less well by the data than by the prior
WEAK_SINGULAR_VALUE = 1.0
#: ... and below this (relative to the largest) not at all
NULL_RELATIVE = 1e-6


def _pose(T: np.ndarray) -> list[float]:
    return [float(v) for v in se3.matrix_to_pose(T)]


def identified_profile(
    believed: RobotProfile,
    res: Identification,
    logs: list[str],
    date: str,
    believed_source: str | None = None,
    encoders_of: str | None = None,
) -> RobotProfile:
    """The believed profile with the identified exit and anchor points and hand-eye, ``assumptions`` saying so.

    Its simulated robots keep the truth they were identified against: a ``sim`` or ``hil`` section whose
    ``truth`` is unset simulated the believed profile itself, so it gets ``truth: believed_source`` (the
    believed profile's shipped name or file) when that is given — a run of the identified profile in
    simulation is then the identified model on that robot, not on itself.

    ``encoders_of``: the adapter whose encoders the logs read. The estimated offsets ``o`` (reading = length
    + o) are taken out of its drives' ``length_offset_m`` (or, for ``sim``, its ``encoders.offset_m``), so
    that the identified model's lengths are what its encoders read: an operator move (``hw goto``) with the
    identified profile finds the pose its lengths fit.
    """
    p, sig = res.params(), res.sigma()
    L = res.layout
    data = believed.model_dump(mode="json")
    if believed_source is not None:
        for section in data.get("adapters", {}).values():
            if section.get("kind") in ("sim", "hil") and section.get("truth") is None:
                section["truth"] = believed_source
    data["name"] = believed.name if believed.name.endswith("-identified") else f"{believed.name}-identified"
    data["geometry"] = {"exit_points_m": p["a"].tolist(), "anchor_points_m": p["b"].tolist()}
    offsets = [float(v) for v in p["offsets"]]
    section = data.get("adapters", {}).get(encoders_of) if encoders_of is not None and L.offsets else None
    if section is not None and isinstance(section.get("drives"), list) and len(section["drives"]) == len(offsets):
        for drive, o in zip(section["drives"], offsets):
            drive["length_offset_m"] = float(drive.get("length_offset_m", 0.0)) - o
    elif section is not None and section.get("kind") == "sim":
        enc = dict(section.get("encoders") or {})
        old = enc.get("offset_m", 0.0)
        old = old if isinstance(old, list) else [float(old)] * len(offsets)
        enc["offset_m"] = [float(a) - o for a, o in zip(old, offsets)]
        section["encoders"] = enc
    data["camera"]["hand_eye"] = _pose(res.pTc())
    src = ", ".join(logs) if len(logs) <= 3 else f"{logs[0]} … {logs[-1]}"
    sa = sig[L.exit].reshape(-1, 3).max() * 1e3
    sb = sig[L.anchor].reshape(-1, 3).max() * 1e3
    sh = sig[L.hand_eye]
    what = (
        f"identified by cdprctl identify on {date} from {len(logs)} log(s) ({src}), starting from "
        f"profile '{believed.name}'"
    )
    assumptions = dict(data.get("assumptions") or {})
    assumptions["geometry.exit_points_m"] = f"{what}; largest standard deviation {sa:.2g} mm per axis (identify.md)."
    assumptions["geometry.anchor_points_m"] = f"{what}; largest standard deviation {sb:.2g} mm per axis (identify.md)."
    assumptions["camera.hand_eye"] = (
        f"{what}; standard deviation {sh[:3].max() * 1e3:.2g} mm, "
        f"{math.degrees(sh[3:].max()):.2g} deg per axis (identify.md)."
    )
    if section is not None:
        key = "drives" if isinstance(section.get("drives"), list) else "encoders"
        assumptions[f"adapters.{encoders_of}.{key}"] = (
            f"{what}: the estimated encoder offsets taken out (largest {max(map(abs, offsets)) * 1e3:.2f} mm)."
        )
    data["assumptions"] = assumptions
    data["description"] = (data.get("description") or "").rstrip() + f" Calibrated by cdprctl identify on {date}."
    return RobotProfile.model_validate(data)


def _directions(res: Identification) -> list[dict[str, Any]]:
    """The data's weak and unseen directions, named by their largest components and their part in the gauge."""
    names = res.layout.global_names()
    sv = res.data_singular_values
    out = []
    top = float(sv[0]) if len(sv) else 0.0
    for j in range(len(sv)):
        if sv[j] >= WEAK_SINGULAR_VALUE:
            continue
        v = res.data_directions[:, j]
        order = np.argsort(-np.abs(v))[:4]
        out.append(
            {
                "singular_value": float(sv[j]),
                "seen": "not at all" if sv[j] < NULL_RELATIVE * top else "less than the prior",
                "gauge_fraction": float(res.gauge_in_weak[j]),
                "components": [{"parameter": names[i], "weight": float(v[i])} for i in order],
            }
        )
    return out


def report_data(
    res: Identification, believed: RobotProfile, logs: list[str], date: str, truth: RobotProfile | None = None
) -> dict[str, Any]:
    """Everything the report holds, as JSON-ready data (``identify.json``)."""
    L, names = res.layout, res.layout.global_names()
    x0, x, sig = res.x_before, res.x, res.sigma()
    p0, p = res.params(x0), res.params()
    believed_vals = np.concatenate(
        [p0["a"].ravel(), p0["b"].ravel(), _pose(res.pTc(x0)), _pose(res.bTo(x0)), p0["offsets"]]
    )
    ident_vals = np.concatenate([p["a"].ravel(), p["b"].ravel(), _pose(res.pTc()), _pose(res.bTo()), p["offsets"]])
    if not L.offsets:
        believed_vals, ident_vals = believed_vals[: L.n_global], ident_vals[: L.n_global]
    sig_out = sig.copy()
    for sl in (L.hand_eye, L.tag):
        sig_out[sl.start + 3 : sl.stop] = np.degrees(sig[sl.start + 3 : sl.stop])
    params = []
    for i, name in enumerate(names):
        unit = "deg" if name.split(".")[-1] in ("rx", "ry", "rz") else "m"
        params.append(
            {
                "name": name,
                "unit": unit,
                "believed": float(believed_vals[i]),
                "identified": float(ident_vals[i]),
                "change": float(ident_vals[i] - believed_vals[i]),
                "sigma": float(sig_out[i]),
            }
        )
    sv = res.data_singular_values
    nz = sv[sv > NULL_RELATIVE * sv[0]]
    out: dict[str, Any] = {
        "date": date,
        "believed_profile": believed.name,
        "logs": logs,
        "samples": int(res.problem.N),
        "solver": res.solver,
        "weights": res.problem.weights.__dict__,
        "offsets_estimated": L.offsets,
        "residuals": {"before": res.residual_stats(x0), "after": res.residual_stats(x)},
        "parameters": params,
        "conditioning": {
            "with_priors": res.condition,
            "data_only_seen_directions": float(nz[0] / nz[-1]) if len(nz) else math.inf,
            "data_singular_values": [float(v) for v in sv],
            "scale": "each parameter divided by its prior standard deviation",
        },
        "gauge": res.gauge_names,
        "weak_directions": _directions(res),
        "cables": {
            "tensions_known": res.solver.get("tensions_known", False),
            "taut_above_n": res.solver.get("taut_above_n"),
            "axial_stiffness_n": res.solver.get("axial_stiffness_n"),
            "slack_samples": res.solver.get("slack_samples", [0] * res.problem.m),
            "largest_stretch_mm": res.solver.get("largest_stretch_mm", 0.0),
        },
        "held_directions": res.held,
        "largest_point_move_mm": res.solver.get("largest_point_move_mm"),
        "largest_point_move_free_mm": res.solver.get("largest_point_move_free_mm"),
    }
    if truth is not None:
        out["truth"] = truth_errors(res, believed, truth)
    return out


def truth_errors(res: Identification, believed: RobotProfile, truth: RobotProfile) -> dict[str, float]:
    """Errors against a known truth (simulation): RMS over the exit and anchor points, hand-eye."""
    p = res.params()

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))

    a_t, b_t = np.array(truth.geometry.exit_points_m), np.array(truth.geometry.anchor_points_m)
    a_b, b_b = np.array(believed.geometry.exit_points_m), np.array(believed.geometry.anchor_points_m)
    T_t, T_b = se3.pose_to_matrix(truth.camera.hand_eye), se3.pose_to_matrix(believed.camera.hand_eye)
    out = {}
    for label, a, b, T in (("before", a_b, b_b, T_b), ("after", p["a"], p["b"], res.pTc())):
        E = se3.inverse(T_t) @ T
        out[f"exit_rms_mm_{label}"] = rms(a - a_t) * 1e3
        out[f"anchor_rms_mm_{label}"] = rms(b - b_t) * 1e3
        out[f"hand_eye_mm_{label}"] = float(np.linalg.norm(T[:3, 3] - T_t[:3, 3]) * 1e3)
        out[f"hand_eye_deg_{label}"] = float(np.degrees(np.linalg.norm(se3.theta_u(E[:3, :3]))))
    return out


def _fmt(v: float, unit: str) -> str:
    return f"{v * 1e3:.3f} mm" if unit == "m" else f"{v:.4f}°"


def report_markdown(data: dict[str, Any]) -> str:
    """``identify.md``: the same content as ``identify.json``, as tables."""
    r0, r1 = data["residuals"]["before"], data["residuals"]["after"]
    c = data["conditioning"]
    lines = [
        f"# Calibration of '{data['believed_profile']}' ({data['date']})",
        "",
        f"{data['samples']} samples from {len(data['logs'])} log(s): " + ", ".join(f"`{g}`" for g in data["logs"]),
        "",
        f"Solver: {data['solver']['message']} ({data['solver']['nfev']} evaluations, "
        f"{data['solver']['setup_s'] + data['solver']['solve_s']:.2f} s).",
        "",
        "## Residuals (RMS)",
        "",
        "| | cable length | tag position | tag orientation | weighted cost |",
        "|---|---|---|---|---|",
        f"| believed profile | {r0['cable_rms_mm']:.3f} mm | {r0['camera_translation_rms_mm']:.3f} mm | "
        f"{r0['camera_rotation_rms_deg']:.4f}° | {r0['weighted_cost']:.4g} |",
        f"| identified | {r1['cable_rms_mm']:.3f} mm | {r1['camera_translation_rms_mm']:.3f} mm | "
        f"{r1['camera_rotation_rms_deg']:.4f}° | {r1['weighted_cost']:.4g} |",
        "",
        "Before: the believed geometry, hand-eye and tag pose, each pose fitted to its cable lengths.",
        "",
    ]
    if "truth" in data:
        t = data["truth"]
        lines += [
            "## Against the truth (simulation)",
            "",
            "| | exit points RMS | anchor points RMS | hand-eye |",
            "|---|---|---|---|",
            f"| believed | {t['exit_rms_mm_before']:.3f} mm | {t['anchor_rms_mm_before']:.3f} mm | "
            f"{t['hand_eye_mm_before']:.3f} mm, {t['hand_eye_deg_before']:.3f}° |",
            f"| identified | {t['exit_rms_mm_after']:.3f} mm | {t['anchor_rms_mm_after']:.3f} mm | "
            f"{t['hand_eye_mm_after']:.3f} mm, {t['hand_eye_deg_after']:.3f}° |",
            "",
        ]
    lines += [
        "## Parameters",
        "",
        "Rotations of the hand-eye and the tag pose as `[rx, ry, rz]` (R = Rx·Ry·Rz); "
        "σ of a rotation: about each axis of its own frame.",
        "",
        "| parameter | believed | identified | change | σ |",
        "|---|---|---|---|---|",
    ]
    for q in data["parameters"]:
        u = q["unit"]
        bel = f"{q['believed']:.6f}" + (" m" if u == "m" else "°")
        idn = f"{q['identified']:.6f}" + (" m" if u == "m" else "°")
        lines.append(f"| {q['name']} | {bel} | {idn} | {_fmt(q['change'], u)} | {_fmt(q['sigma'], u)} |")
    lines += [
        "",
        "## Conditioning",
        "",
        f"Condition number of the weighted Jacobian with the priors (poses eliminated, each parameter scaled by "
        f"its prior σ): {c['with_priors']:.4g}. Of the data alone, over the directions it sees: "
        f"{c['data_only_seen_directions']:.4g}.",
        "",
        "## What the data cannot see",
        "",
        "Directions of the global parameters (prior-scaled) whose singular value in the data's weighted "
        "Jacobian is below 1: the data pins them less than the prior does, so they stay near the believed "
        "values. The gauge is the twelve motions of the base frame (the exit points and the tag together) "
        "and of the platform frame (the anchor points and the camera together) that change no measurement; "
        "the priors on the tag pose and the start pose fix them.",
        "",
        "| singular value | seen | part in the gauge | largest components |",
        "|---|---|---|---|",
    ]
    for d in data["weak_directions"]:
        comps = ", ".join(f"{e['parameter']} {e['weight']:+.2f}" for e in d["components"])
        lines.append(f"| {d['singular_value']:.3g} | {d['seen']} | {d['gauge_fraction']:.3f} | {comps} |")
    lines += ["", "Gauge directions: " + "; ".join(data["gauge"]) + ".", ""]
    lines += _held_markdown(data)
    lines += _cables_markdown(data)
    return "\n".join(lines)


def _held_markdown(data: dict[str, Any]) -> list[str]:
    """The section on the directions kept at the believed values."""
    held = data.get("held_directions") or []
    lines = ["## Held at the believed values", ""]
    if not held:
        return lines + [
            "None: the data determines every direction outside the gauge (singular value 1 or more). "
            f"Largest move of an exit or anchor point: {data['largest_point_move_mm']:.2f} mm.",
            "",
        ]
    lines += [
        f"The data does not determine {len(held)} direction(s) outside the gauge (singular value below 1): "
        "the identified profile keeps the believed values along them and changes only the determined "
        f"directions. Largest move of an exit or anchor point: {data['largest_point_move_mm']:.2f} mm "
        f"(the free fit: {data['largest_point_move_free_mm']:.2f} mm). Excite the robot through more poses "
        "(`cdprctl identify --excite`) to determine them.",
        "",
        "| singular value | the free fit's change (prior σ) | its largest change | largest components |",
        "|---|---|---|---|",
    ]
    for h in held:
        big = h["largest_free_change"]
        unit = "°" if big["parameter"].split(".")[-1] in ("rx", "ry", "rz") else " mm"
        value = math.degrees(big["value"]) if unit == "°" else big["value"] * 1e3
        comps = ", ".join(f"{e['parameter']} {e['weight']:+.2f}" for e in h["components"])
        lines.append(
            f"| {h['singular_value']:.3g} | {h['free_change_prior_sigma']:+.3g} | {big['parameter']} "
            f"{value:+.2f}{unit} | {comps} |"
        )
    return lines + [""]


def _cables_markdown(data: dict[str, Any]) -> list[str]:
    """The section on slack cables and stretch."""
    c = data["cables"]
    if not c["tensions_known"]:
        return [
            "## Slack cables",
            "",
            "The logs report no tensions: every cable reading counts, as the length of a rigid cable.",
            "",
        ]
    n = data["samples"]
    ea = c["axial_stiffness_n"]
    lines = [
        "## Slack cables",
        "",
        f"The logs report the cables' tensions: a reading whose tension is at or below {c['taut_above_n']:g} N "
        "in either winch reading around its sample is dropped (a slack cable's paid-out length says nothing "
        "about the geometry); "
        + (
            f"a taut cable's paid-out length L is taken as the geometric length L·(1 + τ/EA) with EA = {ea:g} N "
            f"(largest stretch {c['largest_stretch_mm']:.3f} mm)."
            if ea is not None
            else "cables.axial_stiffness_n is not given: the paid-out length is taken as the geometric one."
        ),
        "",
        "| cable | readings dropped (slack) | of |",
        "|---|---|---|",
    ]
    for i, k in enumerate(c["slack_samples"]):
        lines.append(f"| {i + 1} | {k} ({100.0 * k / max(n, 1):.1f} %) | {n} |")
    return lines + [""]


def _finite(value: Any) -> Any:
    """NaN and infinities as null: the report is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def output_paths(out: Path) -> tuple[Path, Path, Path]:
    """The identified profile ``out`` and the report files beside it: (out, identify.md, identify.json)."""
    return out, out.parent / "identify.md", out.parent / "identify.json"


def write_outputs(
    out: Path, profile: RobotProfile, data: dict[str, Any], force: bool = False
) -> tuple[Path, Path, Path]:
    """Write the profile at ``out`` and ``identify.md`` / ``identify.json`` beside it, each atomically.

    Existing files are replaced only with ``force`` and only when cdprctl wrote them (:mod:`cdprctl.outputs`).
    """
    md, js = out.parent / "identify.md", out.parent / "identify.json"
    text = yaml.dump(profile.model_dump(mode="json"), Dumper=SafeDumper, sort_keys=False, allow_unicode=True)
    payloads = [
        (js, (json.dumps(_finite(data), indent=2, allow_nan=False, default=str) + "\n").encode()),
        (md, report_markdown(data).encode()),
        (out, ("# written by cdprctl identify (see identify.md beside it)\n" + text).encode()),
    ]
    for path, payload in payloads:
        write_file(path, payload, force=force)
    return out, md, js


def today() -> str:
    """The date stamped on an identified profile (UTC)."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d")
