"""Tests of the named random streams (cdprctl.seeds) against numpy's own SeedSequence.spawn."""

from __future__ import annotations

import numpy as np
import pytest

from cdprctl import seeds


@pytest.mark.parametrize("seed", [0, 1, 3, 2**40 + 7])
@pytest.mark.parametrize("family", [seeds.RunStream, seeds.SampleStream])
def test_a_named_stream_is_the_spawned_child_of_its_index(seed, family):
    children = np.random.SeedSequence(seed).spawn(len(family))
    for stream in family:
        expected = np.random.default_rng(children[int(stream)]).standard_normal(16)
        np.testing.assert_array_equal(seeds.generator(seed, stream).standard_normal(16), expected)
        state = seeds.child_seed(seed, stream).generate_state(4)
        np.testing.assert_array_equal(state, children[int(stream)].generate_state(4))


def test_streams_of_one_seed_differ_and_repeat():
    draws = {s: seeds.generator(5, s).random(8).tolist() for s in seeds.RunStream}
    assert len({tuple(d) for d in draws.values()}) == len(seeds.RunStream)
    noise = seeds.RunStream.MEASUREMENT_NOISE
    assert seeds.generator(5, noise).random(8).tolist() == draws[noise]
    assert seeds.generator(6, noise).random(8).tolist() != draws[noise]


def test_the_spawn_indices_are_fixed():
    # renumbering a stream would change every published run: the indices are part of the reproduction
    assert [(s.name, int(s)) for s in seeds.RunStream] == [
        ("MODEL_ERRORS", 0),
        ("MEASUREMENT_NOISE", 1),
        ("IMAGE_NOISE", 2),
        ("ENCODER_NOISE", 3),
        ("PERTURBATION_DRAW", 4),
    ]
    assert [(s.name, int(s)) for s in seeds.SampleStream] == [("EXIT_POINTS", 0), ("ANCHOR_POINTS", 1)]
