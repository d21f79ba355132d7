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


@pytest.mark.parametrize(
    "stream", [seeds.RunStream.MODEL_ERRORS, seeds.RunStream.MEASUREMENT_NOISE, seeds.SampleStream.EXIT_POINTS]
)
def test_pcg64_states_are_the_generators_states(stream):
    # SeedSequence's hash vectorised over the seeds: the same draws as each seed's own generator, seeds
    # beyond 2**32 (through the generator itself) included
    run_seeds = [
        0,
        1,
        2,
        12345,
        2**32 - 1,
        2**32,
        2**40 + 7,
        *np.random.default_rng(3).integers(0, 2**32, 200).tolist(),
    ]
    gen = np.random.Generator(np.random.PCG64())
    for s, state in zip(run_seeds, seeds.pcg64_states(run_seeds, stream)):
        assert state == seeds.generator(s, stream).bit_generator.state
        gen.bit_generator.state = state
        assert np.array_equal(gen.standard_normal(16), seeds.generator(s, stream).standard_normal(16))
