"""The calibration as a least-squares problem: parameters, residuals and their sparse Jacobian.

Unknowns (docs/identify.md): the exit points ``a_i`` (base frame) and anchor
points ``b_i`` (platform frame), the hand-eye ``pTc``, the tag's base pose
``bTo``, one length offset per cable and one platform pose ``bTp_k`` per
sample. Rotations are parametrised on the right of a reference,
``R = R_ref·Exp(φ)``, translations additively, ``t = t_ref + ρ``; every
parameter is 0 at its reference.

Residuals, each divided by its standard deviation:

- cable ``k, i``: ``(l_ki − o_i)·s_ki − ‖a_i − t_k − R_k b_i‖`` (the encoder
  reads the paid-out length plus the cable's offset; a taut cable under
  tension ``τ`` is longer than it by ``s = 1 + τ/EA``, 1 where the tension is
  not known), times the row's weight ``w_ki`` (0: a slack cable, whose reading
  says nothing about the geometry);
- camera ``k``: the measured tag pose ``cTo_k`` against the predicted
  ``(bTp_k·pTc)⁻¹·bTo``: translation difference in the camera frame, and
  ``½ vee(M − Mᵀ)`` of ``M = R_measᵀ R_pred`` (sin θ·u of the rotation error);
- prior: every geometric parameter, the hand-eye, the tag pose and the
  offsets from their prior (the believed profile), and the start poses.

The Jacobian is written out (and checked against finite differences in the
tests); :meth:`Problem.sparsity` gives its pattern, as scipy's
``least_squares(jac_sparsity=…)`` takes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.spatial.transform import Rotation

__all__ = ["Layout", "Problem", "Weights", "exp_so3", "log_so3", "right_jacobian"]


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors (…×3 → …×3×3)."""
    phi = np.asarray(phi, dtype=float)
    return Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (…×3×3 → …×3)."""
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices of vectors (…×3 → …×3×3)."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """``J_r(φ)``: ``Exp(φ + δ) ≈ Exp(φ)·Exp(J_r(φ) δ)`` (…×3 → …×3×3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _skew(phi)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return np.eye(3) - a * K + b * (K @ K)


@dataclass(frozen=True)
class Weights:
    """Standard deviations (1σ) of the measurements and of the priors.

    Measurements: ``length_m`` per encoder reading taken as a rigid cable's,
    ``taut_length_m`` per reading of a taut cable whose stretch is known from
    its measured tension (``1 + τ/EA``); the tag position per axis
    ``tag_rel`` times its depth, its orientation ``tag_deg`` per axis. Priors:
    how far the believed profile may be from the truth (exit and anchor
    points per axis, hand-eye and tag pose per axis), the encoder offsets and
    the start pose of a log (the pose the run believed it started from).
    """

    length_m: float = 2e-4
    taut_length_m: float = 5e-5
    tag_rel: float = 1e-3
    tag_deg: float = 0.03
    exit_m: float = 0.01
    anchor_m: float = 0.01
    hand_eye_m: float = 0.1
    hand_eye_deg: float = 20.0
    tag_pose_m: float = 1e-3
    tag_pose_deg: float = 0.1
    offset_m: float = 0.05
    start_m: float = 1e-3
    start_deg: float = 0.1


@dataclass
class Layout:
    """Where each unknown sits in the parameter vector ``x`` (and its name in reports)."""

    m: int
    n_samples: int
    offsets: bool = True

    @property
    def exit(self) -> slice:
        return slice(0, 3 * self.m)

    @property
    def anchor(self) -> slice:
        return slice(3 * self.m, 6 * self.m)

    @property
    def hand_eye(self) -> slice:
        return slice(6 * self.m, 6 * self.m + 6)

    @property
    def tag(self) -> slice:
        return slice(6 * self.m + 6, 6 * self.m + 12)

    @property
    def offset(self) -> slice:
        s = 6 * self.m + 12
        return slice(s, s + (self.m if self.offsets else 0))

    @property
    def n_global(self) -> int:
        """Parameters shared by every sample (geometry, hand-eye, tag, offsets)."""
        return self.offset.stop

    @property
    def n(self) -> int:
        return self.n_global + 6 * self.n_samples

    def pose(self, k: int | np.ndarray) -> np.ndarray:
        """Columns of sample ``k``'s pose parameters (ρ then φ)."""
        return self.n_global + 6 * np.asarray(k)[..., None] + np.arange(6)

    def global_names(self) -> list[str]:
        """One name per global parameter, in order."""
        names = [f"exit[{i}].{c}" for i in range(self.m) for c in "xyz"]
        names += [f"anchor[{i}].{c}" for i in range(self.m) for c in "xyz"]
        names += [f"hand_eye.{c}" for c in ("x", "y", "z", "rx", "ry", "rz")]
        names += [f"tag.{c}" for c in ("x", "y", "z", "rx", "ry", "rz")]
        if self.offsets:
            names += [f"offset[{i}]" for i in range(self.m)]
        return names


@dataclass
class Problem:
    """Residuals and Jacobian of the calibration for given samples, references and priors.

    :param lengths: encoder readings, samples × cables (m).
    :param cTo: measured tag poses, samples × 4 × 4.
    :param a_ref, b_ref: reference exit / anchor points (the believed ones, also their prior).
    :param pTc_ref, bTo_ref: reference (and prior) hand-eye and tag pose.
    :param bTp_ref: per-sample reference poses, samples × 4 × 4.
    :param start: samples whose pose has a prior at its reference (the start of a log).
    :param stretch: per sample and cable, the geometric over the paid-out length of the taut cable,
        ``1 + τ/EA`` (samples × cables; None: 1, rigid cables).
    :param cable_weight: per sample and cable, 1 for a reading that counts, 0 for one that does not
        (a slack cable; samples × cables; None: all count).
    :param length_sigma: per sample and cable, the reading's standard deviation (m; None: ``weights.length_m``
        for all).
    """

    lengths: np.ndarray
    cTo: np.ndarray
    a_ref: np.ndarray
    b_ref: np.ndarray
    pTc_ref: np.ndarray
    bTo_ref: np.ndarray
    bTp_ref: np.ndarray
    weights: Weights = field(default_factory=Weights)
    start: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    offsets: bool = True
    stretch: np.ndarray | None = None
    cable_weight: np.ndarray | None = None
    length_sigma: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.N, self.m = self.lengths.shape
        self._s = np.ones((self.N, self.m)) if self.stretch is None else np.asarray(self.stretch, dtype=float)
        self._w = np.ones((self.N, self.m)) if self.cable_weight is None else np.asarray(self.cable_weight, float)
        self._l_sigma = (
            np.full((self.N, self.m), self.weights.length_m)
            if self.length_sigma is None
            else np.asarray(self.length_sigma, dtype=float)
        )
        self.layout = Layout(self.m, self.N, self.offsets)
        w = self.weights
        self.start = np.asarray(self.start, dtype=int)
        self._t_sigma = w.tag_rel * np.maximum(np.abs(self.cTo[:, 2, 3]), 1e-3)  # per sample
        self._r_sigma = np.radians(w.tag_deg)
        self._prior_sigma = self._global_prior_sigmas()
        self._start_sigma = np.array([w.start_m] * 3 + [np.radians(w.start_deg)] * 3)
        self._Rm_T = np.transpose(self.cTo[:, :3, :3], (0, 2, 1))
        self._cache: tuple[bytes, np.ndarray, sparse.csr_matrix | None] | None = None

    # ------------------------------------------------------------ layout

    @property
    def n_rows(self) -> int:
        """Residual count: cables, camera, priors on the globals, start-pose priors."""
        return self.N * self.m + 6 * self.N + self.layout.n_global + 6 * len(self.start)

    def _global_prior_sigmas(self) -> np.ndarray:
        w, m = self.weights, self.m
        s = [
            np.full(3 * m, w.exit_m),
            np.full(3 * m, w.anchor_m),
            np.array([w.hand_eye_m] * 3 + [np.radians(w.hand_eye_deg)] * 3),
            np.array([w.tag_pose_m] * 3 + [np.radians(w.tag_pose_deg)] * 3),
        ]
        if self.offsets:
            s.append(np.full(m, w.offset_m))
        return np.concatenate(s)

    @property
    def prior_sigmas(self) -> np.ndarray:
        """The prior standard deviation of each global parameter (the report's scale)."""
        return self._prior_sigma

    def row_kinds(self) -> np.ndarray:
        """Per residual row: 0 cable, 1 camera translation, 2 camera rotation, 3 prior, 4 start prior."""
        cam = np.tile([1, 1, 1, 2, 2, 2], self.N)
        return np.concatenate(
            [np.zeros(self.N * self.m, int), cam, np.full(self.layout.n_global, 3), np.full(6 * len(self.start), 4)]
        )

    # ------------------------------------------------------------ unpacking

    def unpack(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """The physical quantities of a parameter vector ``x``."""
        L = self.layout
        a = self.a_ref + x[L.exit].reshape(self.m, 3)
        b = self.b_ref + x[L.anchor].reshape(self.m, 3)
        he, tg = x[L.hand_eye], x[L.tag]
        poses = x[L.n_global :].reshape(self.N, 6)
        Rc = self.pTc_ref[:3, :3] @ exp_so3(he[3:])
        Ro = self.bTo_ref[:3, :3] @ exp_so3(tg[3:])
        Rp = self.bTp_ref[:, :3, :3] @ exp_so3(poses[:, 3:])
        return {
            "a": a,
            "b": b,
            "offsets": x[L.offset] if self.offsets else np.zeros(self.m),
            "Rc": Rc,
            "tc": self.pTc_ref[:3, 3] + he[:3],
            "phi_c": he[3:],
            "Ro": Ro,
            "to": self.bTo_ref[:3, 3] + tg[:3],
            "phi_o": tg[3:],
            "Rp": Rp,
            "tp": self.bTp_ref[:, :3, 3] + poses[:, :3],
            "phi_p": poses[:, 3:],
        }

    @staticmethod
    def matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """4×4 transform(s) from rotation(s) and translation(s)."""
        T = np.zeros(R.shape[:-2] + (4, 4))
        T[..., :3, :3] = R
        T[..., :3, 3] = t
        T[..., 3, 3] = 1.0
        return T

    # ------------------------------------------------------------ residuals

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Weighted residuals at ``x`` (cables, camera, priors, start priors)."""
        return self._evaluate(x, jacobian=False)[0]

    def jacobian(self, x: np.ndarray) -> sparse.csr_matrix:
        """Sparse Jacobian of :meth:`residuals` at ``x``."""
        J = self._evaluate(x, jacobian=True)[1]
        assert J is not None
        return J

    def sparsity(self) -> sparse.csr_matrix:
        """The Jacobian's non-zero pattern (1 where an entry may be non-zero)."""
        J = self.jacobian(np.zeros(self.layout.n)).copy()
        J.data[:] = 1.0
        return J

    def _evaluate(self, x: np.ndarray, jacobian: bool) -> tuple[np.ndarray, sparse.csr_matrix | None]:
        key = x.tobytes()
        if self._cache is not None and self._cache[0] == key and (self._cache[2] is not None or not jacobian):
            return self._cache[1], self._cache[2]
        r, J = self._compute(x, jacobian)
        self._cache = (key, r, J)
        return r, J

    def blocks(self, x: np.ndarray, jacobian: bool = True, pose_only: bool = False) -> dict[str, np.ndarray]:
        """The data residuals and their Jacobian per sample: ``r`` (N × R), ``Jg`` (N × R × n_global) and
        ``Jp`` (N × R × 6) over the sample's R = m + 6 rows (its cables, then its camera)."""
        L, N, m = self.layout, self.N, self.m
        p = self.unpack(x)
        a, b, Rp, tp, Rc, tc, Ro, to = p["a"], p["b"], p["Rp"], p["tp"], p["Rc"], p["tc"], p["Ro"], p["to"]
        # cables: d_ki = a_i − t_k − R_k b_i
        Rb = np.einsum("kij,mj->kmi", Rp, b)
        d = a[None] - tp[:, None] - Rb
        length = np.linalg.norm(d, axis=-1)
        cw = self._w
        r_cable = cw * ((self.lengths - p["offsets"][None]) * self._s - length) / self._l_sigma
        # camera: t_pred = Rcᵀ (Rpᵀ (to − tp) − tc), R_pred = Rcᵀ Rpᵀ Ro
        RpT = np.transpose(Rp, (0, 2, 1))
        q = np.einsum("kij,kj->ki", RpT, to[None] - tp)
        t_pred = (q - tc) @ Rc  # rows: Rcᵀ (q − tc)
        R_pred = np.einsum("ji,klj,lm->kim", Rc, Rp, Ro)
        M = self._Rm_T @ R_pred
        r_t = (t_pred - self.cTo[:, :3, 3]) / self._t_sigma[:, None]
        r_r = 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
        r_r = r_r / self._r_sigma
        out = {"r": np.concatenate([r_cable, r_t, r_r], axis=1)}
        if not jacobian:
            return out
        R = m + 6
        Jp = np.zeros((N, R, 6))
        # -- cable rows: r = w((l − o)s − L)/σ, so dr = −w dL/σ (and −w s do/σ)
        u = d / length[..., None]
        s = -(cw / self._l_sigma)[..., None]  # N × m × 1
        RTu = np.einsum("kji,kmj->kmi", Rp, u)  # Rpᵀ u
        Jr_p = right_jacobian(p["phi_p"])  # N × 3 × 3
        Jp[:, :m, :3] = -s * u
        Jp[:, :m, 3:] = s * np.einsum("kmi,kij->kmj", np.cross(RTu, b[None]), Jr_p)  # ∂L/∂ω = (Rpᵀ u) × b
        # -- camera rows
        inv_t = (1.0 / self._t_sigma)[:, None, None]
        RcT = Rc.T
        RcT_RpT = np.einsum("ij,kjl->kil", RcT, RpT)
        # translation: ∂/∂to = Rcᵀ Rpᵀ, ∂/∂tp = −Rcᵀ Rpᵀ, ∂/∂tc = −Rcᵀ, ∂/∂ω_p = Rcᵀ [q]×, ∂/∂ω_c = [t_pred]×
        Jp[:, m : m + 3, :3] = -inv_t * RcT_RpT
        Jp[:, m : m + 3, 3:] = inv_t * (RcT[None] @ _skew(q) @ Jr_p)
        # rotation: dR_pred = R_pred [w]×, d r_r = G w with G = ½ (tr(M) I − Mᵀ)
        G = 0.5 * (np.trace(M, axis1=1, axis2=2)[:, None, None] * np.eye(3) - np.transpose(M, (0, 2, 1)))
        G = G / self._r_sigma
        GRt = G @ np.transpose(R_pred, (0, 2, 1))
        Jp[:, m + 3 :, 3:] = -(GRt @ RcT[None]) @ Jr_p
        out["Jp"] = Jp
        if pose_only:
            return out
        Jg = np.zeros((N, R, L.n_global))
        i = np.arange(m)
        ex = L.exit.start + 3 * i[:, None] + np.arange(3)  # m × 3 columns
        an = L.anchor.start + 3 * i[:, None] + np.arange(3)
        Jg[:, i[:, None], ex] = s * u
        Jg[:, i[:, None], an] = -s * RTu
        if self.offsets:
            Jg[:, i, L.offset.start + i] = s[..., 0] * self._s
        he, tg = L.hand_eye.start, L.tag.start
        Jr_c, Jr_o = right_jacobian(p["phi_c"]), right_jacobian(p["phi_o"])
        Jg[:, m : m + 3, tg : tg + 3] = inv_t * RcT_RpT
        Jg[:, m : m + 3, he : he + 3] = -inv_t * RcT[None]
        Jg[:, m : m + 3, he + 3 : he + 6] = inv_t * (_skew(t_pred) @ Jr_c[None])
        Jg[:, m + 3 :, tg + 3 : tg + 6] = G @ Jr_o[None]
        Jg[:, m + 3 :, he + 3 : he + 6] = -GRt @ Jr_c[None]
        out["Jg"] = Jg
        return out

    def _global_pattern(self) -> np.ndarray:
        """Which global parameters each of a sample's R = m + 6 rows depends on (R × n_global, the same for all)."""
        L, m = self.layout, self.m
        mask = np.zeros((m + 6, L.n_global), dtype=bool)
        for i in range(m):
            mask[i, L.exit.start + 3 * i : L.exit.start + 3 * i + 3] = True
            mask[i, L.anchor.start + 3 * i : L.anchor.start + 3 * i + 3] = True
            if self.offsets:
                mask[i, L.offset.start + i] = True
        he, tg = L.hand_eye.start, L.tag.start
        mask[m : m + 3, tg : tg + 3] = mask[m : m + 3, he : he + 6] = True
        mask[m + 3 :, tg + 3 : tg + 6] = mask[m + 3 :, he + 3 : he + 6] = True
        return mask

    def _compute(self, x: np.ndarray, jacobian: bool) -> tuple[np.ndarray, sparse.csr_matrix | None]:
        L, N, m = self.layout, self.N, self.m
        bl = self.blocks(x, jacobian)
        r_data = bl["r"]
        r_prior = x[: L.n_global] / self._prior_sigma
        r_start = (x[L.pose(self.start)].reshape(-1, 6) / self._start_sigma).ravel()
        # row order: every cable row (sample-major), then every camera row, then the priors
        r = np.concatenate([r_data[:, :m].ravel(), r_data[:, m:].ravel(), r_prior, r_start])
        if not jacobian:
            return r, None
        R = m + 6
        row_of = np.concatenate(
            [np.arange(N)[:, None] * m + np.arange(m), N * m + 6 * np.arange(N)[:, None] + np.arange(6)], axis=1
        )  # N × R
        rr, cc = np.nonzero(self._global_pattern())
        kk = np.repeat(np.arange(N), len(rr))
        rr, cc = np.tile(rr, N), np.tile(cc, N)
        rows = [row_of[kk, rr]]
        cols = [cc]
        vals = [bl["Jg"][kk, rr, cc]]
        pose_cols = L.pose(np.arange(N))  # N × 6
        rows.append(np.broadcast_to(row_of[..., None], (N, R, 6)).ravel())
        cols.append(np.broadcast_to(pose_cols[:, None, :], (N, R, 6)).ravel())
        vals.append(bl["Jp"].ravel())
        base = N * m + 6 * N
        g = np.arange(L.n_global)
        rows.append(base + g)
        cols.append(g)
        vals.append(1.0 / self._prior_sigma)
        base += L.n_global
        if len(self.start):
            k = np.arange(len(self.start))
            rows.append((base + 6 * k[:, None] + np.arange(6)).ravel())
            cols.append(L.pose(self.start).ravel())
            vals.append(np.broadcast_to(1.0 / self._start_sigma, (len(k), 6)).ravel())
        J = sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(self.n_rows, L.n)
        )
        return r, J
