"""The all-frames structural climb (``kernels.structure_refit``) on the planted flight, given the true path: two
objects standing for one are merged, one object covering two touching true ones is split, and the true world
is a fixed point."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from flight_cases import CAP, padded_frames, planted_flight
from kernels.structure_refit import restructure_objects, world_objective
from model.scene import scene_from_lists
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def _objects(world):
    return sorted((int(world.kind[i]), float(world.x[i]), float(world.y[i]), float(world.size[i]))
                  for i in np.flatnonzero(np.asarray(world.active)))


def test_merge_of_a_duplicate_and_the_truth_as_a_fixed_point():
    """The circle (radius 6 at (30, 22)) held as two overlapping circles of radius 5: one merge, a circle within
    0.3 px of the truth, ``J`` raised; from the true world (whose two objects' discs overlap, and both are large
    enough to split) nothing changes."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    path = jnp.asarray(poses)
    pieces = scene_from_lists(CAP, [1, 0, 0], [20.0, 29.0, 31.5], [18.0, 22.0, 22.0], [5.0, 5.0, 5.0],
                              angle=[0.3, 0.0, 0.0], depth=[0.3, 0.6, 0.7])
    fitted, counts = restructure_objects(config, pieces, path, padded)
    assert np.asarray(counts).tolist() == [1, 0]
    (square, circle) = sorted(_objects(fitted), reverse=True)
    assert square == (1, 20.0, 18.0, 5.0)
    assert circle[0] == 0
    np.testing.assert_allclose(circle[1:], [30.0, 22.0, 6.0], atol=0.3)
    assert float(world_objective(config, fitted, path, padded)) > float(world_objective(config, pieces, path, padded))
    same, unchanged = restructure_objects(config, world, path, padded)
    assert np.asarray(unchanged).tolist() == [0, 0]
    assert _objects(same) == _objects(world)


def test_split_of_one_object_over_two_touching_ones():
    """Two touching circles of radius 4.5 at (15, 20) and (24, 20) held as one circle of radius 8 between them: one
    split, both circles within 0.25 px of the truth."""
    truth = scene_from_lists(CAP, [0, 0], [15.0, 24.0], [20.0, 20.0], [4.5, 4.5], depth=[0.3, 0.6])
    config, frames, poses, _ = planted_flight(5, truth)
    padded = padded_frames(config, frames)
    path = jnp.asarray(poses)
    one = scene_from_lists(CAP, [0], [19.5], [20.0], [8.0], depth=[0.4])
    fitted, counts = restructure_objects(config, one, path, padded)
    assert np.asarray(counts).tolist() == [0, 1]
    found = _objects(fitted)
    assert [k for k, *_ in found] == [0, 0]
    np.testing.assert_allclose([o[1:] for o in found], [[15.0, 20.0, 4.5], [24.0, 20.0, 4.5]], atol=0.25)
