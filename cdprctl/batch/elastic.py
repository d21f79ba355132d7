"""The elastic plant for N runs: ``ElasticPlatform`` of ``cdprctl_adapters.sim.platform_model``, batched.

Each cable is a one-sided spring ``τᵢ = EA/Lᵢ·max(0, lᵢ − Lᵢ)`` on its free
length ``Lᵢ``, the integral of its winch velocity; at every plant step the
platform moves to the static equilibrium nearest the step's warm start, the
minimum of ``U = Σ ½kᵢ(lᵢ − Lᵢ)₊² + m g z_G``
(:mod:`cdprctl.geometry.statics`). :func:`solve` finds N of them together:
the states (lengths, Jacobians, tensions, energies, gradients) of every run
from one matrix product (:meth:`~cdprctl.geometry.kinematics.CableGeometry.jacobians_and_lengths`),
the Hessians from the per-run solver's own second-order terms
(``statics._Constants``), then per run, as masks over the batch: its taut set
and the local model's active set, Newton's step on the wrench balance near
balance and the (saddle-free) Newton step of the energy otherwise, the
per-run trust region and a backtracking line search on ``U``.

A run the batched iteration does not bring to balance — no cable taut, a
step that does not lower the energy, more Newton steps than the per-run
limit, a platform running away — is handed to the per-run solver
(:func:`cdprctl.geometry.statics.solve`) from the same start, and its verdict
is the run's: an equilibrium, or the :class:`~cdprctl.geometry.statics.EquilibriumError`
that ends the run as the per-run plant's safety stop does. The minimum a
solve converges to is the per-run solver's to its tolerance (relative wrench
1e-10), whatever steps led there.

:class:`ElasticPlant` is the plant: the winches of :class:`~.plant.KinematicPlant`
(speed limit, lag), the free lengths integrated from their mean velocities,
the per-run plant's warm start (:meth:`ElasticPlatform._guess`: the taut
cables' least-squares twist plus what that missed at the step before), the
pretension at the initial pose (:func:`~cdprctl.geometry.statics.pretension`:
the least-norm tensions of N runs where they hold every bound, the per-run QP
elsewhere) and the run loop's tension guard
(:class:`~cdprctl.runner.safety.TensionGuard`). With exit pulleys
(``geometry.pulley_radius_m``) the lengths, Jacobians and the Hessian's
swivel term are the per-run solver's over the pulleys
(:func:`cdprctl.geometry.pulleys.pulley_paths` of every cable of every run at once).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import kinematics, pulleys, statics
from ..settings.config import RunConfig
from ..settings.profiles import SafetySettings
from . import kernels
from .plant import KinematicPlant

#: the arrays of :class:`_States`, one row per run (``swivel``: pulleys only)
_FIELDS = ("bTp", "A", "lengths", "free", "excess", "stretch", "tensions", "up", "energy", "gradient")


class _States:
    """Everything at N poses (one row per run): lengths, Jacobians, tensions, energies, gradients."""

    def __init__(self, problem: _Problem, rows: np.ndarray, bTp: np.ndarray):
        c = problem.const
        self.rows, self.bTp = rows, bTp
        self.swivel: tuple[np.ndarray, np.ndarray] | None = None
        if problem.radius > 0.0:
            self.A, self.lengths, self.free, self.swivel = over_pulleys(problem, bTp)
        else:
            self.A, self.lengths = problem.cables.jacobians_and_lengths(bTp)
            self.free = self.lengths  # the straight part: all of it
        self.excess = self.lengths - problem.L[rows]  # < 0: slack by that much
        self.stretch = np.maximum(self.excess, 0.0)
        self.tensions = problem.k[rows] * self.stretch
        self.up = bTp[:, 2, :3]  # the base's z axis in the platform frame
        self.energy = 0.5 * np.einsum("nm,nm->n", self.tensions, self.stretch) + bTp[:, 2, :] @ c.gravity_energy
        self.gradient = np.einsum("nmi,nm->ni", self.A, self.tensions) + self.up @ c.gravity_gradient.T

    def take(self, sel: np.ndarray) -> _States:
        """The states of the rows ``sel`` (increasing indices into these; all of them: these, not a copy)."""
        if len(sel) == len(self.rows):
            return self
        return self.copy(sel)

    def copy(self, sel: np.ndarray | None = None) -> _States:
        """A copy of the states of the rows ``sel`` (indices into these; None: all)."""
        out = object.__new__(_States)
        for name in ("rows", *_FIELDS):
            value = getattr(self, name)
            setattr(out, name, value.copy() if sel is None else value[sel])  # (an index array copies)
        if self.free is self.lengths:  # point exits: one array
            out.free = out.lengths
        sw = self.swivel
        out.swivel = None if sw is None else (sw[0].copy(), sw[1].copy()) if sel is None else (sw[0][sel], sw[1][sel])
        return out

    def put(self, sel: np.ndarray, other: _States) -> None:
        """Replace the rows ``sel`` (indices into these) by ``other``'s."""
        for name in _FIELDS:
            if name != "free" or self.free is not self.lengths:
                getattr(self, name)[sel] = getattr(other, name)
        if self.swivel is not None and other.swivel is not None:
            self.swivel[0][sel], self.swivel[1][sel] = other.swivel

    def residual(self, const: statics._Constants) -> np.ndarray:
        """The relative net wrench of each run (``statics`` module docstring)."""
        g = self.gradient
        return np.sqrt((g * g) @ const.residual_metric) / const.weight

    def second_order(self, terms: np.ndarray, axial: np.ndarray) -> np.ndarray:
        """``Σ (axial_i − s_i) A_iᵀA_i + G`` (N×6×6) with the constants ``terms`` (the Hessian's or the wrench
        derivative's, ``statics._Constants``), ``s_i = τ_i / l_i`` and ``G`` their terms in ``s``, ``τ u`` and ``e``
        (``statics._State._geometric``)."""
        n = len(self.rows)
        s = self.tensions / self.free
        tu = (self.A[:, :, :3] * self.tensions[:, :, None]).reshape(n, -1)
        G = (np.concatenate((s, tu, self.up), axis=1) @ terms).reshape(n, 6, 6)
        if self.swivel is not None:  # the pulleys' swivel term, −Σ τ_i (ρ_T/ρ_B)_i / f_i · n_iᵀn_i
            rows, factor = self.swivel
            G = G - np.swapaxes(rows * (self.tensions * factor)[:, :, None], 1, 2) @ rows
        return np.swapaxes(self.A * (axial - s)[:, :, None], 1, 2) @ self.A + G


