"""Local replace and pair split/merges (``kernels.moves.local_refit``): the prior left invariant by the three
moves alone (from exact prior draws: count, types, location, sizes, angle, depth), the local proposal's
density against its draws, and simulation-based calibration of two-object posteriors on a 16x16 image.
Their Geweke joint-distribution test is test_geweke.py's (all registered moves together)."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atom_proposals import assert_reversible_on_atoms
from kernels.moves.local_refit import (build_close_pair_split_merge_move, build_local_replace_move,
                                       build_pair_split_merge_move, log_local_density)
from kernels.scene_state import MoveContext
from model.scene import scene_from_lists
from quick_compile import quick_compile
from rjmcmc_checks import assert_consistent_state, assert_recovered, prior_recovery_pvalues, prior_states, run_chains
from test_moves_object_proposal import synthetic_proposal
from test_moves_split_merge import SHAPE, _prior


def _ctx(seed: int) -> MoveContext:
    prior = _prior()
    # a broad table (p_prior 0.6, wide rows) so that local draws are often accepted under the prior
    return MoveContext(prior, None, SHAPE, synthetic_proposal(prior, SHAPE, seed=seed, rows=16, used=12, p_prior=0.6))


@pytest.mark.slow
def test_local_replace_and_pair_split_merges_leave_the_prior_invariant():
    # exact prior draws, then the three local moves only (one compiled mixture: the uniform-pair and the
    # close-pair split/merge, and the local replace): an error in any ratio moves the count law, the type
    # proportions or the location/size marginals away from the prior
    ctx = _ctx(seed=21)
    start = prior_states(ctx, num_chains=2500, seed=22)
    final = run_chains(ctx, [(build_pair_split_merge_move, 0.35), (build_close_pair_split_merge_move, 0.35),
                             (build_local_replace_move, 0.3)], num_chains=2500, num_steps=120, seed=23, init=start)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


def test_local_density_is_the_draws_density():
    # importance identity E_Q[f / Q] = 1 (f the prior object density, a normalised density, and Q > 0
    # wherever f > 0 through its e_q q part): a log density that is not the draws' density, or a wrongly
    # normalised mixture part, shifts it. f / Q <= 1 / (e_q p_prior), so the estimate has a small MC error.
    from kernels.moves.local_refit import draw_local
    from model.prior import log_object_density

    ctx = _ctx(seed=26)
    prior = ctx.prior
    anchor = scene_from_lists(prior.capacity, [0, 1], [12.0, 14.0], [10.0, 11.0], [4.0, 3.0])
    n = 50_000

    @jax.jit
    def ratios(key, anchors, use):
        def r(k):
            obj = draw_local(k, prior, ctx.proposal, anchor, anchors, use, SHAPE)
            sc = scene_from_lists(prior.capacity, [0], [0.0], [0.0], [1.0])
            sc = sc._replace(**{name: getattr(sc, name).at[0].set(v) for name, v in obj.items()})
            lq = log_local_density(prior, ctx.proposal, anchor, anchors, use, sc, 0, SHAPE)
            return jnp.exp(log_object_density(prior, sc, SHAPE)[0] - lq)

        return jax.vmap(r)(jax.random.split(key, n))

    for anchors, use in ((jnp.array([0]), jnp.array([True])), (jnp.array([0, 1]), jnp.array([True, True]))):
        w = np.asarray(ratios(jax.random.PRNGKey(int(anchors.shape[0])), anchors, use), np.float64)
        w = np.where(np.isfinite(w), w, 0.0)  # draws off f's support (f = 0) contribute 0
        assert abs(w.mean() - 1.0) < 4 * w.std() / np.sqrt(n), (w.mean(), w.std())


@pytest.mark.slow
def test_two_object_posteriors_are_calibrated(monkeypatch):
    # SBC (Talts et al. 2018) at capacity 2 so that merges and splits act: theta* ~ p(theta), y ~ p(y | theta*),
    # the local moves (with births/deaths and a location move) from the empty scene; label-invariant
    # statistics of the scene (below) ranked among thinned draws
    from model.appearance import NormalInverseGamma
    from model.prior import ScenePrior
    from model.render import owner_map
    from model.shapes import circle, square
    from rjmcmc_checks import assert_sbc_ranks_uniform, use_full_render_engine
    from test_geweke import simulate_image

    use_full_render_engine(monkeypatch)
    shape = (16, 16)
    area = shape[0] * shape[1]
    nig = NormalInverseGamma(mean=0.5, kappa=1.0, alpha=3.0, beta=0.08)
    prior = ScenePrior(types=(circle(rate=0.8 / area, radius=(2, 4)), square(rate=0.6 / area, half_side=(1.5, 3.5))),
                       appearance=nig, background=nig, capacity=2)
    proposal = synthetic_proposal(prior, shape, seed=33, rows=6, used=4)
    # centres by the Metropolis location move: it joins the Metropolis-Hastings group of the mixture (one
    # compiled likelihood evaluation), where slice sampling's loops compiled theirs apart, ~2/3 of the test's
    # time (the statistics below are blind to hidden objects, which made slice sampling necessary before)
    names = ("split_merge_pair", "split_merge_close", "replace_local", "birth_death_fit", "location", "resize")
    weights = (1.0, 1.0, 1.0, 1.0, 2.0, 2.0)
    options = {"resize": {"step": 0.15}}
    reps, num_draws, thin, burn = 150, 9, 70, 400

    cols = jnp.arange(shape[1], dtype=jnp.float32)[None, :] + 0.5

    def statistics(scene):
        # label-invariant, and blind to fully hidden objects (whose x has a flat posterior under their
        # occluder, which local moves explore slowly: summed centres gave U-shaped ranks with the plain
        # fitted moves too): the count, the covered area and the covered pixels' mean column
        covered = (owner_map(prior, scene, shape) < prior.capacity).astype(jnp.float32)
        area = jnp.sum(covered)
        return jnp.stack([jnp.sum(scene.active).astype(jnp.float32), area,
                          jnp.where(area > 0, jnp.sum(covered * cols) / jnp.maximum(area, 1.0), -1.0)])

    # compiling the six-move program is ~95% of the test (~50 s against ~1.5 s of running, load ~5): most XLA
    # optimisations off cut the compile by ~40% and cost ~2 s of slower running
    with contextlib.contextmanager(quick_compile)():
        assert_sbc_ranks_uniform(jax.random.PRNGKey(34), prior, shape, proposal, names, weights, options,
                                 simulate_image, statistics, ("count", "covered_area", "covered_mean_x"), reps=reps,
                                 num_draws=num_draws, thin=thin, burn=burn)


@pytest.mark.parametrize("build, change", [(build_pair_split_merge_move, 1), (build_close_pair_split_merge_move, 1),
                                           (build_local_replace_move, 0)],
                         ids=["split_merge_pair", "split_merge_close", "replace_local"])
def test_local_redraws_and_their_reverses_have_inverse_proposal_ratios(monkeypatch, build, change):
    """Every pair merge that undoes a split, and every local replacement that undoes one, carries minus its ratio
    (``rjmcmc_checks.assert_reversible``). The moves redraw an object from ``Q``, so its continuous pieces are made
    discrete (``atom_proposals``: the candidates' densities point masses at five atoms of different probabilities,
    the start's objects among them, and the jitter a step left or right); the choices, counts, box areas, offset
    densities, near weights, mixture weights and anchors are the moves' own. Planted and caught: either
    direction's count off by one (both pair moves), the merge's ``log b`` as ``log(b - 1)``, the split's box area
    dropped, the merge's ``Q`` anchored at ``j`` alone, the close pair's offset density dropped (either direction)
    or its pair weight unnormalised, a 0.1-nat merge bias (both), the local replacement's reverse ``Q`` anchored
    at the old object, a 0.1-nat replacement bias. The prior-invariance test above missed both merges' counts, the
    close split's count, the merge's ``Q`` anchored at ``j`` alone and the 0.1-nat biases (SBC missed the counts and
    the replacement bias too). Not caught here nor by those two (the same in both directions): both refit densities
    anchored at ``j`` alone while the merge draws from both anchors."""
    assert assert_reversible_on_atoms(monkeypatch, _prior(), build, change, seed=7) > 30
