"""Frame 0's maps from the scene kernel: the warm-up restarts of stuck chains are wired as stated."""

from __future__ import annotations

import jax
import numpy as np

from kernels.frame_zero_map import frame_zero_chains
from model.prior import ScenePrior
from model.shapes import circle, square
from model.simulate import simulate_scene

PRIOR = ScenePrior(types=(circle(rate=2e-3, radius=(2.0, 5.0)), square(rate=1e-3, half_side=(2.0, 4.0))), capacity=12)
SHAPE = (32, 32)
# the cheapest mixture that still changes the count: one compile of two moves
WEIGHTS = {"birth_death": 1.0, "location": 1.0}


def test_restart_copies_exactly_the_chains_far_below_the_best():
    """A run restarted halfway equals, up to the restart, the unrestarted half-length run (same keys, same
    schedule); the chains it restarts are exactly those more than ``gap`` nats of log joint below that
    run's best, and a run without restarts restarts none."""
    image = np.asarray(simulate_scene(jax.random.PRNGKey(3), PRIOR, SHAPE, noise_sd=0.05)[0])
    key, chains, gap = jax.random.PRNGKey(4), 6, 10.0
    _, half, none = frame_zero_chains(key, PRIOR, image, chains, 40, WEIGHTS, restart_fractions=(), restart_gap=gap,
                                    warmup=40)
    assert none.shape == (0, chains)
    _, log_joint, restarted = frame_zero_chains(key, PRIOR, image, chains, 80, WEIGHTS, restart_fractions=(0.5,),
                                                restart_gap=gap, warmup=40)
    half = np.asarray(half)
    expected = half < half.max() - gap
    assert expected.any() and not expected.all()  # the case is informative: some chains are stuck, not all
    np.testing.assert_array_equal(np.asarray(restarted)[0], expected)
    assert np.all(np.isfinite(np.asarray(log_joint)))
