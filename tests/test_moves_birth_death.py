"""Birth/death moves: prior recovery (count incl. the capacity bin, types, locations, sizes), the
data-driven proposal map's exact densities, capacity reporting, and state consistency with an image."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from kernels.moves.birth_death import (build_birth_death_move, build_data_driven_birth_death_move, capacity_hit,
                                       log_proposal_map, proposes_birth, surprise_map)
from kernels.moves.location import build_location_move
from kernels.scene_state import MoveContext, init_state
from model.prior import ScenePrior
from model.render import log_likelihood
from model.scene import empty_scene, num_objects, scene_from_lists
from model.shapes import circle, rectangle, square
from quick_compile import quick_compile
from rjmcmc_checks import (P_MIN, assert_consistent_state, assert_recovered, assert_reversible, prior_recovery_pvalues,
                           run_chains, use_full_render_engine)

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)  # compiling, not running, is these tests' cost

SHAPE = (24, 32)


def _prior(capacity: int = 6, intensity=None) -> ScenePrior:
    # mean count Lambda |B| = 4.6 against capacity 6: the truncation carries ~15% of the mass
    area = SHAPE[0] * SHAPE[1]
    return ScenePrior(types=(circle(rate=2.0 / area, radius=(2, 5)), square(rate=1.6 / area, half_side=(1.5, 4)),
                             rectangle(rate=1.0 / area, half_width=(1, 3), half_height=(2, 6))),
                      capacity=capacity, intensity=intensity)


@pytest.mark.slow
def test_birth_death_recovers_the_prior():
    ctx = MoveContext(_prior(), None, SHAPE)
    final = run_chains(ctx, [(build_birth_death_move, 1.0)], num_chains=2000, num_steps=250, seed=1)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


@pytest.mark.slow
def test_data_driven_birth_death_recovers_the_prior_with_a_peaked_map():
    # a strongly non-uniform proposal map: errors in either direction's density shift the count and
    # the location marginals
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    peaked = np.exp(-((cols - 6.0) ** 2 + (rows - 16.0) ** 2) / 20.0) * 50.0
    ctx = MoveContext(_prior(), None, SHAPE)
    build = lambda c: build_data_driven_birth_death_move(c, proposal_map=peaked, p_uniform=0.2)
    final = run_chains(ctx, [(build, 0.8), (build_location_move, 0.2)], num_chains=2000, num_steps=250, seed=2)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


def _three_objects():
    return scene_from_lists(6, [0, 1, 2], [8.0, 20.0, 26.0], [7.0, 15.0, 6.0], [3.0, 2.5, 2.0], size2=[3.0, 2.5, 4.0],
                            angle=[0.0, 0.4, 0.2], depth=[0.2, 0.5, 0.7])


def test_births_and_their_deaths_have_inverse_proposal_ratios():
    """Plain and data-driven (peaked map) birth/death: every death that undoes a birth carries minus its ratio
    (``rjmcmc_checks.assert_reversible``; a death's ``1/(K+1)`` choice off by one breaks it)."""
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    peaked = np.exp(-((cols - 6.0) ** 2 + (rows - 16.0) ** 2) / 20.0) * 50.0
    ctx = MoveContext(_prior(), None, SHAPE)
    for move in (build_birth_death_move(ctx), build_data_driven_birth_death_move(ctx, proposal_map=peaked, p_uniform=0.2)):
        assert assert_reversible(ctx, move, _three_objects(), seed=4) > 50


@pytest.mark.slow
def test_birth_death_recovers_an_inhomogeneous_prior():
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    intensity = 0.2 + (cols >= SHAPE[1] // 2) * 1.0 + (rows < 6) * 2.0
    prior = _prior(intensity=intensity)
    ctx = MoveContext(prior, None, SHAPE)
    final = run_chains(ctx, [(build_birth_death_move, 1.0)], num_chains=2000, num_steps=250, seed=3)
    counts = np.asarray(final.scene.active).sum(-1)
    expected = np.exp(prior.log_count_probabilities(SHAPE))
    # the count law: chi-square over k = 0..capacity (the helper merges sparse bins)
    from rjmcmc_checks import count_chi_square_pvalue
    assert count_chi_square_pvalue(counts, prior.log_count_probabilities(SHAPE)) > P_MIN, expected
    # which pixel holds each centre: chi-square against w / sum(w)
    act = np.asarray(final.scene.active).reshape(-1)
    col = np.floor(np.asarray(final.scene.x).reshape(-1)[act]).astype(int)
    row = np.floor(np.asarray(final.scene.y).reshape(-1)[act]).astype(int)
    region = (col >= SHAPE[1] // 2).astype(int) + 2 * (row < 6)
    w_region = np.array([intensity[(cols >= SHAPE[1] // 2).astype(int) + 2 * (rows < 6) == r].sum() for r in range(4)])
    observed = np.bincount(region, minlength=4)
    assert stats.chisquare(observed, observed.sum() * w_region / w_region.sum()).pvalue > P_MIN


def test_births_are_blocked_and_reported_at_capacity():
    prior = _prior(capacity=2)
    ctx = MoveContext(prior, None, SHAPE)
    move = jax.vmap(build_birth_death_move(ctx), in_axes=(0, None, None))
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    births = np.asarray(jax.vmap(proposes_birth)(keys))
    assert 0 < births.sum() < len(births)
    full = init_state(ctx, scene_from_lists(2, [0, 1], [5.0, 20.0], [5.0, 10.0], [3.0, 2.0]))
    new, info = jax.jit(move)(keys, full, jnp.float32(1.0))
    np.testing.assert_array_equal(np.asarray(jax.vmap(capacity_hit, in_axes=(0, None))(keys, full)), births)
    # never past the capacity: every birth at K = C is a rejection, deaths can go ahead
    assert not np.any(np.asarray(info.accepted)[births])
    assert np.all(np.asarray(num_objects(new.scene))[births] == 2)
    assert np.any(np.asarray(info.accepted)[~births])
    empty = init_state(ctx, empty_scene(2))
    new, info = jax.jit(move)(keys, empty, jnp.float32(1.0))
    assert not np.any(np.asarray(jax.vmap(capacity_hit, in_axes=(0, None))(keys, empty)))
    assert not np.any(np.asarray(info.accepted)[~births])  # nothing to delete


def test_proposal_map_is_a_normalised_mixture_and_surprise_finds_objects():
    image = np.full((16, 16), 0.3, np.float32) + 0.01 * np.random.default_rng(0).standard_normal((16, 16))
    image[4:8, 9:13] = 0.9
    s = np.asarray(surprise_map(jnp.asarray(image)))
    assert s[4:8, 9:13].min() > np.percentile(s, 90)
    log_m = np.asarray(log_proposal_map(jnp.asarray(s), 0.25))
    np.testing.assert_allclose(np.exp(log_m).sum(), 1.0, rtol=1e-5)
    assert np.exp(log_m).min() >= 0.25 / 256 * (1 - 1e-5)


def test_data_driven_births_keep_the_state_consistent_on_an_image(monkeypatch):
    use_full_render_engine(monkeypatch)  # the move's bookkeeping, not the window engine, is under test
    prior = _prior(capacity=4)
    image = np.full(SHAPE, 0.3, np.float32) + 0.02 * np.random.default_rng(1).standard_normal(SHAPE).astype(np.float32)
    image[5:12, 8:15] = 0.8
    ctx = MoveContext(prior, jnp.asarray(image), SHAPE)
    move = build_data_driven_birth_death_move(ctx)
    state = init_state(ctx, empty_scene(4))

    def step(st, key):
        new, info = move(key, st, jnp.float32(1.0))
        return new, info.accepted

    state, accepted = jax.jit(lambda s: jax.lax.scan(step, s, jax.random.split(jax.random.PRNGKey(0), 60)))(state)
    assert 0 < int(accepted.sum())
    assert int(num_objects(state.scene)) >= 1  # the bright square is found
    np.testing.assert_allclose(float(state.log_likelihood), float(log_likelihood(prior, state.scene, ctx.image)),
                               rtol=1e-5, atol=1e-2)
