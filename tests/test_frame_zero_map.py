"""Frame 0's maps from the scene kernel: the restarts of stuck chains happen where and as stated
(``kernels.frame_zero_map.run_with_restarts``, on a stand-in for the kernel's runner: no compile)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from kernels.frame_zero_map import run_with_restarts


class _Z(NamedTuple):
    scene: jnp.ndarray
    log_prior: jnp.ndarray
    log_likelihood: jnp.ndarray


class _States(NamedTuple):
    z: _Z
    key: jnp.ndarray


def test_restarts_copy_the_best_chain_into_the_stuck_ones_at_the_stated_iterations():
    """Segments end at 25/50/75% of the run; after each, chains more than ``gap`` below the best take the
    best's ``z`` (not its key); the rest is untouched; no fractions, no restarts."""
    gains = jnp.asarray([0.0, -30.0, -5.0, -12.0])  # log likelihood gained per iteration by each chain
    calls = []

    def run(states, start, stop):
        calls.append((start, stop))
        z = states.z
        return states._replace(z=z._replace(log_likelihood=z.log_likelihood + (stop - start) * gains,
                                            scene=z.scene + (stop - start)))

    start = _States(_Z(jnp.arange(4.0), jnp.zeros(4), jnp.zeros(4)), jnp.arange(4) + 100)
    states, restarted = run_with_restarts(run, start, 8, (0.25, 0.5, 0.75), gap=10.0)
    assert calls == [(0, 2), (2, 4), (4, 6), (6, 8)]
    # after 2 iterations chain 1 is 60 below (restarted), chain 3 24 below (restarted), chain 2 10 (kept)
    np.testing.assert_array_equal(np.asarray(restarted[0]), [False, True, False, True])
    np.testing.assert_array_equal(np.asarray(states.key), [100, 101, 102, 103])  # keys are never copied
    # every restart copies chain 0's scene; chain 2 falls behind by 10 per segment and is copied from the 2nd on
    np.testing.assert_array_equal(np.asarray(restarted[1]), [False, True, True, True])
    np.testing.assert_allclose(np.asarray(states.z.scene), [8.0, 8.0, 8.0, 8.0])
    _, none = run_with_restarts(run, start, 8, (), gap=10.0)
    assert none.shape == (0, 4)
