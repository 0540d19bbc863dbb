"""Morph move: prior recovery paired with birth/death, invariance of the prior under morphs alone (from
exact prior draws: types and size marginals), area preservation, and the type-choice probabilities."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.moves.birth_death import build_birth_death_move
from kernels.moves.morph import area_constants, build_morph_move
from kernels.scene_state import MoveContext, init_state
from model.prior import ScenePrior, object_area
from model.scene import scene_from_lists
from model.shapes import circle, ellipse, rectangle, square
from rjmcmc_checks import assert_consistent_state, assert_recovered, prior_recovery_pvalues, prior_states, run_chains

SHAPE = (24, 32)


def _prior(capacity: int = 6) -> ScenePrior:
    # overlapping area ranges: circle 12.6..78.5, square 9..64, rectangle 8..72, ellipse 9.4..75.4
    area = SHAPE[0] * SHAPE[1]
    return ScenePrior(types=(circle(rate=1.6 / area, radius=(2, 5)), square(rate=1.2 / area, half_side=(1.5, 4)),
                             rectangle(rate=1.0 / area, half_width=(1, 3), half_height=(2, 6)),
                             ellipse(rate=0.8 / area, radius_u=(1.5, 4), radius_v=(2, 6))), capacity=capacity)


@pytest.mark.slow
def test_morph_recovers_the_prior_paired_with_birth_death():
    ctx = MoveContext(_prior(), None, SHAPE)
    final = run_chains(ctx, [(build_morph_move, 0.7), (build_birth_death_move, 0.3)], num_chains=3000,
                       num_steps=250, seed=21)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


@pytest.mark.slow
def test_morph_alone_leaves_the_prior_invariant():
    ctx = MoveContext(_prior(), None, SHAPE)
    start = prior_states(ctx, num_chains=3000, seed=22)  # exact prior draws
    final = run_chains(ctx, [(build_morph_move, 1.0)], num_chains=3000, num_steps=60, seed=23, init=start)
    assert_consistent_state(ctx, final)
    changed = np.mean(np.asarray(final.scene.kind != start.scene.kind)[np.asarray(final.scene.active)])
    assert changed > 0.3  # the morphs did happen
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


def test_morph_keeps_area_location_and_depth():
    prior = _prior()
    np.testing.assert_allclose(area_constants(prior), [math.pi, 4.0, 4.0, math.pi], rtol=1e-6)
    ctx = MoveContext(prior, None, SHAPE)
    scene = scene_from_lists(6, [0, 2], [8.0, 20.0], [8.0, 12.0], [3.0, 2.0], size2=[3.0, 4.0], angle=[0.0, 1.0])
    state = init_state(ctx, scene)
    move = jax.jit(build_morph_move(ctx))
    area0 = np.asarray(object_area(prior, scene.kind, scene.size, scene.size2))
    seen = set()
    for i in range(40):
        new, info = move(jax.random.PRNGKey(i), state, jnp.float32(1.0))
        s = new.scene
        np.testing.assert_allclose(np.asarray(object_area(prior, s.kind, s.size, s.size2))[:2], area0[:2], rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(s.x), np.asarray(scene.x))
        np.testing.assert_array_equal(np.asarray(s.depth), np.asarray(scene.depth))
        if bool(info.accepted):
            seen.update(int(k) for k in np.asarray(s.kind)[:2])
    assert len(seen) >= 3


def test_morph_is_rejected_when_no_other_type_can_have_the_area():
    area = SHAPE[0] * SHAPE[1]
    prior = ScenePrior(types=(circle(rate=1.0 / area, radius=(2, 3)), square(rate=1.0 / area, half_side=(5, 6))))
    ctx = MoveContext(prior, None, SHAPE)
    state = init_state(ctx, scene_from_lists(4, [0], [8.0], [8.0], [2.5]))
    move = jax.jit(build_morph_move(ctx))
    for i in range(8):
        _, info = move(jax.random.PRNGKey(i), state, jnp.float32(1.0))
        assert not bool(info.accepted) and float(info.log_accept_ratio) == -np.inf
