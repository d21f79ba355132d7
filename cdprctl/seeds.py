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

from collections.abc import Mapping, Sequence
from enum import IntEnum
from typing import Any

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


# numpy's SeedSequence hash and PCG64 seeding (numpy/random/bit_generator.pyx, _pcg64.pyx), vectorised over seeds
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_MASK128 = (1 << 128) - 1


def pcg64_states(run_seeds: Sequence[int], stream: RunStream | SampleStream) -> list[Mapping[str, Any]]:
    """The states :func:`generator` ``(seed, stream)`` starts in, for many seeds at once: ``PCG64.state`` dicts.

    Creating a generator is mostly ``SeedSequence``'s hash in Python-level calls (about 15 µs a seed);
    here it runs as array operations over all the seeds below 2³² (the others through :func:`generator`),
    so that one generator can stand for many streams by taking each one's state in turn (the batched
    engine). tests/test_seeds.py checks the draws are :func:`generator`'s.
    """
    small = [int(x) for x in run_seeds]
    fast = [0 <= x < 1 << 32 for x in small]
    states = _pcg64_states(np.array([x for x, f in zip(small, fast) if f], dtype=np.int64), stream)
    it = iter(states)
    return [next(it) if f else generator(x, stream).bit_generator.state for x, f in zip(small, fast)]


def _pcg64_states(s: np.ndarray, stream: RunStream | SampleStream) -> list[Mapping[str, Any]]:
    """:func:`pcg64_states` of seeds in [0, 2³²)."""
    u32 = np.uint32
    # the assembled entropy: the seed, zeros to the pool size (a spawn key follows), the stream's index
    words = [s.astype(u32), *(np.zeros(len(s), u32) for _ in range(3)), np.full(len(s), int(stream), u32)]
    with np.errstate(over="ignore"):
        h = [u32(_INIT_A)]

        def hashmix(v: np.ndarray) -> np.ndarray:
            v = v ^ h[0]
            h[0] = u32((int(h[0]) * _MULT_A) & 0xFFFFFFFF)
            v = v * h[0]
            return v ^ (v >> u32(16))

        def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            r = u32(_MIX_L) * x - u32(_MIX_R) * y
            return r ^ (r >> u32(16))

        pool = [hashmix(words[i]) for i in range(4)]
        for i_src in range(4):
            for i_dst in range(4):
                if i_src != i_dst:
                    pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src]))
        for w in words[4:]:
            for i_dst in range(4):
                pool[i_dst] = mix(pool[i_dst], hashmix(w))
        hb = _INIT_B
        out = []
        for i in range(8):  # generate_state(4, uint64): 8 words, little-endian pairs
            v = pool[i % 4] ^ u32(hb)
            hb = (hb * _MULT_B) & 0xFFFFFFFF
            v = v * u32(hb)
            out.append((v ^ (v >> u32(16))).astype(np.uint64))
    val = [out[2 * k] | (out[2 * k + 1] << np.uint64(32)) for k in range(4)]
    states: list[Mapping[str, Any]] = []
    for v0, v1, v2, v3 in zip(*(a.tolist() for a in val)):
        initstate, initseq = (v0 << 64) | v1, (v2 << 64) | v3
        inc = ((initseq << 1) | 1) & _MASK128
        state = (inc + initstate) & _MASK128  # one step from state 0 is inc; plus the seed
        state = (state * _PCG_MULT + inc) & _MASK128
        states.append({"bit_generator": "PCG64", "state": {"state": state, "inc": inc}, "has_uint32": 0, "uinteger": 0})
    return states
