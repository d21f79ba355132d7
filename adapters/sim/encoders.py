"""The simulated winches' encoders: the cable length each drum has paid out, as a reading with an offset and noise."""

from __future__ import annotations

import numpy as np

from cdprctl.errors import ProfileError

from .config import EncoderConfig


class Encoders:
    """Length readings ``l + offset + n``, ``n ~ N(0, noise_m²)`` drawn per reading and cable from ``rng``.

    ``l`` is the cable paid out by the drum (the plant's integrated cable
    lengths), which is what a winch encoder counts, or with ``reads:
    geometric`` the exit-to-anchor distance at the true pose (the caller
    passes the one :attr:`geometric` asks for).
    """

    def __init__(self, cfg: EncoderConfig, n_cables: int, rng: np.random.Generator):
        offset = np.asarray(cfg.offset_m, dtype=float)
        if offset.ndim == 1 and offset.shape != (n_cables,):
            raise ProfileError(f"{offset.size} offsets for {n_cables} cables", field="adapters.sim.encoders.offset_m")
        self.offset = np.broadcast_to(offset, (n_cables,)).copy()
        self.noise = cfg.noise_m
        self.geometric = cfg.reads == "geometric"
        self.rng = rng

    def read(self, lengths: np.ndarray) -> np.ndarray:
        """The readings of cables whose (paid-out or geometric) lengths are ``lengths``."""
        out = lengths + self.offset
        if self.noise > 0.0:
            out = out + self.rng.standard_normal(out.shape) * self.noise
        return out
