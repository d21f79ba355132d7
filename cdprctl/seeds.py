"""Named random streams: one seed, one independent generator per purpose.

A run's seed feeds several independent streams (the controller's model
errors, the measurement noise, the rendered image noise); the CSW sampling
seed feeds one stream per perturbed point set. Each stream is the child of
``SeedSequence(seed)`` with a fixed spawn index, chosen here by name, so
adding a stream never changes the numbers of another and a name says what a
stream is for. The child with index ``i`` is exactly
``SeedSequence(seed).spawn(i + 1)[i]``.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class RunStream(IntEnum):
    """The streams of one run's seed (values are spawn indices: never renumber them)."""

    MODEL_ERRORS = 0  #: the controller's geometry errors (directions of the perturbed points)
    MEASUREMENT_NOISE = 1  #: the simulated tag detector's noise
    IMAGE_NOISE = 2  #: the rendered images' pixel noise
    ENCODER_NOISE = 3  #: the simulated winches' length readings
    PERTURBATION_DRAW = 4  #: a convergence map's perturbation of the run, drawn from the bounds' box


class SampleStream(IntEnum):
    """The streams of a CSW sampling seed (values are spawn indices: never renumber them)."""

    EXIT_POINTS = 0  #: offsets of the frame's cable exit points
    ANCHOR_POINTS = 1  #: offsets of the platform's anchor points


def child_seed(seed: int, stream: RunStream | SampleStream) -> np.random.SeedSequence:
    """The seed sequence of ``stream`` under ``seed`` (deterministic, independent of the other streams)."""
    return np.random.SeedSequence(seed, spawn_key=(int(stream),))


def generator(seed: int, stream: RunStream | SampleStream) -> np.random.Generator:
    """A fresh generator on ``stream`` under ``seed``."""
    return np.random.default_rng(child_seed(seed, stream))
