"""A map's files: points.csv, the PLY point cloud of a workspace, and the figures (as paper Fig. 5)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..durable import writing
from ..geometry import se3
from .maps import WorkspaceMap


def points_table(wm: WorkspaceMap) -> tuple[list[str], np.ndarray]:
    """Header and rows of points.csv: x, y, z, rx_deg, ry_deg, rz_deg, sfw, csw, fc (0/1; empty when not computed), margins."""
    r = wm.results
    eul = np.array([se3.matrix_to_pose(_T(R))[3:] for R in wm.orientations])
    eul = np.tile(eul, (len(r.positions) // wm.n_orient, 1))
    nan = np.full(len(r.positions), np.nan)
    cols = [
        r.positions[:, 0],
        r.positions[:, 1],
        r.positions[:, 2],
        eul[:, 0],
        eul[:, 1],
        eul[:, 2],
        nan if r.sfw is None else r.sfw.astype(float),
        nan if r.csw is None else r.csw.astype(float),
        nan if r.fc is None else r.fc.astype(float),
        nan if r.sfw_slack is None else r.sfw_slack,
        nan if r.csw_margin is None else r.csw_margin,
    ]
    return (
        ["x", "y", "z", "rx_deg", "ry_deg", "rz_deg", "sfw", "csw", "fc", "tension_slack_n", "stability_margin"],
        np.stack(cols, axis=1),
    )


def _T(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def write_csv(wm: WorkspaceMap, path: Path) -> None:
    """points.csv (flags as 0/1, margins with 6 significant digits, empty where not computed)."""
    with writing(path):
        _write_csv(wm, path)


def _write_csv(wm: WorkspaceMap, path: Path) -> None:
    header, rows = points_table(wm)
    with path.open("w", encoding="utf-8") as f:
        f.write(",".join(header) + "\n")
        for row in rows:
            cells = []
            for j, v in enumerate(row):
                if math.isnan(v):
                    cells.append("")
                elif 6 <= j <= 8:
                    cells.append(str(int(v)))
                else:
                    cells.append(f"{v:.6g}")
            f.write(",".join(cells) + "\n")


def write_ply(wm: WorkspaceMap, path: Path) -> int:
    """ASCII PLY of the positions in the map's workspace (every orientation), coloured by margin; returns the count."""
    name = wm.kind
    flags = wm.computed(name)
    margin_name = "sfw_slack" if name == "sfw" else "csw_margin"
    margins = wm.computed(margin_name)
    pos = wm.results.positions[:: wm.n_orient][flags]
    mv = margins[flags]
    lo, hi = (float(mv.min()), float(mv.max())) if len(mv) else (0.0, 1.0)
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    cols = (np.asarray(cmap((mv - lo) / (hi - lo) if hi > lo else np.zeros_like(mv)))[:, :3] * 255).astype(int)
    with writing(path), path.open("w", encoding="ascii") as f:
        f.write("ply\nformat ascii 1.0\n")
        f.write(f"comment cdprctl workspace {name} bounds {wm.bounds.name}; margin = {margin_name}\n")
        f.write(
            f"element vertex {len(pos)}\nproperty float x\nproperty float y\nproperty float z\n"
            "property float margin\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        )
        for p, m_, c in zip(pos, mv, cols):
            f.write(f"{p[0]:.6g} {p[1]:.6g} {p[2]:.6g} {m_:.6g} {c[0]} {c[1]} {c[2]}\n")
    return len(pos)


#: Half the span (m) a figure gives an axis along which the grid has one value.
ONE_VALUE_HALF_SPAN_M = 0.05


def _span(a: float, b: float) -> tuple[float, float]:
    """Plot limits for a grid axis from ``a`` to ``b``: the axis itself, or ±:data:`ONE_VALUE_HALF_SPAN_M` around one value."""
    return (a, b) if b > a else (a - ONE_VALUE_HALF_SPAN_M, a + ONE_VALUE_HALF_SPAN_M)


def margin_norm(vol: np.ndarray) -> tuple[Any, float, float]:
    """A colour scale centred on 0 with its own range on each side: (norm, low, high).

    Each side ends at the 95th percentile of that side's magnitudes (a few
    extreme cells must not wash out the rest), so a region of small positive
    margins next to large negative ones still shows green across its range
    instead of a pale band around its contour.
    """
    from matplotlib.colors import TwoSlopeNorm

    finite = vol[np.isfinite(vol)]
    neg, pos = -finite[finite < 0], finite[finite > 0]
    hi = float(np.percentile(pos, 95)) if pos.size else 0.0
    lo = -float(np.percentile(neg, 95)) if neg.size else 0.0
    scale = max(hi, -lo, 1e-12)
    hi = hi if hi > 0 else 1e-3 * scale  # a side with no value keeps a sliver, so that 0 stays the centre
    lo = lo if lo < 0 else -1e-3 * scale
    return TwoSlopeNorm(vcenter=0.0, vmin=lo, vmax=hi), lo, hi


def write_figures(wm: WorkspaceMap, out: Path) -> list[Path]:
    """workspace_3d.png (point clouds, as Fig. 5) and slices_<margin>.png (z slices coloured by margin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("sfw", "csw", "fc") if wm.per_position(n) is not None]
    titles = {"sfw": "SFW (static feasible)", "csw": "CSW (control stability)", "fc": "FC = SFW ∩ CSW"}
    pos = wm.results.positions[:: wm.n_orient]
    # an axis of one value gets a span around it: a figure's limits must differ (matplotlib warns otherwise)
    (x0, x1), (y0, y1), (z0, z1) = (_span(a, b) for a, b, _ in wm.grid.axes)
    paths = []
    fig = plt.figure(figsize=(5.2 * len(names), 5.4))
    for i, name in enumerate(names):
        ax = fig.add_subplot(1, len(names), i + 1, projection="3d")
        f = wm.computed(name)
        p = pos[f]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=p[:, 2], cmap="viridis", s=14, depthshade=True, vmin=z0, vmax=z1)
        ax.set(xlim=(x0, x1), ylim=(y0, y1), zlim=(z0, z1), xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
        ax.set_title(f"{titles[name]}\n{int(f.sum())}/{len(f)} positions ({100 * f.mean():.1f} %)", fontsize=11)
        ax.view_init(elev=22, azim=-55)
    orient = (
        "constant orientation"
        if wm.n_orient == 1
        else f"{wm.n_orient} orientations (up to {wm.bounds.orientations.max_rotation_deg:g}°)"
    )
    fig.suptitle(f"ACROBOT workspaces — bounds '{wm.bounds.name}', {orient} (colour: height)", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    p3 = out / "workspace_3d.png"
    with writing(p3):
        fig.savefig(p3, dpi=110)
    plt.close(fig)
    paths.append(p3)

    nx, ny, nz = wm.grid.shape
    zs = sorted(set(np.linspace(0, nz - 1, min(nz, 4)).round().astype(int)))
    for mname, label in (("sfw_slack", "tension slack (N)"), ("csw_margin", "stability margin (min eig)")):
        mv = wm.per_position(mname)
        if mv is None:
            continue
        vol = mv.reshape(nx, ny, nz)
        norm, lo, hi = margin_norm(vol)
        fig, axes = plt.subplots(1, len(zs), figsize=(3.6 * len(zs) + 1.4, 3.9), squeeze=False, layout="constrained")
        zv = wm.grid.values()[2]
        for ax, k in zip(axes[0], zs):
            im = ax.imshow(
                np.clip(vol[:, :, k].T, lo, hi),
                origin="lower",
                extent=(x0, x1, y0, y1),
                cmap="RdYlGn",
                norm=norm,
                aspect="equal",
                interpolation="nearest",
            )
            if nx > 1 and ny > 1 and np.nanmin(vol[:, :, k]) < 0 < np.nanmax(vol[:, :, k]):
                xs, ys = wm.grid.values()[:2]
                ax.contour(xs, ys, vol[:, :, k].T, levels=[0.0], colors="k", linewidths=1.5)
            ax.set_title(f"z = {zv[k]:.2f} m", fontsize=11)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        fig.colorbar(im, ax=axes[0].tolist(), label=f"{label}\ngreen > 0 (inside), red < 0; black line: 0", shrink=0.9)
        fig.suptitle(f"{label} — bounds '{wm.bounds.name}' (min over orientations; > 0 inside)", fontsize=12)
        path = out / f"slices_{mname}.png"
        with writing(path):
            fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
