"""Replica exchange (``kernels.replica_exchange``): the swap ratio, invariance of the product of tempered
targets, mixing on a bimodal toy target, and the scene kernel with tempered replicas (prior recovery with the
likelihood off, simulation-based calibration on a tiny image)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from kernels.move_mixture import mixture_step
from kernels.move_registry import build_move
from kernels.replica_exchange import (Ladder, init_ladder, ladder_betas, permute_replicas, swap_log_ratios,
                                      swap_round)
from kernels.scene_state import MoveContext, init_state
from model.scene import empty_scene
from model.simulate import sample_scene
from quick_compile import quick_compile
from rjmcmc_checks import P_MIN, assert_recovered, prior_recovery_pvalues, use_full_render_engine

# compiling the scene mixtures dominates the scene-kernel tests: most XLA optimisations off in this module
quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

# a bimodal toy target on the states 0..K-1: two peaks 12 nats above a valley, unequal weights
K = 16
LOG_LIK = jnp.asarray(np.where(np.arange(K) < K // 2, -np.abs(np.arange(K) - 3.0), -np.abs(np.arange(K) - 12.0) + 0.7)
                      * 4.0, jnp.float32)
LOG_PRIOR = jnp.asarray(np.log(np.linspace(1.0, 2.0, K) / np.linspace(1.0, 2.0, K).sum()), jnp.float32)


def _tempered(beta: float) -> np.ndarray:
    w = np.exp(np.asarray(LOG_PRIOR, np.float64) + beta * np.asarray(LOG_LIK, np.float64))
    return w / w.sum()


def _fixed_ladder(betas) -> Ladder:
    gaps = -np.diff(np.log(np.asarray(betas, np.float64)))
    zeros = jnp.zeros((len(betas) - 1,), jnp.int32)
    return Ladder(jnp.asarray(np.log(gaps), jnp.float32), jnp.int32(0), zeros, zeros)


def test_ladder_is_geometric_and_checked():
    betas = np.asarray(ladder_betas(init_ladder(4, 0.125)))
    np.testing.assert_allclose(betas, [1.0, 0.5, 0.25, 0.125], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ladder_betas(_fixed_ladder([1.0, 0.7, 0.2]))), [1.0, 0.7, 0.2], rtol=1e-5)
    for bad in ((1, 0.5), (3, 1.0), (3, 0.0)):
        with pytest.raises(ValueError):
            init_ladder(*bad)


def test_swap_ratio_is_the_product_target_ratio():
    """``(b_i - b_j)(l_j - l_i)`` equals log prod_k pi_k(x after) - log prod_k pi_k(x before), priors included."""
    rng = np.random.default_rng(0)
    betas = np.array([1.0, 0.6, 0.3, 0.1])
    lp, ll = rng.normal(size=4), rng.normal(scale=5.0, size=4)
    r = np.asarray(swap_log_ratios(jnp.asarray(betas, jnp.float32), jnp.asarray(ll, jnp.float32)))
    for i in range(3):
        perm = np.arange(4)
        perm[[i, i + 1]] = perm[[i + 1, i]]
        direct = np.sum(lp[perm] + betas * ll[perm]) - np.sum(lp + betas * ll)
        assert r[i] == pytest.approx(direct, rel=1e-5, abs=1e-5)
    assert np.asarray(swap_log_ratios(jnp.ones(2), jnp.asarray([0.0, jnp.nan])))[0] == -np.inf


def test_swap_rounds_leave_the_product_of_tempered_targets_invariant():
    """Exact product draws ``x_i ~ pi_i`` (independent), then an even and an odd round of swaps: every slot's
    mode weight (and its whole histogram) is still ``pi_i``'s, within 4 Monte Carlo standard errors; the
    swaps do happen (a kernel that never swaps would pass trivially)."""
    betas = [1.0, 0.5, 0.2, 0.05]
    ladder = _fixed_ladder(betas)
    n = 100_000
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    probs = [jnp.asarray(_tempered(b), jnp.float32) for b in betas]
    x = jnp.stack([jax.random.categorical(jax.random.fold_in(keys[0], i), jnp.log(p), shape=(n,))
                   for i, p in enumerate(probs)], axis=1)

    def two_rounds(key, xs):
        lad = ladder
        moved = 0
        for r in range(2):
            perm, lad = swap_round(jax.random.fold_in(key, r), lad, LOG_LIK[xs])
            xs = permute_replicas(xs, perm)
            moved += jnp.sum(perm != jnp.arange(len(betas)))
        return xs, moved

    after, moved = jax.jit(jax.vmap(two_rounds))(jax.random.split(keys[1], n), x)
    after = np.asarray(after)
    assert np.mean(np.asarray(moved)) > 0.3
    for i, b in enumerate(betas):
        p = _tempered(b)
        mode_a = p[: K // 2].sum()
        est = np.mean(after[:, i] < K // 2)
        assert abs(est - mode_a) < 4 * np.sqrt(mode_a * (1 - mode_a) / n), (i, est, mode_a)
        hist = np.bincount(after[:, i], minlength=K)
        keep = p * n >= 5
        assert stats.chisquare(hist[keep], p[keep] * n * hist[keep].sum() / (p[keep] * n).sum()).pvalue > P_MIN


def _toy_chains(num_replicas: int, betas, steps: int, chains: int, seed: int, swap_every: int = 2):
    """Final states of ``chains`` independent toy chains (all replicas started in the first mode): a +-1
    random walk Metropolis step per replica for its tempered target, a swap round every ``swap_every``."""
    ladder = _fixed_ladder(betas) if num_replicas > 1 else None
    b = jnp.asarray(betas[:num_replicas], jnp.float32)

    def log_target(x, beta):
        return jnp.where((x >= 0) & (x < K), LOG_PRIOR[jnp.clip(x, 0, K - 1)] + beta * LOG_LIK[jnp.clip(x, 0, K - 1)],
                         -jnp.inf)

    def chain(key):
        def it(carry, t):
            xs, lad = carry
            k_move, k_u, k_swap = jax.random.split(jax.random.fold_in(key, t), 3)
            prop = xs + jnp.where(jax.random.bernoulli(k_move, 0.5, xs.shape), 1, -1)
            log_r = log_target(prop, b) - log_target(xs, b)
            xs = jnp.where(jnp.log(jax.random.uniform(k_u, xs.shape)) < log_r, prop, xs)
            if lad is not None:
                def swapped(c):
                    perm, lad2 = swap_round(k_swap, c[1], LOG_LIK[c[0]])
                    return permute_replicas(c[0], perm), lad2
                xs, lad = jax.lax.cond((t + 1) % swap_every == 0, swapped, lambda c: c, (xs, lad))
            return (xs, lad), None

        (xs, _), _ = jax.lax.scan(it, (jnp.full((num_replicas,), 3, jnp.int32), ladder), jnp.arange(steps))
        return xs[0]

    return np.asarray(jax.jit(jax.vmap(chain))(jax.random.split(jax.random.PRNGKey(seed), chains)))


def test_tempering_mixes_a_bimodal_target_that_one_chain_does_not():
    """The cold replica's final states over independent chains: with a ladder down to b = 0.05 its mode
    weight is the target's within 4 MCSE; the same local moves without replicas stay in the starting mode."""
    betas = [1.0, 0.45, 0.2, 0.05]
    chains, steps = 4000, 600
    p = _tempered(1.0)
    mode_b = p[K // 2:].sum()
    tempered = _toy_chains(4, betas, steps, chains, seed=1)
    est = np.mean(tempered >= K // 2)
    assert abs(est - mode_b) < 4 * np.sqrt(mode_b * (1 - mode_b) / chains), (est, mode_b)
    single = _toy_chains(1, betas, steps, chains, seed=1)
    assert np.mean(single >= K // 2) < 0.05 < mode_b


def test_warm_up_adapts_the_ladder_towards_the_target_rate_then_freezes_it():
    """Adapting rounds move the gaps and count nothing; frozen rounds count the swaps and keep the ladder."""
    ladder = init_ladder(3, 0.01)
    ll = jnp.asarray([0.0, -30.0, -60.0])  # hot replicas far below the cold one: swaps nearly never accepted
    for r in range(20):
        _, ladder = swap_round(jax.random.PRNGKey(r), ladder, ll, adapt=True)
    assert np.all(np.asarray(ladder.attempted) == 0)
    betas = np.asarray(ladder_betas(ladder))
    assert betas[-1] > 0.01 and np.all(np.diff(betas) < 0)  # the rung moved up, the order kept
    for r in range(10):
        _, frozen = swap_round(jax.random.PRNGKey(100 + r), ladder, ll, adapt=False)
        np.testing.assert_array_equal(np.asarray(frozen.log_gaps), np.asarray(ladder.log_gaps))
        ladder = frozen
    np.testing.assert_array_equal(np.asarray(ladder.attempted), [5, 5])


# -- the scene kernel with tempered replicas ------------------------------------------------------------
def _tempered_scene_run(ctx: MoveContext, names, weights, betas, *, chains: int, burn: int, num_draws: int,
                        thin: int, swap_every: int, key, statistics):
    """``chains`` independent runs of the scene mixture with ``len(betas)`` replicas from the empty scene
    (replica ``j``'s Metropolis-Hastings moves at likelihood power ``b_j``, a swap round every
    ``swap_every`` steps); ``statistics`` of the cold replica's ``num_draws`` draws after ``burn`` steps."""
    with jax.ensure_compile_time_eval():
        moves = [build_move(name, ctx) for name in names]
    log_w = jnp.log(jnp.asarray(weights, jnp.float32))
    scales = jnp.ones((len(moves),), jnp.float32)
    num = len(betas)
    b = jnp.asarray(betas, jnp.float32)
    ladder0 = _fixed_ladder(betas)
    start = init_state(ctx, empty_scene(ctx.prior.capacity))
    reps0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (num,) + jnp.shape(a)), start)

    def chain(key):
        def it(carry, t):
            reps, lad = carry
            k = jax.random.fold_in(key, t)
            k_sel, k_mv, k_swap = jax.random.split(k, 3)
            reps, _ = jax.vmap(lambda kk, s, bb: mixture_step(k_sel, kk, s, moves, log_w, scales, bb))(
                jax.random.split(k_mv, num), reps, b)

            def swapped(c):
                perm, lad2 = swap_round(k_swap, c[1], c[0].log_likelihood)
                return permute_replicas(c[0], perm), lad2

            return jax.lax.cond((t + 1) % swap_every == 0, swapped, lambda c: c, (reps, lad)), None

        carry, _ = jax.lax.scan(it, (reps0, ladder0), jnp.arange(burn))

        def draw(c, d):
            c, _ = jax.lax.scan(it, c, burn + d * thin + jnp.arange(thin))
            return c, statistics(jax.tree_util.tree_map(lambda a: a[0], c[0]))

        _, stats_ = jax.lax.scan(draw, carry, jnp.arange(num_draws))
        return stats_

    return jax.jit(jax.vmap(chain))(jax.random.split(key, chains))


@pytest.mark.slow
def test_tempered_scene_kernel_recovers_the_prior():
    """Likelihood off: every replica targets the prior (l = 0, every swap accepted), and the cold replica's
    final scenes over independent chains are prior draws (count, types, centres, sizes, angles, depths)."""
    from within_model_checks import SHAPE, tiny_prior

    prior = tiny_prior()
    ctx = MoveContext(prior, None, SHAPE)
    names = ("birth_death", "location", "resize", "morph")
    scenes = _tempered_scene_run(ctx, names, (4.0, 1.0, 1.0, 1.0), [1.0, 0.5, 0.2], chains=250, burn=100,
                                 num_draws=1, thin=1, swap_every=3, key=jax.random.PRNGKey(5),
                                 statistics=lambda s: s.scene)
    scenes = jax.tree_util.tree_map(lambda a: a[:, 0], scenes)
    assert_recovered(prior_recovery_pvalues(prior, SHAPE, scenes))


@pytest.mark.slow
def test_tempered_scene_kernel_is_calibrated(monkeypatch):
    """Simulation-based calibration (``rjmcmc_checks.assert_sbc_ranks_uniform``'s design, with three
    replicas per run): ``theta* ~ p(theta)``, ``y ~ p(y | theta*)``, the cold replica's draws of the count,
    the object's ``x`` and ``size`` must rank ``theta*`` uniformly. A swap ratio with the wrong sign or
    without the temperature difference biases the cold replica towards the hot ones' (the prior's) values."""
    from test_geweke import simulate_image
    from test_sbc_transdimensional import SHAPE, _prior, _statistics

    use_full_render_engine(monkeypatch)
    prior = _prior()
    names = ("birth_death", "morph", "location", "resize")
    reps, num_draws, thin, burn = 100, 9, 30, 150

    def replication(key):
        k_scene, k_image, k_run = jax.random.split(key, 3)
        truth = sample_scene(k_scene, prior, SHAPE)
        ctx = MoveContext(prior, simulate_image(k_image, prior, truth), SHAPE)
        draws = _tempered_scene_run(ctx, names, (3.0, 1.0, 2.0, 2.0), [1.0, 0.4, 0.1], chains=1, burn=burn,
                                    num_draws=num_draws, thin=thin, swap_every=4, key=k_run,
                                    statistics=lambda st: _statistics(st.scene))
        return _statistics(truth), draws[0]

    truth, draws = (np.asarray(a) for a in jax.jit(jax.vmap(replication))(jax.random.split(jax.random.PRNGKey(7),
                                                                                            reps)))
    rng = np.random.default_rng(0)
    for s, name in enumerate(("count", "x", "size")):
        below = (draws[:, :, s] < truth[:, None, s]).sum(axis=1)
        ties = (draws[:, :, s] == truth[:, None, s]).sum(axis=1)
        ranks = below + rng.integers(0, ties + 1)
        hist = np.bincount(ranks, minlength=num_draws + 1)
        p = stats.chisquare(hist).pvalue
        assert p > P_MIN, f"{name}: rank histogram not uniform (p = {p:.2g}): {hist.tolist()}"
