"""The detector's sequential sampler (``experiments.sequential_sampler``): warm-up restarts of stuck chains."""

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import detect
from experiments.sequential_sampler import SequentialSampler, restart_iterations
from model.scene import empty_scene, scene_from_lists, scene_to_sites
from quick_compile import quick_compile
from scene_cases import disc_and_square_image

DISC = (10.0, 11.0, 3.5)
SQUARE = (22.0, 21.0, 3.0)


@functools.lru_cache(maxsize=None)
def _sampler_and_image():
    """One sampler for the module's tests: its chunk program compiles once."""
    # location moves only: they never change the count, so a chain's count tells where its scene came from
    prepared, prior = detect.prepare(disc_and_square_image(32, disc=DISC, square=SQUARE))
    kernel = detect.build_kernel(0, {"location": 1.0})
    return SequentialSampler(kernel, prior, chains=3, chunk=10), prepared, prior


def test_restart_copies_the_best_chain_into_chains_far_below_it():
    """At a restart, a chain far below the best (empty, against the true two objects) continues from the
    best chain's scene; a chain within the gap (here: tied with the best) keeps its own; without the flag
    nothing is copied. The copied chain then moves on its own (its own key)."""
    sampler, image, prior = _sampler_and_image()
    names = [t.name for t in prior.types]
    truth = scene_from_lists(prior.capacity, [names.index("circle"), names.index("square")],
                             [DISC[0], SQUARE[0]], [DISC[1], SQUARE[1]], [DISC[2], SQUARE[2]])
    starts = [truth, empty_scene(prior.capacity), truth]  # chain 2 ties the best: within the gap
    params = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[scene_to_sites(s) for s in starts])
    states = sampler.kernel.init(jax.random.split(jax.random.PRNGKey(1), 3), 20, params, (jnp.asarray(image), prior),
                                 {})
    log_joint = np.asarray(states.z.log_prior + states.z.log_likelihood)
    assert log_joint[0] - log_joint[1] > 100.0 and log_joint[2] == log_joint[0]
    key = jax.random.PRNGKey(2)
    image = jnp.asarray(image)

    kept, _, sources = sampler._run_chunk(states, image, key, jnp.int32(0), jnp.bool_(False))
    np.testing.assert_array_equal(np.asarray(sources), [0, 1, 2])
    np.testing.assert_array_equal(np.asarray(kept.z.scene.active.sum(-1)), [2, 0, 2])

    moved, _, sources = sampler._run_chunk(states, image, key, jnp.int32(0), jnp.bool_(True))
    np.testing.assert_array_equal(np.asarray(sources), [0, 0, 2])
    np.testing.assert_array_equal(np.asarray(moved.z.scene.active.sum(-1)), [2, 2, 2])
    # chains 0 and 2 are untouched by the restart: the same iterations as without it
    for c in (0, 2):
        np.testing.assert_array_equal(np.asarray(moved.z.scene.x[c]), np.asarray(kept.z.scene.x[c]))
    # chain 1 started from chain 0's scene but took its own moves
    assert not np.array_equal(np.asarray(moved.z.scene.x[1]), np.asarray(moved.z.scene.x[0]))
    # its densities came with the scene (the whole chain state ``z``): it sits with chain 0, not the empty start
    after = np.asarray(moved.z.log_prior + moved.z.log_likelihood)
    assert abs(after[1] - after[0]) < 10.0 and after[1] - log_joint[1] > 100.0


def test_run_restarts_at_chunk_ends_inside_warm_up_only():
    sampler, image, _ = _sampler_and_image()
    for bad in ((20,), (15,), (0,), (30,)):  # the warm-up's end, not a chunk end, the start, after warm-up
        with pytest.raises(ValueError, match="restart_at"):
            sampler.run(jax.random.PRNGKey(0), image, warmup=20, draws=5, restart_at=bad)
    run = sampler.run(jax.random.PRNGKey(0), image, warmup=20, draws=5, restart_at=(10,))
    assert list(run.restarts) == [10]
    # every chain started empty and moves no object: equal log joints, nobody is stuck
    np.testing.assert_array_equal(run.restarts[10], [0, 1, 2])
    assert run.num_restarted == 0
    assert run.samples["num_objects"].shape == (3, 5)


