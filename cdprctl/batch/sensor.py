"""The simulated tag detector for N runs: the true views, visibility and the per-run measurement noise.

:class:`TagSensor` is ``cdprctl_adapters.sim.sensor.TagSensor`` (latency 0,
no faults) for N runs. Each run draws its noise from its own seed's
measurement-noise stream (:attr:`cdprctl.seeds.RunStream.MEASUREMENT_NOISE`)
exactly as the per-run sensor does — blocks of 64 frames of 8 standard
normals scaled by the σs, one row per frame in which the whole tag is seen —
so a run replayed alone with ``cdprctl run`` sees the same noise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cdprctl_adapters.sim.sensor import _NOISE_BLOCK

from .. import seeds
from . import kernels


class TagSensor:
    """True views and noisy measurements of the tag for N runs of one robot and task.

    ``pTc`` and ``bTo`` (4×4) are the true hand-eye and tag pose; ``intrinsics``
    the camera's (fx, fy, cx, cy, width, height); ``sigmas`` the 8 noise σs
    (3 translation relative to depth, 3 θu in rad, 2 centre in px); ``run_seeds``
    one seed per run.
    """

    def __init__(
        self,
        pTc: np.ndarray,
        bTo: np.ndarray,
        intrinsics: tuple[float, float, float, float, int, int],
        half_size: float,
        sigmas: np.ndarray,
        run_seeds: Sequence[int],
    ):
        self.pTc, self.bTo = np.asarray(pTc, dtype=float), np.asarray(bTo, dtype=float)
        self.fx, self.fy, self.cx, self.cy, w, h = intrinsics
        self.umax, self.vmax = w - 1, h - 1
        self.half_size = half_size
        self.sigmas = np.asarray(sigmas, dtype=float)
        self.noisy = bool(np.any(self.sigmas > 0.0))
        n = len(run_seeds)
        self._rngs = [seeds.generator(s, seeds.RunStream.MEASUREMENT_NOISE) for s in run_seeds] if self.noisy else []
        self._block = np.zeros((n, _NOISE_BLOCK, 8))
        self._next = np.full(n, _NOISE_BLOCK)  # the row each run draws next (a full block: refill first)

    def views(self, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True ``(cTo, tag centre px, camera position in F_b)`` at poses ``bTp`` (``SimPlant.view_of``)."""
        bTc = bTp @ self.pTc
        cTo = kernels.inverses(bTc) @ self.bTo
        x, y, z = cTo[:, 0, 3], cTo[:, 1, 3], cTo[:, 2, 3]
        with np.errstate(divide="ignore", invalid="ignore"):  # Pinhole.project: at infinity for z = 0
            center = np.stack([self.fx * x / z + self.cx, self.fy * y / z + self.cy], axis=1)
        return cTo, center, bTc[:, :3, 3].copy()

    def sees(self, cTo: np.ndarray) -> np.ndarray:
        """``Pinhole.sees_square``: all four tag corners in front of the camera and inside the image (N bools)."""
        h = self.half_size
        ok = np.ones(len(cTo), dtype=bool)
        for a, b in ((-h, h), (h, h), (h, -h), (-h, -h)):
            z = cTo[:, 2, 0] * a + cTo[:, 2, 1] * b + cTo[:, 2, 3]
            front = z > 1e-6
            zs = np.where(front, z, 1.0)
            u = self.fx * (cTo[:, 0, 0] * a + cTo[:, 0, 1] * b + cTo[:, 0, 3]) / zs + self.cx
            v = self.fy * (cTo[:, 1, 0] * a + cTo[:, 1, 1] * b + cTo[:, 1, 3]) / zs + self.cy
            ok &= front & (u >= 0.0) & (v >= 0.0) & (u <= self.umax) & (v <= self.vmax)
        return ok

    def measure(self, cTo: np.ndarray, center_px: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measured ``(cTo, centre xy normalized)`` of the runs that see the tag (rows where ``seen``).

        A noisy sensor takes each seen run's next noise row: ``meas = N·cTo``
        with ``N = [Rn, t + n·z − Rn·t]``, the centre moved by the last two.
        """
        rows = np.flatnonzero(seen)
        cT, uv = cTo[rows], center_px[rows]
        if self.noisy:
            n = self._draw(rows)
            t = cT[:, :3, 3]
            Rn = kernels.rotations_from_theta_u(n[:, 3:6])
            M = np.zeros((len(rows), 4, 4))
            M[:, :3, :3] = Rn
            M[:, :3, 3] = t + n[:, :3] * t[:, 2:3] - np.einsum("nij,nj->ni", Rn, t)
            M[:, 3, 3] = 1.0
            cT = M @ cT
            uv = uv + n[:, 6:8]
        xy = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        return cT, xy

    def _draw(self, rows: np.ndarray) -> np.ndarray:
        """The next noise row of each run in ``rows`` (refilling a run's block as its sensor does)."""
        for i in rows[self._next[rows] >= _NOISE_BLOCK].tolist():  # once every 64 frames of a run
            self._block[i] = self._rngs[i].standard_normal((_NOISE_BLOCK, 8)) * self.sigmas
            self._next[i] = 0
        out = self._block[rows, self._next[rows]]
        self._next[rows] += 1
        return out

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the runs ``rows`` (indices into the current N), in that order."""
        if self.noisy:
            self._rngs = [self._rngs[i] for i in rows.tolist()]
        self._block, self._next = self._block[rows], self._next[rows]
