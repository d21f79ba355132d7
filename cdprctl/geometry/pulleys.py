"""Cable lengths through swivelling exit pulleys.

Each exit point ``A_i`` (base frame) sits on a pulley of radius ``r`` that swivels about the vertical
line through ``A_i``. The pulley's plane contains that axis and the anchor ``B_i``; the pulley's circle
touches the axis at ``A_i``, its centre ``r`` from the axis on ``B_i``'s side. The cable runs along the
axis into ``A_i`` (``entry="above"``: from above, moving down; ``"below"``: from below, moving up),
wraps the pulley by an angle ``β_i`` and leaves it at the tangent point ``T_i`` in a straight line to
``B_i``. Its length from ``A_i`` is ``r β_i + |B_i − T_i|``; with ``r = 0`` this is today's point exit.

Coordinates in the pulley's plane: ``ρ`` horizontal from the axis toward ``B_i`` (unit ``h_i``), ``ζ``
along the axis, oriented so that the cable enters moving toward −ζ (ζ = z for ``"above"``, −z for
``"below"``). The centre is at ``(r, 0)``; a point of the circle at angle ``φ`` is
``(r + r cos φ, r sin φ)``, ``A_i`` at ``φ = π``, and the cable wraps toward increasing ``φ``.

The gradient of the length with respect to the anchor is the unit vector ``u_i`` of the straight
part (from ``T_i`` to ``B_i``), as for a point exit; its Hessian is
``[(I − u uᵀ) − (ρ_T / ρ_B) n nᵀ] / f`` with ``f`` the straight part's length, ``n`` the normal of the
pulley's plane and ``ρ_T``, ``ρ_B`` the distances of ``T_i`` and ``B_i`` from the swivel axis: the
swivel carries the tangent point sideways (the wrap's own change is along ``u`` and drops out).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

_TWO_PI = 2.0 * np.pi


class PulleyPaths(NamedTuple):
    """Cable paths over swivelling pulleys (arrays over the cables, base frame)."""

    lengths: np.ndarray  # (m,) wrapped arc plus straight part, m
    tangent_points: np.ndarray  # (m, 3) where the cable leaves the pulley
    units: np.ndarray  # (m, 3) unit vectors of the straight parts, tangent point → anchor
    straight: np.ndarray  # (m,) straight parts' lengths f, m
    wrap: np.ndarray  # (m,) wrap angles β, rad
    normals: np.ndarray  # (m, 3) unit normals of the pulleys' planes (horizontal)
    swivel_ratio: np.ndarray  # (m,) ρ_T / ρ_B: tangent point's over anchor's distance from the swivel axis


def pulley_paths(
    exit_points: np.ndarray, radius: float | np.ndarray, anchors_base: np.ndarray, *, entry: str = "above"
) -> PulleyPaths:
    """Cable paths from the exit points ``A_i`` over their pulleys to the anchors ``B_i`` (both base frame).

    Raises ValueError when an anchor lies inside its pulley's circle, on a swivel axis (the pulley's
    plane is undefined there) with ``r > 0``, or ``entry`` is neither ``"above"`` nor ``"below"``.
    """
    if entry not in ("above", "below"):
        raise ValueError(f'pulley entry must be "above" or "below", got {entry!r}')
    a = np.asarray(exit_points, dtype=float)
    B = np.asarray(anchors_base, dtype=float)
    r = np.asarray(radius, dtype=float)  # one radius or one per cable: broadcast below
    m = len(a)
    sign = 1.0 if entry == "above" else -1.0
    D = B - a
    rho_b = np.hypot(D[:, 0], D[:, 1])
    # (list minima: a third of an array reduction's cost for a handful of cables)
    if min(rho_b.tolist()) > 0.0:
        safe = rho_b
        hx, hy = D[:, 0] / rho_b, D[:, 1] / rho_b
    else:
        if np.any((rho_b == 0.0) & (r > 0.0)):
            raise ValueError("an anchor is on its pulley's swivel axis: the pulley's plane is undefined")
        safe = np.where(rho_b > 0.0, rho_b, 1.0)
        hx = np.where(rho_b > 0.0, D[:, 0] / safe, 1.0)
        hy = np.where(rho_b > 0.0, D[:, 1] / safe, 0.0)
    p, q = rho_b - r, sign * D[:, 2]  # anchor relative to the pulley's centre, in the plane
    d2 = p * p + q * q
    f2 = d2 - r * r
    if not min(f2.tolist()) > 0.0:
        raise ValueError("an anchor is inside its pulley's circle")
    straight = np.sqrt(f2)
    # the straight part leaves at φ = ψ − α: ψ the anchor's angle about the centre, cos α = r / d
    phi = np.arctan2(q, p) - np.arccos(r / np.sqrt(d2))
    wrap = np.mod(phi - np.pi, _TWO_PI)
    rho_t = r * (1.0 + np.cos(phi))
    T = np.empty((m, 3))
    T[:, 0] = a[:, 0] + hx * rho_t
    T[:, 1] = a[:, 1] + hy * rho_t
    T[:, 2] = a[:, 2] + (sign * r) * np.sin(phi)
    units = (B - T) / straight[:, None]
    normals = np.zeros((m, 3))
    normals[:, 0] = -hy
    normals[:, 1] = hx
    return PulleyPaths(r * wrap + straight, T, units, straight, wrap, normals, rho_t / safe)


def pulley_lengths(
    exit_points: np.ndarray, radius: float | np.ndarray, anchors_base: np.ndarray, *, entry: str = "above"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lengths incl. the wrapped arc, tangent exit points, unit vectors tangent point → anchor)``.

    The unit vectors are also the gradient of each length with respect to its anchor (base frame).
    """
    paths = pulley_paths(exit_points, radius, anchors_base, entry=entry)
    return paths.lengths, paths.tangent_points, paths.units


def pulley_jacobian(
    exit_points: np.ndarray,
    radius: float | np.ndarray,
    anchor_points: np.ndarray,
    bTp: np.ndarray,
    *,
    entry: str = "above",
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, lengths)`` at pose ``bTp`` with pulleys: rows ``[u_iᵀ, (b_i × u_i)ᵀ]``, ``u_i`` in the platform
    frame, so that ``l̇ = A · pv_p`` as for point exits (``anchor_points`` ``p b_i`` in the platform frame)."""
    b = np.asarray(anchor_points, dtype=float)
    R = bTp[:3, :3]
    paths = pulley_paths(exit_points, radius, b @ R.T + bTp[:3, 3], entry=entry)
    u = paths.units @ R  # rows Rᵀ u_i
    return np.hstack([u, np.cross(b, u)]), paths.lengths