def test_restart_schedule_rounds_to_chunk_ends_inside_warm_up():
    assert restart_iterations(1500, 250, (0.8,)) == (1250,)
    assert restart_iterations(1000, 200, (0.5, 0.8)) == (400, 800)
    assert restart_iterations(100, 250, (0.8,)) == ()  # a warm-up shorter than a chunk: no restart
    assert restart_iterations(1500, 250, (0.99,)) == ()  # rounded onto the warm-up's end
    assert detect.restart_schedule(detect.DEFAULT_WARMUP) == (1250,)


def test_optimization_level_changes_compilation_not_the_chains():
    """At XLA optimisation level 0 (``skyscene detect``'s one-image setting) the chunk program moves the
    chains as the default level's does, and it is compiled once per shape."""
    sampler, image, prior = _sampler_and_image()
    fast = SequentialSampler(sampler.kernel, prior, chains=3, chunk=10, optimization_level=0)
    start = scene_from_lists(prior.capacity, [0], [DISC[0] + 1.0], [DISC[1] - 1.0], [DISC[2]])
    params = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), scene_to_sites(start))
    states = sampler.kernel.init(jax.random.split(jax.random.PRNGKey(1), 3), 20, params, (jnp.asarray(image), prior),
                                 {})
    args = (states, jnp.asarray(image), jax.random.PRNGKey(3), jnp.int32(0), jnp.bool_(False))
    default, level0 = sampler._run_chunk(*args), fast._chunk_program(*args)(*args)
    for a, b in zip(jax.tree_util.tree_leaves(default[1]), jax.tree_util.tree_leaves(level0[1])):
        np.testing.assert_allclose(np.asarray(b, np.float64), np.asarray(a, np.float64), rtol=1e-5, atol=1e-3)
    assert fast._chunk_program(*args) is fast._chunk_program(*args) and len(fast._program._compiled) == 1


def test_parallel_tempering_steps_replicas_in_lockstep_and_keeps_the_cold_one():
    """``replicas=2``: every chain carries two replicas that move in the same compiled chunks; the kept draws
    are replica 0's (``b = 1``); after swaps every replica's carried likelihood is still its own scene's (the
    cache travels with the scene); the ladder starts geometric, stays ``b_0 = 1`` and is reported with the
    kept phase's swap acceptance. A kernel with slice moves (which ignore the likelihood power) is refused."""
    from kernels.replica_exchange import ladder_betas
    from kernels.scene_state import MoveContext, init_state

    _, image, prior = _sampler_and_image()
    kernel = detect.build_kernel(0, {"location": 1.0, "birth_death": 1.0})
    sampler = SequentialSampler(kernel, prior, chains=2, chunk=10, replicas=2, swap_every=2, min_beta=0.5)
    with contextlib.contextmanager(quick_compile)():  # compiling the chunk program is the test's cost
        run = sampler.run(jax.random.PRNGKey(0), image, warmup=20, draws=10)
        assert run.samples["num_objects"].shape == (2, 10)
        assert run.betas.shape == (2, 2) and np.all(run.betas[:, 0] == 1.0) and np.all(run.betas[:, 1] < 1.0)
        assert run.swap_acceptance.shape == (2, 1)
        assert np.all((run.swap_acceptance >= 0) & (run.swap_acceptance <= 1))

        states = sampler._initial_states(kernel, jax.random.PRNGKey(4), 20, None, jnp.asarray(image))
        np.testing.assert_allclose(np.asarray(ladder_betas(jax.tree_util.tree_map(lambda a: a[0], states.ladder))),
                                   [1.0, 0.5], rtol=1e-5)
        out, sites, _ = sampler._run_chunk(states, jnp.asarray(image), jax.random.PRNGKey(2), jnp.int32(0),
                                           jnp.bool_(False))
        assert int(np.asarray(out.replicas.iteration).min()) == 10 == int(np.asarray(out.replicas.iteration).max())
        ctx = MoveContext(prior, jnp.asarray(image), tuple(image.shape[:2]))
        fresh = jax.jit(jax.vmap(jax.vmap(lambda sc: init_state(ctx, sc).log_likelihood)))(out.replicas.z.scene)
        np.testing.assert_allclose(np.asarray(out.replicas.z.log_likelihood), np.asarray(fresh), atol=0.05)
        np.testing.assert_allclose(np.asarray(sites["log_likelihood"][:, -1]),
                                   np.asarray(out.replicas.z.log_likelihood[:, 0]), rtol=1e-6)
    with pytest.raises(ValueError, match="slice"):
        SequentialSampler(detect.build_kernel(0, {"location": 1.0, "slice_size": 1.0}), prior, chains=2, replicas=2)
