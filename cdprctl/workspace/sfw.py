"""The static feasible workspace (SFW, paper eq. 30): feasibility and tension slack, batched over poses.

Workspaces of paper §V: static feasible (SFW, eq. 30), control stability (CSW, eq. 31) and FC (eq. 32).

SFW — a pose is statically feasible when some tension vector within
``[τ_min, τ_max]`` balances gravity: ``W τ + w_g = 0`` with ``W = −Aᵀ``, i.e.
``Aᵀ τ = w_g``. With m = 8 cables and 6 DOF the solutions are
``τ = τ_p + N λ``, ``λ ∈ R²`` (``τ_p`` the least-norm solution, ``N`` an
orthonormal basis of the null space of ``Aᵀ``), so feasibility is the
non-emptiness of the polygon ``{λ : τ_min ≤ τ_p + Nλ ≤ τ_max}`` (16
half-planes). That polygon is bounded (τ is boxed and N has full rank), so
it is non-empty iff one of the 120 pairwise intersections of its edge lines
satisfies all 16 constraints: :func:`sfw_feasible`, batched over poses.

SFW margin — the *tension slack*: the largest ``s`` such that a balancing
``τ`` exists with ``τ_min + s ≤ τ_i ≤ τ_max − s`` for every cable (N), i.e.
the uniform reserve every cable keeps from both of its limits. ``s ≥ 0`` ⇔
feasible; ``s < 0`` says by how much the bounds would have to widen. It is a
3-variable LP ``max s : G λ + s ≤ h`` whose optimum is a vertex where three
constraints are active: :func:`sfw_slack` evaluates the 560 triples.
Both are checked against ``scipy.optimize.linprog`` (HiGHS) in the tests.

The gravity wrench is expressed in F_p like A: force ``f = m·pRb·(0, 0, −g)``
applied at the centre of mass ``c``: ``w_g = [f, c × f]``.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..errors import InputError
from ..geometry.statics import GRAVITY as GRAVITY  # one constant for the statics and the SFW (re-exported)


def gravity_wrench(R: np.ndarray, mass: float, com: np.ndarray) -> np.ndarray:
    """``w_g`` in F_p (…×6) at platform orientations ``R = bRp`` (…×3×3)."""
    f = mass * GRAVITY * -R[..., 2, :]  # pRb (0, 0, −g) = −g · (third row of bRp)
    return np.concatenate([f, np.cross(com, f)], axis=-1)


def tension_polygon(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float) -> tuple[np.ndarray, np.ndarray]:
    """``(G, h)`` with the balancing tensions ``{τ_p + Nλ}`` inside the bounds ⇔ ``G λ ≤ h`` (2m half-planes)."""
    At = np.swapaxes(A, -1, -2)  # P×6×m
    _, _, Vh = np.linalg.svd(At)  # rows 6… of Vh span null(Aᵀ)
    N = np.swapaxes(Vh[..., 6:, :], -1, -2)  # P×m×(m−6)
    tp = np.einsum("pmi,pi->pm", A, np.linalg.solve(At @ A, wg[..., None])[..., 0])  # least-norm A(AᵀA)⁻¹ w_g
    G = np.concatenate([-N, N], axis=-2)
    h = np.concatenate([tp - tmin, tmax - tp], axis=-1)
    return G, h


_PAIRS = np.array(list(itertools.combinations(range(16), 2)))
_TRIPLES = np.array(list(itertools.combinations(range(16), 3)))


def tolerance(tmax: float) -> float:
    """Slack below which a pose still counts as balanced within the bounds (N): rounding, not a margin."""
    return 1e-9 * max(1.0, tmax)


def sfw_feasible(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float, chunk: int = 4096) -> np.ndarray:
    """Fast SFW test (P,) by polygon vertex enumeration; needs m = 8 (a 2-D null space)."""
    _require_eight(A)
    out = np.empty(len(A), dtype=bool)
    tol = tolerance(tmax)
    for lo in range(0, len(A), chunk):
        G, h = tension_polygon(A[lo : lo + chunk], wg[lo : lo + chunk], tmin, tmax)
        g1, g2 = G[:, _PAIRS[:, 0]], G[:, _PAIRS[:, 1]]  # P×120×2
        h1, h2 = h[:, _PAIRS[:, 0]], h[:, _PAIRS[:, 1]]
        det = g1[..., 0] * g2[..., 1] - g1[..., 1] * g2[..., 0]
        ok = np.abs(det) > 1e-12
        det = np.where(ok, det, 1.0)
        lam = np.stack([(h1 * g2[..., 1] - h2 * g1[..., 1]) / det, (g1[..., 0] * h2 - g2[..., 0] * h1) / det], -1)
        viol = lam @ np.swapaxes(G, -1, -2) - h[:, None, :]  # P×120×16
        out[lo : lo + chunk] = np.any(ok & np.all(viol <= tol, axis=-1), axis=-1)
    return out


def sfw_slack(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float, chunk: int = 512) -> np.ndarray:
    """Tension slack (N) per pose (P,): max s with a balancing τ in [τ_min + s, τ_max − s] (module doc)."""
    _require_eight(A)
    out = np.empty(len(A))
    tol = tolerance(tmax)
    T = _TRIPLES
    for lo in range(0, len(A), chunk):
        G, h = tension_polygon(A[lo : lo + chunk], wg[lo : lo + chunk], tmin, tmax)
        Gs = np.concatenate([G, np.ones(G.shape[:-1] + (1,))], axis=-1)  # rows [g_j, 1]·(λ, s) ≤ h_j
        M = Gs[:, T]  # P×560×3×3
        rhs = h[:, T]  # P×560×3
        det = np.linalg.det(M)
        ok = np.abs(det) > 1e-12
        M = np.where(ok[..., None, None], M, np.eye(3))
        x = np.linalg.solve(M, rhs[..., None])[..., 0]  # (λ1, λ2, s)
        viol = x @ np.swapaxes(Gs, -1, -2) - h[:, None, :]
        valid = ok & np.all(viol <= tol, axis=-1)
        out[lo : lo + chunk] = np.max(np.where(valid, x[..., 2], -np.inf), axis=-1)
    return out


def _require_eight(A: np.ndarray) -> None:
    if A.shape[-2] != 8:
        raise InputError(
            f"the fast static-feasibility test needs 8 cables, the robot has {A.shape[-2]}", field="geometry"
        )


def sfw_lp(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float) -> bool:
    """Reference SFW test for one pose: ``linprog`` (HiGHS) feasibility of ``Aᵀτ = w_g``, τ in bounds."""
    from scipy.optimize import linprog

    res = linprog(np.zeros(A.shape[0]), A_eq=A.T, b_eq=wg, bounds=[(tmin, tmax)] * A.shape[0], method="highs")
    return res.status == 0


def sfw_slack_lp(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float) -> float:
    """Reference tension slack for one pose by ``linprog`` (HiGHS): max s, τ_min + s ≤ τ ≤ τ_max − s."""
    from scipy.optimize import linprog

    m = A.shape[0]
    c = np.zeros(m + 1)
    c[-1] = -1.0
    eye = np.eye(m)
    A_ub = np.block([[-eye, np.ones((m, 1))], [eye, np.ones((m, 1))]])
    b_ub = np.concatenate([-np.full(m, tmin), np.full(m, tmax)])
    A_eq = np.hstack([A.T, np.zeros((6, 1))])
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=wg, bounds=[(None, None)] * (m + 1), method="highs")
    if res.status != 0:
        raise RuntimeError(f"slack LP failed: {res.message}")
    return float(res.x[-1])
