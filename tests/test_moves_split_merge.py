"""Split/merge move: prior recovery paired with birth/death and location moves, invariance of the
prior under split/merge alone (from exact prior draws), the exact reversibility of its proposal ratios (a
merge and its reverse split), and the selection rules at the boundaries."""

from __future__ import annotations

import contextlib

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
from quick_compile import quick_compile
from rjmcmc_checks import assert_consistent_state, assert_recovered, prior_recovery_pvalues, prior_states, run_chains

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
    # exact prior draws, then split/merge only: any error in the ratio moves the count law and the
    # location marginals away from the prior
    ctx = MoveContext(_prior(), None, SHAPE)
    start = prior_states(ctx, num_chains=3000, seed=12)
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


def test_a_merge_and_its_reverse_split_have_inverse_proposal_ratios():
    """The proposal ratio's exact reversibility. From S = {A: circle r = 6 at (15, 12); B: r = 2.5 at (19.5, 13), centred
    in A's box while A's centre is outside B's; C far away} the only valid merge anchors A and removes B; from
    S' = S without B, a split anchored at A adds nu centred in A's box (b = 1 both ways). Then for every such nu

        log r_merge(S -> S') + log r_split(S' -> S' + nu) = log f_0(B) - log f_0(nu),

    which is what detailed balance needs of the two ratios. A count off by one in either ratio's anchor choice
    (a bias of log(3/2) here; ~0.2-0.3 nats at the prior tests' counts, below what they detect) breaks it."""
    from kernels.moves.split_merge import log_density_without_location

    prior = _prior()
    ctx = MoveContext(prior, None, SHAPE)
    scene = scene_from_lists(prior.capacity, [0, 0, 0], [15.0, 19.5, 4.0], [12.0, 13.0, 21.0], [6.0, 2.5, 2.0],
                             depth=[0.3, 0.6, 0.8])
    assert np.asarray(centred_in_box(scene, 15.0, 12.0, 6.0)).tolist()[:3] == [True, True, False]
    assert not bool(centred_in_box(scene, 19.5, 13.0, 2.5)[0])
    without_b = scene._replace(active=scene.active.at[1].set(False))
    move = build_split_merge_move(ctx)
    propose = jax.jit(jax.vmap(move.propose, in_axes=(0, None, None)))
    keys = jax.random.split(jax.random.PRNGKey(21), 400)
    merges = propose(keys, init_state(ctx, scene), jnp.float32(1.0))
    merged = np.asarray(merges.valid) & (np.asarray(jax.vmap(num_objects)(merges.new_scene)) == 2)
    assert merged.sum() > 20
    assert np.all(np.asarray(merges.slots)[merged, 0] == 1)  # B, never A or C
    log_merge = np.asarray(merges.log_proposal_ratio)[merged]
    np.testing.assert_allclose(log_merge, log_merge[0], rtol=0, atol=1e-5)  # deterministic given S
    log_f0_b = float(log_density_without_location(prior, scene, jnp.int32(1), SHAPE))

    splits = propose(keys, init_state(ctx, without_b), jnp.float32(1.0))
    new_slot = np.asarray(splits.slots)[:, 0]
    anchored_at_a = np.asarray(splits.valid) & (np.asarray(jax.vmap(num_objects)(splits.new_scene)) == 3) & \
        np.asarray(jax.vmap(lambda s, k: centred_in_box(s, 15.0, 12.0, 6.0)[k])(splits.new_scene, jnp.asarray(new_slot)))
    anchored_at_a &= np.abs(np.asarray(splits.new_scene.x)[np.arange(400), new_slot] - 4.0) > 2.0  # not in C's box
    assert anchored_at_a.sum() > 20
    log_f0_new = np.asarray(jax.vmap(lambda s, k: log_density_without_location(prior, s, k, SHAPE))(
        splits.new_scene, jnp.asarray(new_slot)))
    finite = anchored_at_a & np.isfinite(log_f0_new)
    assert finite.sum() > 20
    np.testing.assert_allclose(log_merge[0] + np.asarray(splits.log_proposal_ratio)[finite],
                               log_f0_b - log_f0_new[finite], rtol=0, atol=2e-4)


def test_transdimensional_moves_keep_the_window_cache_exact():
    # the real window engine: every accepted birth, death, split, merge and morph must leave the carried
    # log likelihood equal to a full render (the moves pass the right changed slots to the engine)
    from kernels.moves.birth_death import build_data_driven_birth_death_move
    from kernels.moves.morph import build_morph_move
    from model.render import log_likelihood
    from model.scene import empty_scene

    prior = _prior()
    rng = np.random.default_rng(4)
    image = np.full(SHAPE, 0.3, np.float32) + 0.03 * rng.standard_normal(SHAPE).astype(np.float32)
    image[4:11, 5:12] = 0.8
    image[14:20, 20:28] = 0.6
    ctx = MoveContext(prior, jnp.asarray(image), SHAPE)
    moves = [build_data_driven_birth_death_move(ctx), build_birth_death_move(ctx), build_split_merge_move(ctx),
             build_morph_move(ctx)]
    from kernels.move_mixture import mixture_step

    log_w = jnp.log(jnp.asarray([0.3, 0.2, 0.3, 0.2]))
    scales = jnp.ones((4,), jnp.float32)

    def step(st, key):
        k_sel, k_mv = jax.random.split(key)
        st, info = mixture_step(k_sel, k_mv, st, moves, log_w, scales)
        return st, (info.move_id, info.accepted)

    # one chain of 300 steps: compiling the window engine's moves is nearly all of it (most optimisations off)
    with contextlib.contextmanager(quick_compile)():
        state, (ids, acc) = jax.jit(lambda s: jax.lax.scan(step, s, jax.random.split(jax.random.PRNGKey(9), 300)))(
            init_state(ctx, empty_scene(prior.capacity)))
    ids, acc = np.asarray(ids), np.asarray(acc)
    assert all(acc[ids == m].any() for m in range(4)), "every move should have been accepted at least once"
    np.testing.assert_allclose(float(state.log_likelihood), float(log_likelihood(prior, state.scene, ctx.image)),
                               rtol=1e-5, atol=2e-2)