def over_pulleys(
    p: _Problem, bTp: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """``(A, lengths, straight parts, swivel)`` of N poses over the pulleys (``statics._State._over_pulleys``):
    the rows ``[u_i, b_i × u_i]``, the swivel term's rows ``[n_i, b_i × n_i]`` and factors ``(ρ_T/ρ_B)_i / f_i``."""
    n, m = len(bTp), p.cables.m
    R = bTp[:, :3, :3]
    anchors = p.cables.b @ np.swapaxes(R, 1, 2) + bTp[:, None, :3, 3]  # R b_i + t
    paths = pulleys.pulley_paths(np.tile(p.cables.a, (n, 1)), p.radius, anchors.reshape(-1, 3))
    straight = paths.straight.reshape(n, m)
    # u_iᵀR, n_iᵀR = (Rᵀu_i)ᵀ, (Rᵀn_i)ᵀ, then the rows [x, b_i × x] (kinematics.jacobians' rows)
    A = _point_rows(p.cables.b, paths.units.reshape(n, m, 3) @ R)
    swivel = _point_rows(p.cables.b, paths.normals.reshape(n, m, 3) @ R)
    return A, paths.lengths.reshape(n, m), straight, (swivel, paths.swivel_ratio.reshape(n, m) / straight)


def _point_rows(b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``[x_i, b_i × x_i]`` (N×m×6) of unit vectors ``x`` (N×m×3, platform frame) at the anchors ``b`` (m×3)."""
    out = np.empty(x.shape[:-1] + (6,))
    out[..., :3] = x
    out[..., 3] = b[:, 1] * x[..., 2] - b[:, 2] * x[..., 1]
    out[..., 4] = b[:, 2] * x[..., 0] - b[:, 0] * x[..., 2]
    out[..., 5] = b[:, 0] * x[..., 1] - b[:, 1] * x[..., 0]
    return out


class _Problem:
    """N equilibrium problems of one robot: its constants, the free lengths and stiffnesses of each run, the exit
    pulleys' radius (m; 0: point exits)."""

    def __init__(
        self,
        cables: kinematics.CableGeometry,
        free_lengths: np.ndarray,
        ea: float,
        mass: float,
        com: np.ndarray,
        radius: float = 0.0,
    ):
        self.cables = cables
        self.radius = float(radius)
        self.const = statics._constants(cables, mass, com)
        self.L = np.asarray(free_lengths, dtype=float)
        if not (self.L > 0.0).all():
            raise ValueError(f"free lengths must be positive, got {self.L.min()} m")
        self.k = ea / self.L
        self.ea, self.mass, self.com = ea, mass, com


@dataclass
class Equilibria:
    """N static equilibria found by :func:`solve` (rows of failed runs hold their start and NaN)."""

    bTp: np.ndarray  #: N×4×4 poses
    tensions: np.ndarray  #: N×m, N
    lengths: np.ndarray  #: N×m geometric lengths at bTp, m
    jacobian: np.ndarray  #: N×m×6 forward Jacobians at bTp
    displacement: np.ndarray  #: N×6 the sum of the Newton steps from the start
    iterations: np.ndarray  #: Newton steps taken (the per-run solver's where it solved the run)
    failed: np.ndarray  #: N bools: no equilibrium (the per-run solver's EquilibriumError)
    reasons: dict[int, str]  #: the one-line reason of each failed run, by row
    handed: np.ndarray  #: N bools: the run was solved by the per-run solver


def solve(
    cables: kinematics.CableGeometry,
    free_lengths: np.ndarray,
    ea: float,
    mass: float,
    com_p: np.ndarray,
    bTp0: np.ndarray,
    *,
    tol: float = statics.TOL,
    max_iter: int = statics.MAX_ITER,
    max_travel: float = statics.MAX_TRAVEL,
    pulley_radius: float = 0.0,
) -> Equilibria:
    """:func:`cdprctl.geometry.statics.solve` of N runs (free lengths N×m, warm starts ``bTp0`` N×4×4), together.

    ``pulley_radius`` > 0: exits on swivelling pulleys of that radius (every cable; free lengths from the nominal
    exit points, the cable entering from above), as there. A run is converged when its relative wrench residual
    is at most ``tol`` (or its rounding floor, as there); see the module docstring for the runs handed to the
    per-run solver.
    """
    p = _Problem(cables, free_lengths, float(ea), float(mass), np.asarray(com_p, dtype=float), pulley_radius)
    c = p.const
    n, m = p.L.shape
    bTp0 = np.array(bTp0, dtype=float)
    out = Equilibria(
        bTp0.copy(), np.full((n, m), np.nan), np.full((n, m), np.nan), np.full((n, m, 6), np.nan),
        np.zeros((n, 6)), np.zeros(n, dtype=int), np.zeros(n, dtype=bool), {}, np.zeros(n, dtype=bool),
    )  # fmt: skip
    st = _States(p, np.arange(n), bTp0)
    floor = np.maximum(tol, statics.tolerance_floor(np.einsum("nm,nm->n", p.k, st.lengths), c.weight))
    hand: list[np.ndarray] = []
    for it in range(max_iter + 1):
        res = st.residual(c)
        done = res <= floor[st.rows]
        if done.any():
            _record(out, st.take(np.flatnonzero(done)), it)
        go = np.flatnonzero(~done)
        if not len(go) or it == max_iter:
            hand.append(st.rows[go])
            break
        st = st.take(go)
        ok, moved, st = _step(p, st, res[go], it == 0)
        bad = ~ok
        travel = np.linalg.norm(st.bTp[:, :3, 3] - bTp0[st.rows, :3, 3], axis=1)
        bad |= ~(travel <= max_travel)
        out.displacement[st.rows] += moved
        if bad.any():
            hand.append(st.rows[bad])
            st = st.take(np.flatnonzero(~bad))
        if not len(st.rows):
            break
    for i in np.concatenate(hand).tolist() if hand else []:
        _per_run(p, out, i, bTp0[i], tol, max_iter, max_travel)
    return out


def _record(out: Equilibria, st: _States, it: int) -> None:
    """The converged runs of ``st``."""
    r = st.rows
    out.bTp[r], out.tensions[r], out.lengths[r], out.jacobian[r] = st.bTp, st.tensions, st.lengths, st.A
    out.iterations[r] = it


def _per_run(p: _Problem, out: Equilibria, i: int, start: np.ndarray, tol: float, max_iter: int, travel: float) -> None:
    """Run ``i`` solved by the per-run solver from its start: its equilibrium or its error is the run's."""
    out.handed[i] = True
    try:
        eq = statics.solve(
            p.cables, p.L[i], p.ea, p.mass, p.com, start, tol=tol, max_iter=max_iter, max_travel=travel,
            pulley_radius=p.radius,
        )  # fmt: skip
    except statics.EquilibriumError as exc:
        out.failed[i], out.reasons[i] = True, str(exc)
        out.bTp[i] = start
        out.tensions[i] = out.lengths[i] = out.jacobian[i] = np.nan
        return
    out.bTp[i], out.tensions[i], out.lengths[i], out.jacobian[i] = eq.bTp, eq.tensions, eq.lengths, eq.jacobian
    out.displacement[i], out.iterations[i] = eq.displacement, eq.iterations


def _step(p: _Problem, st: _States, residual: np.ndarray, first: bool) -> tuple[np.ndarray, np.ndarray, _States]:
    """One damped Newton step of every run of ``st`` (``first``: the solve's first): which runs took one (the
    others are the per-run solver's), the body twist each took and the states after it."""
    c = p.const
    n = len(st.rows)
    k, e, A = p.k[st.rows], st.excess, st.A
    taut = e > 0.0
    n_taut = taut.sum(axis=1)
    # none taut: first the model with every cable in it (free lengths paid out since the last pose), later the
    # per-run solver's drop to where one is
    slack = n_taut == 0
    ok = ~slack | first
    # next to balance with the platform held in every direction: Newton on the balance itself (D)
    near = (residual <= statics.POLISH_RESIDUAL) & (n_taut >= 6)
    xi, curved = np.zeros((n, 6)), np.zeros(n, dtype=bool)
    rest = np.flatnonzero(~near)
    if near.any():
        ni = np.flatnonzero(near)
        sub = st.take(ni)
        D = sub.second_order(c.derivative_terms, k[ni] * taut[ni])
        x, singular = kernels.solve6_checked(D, sub.gradient)
        xi[ni] = -x
        rest = np.sort(np.concatenate((rest, ni[singular])))
    if len(rest):
        xi[rest], curved[rest] = _newton(st.take(rest), c, k[rest] * taut[rest], p.const.damping_sqrt)
    active = taut
    if first and slack.any():
        si = np.flatnonzero(slack)
        active = taut.copy()
        active[si] = True
        xi[si], curved[si] = _newton(st.take(si), c, k[si], c.damping_sqrt, e[si])
    # the local model's active set, iterated on the predicted stretches (statics._Model._model_step)
    for _ in range(8):
        predicted = e + np.einsum("nmi,ni->nm", A, xi) > 0.0
        change = np.flatnonzero(ok & (predicted != active).any(axis=1) & predicted.any(axis=1))
        if not len(change):
            break
        active = active.copy()
        active[change] = predicted[change]
        xi[change], curved[change] = _newton(st.take(change), c, k[change] * active[change], c.damping_sqrt, e[change])
    slope = np.einsum("ni,ni->n", st.gradient, xi)
    uphill = np.flatnonzero(ok & ~slack & ~(slope < 0.0))  # the model's step is not downhill: today's taut set
    if len(uphill):
        xi[uphill], curved[uphill] = _newton(st.take(uphill), c, k[uphill] * taut[uphill], c.damping_sqrt)
        slope[uphill] = np.einsum("ni,ni->n", st.gradient[uphill], xi[uphill])
    ok &= np.isfinite(xi).all(axis=1) & (slope < 0.0)
    xi[~ok] = 0.0
    v = np.sqrt(np.einsum("ni,ni->n", xi[:, :3], xi[:, :3]))
    w = np.sqrt(np.einsum("ni,ni->n", xi[:, 3:], xi[:, 3:]))
    with np.errstate(divide="ignore"):
        reach = np.minimum(
            np.where(v > 0.0, statics.STEP_MAX_M / v, np.inf), np.where(w > 0.0, statics.STEP_MAX_RAD / w, np.inf)
        )
    scale = np.minimum(1.0, reach)
    noise = statics.energy_noise(np.einsum("nm,nm->n", st.tensions, st.lengths), c.weight, st.bTp[:, 2, 3])
    # backtracking line search on U, each run its own scale
    trial: _States | None = None
    searching = np.flatnonzero(ok)
    for _ in range(statics.HALVINGS):
        if not len(searching):
            break
        t = _States(p, st.rows[searching], st.bTp[searching] @ kernels.exp_maps(xi[searching], scale[searching]))
        fine = (
            t.energy - st.energy[searching] <= statics.ARMIJO * scale[searching] * slope[searching] + noise[searching]
        )
        if trial is None and len(searching) == n and fine.all():  # every run's full step: no copies
            trial, searching = t, searching[:0]
            break
        if trial is None:
            trial = st.copy()
        trial.put(searching[fine], t.take(np.flatnonzero(fine)))
        searching = searching[~fine]
        scale[searching] *= 0.5
    ok[searching] = False
    if trial is None:  # no run stepped
        return ok, np.zeros((n, 6)), st
    # negative curvature: the model has no minimum that way, so go on while the energy falls
    further = np.flatnonzero(ok & curved & (scale == 1.0) & (2.0 * scale <= reach))
    while len(further):
        f = _States(p, st.rows[further], st.bTp[further] @ kernels.exp_maps(xi[further], 2.0 * scale[further]))
        lower = f.energy < trial.energy[further]
        trial.put(further[lower], f.take(np.flatnonzero(lower)))
        scale[further[lower]] *= 2.0
        further = further[lower]
        further = further[2.0 * scale[further] <= reach[further]]
    return ok, xi * scale[:, None], trial


def _newton(
    st: _States, c: statics._Constants, axial: np.ndarray, d: np.ndarray, excess: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The Newton step of the local model whose cables have axial stiffnesses ``axial`` (``k_i`` on its taut set),
    and which runs' model had negative curvature (their step saddle-free: ``statics._Model._newton``).

    The model's gradient is the state's with the taut cables' tensions ``axial·excess`` (``excess``: the states'
    own, given where the model's set differs from today's taut set).
    """
    H = st.second_order(c.hessian_terms, axial)
    g = st.gradient
    if excess is not None:  # statics._Model._model_newton: gravity's part plus the model's springs
        g = g + np.einsum("nmi,nm->ni", st.A, axial * excess - st.tensions)
    try:  # every model positive definite (Cholesky, as the per-run step tests it): Newton's step
        np.linalg.cholesky(H)
        return -np.linalg.solve(H, g[:, :, None])[:, :, 0], np.zeros(len(H), dtype=bool)
    except np.linalg.LinAlgError:
        pass
    lam, Q = np.linalg.eigh(H / np.outer(d, d))
    bad = ~np.isfinite(lam).all(axis=1)
    curved = ~(lam[:, 0] > 0.0)
    top = np.abs(lam).max(axis=1)
    mag = np.where(curved[:, None], np.maximum(np.abs(lam), 1e-9 * top[:, None] + 1e-300), lam)
    xi = -np.einsum("nij,nj->ni", Q, np.einsum("nji,nj->ni", Q, g / d) / mag) / d
    xi[bad] = np.nan
    return xi, curved


class TensionGuard:
    """:class:`cdprctl.runner.safety.TensionGuard` for N runs: the counts in a row of its three conditions."""

    def __init__(self, settings: SafetySettings, tension_max: float, n: int):
        self.min_taut, self.max_slack, self.periods = (
            settings.min_taut_cables,
            settings.max_slack_m,
            settings.tension_periods,
        )
        self.taut_above, self.tension_max = settings.taut_above_n, tension_max
        self.count = np.zeros((n, 3), dtype=int)  # taut, over, slack

    def check(self, going: np.ndarray, tensions: np.ndarray, paid_out: np.ndarray, geometric: np.ndarray) -> np.ndarray:
        """Update the runs ``going`` (a mask) with their tensions, paid-out and geometric lengths; which stop now."""
        slack = tensions <= self.taut_above
        slack_m = np.where(slack, np.maximum(paid_out - geometric, 0.0), 0.0)
        holds = np.stack(
            [
                (~slack).sum(axis=1) < self.min_taut,
                (tensions > self.tension_max).any(axis=1),
                (slack_m > self.max_slack).any(axis=1),
            ],
            axis=1,
        )
        self.count[going] = np.where(holds[going], self.count[going] + 1, 0)
        return going & (self.count >= self.periods).any(axis=1)

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the runs ``rows``."""
        self.count = self.count[rows]


def least_norm_tensions(
    A: np.ndarray, bTp: np.ndarray, mass: float, com: np.ndarray, tension_min: float
) -> tuple[np.ndarray, np.ndarray]:
    """The least-norm tensions balancing the weight at N poses, ``τ = A (AᵀA)⁻¹ (−w)`` (N×m), and which of them
    hold every tension at ``tension_min`` or more (N bools).

    :func:`~cdprctl.geometry.statics.pretension`'s QP without its bounds: where these hold them, they
    are its answer (its SLSQP starts there and stays); elsewhere the QP decides.
    """
    w = statics.gravity_wrench(bTp, mass, com)
    At = np.swapaxes(A, 1, 2)
    lam, singular = kernels.solve6_checked(At @ A, -w)
    taus = np.einsum("nmi,ni->nm", A, lam)
    with np.errstate(invalid="ignore"):
        holds = ~singular & (taus >= tension_min).all(axis=1)
    return taus, holds


class ElasticPlant(KinematicPlant):
    """N elastic plants of one robot (``SimPlant`` with ``plant: elastic``, no faults).

    ``ea`` the cables' EA (N), ``mass`` and ``com`` the platform's, ``tension_min`` the pretension's bound (N),
    ``pulley_radius`` the exit pulleys' (m; 0: point exits); the rest as :class:`~.plant.KinematicPlant`. Each
    run starts in equilibrium at its pose ``bTp`` on the pretension's free lengths; a run whose initial pose the
    cables cannot hold is :attr:`failed` from the start.
    """

    failure = "no equilibrium"

    def __init__(
        self,
        exit_points: np.ndarray,
        anchor_points: np.ndarray,
        bTp: np.ndarray,
        tau: float,
        max_speed: float,
        *,
        ea: float,
        mass: float,
        com: np.ndarray,
        tension_min: float,
        guard: TensionGuard | None = None,
        pulley_radius: float = 0.0,
    ):
        super().__init__(exit_points, anchor_points, bTp, tau, max_speed)
        self.ea, self.mass, self.com = float(ea), float(mass), np.asarray(com, dtype=float)
        self.guard = guard
        self.pulley_radius = float(pulley_radius)
        n, m = len(self.bTp), len(self.a)
        self.reasons: dict[int, str] = {}
        if self.pulley_radius > 0.0:  # (A, l) over the pulleys (ElasticPlatform.geometry)
            p = _Problem(self.cables, np.ones((n, m)), self.ea, self.mass, self.com, self.pulley_radius)
            A, lengths = over_pulleys(p, self.bTp)[:2]
        else:
            A, lengths = self.cables.jacobians_and_lengths(self.bTp)
        free = lengths.copy()
        least, holds = least_norm_tensions(A, self.bTp, self.mass, self.com, tension_min)
        for i in range(n):
            # the pretension QP's answer: its start where that holds every bound, else the per-run QP itself
            taus = (
                least[i]
                if holds[i]
                else statics.pretension(self.cables, self.bTp[i], self.mass, self.com, tension_min, jacobian=A[i])
            )
            if taus is None:
                self.failed[i] = True
                self.reasons[i] = (
                    "the cables cannot hold the platform at the initial pose with every tension at least "
                    f"{tension_min:g} N"
                )
            else:
                free[i] = lengths[i] / (1.0 + taus / self.ea)  # τ = EA/L·(l − L)  ⇔  L = l / (1 + τ/EA)
        self.lengths = free  # the free lengths
        self.tensions = np.zeros((n, m))
        self.A = A
        self.geometric = lengths
        self._miss = np.zeros((n, 6))
        self._has_miss = np.zeros(n, dtype=bool)
        self._size = np.zeros(n)
        held = np.flatnonzero(~self.failed)
        if len(held):
            self._solve(held, self.bTp[held], np.zeros(len(held), dtype=bool), initial=True)

    def _solve(self, rows: np.ndarray, start: np.ndarray, predicted: np.ndarray, *, initial: bool = False) -> None:
        """The equilibria of the runs ``rows`` on their free lengths from ``start``; the runs without one fail."""
        eq = solve(
            self.cables, self.lengths[rows], self.ea, self.mass, self.com, start, pulley_radius=self.pulley_radius
        )
        good = ~eq.failed
        r = rows[good]
        self.bTp[r], self.tensions[r], self.A[r], self.geometric[r] = (
            eq.bTp[good],
            eq.tensions[good],
            eq.jacobian[good],
            eq.lengths[good],
        )
        # what the prediction missed, for the next one (none where there was no prediction)
        miss = np.where(self._has_miss[rows, None], self._miss[rows] + eq.displacement, eq.displacement)
        self._miss[rows] = np.where(predicted[:, None], miss, 0.0)
        self._has_miss[rows] = predicted
        for j, why in eq.reasons.items():
            i = int(rows[j])
            self.failed[i] = True
            self.reasons[i] = ("no equilibrium at the initial pose: " if initial else "") + why

    def advance(self, h: float, steps: int) -> None:
        """``steps`` plant steps of ``h`` s (``SimPlant._step`` with ``ElasticPlatform.step``)."""
        for _ in range(steps):
            v_mean, v_end = self._cable_velocities(h)
            rows = np.flatnonzero(~self.failed)  # a failed run stops where it failed
            self.lengths[rows] += v_mean[rows] * h
            if len(rows):
                start, predicted = self._guess(rows, v_mean[rows], h)
                self._solve(rows, start, predicted)
            self.velocities = v_end

    def _guess(self, rows: np.ndarray, v: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        """``ElasticPlatform._guess`` of the runs ``rows``: the warm starts and which are predictions."""
        taut = self.tensions[rows] > 0.0
        predicted = taut.sum(axis=1) >= 6
        twist = np.zeros((len(rows), 6))
        pi = np.flatnonzero(predicted)
        if len(pi):
            A = self.A[rows[pi]] * taut[pi, :, None]  # the taut rows' least-squares twist: the slack rows zero
            vt = v[pi] * taut[pi]
            # a run whose Cholesky fails (platform_twist raises there, as dposv) starts from its last pose
            x, bad = kernels.platform_twists_checked(A, vt)
            predicted[pi[bad]] = False
            twist[pi[~bad]] = x[~bad] * h
        size = np.sqrt(np.einsum("ni,ni->n", twist, twist))
        r = rows[predicted]
        last = self._size[r]
        has = self._has_miss[r]
        ratio = np.where(last > 0.0, size[predicted] / np.where(last > 0.0, last, 1.0), 1.0)
        self._miss[r] = np.where(has[:, None], self._miss[r] * ratio[:, None], 0.0)
        twist[predicted] += np.where(has[:, None], self._miss[r], 0.0)
        self._size[r] = size[predicted]
        start = self.bTp[rows].copy()
        if len(r):
            start[predicted] = start[predicted] @ kernels.exp_maps(twist[predicted], 1.0)
        return start, predicted

    def stops(self, going: np.ndarray) -> np.ndarray:
        """The tension guard on this period's tensions and lengths (the run loop's ``check_tensions``)."""
        if self.guard is None:
            return np.zeros(len(going), dtype=bool)
        return self.guard.check(going, self.tensions, self.lengths, self.geometric)

    def keep(self, rows: np.ndarray) -> None:
        """Drop the runs not in ``rows``."""
        super().keep(rows)
        self.lengths, self.tensions, self.A, self.geometric = (
            self.lengths[rows],
            self.tensions[rows],
            self.A[rows],
            self.geometric[rows],
        )
        self._miss, self._has_miss, self._size = self._miss[rows], self._has_miss[rows], self._size[rows]
        self.reasons = {j: self.reasons[int(i)] for j, i in enumerate(rows.tolist()) if int(i) in self.reasons}
        if self.guard is not None:
            self.guard.keep(rows)


def elastic_plant(base: RunConfig, bTp: np.ndarray, lag: bool) -> ElasticPlant:
    """The elastic plant of the base config's robot at poses ``bTp``, the winch lag on or off, with the task's
    tension guard and the robot's exit pulleys (``adapters.sim.plant: elastic``)."""
    robot = base.robot
    ea = robot.cables.axial_stiffness_n
    if ea is None:
        raise ValueError("the elastic plant needs cables.axial_stiffness_n")
    return ElasticPlant(
        np.array(robot.geometry.exit_points_m),
        np.array(robot.geometry.anchor_points_m),
        bTp,
        robot.cables.winch_lag_s if lag else 0.0,
        robot.cables.max_speed_m_s,
        ea=ea,
        mass=robot.platform.mass_kg,
        com=np.array(robot.platform.center_of_mass_m, dtype=float),
        tension_min=robot.cables.tension_min_n,
        guard=TensionGuard(base.task.safety, robot.cables.tension_max_n, len(bTp)),
        pulley_radius=robot.geometry.pulley_radius_m,
    )
