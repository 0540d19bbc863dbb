"""The refits' all-frames score (``kernels.refit_merge``) and the exactness of the exploration's refit moves
with the likelihood on (``flight_filter._explore_step``: one-object refit, refitted merge and split,
scored on all lag frames): a Geweke joint-distribution test on three tiny frames."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels import flight_filter as ff
from kernels import refit_merge
from kernels.map_smoothing import render_flight_statistics, statistics_log_likelihood
from model.appearance import NormalInverseGamma
from model.flight import Pose, frame_owner_map
from model.prior import ScenePrior
from model.render import ComponentStatistics
from model.scene import scene_from_lists
from model.shapes import circle, square
from quick_compile import full_optimisations, quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def test_window_score_on_frames_is_the_all_frames_change_for_a_candidate_behind_the_rest():
    """On three frames seen along a turning path, ``window_score`` of a candidate (given in the last
    frame's coordinates) equals the exact change of ``sum_c log m`` over all frames when the candidate
    joins the world behind every other object (a full render of each frame before and after); a frame
    weighted 0 drops out, and ``focus`` keeps a context of at most ``FOCUS_FRAMES`` frames as it is."""
    prior = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))),
                       capacity=8)
    shape = (32, 40)
    config = ff.FlightFilterConfig(prior=prior, shape=shape, capacity=8, max_visible=8)
    rest = scene_from_lists(8, [0, 1], [14.0, 30.0], [15.0, 18.0], [5.0, 4.0], angle=[0.0, 0.4], depth=[0.2, 0.5])
    poses = np.array([[20.0 + 2.0 * t, 16.0 + 0.5 * t, 0.02 * t] for t in range(3)], np.float32)
    rng = np.random.default_rng(1)
    frames = jnp.asarray(np.clip(0.5 + 0.2 * rng.standard_normal((3,) + shape), 0, 1).astype(np.float32))
    padded = jax.vmap(lambda f: ff.pad_frame(config, f))(frames)
    p, cap = config.window, 8
    free = jax.vmap(lambda row: ff.frame_owner_slots(config, rest, ff._pose_of(row)))(jnp.asarray(poses)) == cap
    z = padded[:, p:p + shape[0], p:p + shape[1]]
    mask = free.astype(jnp.float32)[..., None]
    background = ComponentStatistics(jnp.sum(mask).reshape(1), jnp.sum(mask * z, axis=(0, 1, 2))[None],
                                     jnp.sum(mask * z * z, axis=(0, 1, 2))[None])
    context = refit_merge.RefitContext(free, background, z, jnp.asarray(poses), jnp.asarray(poses[-1]),
                                       jnp.ones((3,), jnp.float32))
    before = float(statistics_log_likelihood(prior, render_flight_statistics(config, rest, jnp.asarray(poses), padded)[0]))
    ref = Pose(*poses[-1])
    for kind, theta in ((0, (18.0, 14.0, 4.5, 0.0)), (1, (27.0, 19.0, 5.0, 0.3))):
        wx, wy = ff.frame_to_world(ref, shape, jnp.float32(theta[0]), jnp.float32(theta[1]))
        with_c = scene_from_lists(8, [0, 1, kind], [14.0, 30.0, float(wx)], [15.0, 18.0, float(wy)],
                                  [5.0, 4.0, theta[2]], angle=[0.0, 0.4, theta[3] + float(poses[-1, 2])],
                                  depth=[0.2, 0.5, 0.99])
        after = float(statistics_log_likelihood(prior, render_flight_statistics(config, with_c, jnp.asarray(poses), padded)[0]))
        score = float(refit_merge.window_score(prior, context, jnp.int32(kind), jnp.asarray(theta, jnp.float32)))
        assert abs(score - (after - before)) < 1e-3 * abs(after - before) + 0.05, (kind, score, after - before)
        assert abs(after - before) > 1.0  # the candidate changes the fit: the comparison is not vacuous
        # frame 0 weighted out: the score of frames 1..2 alone
        first_out = context._replace(weight=jnp.asarray([0.0, 1.0, 1.0], jnp.float32))
        part = float(refit_merge.window_score(prior, first_out, jnp.int32(kind), jnp.asarray(theta, jnp.float32)))
        assert abs(part - score) > 1e-3
        sub = context._replace(background=free[1:], frame=z[1:], poses=jnp.asarray(poses[1:]),
                               weight=jnp.ones((2,), jnp.float32))
        assert abs(part - float(refit_merge.window_score(prior, sub, jnp.int32(kind),
                                                         jnp.asarray(theta, jnp.float32)))) < 1e-3
    kept = refit_merge.focus(prior, context, jnp.asarray([18.0]), jnp.asarray([14.0]), jnp.asarray([0]),
                             jnp.asarray([4.5]))
    assert kept is context


GEWEKE_PRIOR = ScenePrior(types=(circle(rate=1.2e-3, radius=(3.0, 6.0)), square(rate=8e-4, half_side=(3.0, 4.5))),
                          appearance=NormalInverseGamma(mean=0.5, kappa=25.0, alpha=3.0, beta=0.18),
                          background=NormalInverseGamma(mean=0.5, kappa=25.0, alpha=3.0, beta=0.18), capacity=8)
GEWEKE_SHAPE = (20, 20)


def _draw_frames(key, prior: ScenePrior, world, pose: Pose, shape, num_frames: int):
    """``y ~ p(y | X)`` with the appearance integrated out: each component's ``(mu, s2)`` from its NIG prior
    (``s2 ~ InvGamma(alpha, beta)``, ``mu ~ N(mean, s2 / kappa)``), shared by all frames, and every pixel
    ``N(mu_owner, s2_owner)`` (unclipped: the model's likelihood)."""
    nig = prior.appearance
    cap = world.active.shape[0]
    k_s, k_m, k_z = jax.random.split(key, 3)
    s2 = nig.beta / jax.random.gamma(k_s, nig.alpha, (cap + 1,))
    mu = nig.mean + jnp.sqrt(s2 / nig.kappa) * jax.random.normal(k_m, (cap + 1,))
    owner = frame_owner_map(prior, world, pose, shape)
    noise = jax.random.normal(k_z, (num_frames,) + tuple(shape))
    return mu[owner][None] + jnp.sqrt(s2)[owner][None] * noise


@pytest.mark.slow
def test_refit_moves_pass_a_geweke_joint_test_on_three_frames():
    """Successive-conditional Geweke test (Geweke 2004) of the exploration with the one-object refit on
    (tried in a third of the steps), its ascents scored on all three lag frames, the likelihood on (``b = 1``):
    a chain alternating ``X' ~ K(X, . | y)`` (a few exploration steps, the moves' ratios as derived) and
    ``y' ~ p(y | X')`` (three frames along one pose, the appearance drawn afresh from its NIG prior) leaves
    ``p(X, y)`` invariant, so from an exact prior draw ``X_0`` every ``X_k`` is a prior draw: the mean
    count, circle count and sum of normalised sizes (``(s - lo) / (hi - lo)``, uniform under the prior)
    over the chains and iterations must match the Poisson prior's on ``D_0`` (the refit changes types
    and sizes; the appearance prior makes the data weakly informative, so the chains move).
    Chains are independent (the move type is shared, their keys are not), so the MCSE is that of the
    per-chain means; tolerance 4 MCSE. The refits' perturbation is widened so they are accepted often
    (any width keeps them exact): the test asserts every move type was accepted. (The refitted merge and
    split share the refit's score and ascent; at this size they are never accepted with the likelihood on,
    so their ratios are checked by the prior-recovery tests, ``test_flight_filter``, ``test_map_smoothing``.)"""
    prior, shape = GEWEKE_PRIOR, GEWEKE_SHAPE
    num_frames = 3
    config = ff.FlightFilterConfig(prior=prior, shape=shape, capacity=8, max_visible=8, lag=num_frames,
                                   refit_weight=0.5, refit_all_frames=True,
                                   refit_merge_sd=(0.8, 0.8, 0.5, 0.3))
    pose = ff.initial_pose(shape)
    row = jnp.asarray([pose.x, pose.y, pose.heading], jnp.float32)
    t = jnp.int32(num_frames - 1)
    chains, iterations, steps = 48, 30, 4
    weights = jnp.asarray(config.explore_log_weights)
    num_moves = weights.shape[0]

    def work_of(world, lag_frames):
        parts = ff._initial_particles(jax.random.PRNGKey(0), config, 1, 1)
        part = jax.tree.map(lambda a: a[0], parts)._replace(world=world,
                                                            lag_poses=jnp.broadcast_to(row, (num_frames + 1, 3)))
        stats, overflow = ff._render_lag(config, world, part.lag_poses, lag_frames, ff._lag_valid(config, t),
                                         num_frames)
        part = part._replace(lag_stats=stats)
        before, now = ff._split_lag(stats, part.frozen_stats)
        return ff._Work(part, part.flight, ff.log_marginal_change(prior, before, now), overflow, jnp.float32(0.0))

    @jax.jit
    def iteration(key, worlds):
        k_y, k_run = jax.random.split(key)
        frames = jax.vmap(lambda k, wd: _draw_frames(k, prior, wd, pose, shape, num_frames))(
            jax.random.split(k_y, chains), worlds)
        lag_frames = jax.vmap(jax.vmap(lambda f: ff.pad_frame(config, f)))(frames)
        proposals = jax.vmap(lambda lf: ff.birth_proposal(config, lf[-1], jnp.ones(shape, bool)))(lag_frames)
        work = jax.vmap(work_of)(worlds, lag_frames)

        def body(w, i):
            k_sel, k_move = jax.random.split(jax.random.fold_in(k_run, i))
            w, accepted = jax.vmap(lambda k, wk, lf, pr: ff._explore_step(k_sel, k, config, wk, t, jnp.float32(1.0), lf,
                                                                       pr, num_frames))(
                jax.random.split(k_move, chains), w, lag_frames, proposals)
            return w, (jax.random.categorical(k_sel, weights), jnp.sum(accepted))

        work, (moves, accepted) = jax.lax.scan(body, work, jnp.arange(steps))
        per_move = jnp.zeros((num_moves,)).at[moves].add(accepted)
        world = work.particle.world
        lo = jnp.asarray([tp.size_range[0] for tp in prior.types])[world.kind]
        hi = jnp.asarray([tp.size_range[1] for tp in prior.types])[world.kind]
        sizes = jnp.sum(jnp.where(world.active, (world.size - lo) / (hi - lo), 0.0), axis=1)
        return (world, jnp.sum(world.active, axis=1), jnp.sum(world.active & (world.kind == 0), axis=1), sizes,
                per_move)

    worlds = jax.vmap(lambda k: ff._prior_world(k, config))(jax.random.split(jax.random.PRNGKey(5), chains))
    worlds = worlds._replace(active=worlds.active & (jnp.cumsum(worlds.active, axis=1) <= config.max_visible))
    counts, circles, sizes, accepted = [], [], [], np.zeros(num_moves)
    with full_optimisations():  # a small program whose steps run several times slower without them
        for k in range(iterations):
            worlds, n, c, s, per_move = iteration(jax.random.PRNGKey(100 + k), worlds)
            sizes.append(np.asarray(s, np.float64))
            counts.append(np.asarray(n, np.float64))
            circles.append(np.asarray(c, np.float64))
            accepted += np.asarray(per_move)
    assert np.all(accepted > 10), accepted  # every move type, the refits included, was accepted
    from rjmcmc_checks import dilated_frame_means

    means = dilated_frame_means(prior, shape)
    for series, expected in ((counts, sum(means)), (circles, means[0]), (sizes, 0.5 * sum(means))):
        per_chain = np.stack(series).mean(axis=0)  # (chains,): independent
        mcse = per_chain.std(ddof=1) / math.sqrt(chains)
        assert abs(per_chain.mean() - expected) < 4 * mcse, (per_chain.mean(), expected, mcse)


@pytest.mark.slow
def test_one_object_refit_alone_keeps_the_world_prior_at_b0():
    """Likelihood tempered away (frame 0, ``b = 0``: the exploration's target is the world prior on
    ``D_0``), every step the one-object refit (its weight swamps the others'), from exact prior draws:
    the refit keeps the count, so the types and sizes must stay the prior's -- given each chain's count,
    the circles' count and the sum of normalised sizes ``(s - lo) / (hi - lo)`` over the chains and steps
    match the process's on ``D_0`` within 4 MCSE (independent chains). The
    frame holds strong objects whose modes the ascents find, so a refit without its Hastings terms (the
    reverse ascent's density, the type choice, the marks' prior ratio) pulls the types and sizes to the
    fitted ones (this test fails with them dropped)."""
    prior = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))),
                       capacity=16)
    shape = (40, 48)
    config = ff.FlightFilterConfig(prior=prior, shape=shape, capacity=16, max_visible=16, lag=1, refit_weight=1e6,
                                   refit_all_frames=True, refit_merge_sd=(1.0, 1.0, 0.7, 0.3))
    from model.flight import simulate_flight

    frame = jnp.asarray(simulate_flight(jax.random.PRNGKey(3), prior, shape, 1).frames[0])
    padded = ff.pad_frame(config, frame)
    lag_frames = padded[None]
    t = jnp.int32(0)
    chains, steps = 64, 80
    proposal = ff.birth_proposal(config, padded, jnp.ones(shape, bool))
    lo = jnp.asarray([tp.size_range[0] for tp in prior.types])
    hi = jnp.asarray([tp.size_range[1] for tp in prior.types])

    @jax.jit
    def run(key):
        worlds = jax.vmap(lambda k: ff._prior_world(k, config))(jax.random.split(jax.random.fold_in(key, 1), chains))
        worlds = worlds._replace(active=worlds.active & (jnp.cumsum(worlds.active, axis=1) <= config.max_visible))
        parts = ff._initial_particles(jax.random.PRNGKey(0), config, chains, 1)._replace(world=worlds)
        work = ff._start_frame(config, parts, t, lag_frames)

        def body(w, i):
            k_sel, k_run = jax.random.split(jax.random.fold_in(key, i))
            w, a = jax.vmap(lambda k, wk: ff._explore_step(k_sel, k, config, wk, t, jnp.float32(0.0), lag_frames,
                                                        proposal, 1))(jax.random.split(k_run, chains), w)
            wd = w.particle.world
            sizes = jnp.sum(jnp.where(wd.active, (wd.size - lo[wd.kind]) / (hi[wd.kind] - lo[wd.kind]), 0.0), axis=1)
            return w, (jnp.sum(wd.active & (wd.kind == 0), axis=1), sizes, jnp.sum(wd.active, axis=1), jnp.sum(a))

        return jax.lax.scan(body, work, jnp.arange(steps))[1]

    with full_optimisations():
        circles, sizes, counts, accepted = (np.asarray(a, np.float64) for a in run(jax.random.PRNGKey(7)))
    assert accepted.sum() > 0.02 * chains * steps, accepted.sum()  # the refit moves the worlds
    assert np.all(counts == counts[0]), "the refit changed a count"
    per_chain_count = counts[0]
    from rjmcmc_checks import dilated_frame_means

    means = dilated_frame_means(prior, shape)
    share = means[0] / sum(means)
    # given each chain's (fixed) count n, its objects are iid marks of the process on D_0, whose sizes are
    # tilted by |frame + disc(r)|: E[u] = sum_m lambda_m E[u |frame + disc(r)|] / sum_m means_m
    h, w = shape
    tilted = 0.0
    for spec in prior.types:
        lo_m, hi_m = spec.size_range
        d, c = hi_m - lo_m, math.sqrt(2.0) if spec.name == "square" else 1.0
        tilted += spec.rate * (h * w / 2 + 2 * (h + w) * c * (lo_m / 2 + d / 3)
                               + math.pi * c * c * (lo_m * lo_m / 2 + 2 * lo_m * d / 3 + d * d / 4))
    for series, expected in ((circles, share * per_chain_count), (sizes, tilted / sum(means) * per_chain_count)):
        per_chain = series.mean(axis=0) - expected  # (chains,): independent
        mcse = per_chain.std(ddof=1) / math.sqrt(chains)
        assert abs(per_chain.mean()) < 4 * mcse, (per_chain.mean(), mcse)
