"""Fitted birth/death and replace moves: prior recovery with a peaked proposal and state consistency on an
image (their Geweke and SBC checks are in test_geweke.py and test_sbc_transdimensional.py)."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atom_proposals import assert_reversible_on_atoms
from kernels.moves.fitted_objects import (build_fitted_birth_death_move, build_fitted_split_merge_move,
                                          build_replace_move)
from kernels.moves.location import build_location_move
from kernels.scene_state import MoveContext, init_state
from model.render import log_likelihood
from model.scene import empty_scene, num_objects
from quick_compile import quick_compile
from rjmcmc_checks import (assert_consistent_state, assert_recovered, assert_reversible, prior_recovery_pvalues,
                           run_chains, use_full_render_engine)
from test_moves_birth_death import SHAPE, _prior, _three_objects
from test_moves_object_proposal import synthetic_proposal


@pytest.mark.slow
def test_fitted_birth_death_and_replace_recover_the_prior():
    prior = _prior()
    ctx = MoveContext(prior, None, SHAPE, synthetic_proposal(prior, SHAPE, seed=3))
    final = run_chains(ctx, [(build_fitted_birth_death_move, 0.4), (build_replace_move, 0.2),
                             (build_fitted_split_merge_move, 0.3), (build_location_move, 0.1)],
                       num_chains=2000, num_steps=250, seed=4)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(prior, SHAPE, final.scene))


def test_fitted_births_and_their_deaths_have_inverse_proposal_ratios():
    """Every death that undoes a fitted birth (``q = p f + (1 - p) sum_c w_c g_c``) carries minus its ratio
    (``rjmcmc_checks.assert_reversible``)."""
    prior = _prior()
    ctx = MoveContext(prior, None, SHAPE, synthetic_proposal(prior, SHAPE, seed=3))
    with contextlib.contextmanager(quick_compile)():  # compiling is the test's cost
        assert assert_reversible(ctx, build_fitted_birth_death_move(ctx), _three_objects(), seed=5) > 50


@pytest.mark.slow
def test_fitted_split_merge_recovers_the_prior():
    # split/merge changes K only from K >= 1; births/deaths from the prior keep the chain irreducible
    from kernels.moves.birth_death import build_birth_death_move
    prior = _prior()
    # a broad candidate table (p_prior 0.6) so that splits and merges are often accepted under the prior
    ctx = MoveContext(prior, None, SHAPE, synthetic_proposal(prior, SHAPE, seed=8, p_prior=0.6))
    final = run_chains(ctx, [(build_fitted_split_merge_move, 0.85), (build_birth_death_move, 0.1),
                             (build_location_move, 0.05)], num_chains=2000, num_steps=250, seed=9)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(prior, SHAPE, final.scene))


def test_fitted_moves_find_an_object_and_keep_the_state_consistent(monkeypatch):
    use_full_render_engine(monkeypatch)  # the moves' bookkeeping, not the window engine, is under test
    prior = _prior()
    rng = np.random.default_rng(1)
    image = (0.3 + 0.02 * rng.standard_normal(SHAPE)).astype(np.float32)
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    image[(cols + 0.5 - 10.0) ** 2 + (rows + 0.5 - 12.0) ** 2 <= 16.0] = 0.8
    ctx = MoveContext(prior, jnp.asarray(image), SHAPE)  # the proposal is fitted to the image
    moves = [build_fitted_birth_death_move(ctx), build_replace_move(ctx)]
    state = init_state(ctx, empty_scene(prior.capacity))

    def step(st, key):
        k_sel, k_mv = jax.random.split(key)
        new, info = jax.lax.switch(jax.random.bernoulli(k_sel).astype(jnp.int32), moves, k_mv, st, jnp.float32(1.0))
        return new, info.accepted

    # one chain of 100 steps: compiling is nearly all of it, so most XLA optimisations are off
    with contextlib.contextmanager(quick_compile)():
        state, accepted = jax.jit(lambda s: jax.lax.scan(step, s, jax.random.split(jax.random.PRNGKey(0), 100)))(state)
    assert 0 < int(accepted.sum())
    sc = state.scene
    assert int(num_objects(sc)) >= 1
    found = np.asarray(sc.active) & (np.hypot(np.asarray(sc.x) - 10.0, np.asarray(sc.y) - 12.0) < 1.5)
    assert found.any()
    np.testing.assert_allclose(float(state.log_likelihood), float(log_likelihood(prior, sc, ctx.image)),
                               rtol=1e-5, atol=1e-2)


@pytest.mark.parametrize("build, change", [(build_fitted_split_merge_move, 1), (build_replace_move, 0)],
                         ids=["split_merge_fit", "replace"])
def test_fitted_redraws_and_their_reverses_have_inverse_proposal_ratios(monkeypatch, build, change):
    """Every fitted merge that undoes a split, and every replacement that undoes one, carries minus its ratio
    (``rjmcmc_checks.assert_reversible``). Both redraw an object from ``q``, so ``q`` is made discrete
    (``atom_proposals``: five atoms of different probabilities, the start's objects among them) for a reverse to
    return exactly; the choices, neighbour counts, box areas and ``q`` terms are the moves' own. Planted and
    caught: either direction's count off by one, the merge's ``log b`` as ``log(b - 1)``, the split's as
    ``log(b + 1)``, a dropped box area (either direction), the split's box of the old object, a merge without its
    ``q`` terms, a 0.1-nat merge bias; a replacement without ``log q(nu')``, a 0.1-nat replacement bias. The prior
    recovery tests above missed the merge's count, both biases and the replacement without ``log q(nu')`` (the
    split/merge one also caught the split's count and old box). Not caught here (the same in both directions): both
    counts off by one together, which the split/merge prior test caught."""
    assert assert_reversible_on_atoms(monkeypatch, _prior(), build, change, seed=6) > 30
