"""The all-frames re-typing (``kernels.type_refit``) on the planted flight, given the true path: a square held
as the circle of equal area is turned back into the square, the circle of the right type is left alone, and
the true world is a fixed point."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from flight_cases import PRIOR, padded_frames, planted_flight
from kernels.object_refit import flight_log_likelihood
from kernels.type_refit import equal_area_size, retype_objects
from model.prior import object_area
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def test_equal_area_size_inverts_the_area():
    area = object_area(PRIOR, jnp.int32(1), jnp.float32(5.0), jnp.float32(5.0))
    np.testing.assert_allclose(float(equal_area_size(PRIOR, 0, area)), 10.0 / math.sqrt(math.pi), atol=1e-4)


def test_retype_turns_a_wrong_type_back_and_keeps_the_right_ones():
    """Slot 0 (the square, half side 5, angle 0.3) held as the circle of equal area (radius 5.64) at its
    centre: the re-typing makes it a square again within 0.25 px / 0.05 rad of the truth and raises the log
    likelihood; the circle (slot 1) keeps its type and marks; from the true world nothing changes."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    path = jnp.asarray(poses)
    radius = 10.0 / math.sqrt(math.pi)
    wrong = world._replace(kind=world.kind.at[0].set(0), size=world.size.at[0].set(radius),
                           size2=world.size2.at[0].set(radius), angle=world.angle.at[0].set(0.0))
    fitted, changed = retype_objects(config, wrong, path, padded)
    assert int(changed) == 1
    assert np.asarray(fitted.kind)[:2].tolist() == [1, 0]
    np.testing.assert_allclose([float(fitted.x[0]), float(fitted.y[0]), float(fitted.size[0])], [20.0, 18.0, 5.0], atol=0.25)
    assert abs(float(fitted.angle[0]) - 0.3) < 0.05
    for field in ("x", "y", "size", "angle"):
        assert float(getattr(fitted, field)[1]) == float(getattr(world, field)[1])
    assert float(flight_log_likelihood(config, fitted, path, padded)) > float(flight_log_likelihood(config, wrong, path, padded))
    same, unchanged = retype_objects(config, world, path, padded)
    assert int(unchanged) == 0
    np.testing.assert_array_equal(np.asarray(same.kind), np.asarray(world.kind))
