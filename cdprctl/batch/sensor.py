"""The simulated tag detector for N runs: the true views, visibility and the per-run measurement noise.

:class:`TagSensor` is ``cdprctl_adapters.sim.sensor.TagSensor`` (latency 0,
no faults) for N runs. Each run draws its noise from its own seed's
measurement-noise stream (:attr:`cdprctl.seeds.RunStream.MEASUREMENT_NOISE`)
as the per-run sensor does — 8 standard normals scaled by the σs per frame
in which the whole tag is seen, drawn here 128 frames at a time, there 64
(the same stream) — so a run replayed alone with ``cdprctl run`` sees the
same noise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import seeds
from . import jit, kernels

#: frames of noise drawn at once per run (a stream drawn in pieces of any size is the same stream; the per-run
#: sensor draws 64 at a time, and 128 cover most runs with one call)
_BLOCK = 128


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
        # each run's noise stream, as the state of one generator that takes them in turn
        self._states = seeds.pcg64_states(run_seeds, seeds.RunStream.MEASUREMENT_NOISE) if self.noisy else []
        self._gen = np.random.Generator(np.random.PCG64())
        # standard normals, scaled by the σs as they are taken (the per-run sensor scales a block as it draws it:
        # the same products)
        self._block = np.empty((n if self.noisy else 0, _BLOCK, 8))
        self._next = np.full(n, _BLOCK)  # the row each run draws next (a full block: refill first)
        self._ids = np.arange(n)  # each current run's index among the ``run_seeds``
        hs = half_size
        self._corners = (np.array([-hs, hs, hs, -hs]), np.array([hs, hs, -hs, -hs]))
        self._camera = np.array([self.fx, self.fy, self.cx, self.cy, self.umax, self.vmax], dtype=float)

    def views(self, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True ``(cTo, tag centre px, camera position in F_b)`` at poses ``bTp`` (``SimPlant.view_of``)."""
        bTc = kernels.rigid_products(bTp, self.pTc)
        cTo = kernels.rigid_products(kernels.inverses(bTc), self.bTo)
        x, y, z = cTo[:, 0, 3], cTo[:, 1, 3], cTo[:, 2, 3]
        center = np.empty((len(cTo), 2))
        with np.errstate(divide="ignore", invalid="ignore"):  # Pinhole.project: at infinity for z = 0
            center[:, 0] = self.fx * x / z + self.cx
            center[:, 1] = self.fy * y / z + self.cy
        return cTo, center, bTc[:, :3, 3].copy()

    def views_seen(self, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`views` and :meth:`sees` at once: ``(cTo, centre px, camera position, seen)``."""
        if jit.ENABLED:
            return jit.views(bTp, self.pTc, self.bTo, self._camera, self.half_size)
        cTo, center, cam = self.views(bTp)
        return cTo, center, cam, self.sees(cTo)

    def sees(self, cTo: np.ndarray) -> np.ndarray:
        """``Pinhole.sees_square``: all four tag corners in front of the camera and inside the image (N bools)."""
        # the four corners (±h, ±h) at once: N×4 arrays
        ca, cb = self._corners
        z = cTo[:, 2, 0:1] * ca + cTo[:, 2, 1:2] * cb + cTo[:, 2, 3:4]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = self.fx * (cTo[:, 0, 0:1] * ca + cTo[:, 0, 1:2] * cb + cTo[:, 0, 3:4]) / zs + self.cx
        v = self.fy * (cTo[:, 1, 0:1] * ca + cTo[:, 1, 1:2] * cb + cTo[:, 1, 3:4]) / zs + self.cy
        ok = front & (u >= 0.0) & (v >= 0.0) & (u <= self.umax) & (v <= self.vmax)
        return ok.all(axis=1)

    def measure(self, cTo: np.ndarray, center_px: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measured ``(cTo, centre xy normalized)`` of the runs that see the tag (rows where ``seen``).

        A noisy sensor takes each seen run's next noise row: ``meas = N·cTo``
        with ``N = [Rn, t + n·z − Rn·t]``, the centre moved by the last two.
        """
        every = bool(seen.all())
        rows = np.arange(len(seen)) if every else np.flatnonzero(seen)
        cT, uv = (cTo, center_px) if every else (cTo[rows], center_px[rows])
        if self.noisy:
            n = self._draw(rows)
            cT = jit.noisy(np.ascontiguousarray(cT), n) if jit.ENABLED else _noisy(cT, n)
            uv = uv + n[:, 6:8]
        xy = np.empty((len(rows), 2))
        xy[:, 0] = (uv[:, 0] - self.cx) / self.fx
        xy[:, 1] = (uv[:, 1] - self.cy) / self.fy
        return cT, xy

    def _draw(self, rows: np.ndarray) -> np.ndarray:
        """The next noise row of each run in ``rows`` (refilling a run's block from its own stream)."""
        ids = self._ids[rows]
        nxt = self._next[ids]
        empty = nxt >= _BLOCK
        if empty.any():
            gen, states = self._gen, self._states
            for i in ids[empty].tolist():  # once every _BLOCK frames of a run: on from where its stream stopped
                gen.bit_generator.state = states[i]
                gen.standard_normal(out=self._block[i])
                states[i] = gen.bit_generator.state
            self._next[ids[empty]] = 0
            nxt = np.where(empty, 0, nxt)
        self._next[ids] = nxt + 1
        return self._block[ids, nxt] * self.sigmas

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the runs ``rows`` (indices into the current N), in that order."""
        self._ids = self._ids[rows]  # the noise state stays where it is, by the run's first index


def _noisy(cT: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``N·cTo`` of N measurements and their noise rows ``n`` (N×8): ``N = [Rn, t + n·z − Rn·t]``."""
    t = cT[:, :3, 3]
    Rn = kernels.rotations_from_theta_u(n[:, 3:6])
    M = np.empty((len(cT), 4, 4))
    M[:, :3, :3] = Rn
    x, y, z = t[:, 0], t[:, 1], t[:, 2]
    for i in range(3):  # t + n·z − Rn·t, summed as the per-run sensor does
        M[:, i, 3] = t[:, i] + n[:, i] * z - (Rn[:, i, 0] * x + Rn[:, i, 1] * y + Rn[:, i, 2] * z)
    M[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return M @ cT
