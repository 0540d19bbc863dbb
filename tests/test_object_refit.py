"""The all-frames object re-fit (``kernels.object_refit``) on a planted flight, given the true path: the true
world is a fixed point, and from a perturbed world the ascent raises the flight's log likelihood, closing
most of the gap to the truth's, and with its ridge directions two passes end within 0.05 px of the truth."""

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


def _perturbed(world):
    """The square moved by (0.3, -0.3) px, grown by 0.3 and turned by 0.04 rad, the circle moved by 0.4 px and
    shrunk by 0.4 (the mosaic map's errors are of this order)."""
    return world._replace(x=world.x.at[0].add(0.3).at[1].add(0.4), y=world.y.at[0].add(-0.3),
                          size=world.size.at[0].add(0.3).at[1].add(-0.4), size2=world.size2.at[0].add(0.3).at[1].add(-0.4),
                          angle=world.angle.at[0].add(0.04))


def test_object_refit_climbs_from_a_perturbed_world():
    """From ``_perturbed``'s world one Gauss-Seidel pass keeps both refits, never lowers the log likelihood, and
    closes more than half the gap to the true world's (from 5,499 nats to 1,438)."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    path = jnp.asarray(poses)
    moved = _perturbed(world)
    truth = float(flight_log_likelihood(config, world, path, padded))
    before = float(flight_log_likelihood(config, moved, path, padded))
    fitted, kept = refit_objects(config, moved, path, padded)
    after = float(flight_log_likelihood(config, fitted, path, padded))
    assert kept == 2
    assert before < after <= truth + 1.0
    assert truth - after < 0.5 * (truth - before)
    np.testing.assert_array_equal(np.asarray(fitted.size2)[:2], np.asarray(fitted.size)[:2])


def test_object_refit_follows_the_rim_ridge_to_the_truth():
    """From ``_perturbed``'s world two passes end within 0.05 px of the truth in centre and size and within 1 nat
    of its log likelihood. Axis steps alone (``RIDGES = ()``, the refit before session 18) stall on the ridge
    where the centre and the size move together and one rim stays put: after two passes the square is still 0.21
    px too large (0.11 px off in x), the circle 0.10 px off, 1,228 nats below the truth."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    path = jnp.asarray(poses)
    fitted, _ = refit_objects(config, _perturbed(world), path, padded)
    fitted, _ = refit_objects(config, fitted, path, padded)
    for field in ("x", "y", "size"):
        np.testing.assert_allclose(np.asarray(getattr(fitted, field))[:2], np.asarray(getattr(world, field))[:2], atol=0.05)
    truth = float(flight_log_likelihood(config, world, path, padded))
    assert abs(float(flight_log_likelihood(config, fitted, path, padded)) - truth) < 1.0
