"""Births and deaths behind another object (``kernels.moves.hidden_birth_death``): the proposal's density
against its draws, the prior left invariant by the move alone (from exact prior draws), and simulation-based
calibration of a posterior whose statistics see hidden objects. Its Geweke joint-distribution test is
test_geweke.py's (all registered moves together)."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.moves.birth_death import build_birth_death_move
from kernels.moves.hidden_birth_death import build_behind_birth_death_move, draw_behind, log_behind_density
from kernels.scene_state import MoveContext
from model.scene import scene_from_lists
from quick_compile import quick_compile
from rjmcmc_checks import assert_consistent_state, assert_recovered, prior_recovery_pvalues, run_chains
from test_moves_split_merge import SHAPE, _prior


def test_behind_density_is_the_draws_density():
    # q_b is the mixture (1/K) sum_j h_j of the anchors' draw densities h_j (box_j, behind j), kept on H (objects
    # no larger than an anchor they are behind). For draws nu ~ q_b the importance identity
    # E[h_0(nu) 1[r_nu <= r_0] / q_b(nu)] = P_{f_0}(r_nu <= r_0) holds exactly (anchor 0 alone puts such a draw
    # in H); h_0 / q_b <= K. The right side is estimated from plain prior draws, so a wrong box area, depth
    # factor, anchor count or set H in q_b shows as a gap beyond the two Monte Carlo errors.
    from kernels.moves.prior_draws import draw_object_parameters
    from kernels.moves.split_merge import log_density_without_location
    from model.prior import circumradius

    prior = _prior()
    scene = scene_from_lists(prior.capacity, [0, 1, 2], [10.0, 13.0, 20.0], [12.0, 11.0, 14.0], [4.0, 3.0, 3.0],
                             depth=[0.2, 0.6, 0.4])
    r0 = circumradius(prior, scene.kind[0], scene.size[0], scene.size2[0])
    slot, n = 3, 40_000  # slot 3 is free

    @jax.jit
    def ratios(key):
        def one(k):
            k_q, k_f = jax.random.split(k)
            obj = draw_behind(k_q, prior, scene)
            new = scene._replace(**{name: getattr(scene, name).at[slot].set(v) for name, v in obj.items()},
                                 active=scene.active.at[slot].set(True))
            log_q = log_behind_density(prior, scene, new, slot, SHAPE)
            by_0 = ((jnp.abs(obj["x"] - scene.x[0]) <= r0) & (jnp.abs(obj["y"] - scene.y[0]) <= r0)
                    & (obj["depth"] > scene.depth[0]) & (circumradius(prior, obj["kind"], obj["size"], obj["size2"]) <= r0))
            log_h0 = (log_density_without_location(prior, new, slot, SHAPE) - 2.0 * jnp.log(2.0 * r0)
                      - jnp.log1p(-scene.depth[0]))
            plain = draw_object_parameters(k_f, prior)
            small = circumradius(prior, plain["kind"], plain["size"], plain["size2"]) <= r0
            return jnp.where(by_0, jnp.exp(log_h0 - log_q), 0.0), small.astype(jnp.float32)

        return jax.vmap(one)(jax.random.split(key, n))

    w, small = (np.asarray(a, np.float64) for a in ratios(jax.random.PRNGKey(3)))
    assert np.all(np.isfinite(w))  # every box lies inside the 24x32 image: f_0 is defined at every draw
    assert 0.1 < small.mean() < 0.9  # the set H cuts the prior's sizes: the check is not vacuous
    se = np.hypot(w.std(), small.std()) / np.sqrt(n)
    assert abs(w.mean() - small.mean()) < 4 * se, (w.mean(), small.mean(), se)


def test_behind_moves_reject_what_they_cannot_reverse():
    # no anchor (an empty scene, or a death of the only object) and a death of an object behind no box are
    # rejected outright, so the move never leaves states whose reverse it cannot propose
    prior = _prior()
    ctx = MoveContext(prior, None, SHAPE)
    move = build_behind_birth_death_move(ctx)
    from kernels.scene_state import init_state

    far = scene_from_lists(prior.capacity, [0, 0], [6.0, 25.0], [6.0, 17.0], [5.0, 5.0], depth=[0.3, 0.7])
    near = scene_from_lists(prior.capacity, [0, 0], [12.0, 13.0], [12.0, 12.5], [5.0, 2.0], depth=[0.3, 0.7])
    propose = jax.jit(jax.vmap(move.propose, in_axes=(0, None, None)))
    keys = jax.random.split(jax.random.PRNGKey(5), 256)
    for scene, deaths in ((scene_from_lists(prior.capacity, [], [], [], []), False),
                          (scene_from_lists(prior.capacity, [0], [9.0], [9.0], [5.0]), False), (far, False), (near, True)):
        out = propose(keys, init_state(ctx, scene), jnp.float32(1.0))
        k_new = np.asarray(jnp.sum(out.new_scene.active, axis=-1))
        valid = np.asarray(out.valid)
        k_old = int(jnp.sum(scene.active))
        assert not np.any(valid & (k_new < k_old)) or deaths, (k_old, k_new, valid)
        # births need an anchor; in ``near`` the small object behind the large one's box can die
        assert np.any(valid & (k_new > k_old)) == (k_old >= 1)
        assert np.any(valid & (k_new < k_old)) == deaths
        assert np.all(np.isfinite(np.asarray(out.log_proposal_ratio)[valid]))


@pytest.mark.slow
def test_behind_birth_death_leaves_the_prior_invariant():
    # exact prior draws (plain birth/death chains), then the move alone: an error in its ratio (the anchor
    # mixture, the box area, the depth factor, the tuple positions) moves the count law, the type proportions
    # or the location/size/depth marginals away from the prior
    ctx = MoveContext(_prior(), None, SHAPE)
    start = run_chains(ctx, [(build_birth_death_move, 1.0)], num_chains=2500, num_steps=200, seed=41)
    final = run_chains(ctx, [(build_behind_birth_death_move, 1.0)], num_chains=2500, num_steps=150, seed=42,
                       init=start)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


@pytest.mark.slow
def test_posteriors_with_hidden_objects_are_calibrated(monkeypatch):
    # SBC (Talts et al. 2018) on a 16x16 image with large objects (hiding is common): theta* ~ p(theta),
    # y ~ p(y | theta*), births/deaths (fitted and behind) with local moves from the empty scene; the statistics
    # SEE hidden objects (the count, the objects' summed centres), which the local refit moves' SBC had to avoid
    from model.appearance import NormalInverseGamma
    from model.prior import ScenePrior
    from model.shapes import circle, square
    from rjmcmc_checks import assert_sbc_ranks_uniform, use_full_render_engine
    from test_geweke import simulate_image
    from test_moves_object_proposal import synthetic_proposal

    use_full_render_engine(monkeypatch)
    shape = (16, 16)
    area = shape[0] * shape[1]
    nig = NormalInverseGamma(mean=0.5, kappa=1.0, alpha=3.0, beta=0.08)
    prior = ScenePrior(types=(circle(rate=1.0 / area, radius=(1.5, 6)), square(rate=0.8 / area, half_side=(1.5, 5))),
                       appearance=nig, background=nig, capacity=3)
    proposal = synthetic_proposal(prior, shape, seed=43, rows=6, used=4)
    names = ("birth_death_behind", "birth_death_fit", "location", "resize")
    weights = (2.0, 1.0, 2.0, 2.0)
    options = {"resize": {"step": 0.15}}
    reps, num_draws, thin, burn = 150, 9, 70, 400

    def statistics(scene):
        k = jnp.sum(scene.active).astype(jnp.float32)
        return jnp.stack([k, jnp.sum(jnp.where(scene.active, scene.x, 0.0)), jnp.sum(jnp.where(scene.active, scene.depth, 0.0))])

    with contextlib.contextmanager(quick_compile)():
        assert_sbc_ranks_uniform(jax.random.PRNGKey(44), prior, shape, proposal, names, weights, options,
                                 simulate_image, statistics, ("count", "summed_x", "summed_depth"), reps=reps,
                                 num_draws=num_draws, thin=thin, burn=burn)
