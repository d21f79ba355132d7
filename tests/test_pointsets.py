"""Point sets of the workspace maps: Halton nesting, sphere maps, rotations about axes, antipodal symmetry."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cdprctl.workspace import pointsets


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 300), dims=st.integers(1, 8))
def test_halton_sets_are_nested(n, dims):
    """The first n points of 2n are the n points: a denser sample contains the sparser one."""
    small, big = pointsets.halton(n, dims), pointsets.halton(2 * n, dims)
    assert np.array_equal(small, big[:n])
    assert np.all((big >= 0) & (big < 1)) and not np.any(np.all(big == 0, axis=1))  # point 0 skipped


def test_halton_first_points_are_the_radical_inverses():
    """Base 2 and 3 radical inverses of 1, 2, 3, computed by hand."""
    h = pointsets.halton(3, 2)
    assert np.allclose(h, [[1 / 2, 1 / 3], [1 / 4, 2 / 3], [3 / 4, 1 / 9]])


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 500))
def test_sphere_points_are_unit_and_equal_area(n):
    p = pointsets.fibonacci_sphere(n)
    assert p.shape == (n, 3) and np.allclose(np.linalg.norm(p, axis=1), 1.0)
    if n >= 200:  # equal-area: about half above the equator, a quarter in each x/y quadrant pair
        assert abs((p[:, 2] > 0).mean() - 0.5) < 0.02
        assert abs((p[:, 0] > 0).mean() - 0.5) < 0.05


@settings(max_examples=30, deadline=None)
@given(
    axes=st.lists(st.lists(st.floats(-1, 1), min_size=3, max_size=3), min_size=1, max_size=10),
    angle=st.floats(-math.pi, math.pi),
)
def test_axis_angle_batch_is_scipys_rotation_vector(axes, angle):
    u = np.array(axes, dtype=float)
    norms = np.linalg.norm(u, axis=1)
    u = u[norms > 1e-3] / norms[norms > 1e-3, None]
    if len(u) == 0:
        return
    R = pointsets.axis_angle_batch(u, angle)
    assert np.allclose(R, Rotation.from_rotvec(u * angle).as_matrix(), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 60), angle=st.floats(0.01, math.pi))
def test_signed_axis_rotations_are_antipodally_symmetric(n, angle):
    """Every rotation's inverse, R(u, −θ) = R(u, θ)ᵀ, is in the set; the Fibonacci axes alone are not symmetric."""
    axes = pointsets.fibonacci_sphere(n)
    Rs = pointsets.signed_axis_rotations(axes, angle)
    dist = np.linalg.norm(np.swapaxes(Rs, -1, -2)[:, None] - Rs[None], axis=(-2, -1)).min(axis=1)
    assert len(Rs) == 2 * n and np.all(dist < 1e-12)


def test_a_fibonacci_sphere_has_no_antipodal_pairs():
    """Why the negative angles must be listed: the nearest axis to −u is far from it."""
    u = pointsets.fibonacci_sphere(20)
    nearest = np.degrees(np.arccos(np.clip((-u) @ u.T, -1, 1)).min(axis=1))
    assert np.median(nearest) > 10.0
