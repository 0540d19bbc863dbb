"""The all-frames object re-fit (``kernels.object_refit``) on a planted flight, given the true path: the true
world is a fixed point, and from a perturbed world the ascent raises the flight's log likelihood, closing
most of the gap to the truth's (it is a local search: it does not reach the truth)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from flight_cases import padded_frames, planted_flight
from kernels.object_refit import flight_log_likelihood, refit_objects
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def test_true_world_is_a_fixed_point_of_the_object_refit():
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    fitted, _ = refit_objects(config, world, jnp.asarray(poses), padded)
    for field in ("x", "y", "size", "angle"):
        np.testing.assert_allclose(np.asarray(getattr(fitted, field))[:2], np.asarray(getattr(world, field))[:2], atol=0.05)


def test_object_refit_climbs_from_a_perturbed_world():
    """The square moved by (0.3, -0.3) px, grown by 0.3 and turned by 0.04 rad, the circle moved by 0.4 px and
    shrunk by 0.4 (the mosaic map's errors are of this order): one Gauss-Seidel pass keeps both refits, never
    lowers the log likelihood, and closes more than half the gap to the true world's. Measured: the gap falls
    from 5,499 nats to 1,783 after one pass and 1,228 after two, the square stalling ~0.2 px off (the
    collapsed likelihood is piecewise constant in the marks: pixel ownership goes by pixel centres)."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    path = jnp.asarray(poses)
    moved = world._replace(x=world.x.at[0].add(0.3).at[1].add(0.4), y=world.y.at[0].add(-0.3),
                           size=world.size.at[0].add(0.3).at[1].add(-0.4), size2=world.size2.at[0].add(0.3).at[1].add(-0.4),
                           angle=world.angle.at[0].add(0.04))
    truth = float(flight_log_likelihood(config, world, path, padded))
    before = float(flight_log_likelihood(config, moved, path, padded))
    fitted, kept = refit_objects(config, moved, path, padded)
    after = float(flight_log_likelihood(config, fitted, path, padded))
    assert kept == 2
    assert before < after <= truth + 1.0
    assert truth - after < 0.5 * (truth - before)
    np.testing.assert_array_equal(np.asarray(fitted.size2)[:2], np.asarray(fitted.size)[:2])
