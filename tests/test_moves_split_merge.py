"""Split/merge move: prior recovery paired with birth/death and location moves, invariance of the
prior under split/merge alone (from exact prior draws), and the selection rules at the boundaries."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.moves.birth_death import build_birth_death_move
from kernels.moves.location import build_location_move
from kernels.moves.split_merge import build_split_merge_move, capacity_hit, centred_in_box, proposes_split
from kernels.scene_state import MoveContext, init_state
from model.prior import ScenePrior
from model.scene import num_objects, scene_from_lists
from model.shapes import circle, rectangle, square
from rjmcmc_checks import assert_consistent_state, assert_recovered, prior_recovery_pvalues, run_chains

SHAPE = (24, 32)


def _prior(capacity: int = 6) -> ScenePrior:
    # large objects relative to the image, so boxes often hold other centres (b_j > 1) and many splits
    # land outside the image; mean count 4.6 against capacity 6
    area = SHAPE[0] * SHAPE[1]
    return ScenePrior(types=(circle(rate=2.0 / area, radius=(2, 7)), square(rate=1.6 / area, half_side=(1.5, 5)),
                             rectangle(rate=1.0 / area, half_width=(1, 4), half_height=(2, 6))), capacity=capacity)


@pytest.mark.slow
def test_split_merge_recovers_the_prior_paired_with_birth_death():
    ctx = MoveContext(_prior(), None, SHAPE)
    moves = [(build_split_merge_move, 0.7), (build_birth_death_move, 0.15), (build_location_move, 0.15)]
    final = run_chains(ctx, moves, num_chains=3000, num_steps=300, seed=11)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


@pytest.mark.slow
def test_split_merge_alone_leaves_the_prior_invariant():
    # exact prior draws (birth/death chains, checked in test_moves_birth_death), then split/merge only:
    # any error in the ratio moves the count law and the location marginals away from the prior
    ctx = MoveContext(_prior(), None, SHAPE)
    start = run_chains(ctx, [(build_birth_death_move, 1.0)], num_chains=3000, num_steps=200, seed=12)
    final = run_chains(ctx, [(build_split_merge_move, 1.0)], num_chains=3000, num_steps=150, seed=13, init=start)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


def test_merge_picks_only_objects_centred_in_the_box_and_split_respects_capacity():
    prior = _prior(capacity=3)
    ctx = MoveContext(prior, None, SHAPE)
    # object 0 (circle r = 4 at (10, 10)) has object 1 in its box; object 2 is far away
    scene = scene_from_lists(3, [0, 0, 0], [10.0, 13.0, 28.0], [10.0, 7.0, 20.0], [4.0, 2.0, 2.0])
    inbox = np.asarray(centred_in_box(scene, 10.0, 10.0, 4.0))
    assert inbox.tolist() == [True, True, False]
    state = init_state(ctx, scene)
    move = jax.jit(build_split_merge_move(ctx))
    for i in range(40):
        key = jax.random.PRNGKey(i)
        new, info = move(key, state, jnp.float32(1.0))
        assert bool(capacity_hit(key, state)) == bool(proposes_split(key))  # K = C = 3
        if bool(proposes_split(key)):
            assert not bool(info.accepted)
        elif bool(info.accepted):  # a merge removes object 0 or 1 (each in the other's box), never 2
            assert bool(new.scene.active[2]) and int(num_objects(new.scene)) == 2
