"""Warm-up restarts of stuck chains (``kernels.chain_restart``): who is restarted, and from whom."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from kernels.chain_restart import restart_sources, restart_stuck_chains


def test_chains_far_below_the_best_continue_from_it():
    # two images x four chains: per image the best chain is the source of every chain > gap below it
    lj = jnp.asarray([[100.0, 79.0, 81.0, -jnp.inf], [5.0, 50.0, 49.5, jnp.nan]])
    src = np.asarray(restart_sources(lj, gap=20.0))
    np.testing.assert_array_equal(src, [[0, 0, 2, 0], [1, 1, 2, 1]])


def test_restart_copies_every_leaf_of_the_source_chain():
    lj = jnp.asarray([[0.0, -50.0, -1.0]])
    state = {"x": jnp.arange(3.0)[None], "slots": jnp.arange(6).reshape(1, 3, 2)}
    new, src = restart_stuck_chains(state, lj, gap=20.0)
    np.testing.assert_array_equal(np.asarray(src), [[0, 0, 2]])
    np.testing.assert_array_equal(np.asarray(new["x"]), [[0.0, 0.0, 2.0]])
    np.testing.assert_array_equal(np.asarray(new["slots"]), [[[0, 1], [0, 1], [4, 5]]])


def test_no_chain_is_restarted_within_the_gap():
    lj = jnp.asarray([3.0, -10.0, 9.0, 0.5])
    np.testing.assert_array_equal(np.asarray(restart_sources(lj, gap=20.0)), [0, 1, 2, 3])


def test_the_batch_sampler_restarts_only_inside_warm_up_at_chunk_ends():
    import jax
    import pytest

    from experiments.accuracy_rjmcmc import restart_iterations, study_prior
    from experiments.batched_posterior import sample_batch

    prior = study_prior(32, 0.05)
    for bad in ((400,), (300,), (0,)):  # the warm-up's end, not a chunk end, the start
        with pytest.raises(ValueError, match="restart_at"):
            sample_batch(jax.random.PRNGKey(0), np.zeros((1, 32, 32), np.float32), prior, {"location": 1.0},
                         chains=2, warmup=400, draws=10, chunk=200, restart_at=bad)
    assert restart_iterations(1000) == (800,)
    assert restart_iterations(100) == ()  # 80 % of a warm-up shorter than a chunk: no restart
