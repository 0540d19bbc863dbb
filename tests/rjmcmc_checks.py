"""Shared machinery of the transdimensional moves' statistical tests (prior recovery, Geweke).

``run_chains`` runs a move mixture on many independent chains (``vmap``) for ``num_steps`` steps
(``lax.scan``), one compile, the move index drawn from a key shared by all chains (DESIGN.md). With an
empty start and enough steps the FINAL states of independent chains are iid draws from the target,
so the recovery checks use only final states: no autocorrelation, exact iid tests.

Under the prior, given ``K`` the objects are iid with density ``f``; pooling the objects of independent
final scenes gives iid draws from ``f`` (type ``lambda_m / Lambda``, uniform centre, uniform sizes).
"""

from __future__ import annotations

import importlib
import math
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

import kernels.scene_state
from kernels.move_mixture import mixture_step
from kernels.move_registry import MOVES, build_move
from kernels.scene_state import MoveContext, SceneState, init_state
from model.prior import ScenePrior, log_prior, type_table
from model.render import ComponentStatistics, component_log_likelihood, component_statistics, owner_map
from model.scene import empty_scene
from model.simulate import sample_scene

P_MIN = 1e-3  # the p-value below which a recovery check fails (fixed seeds: deterministic)


def run_chains(ctx: MoveContext, builders: Sequence[tuple[Callable, float]], num_chains: int, num_steps: int,
               seed: int, init: SceneState | None = None) -> SceneState:
    """Final states of ``num_chains`` chains, ``num_steps`` mixture steps each, from ``init`` (a batch of
    states) or else from the empty scene."""
    moves = [build(ctx) for build, _ in builders]
    log_w = jnp.log(jnp.asarray([w for _, w in builders], jnp.float32))
    scales = jnp.ones((len(moves),), jnp.float32)
    if init is None:
        state0 = init_state(ctx, empty_scene(ctx.prior.capacity))
        states = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (num_chains,) + jnp.shape(a)), state0)
    else:
        states = init

    def step(states, key):
        k_sel, k_mv = jax.random.split(key)
        keys = jax.random.split(k_mv, num_chains)
        new, _ = jax.vmap(lambda k, s: mixture_step(k_sel, k, s, moves, log_w, scales))(keys, states)
        return new, None

    run = jax.jit(lambda s, k: jax.lax.scan(step, s, jax.random.split(k, num_steps))[0])
    return run(states, jax.random.PRNGKey(seed))


def prior_states(ctx: MoveContext, num_chains: int, seed: int) -> SceneState:
    """``num_chains`` exact, independent prior draws (``model.simulate.sample_scene``, active slots first) as
    states: the start of a test that moves alone leave the prior invariant. (Birth/death chains from the
    empty scene gave approximately the same start at the cost of one more compiled program and its run.)"""
    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    return jax.jit(jax.vmap(lambda k: init_state(ctx, sample_scene(k, ctx.prior, ctx.shape))))(keys)


def count_chi_square_pvalue(counts: np.ndarray, log_probs: np.ndarray) -> float:
    """Chi-square p-value of observed counts ``K`` against ``P(K = k) = exp(log_probs[k])``.

    Bins with expected frequency < 5 are merged into their neighbours (from the tails inwards), so the
    capacity bin stays in the test whenever it is expected at least 5 times.
    """
    n = len(counts)
    expected = n * np.exp(log_probs)
    observed = np.bincount(counts, minlength=len(log_probs)).astype(float)
    assert observed.shape == expected.shape, "a count above the capacity"
    obs_bins, exp_bins, o, e = [], [], 0.0, 0.0
    for ob, ex in zip(observed, expected):
        o, e = o + ob, e + ex
        if e >= 5:
            obs_bins.append(o)
            exp_bins.append(e)
            o = e = 0.0
    if e > 0:
        obs_bins[-1] += o
        exp_bins[-1] += e
    return float(stats.chisquare(obs_bins, exp_bins).pvalue)


def pooled_objects(scenes) -> dict[str, np.ndarray]:
    """The active objects of a batch of scenes, pooled: one array per field."""
    active = np.asarray(scenes.active).reshape(-1)
    return {name: np.asarray(getattr(scenes, name)).reshape(-1)[active]
            for name in ("kind", "x", "y", "size", "size2", "angle", "depth")}


def prior_recovery_pvalues(prior: ScenePrior, shape: tuple[int, int], scenes) -> dict[str, float]:
    """p-values of every recovery check on iid final scenes: count, types, location, sizes, angle, depth."""
    h, w = shape
    counts = np.asarray(scenes.active).sum(axis=-1)
    p = {"count": count_chi_square_pvalue(counts, prior.log_count_probabilities(shape))}
    obj = pooled_objects(scenes)
    if prior.num_types > 1:
        observed = np.bincount(obj["kind"], minlength=prior.num_types)
        p["type"] = float(stats.chisquare(observed, len(obj["kind"]) * prior.type_probabilities).pvalue)
    p["x"] = float(stats.kstest(obj["x"] / w, "uniform").pvalue)
    p["y"] = float(stats.kstest(obj["y"] / h, "uniform").pvalue)
    p["depth"] = float(stats.kstest(obj["depth"], "uniform").pvalue)
    tab = type_table(prior)
    for m, t in enumerate(prior.types):
        sel = obj["kind"] == m
        if sel.sum() < 20:
            continue
        lo, hi = tab["size_lo"][m], tab["size_hi"][m]
        p[f"size[{t.name}]"] = float(stats.kstest((obj["size"][sel] - lo) / (hi - lo), "uniform").pvalue)
        if tab["has_size2"][m]:
            lo2, hi2 = tab["size2_lo"][m], tab["size2_hi"][m]
            p[f"size2[{t.name}]"] = float(stats.kstest((obj["size2"][sel] - lo2) / (hi2 - lo2), "uniform").pvalue)
        else:
            assert np.allclose(obj["size2"][sel], obj["size"][sel]), f"{t.name}: size2 != size"
        period = tab["angle_period"][m]
        if period > 0:
            p[f"angle[{t.name}]"] = float(stats.kstest(obj["angle"][sel] / period, "uniform").pvalue)
        else:
            assert np.all(obj["angle"][sel] == 0), f"{t.name}: a rotation-invariant type got an angle"
    return p


def assert_recovered(pvalues: dict[str, float]) -> None:
    """Every recovery p-value above ``P_MIN``."""
    bad = {k: v for k, v in pvalues.items() if not (v > P_MIN)}
    assert not bad, f"prior not recovered: {bad} (all: {pvalues})"


def count_moments(prior: ScenePrior, shape: tuple[int, int]) -> tuple[float, float]:
    """Mean and variance of the truncated Poisson count."""
    pk = np.exp(prior.log_count_probabilities(shape))
    k = np.arange(len(pk))
    mean = float((k * pk).sum())
    return mean, float(((k - mean) ** 2 * pk).sum())


def dilated_frame_means(prior: ScenePrior, shape: tuple[int, int]) -> list[float]:
    """Per type, the Poisson mean count of objects whose bounding disc meets an ``H x W`` frame (the
    flight filter's ``D_0``): ``lambda_m E[|frame + disc(r)|] = lambda_m (H W + 2 (H + W) E[r] + pi E[r^2])``
    with the circumradius ``r`` of a uniform size."""
    h, w = shape
    means = []
    for spec in prior.types:
        lo, hi = spec.size_range
        scale = math.sqrt(2.0) if spec.name == "square" else 1.0
        e_r, e_r2 = scale * (lo + hi) / 2, scale ** 2 * (lo * lo + lo * hi + hi * hi) / 3
        means.append(spec.rate * (h * w + 2 * (h + w) * e_r + math.pi * e_r2))
    return means


def _same_objects(a, b) -> bool:
    """Whether two scenes hold the same objects in the same slots (inactive slots' leftover marks ignored)."""
    active = np.asarray(a.active)
    if not np.array_equal(active, np.asarray(b.active)):
        return False
    return all(np.array_equal(np.asarray(getattr(a, f))[active], np.asarray(getattr(b, f))[active])
               for f in ("kind", "x", "y", "size", "size2", "angle", "depth"))


def assert_reversible(ctx: MoveContext, move, scene, seed: int, change: int = 1, num_proposals: int = 256,
                      max_states: int = 12, atol: float = 2e-4) -> int:
    """Exact reversibility of a move's proposal ratio. For each valid forward proposal ``S -> S'`` inside the
    target's support (finite log prior) that changes the count by ``change`` (``1``: a birth, a split; ``0``: a
    replacement), the ratio must be finite, and the proposals from ``S'`` that return EXACTLY to ``S`` (a death or
    merge is a discrete choice; a redraw from a continuous proposal returns only when the proposal is discrete,
    ``atom_proposals``) along the same path (the same changed slots: the anchor and the object added or replaced)
    must carry ``log r(S' -> S) = -log r(S -> S')``, which detailed balance needs (the target's ratio is
    antisymmetric by itself; only the same path, as when a split's redraw returns its own object a split anchored at
    another object may reach the same ``S'`` with its own count and box). A ratio error of any size that is not the
    same in both directions, e.g. a count off by one in either direction's choice, breaks it, where the prior tests
    only see errors of ~1 nat; an error made the same way in both directions (both counts off, a density evaluated
    at the wrong anchors by both) keeps the antisymmetry and is left to them. Returns the number of reverse
    proposals checked."""
    propose = jax.jit(jax.vmap(move.propose, in_axes=(0, None, None)))
    count = int(np.asarray(scene.active).sum())
    forward = propose(jax.random.split(jax.random.PRNGKey(seed), num_proposals), init_state(ctx, scene),
                      jnp.float32(1.0))
    in_support = np.isfinite(np.asarray(jax.vmap(lambda s: log_prior(ctx.prior, s, ctx.shape))(forward.new_scene)))
    chosen = (np.asarray(forward.valid) & in_support
              & (np.asarray(forward.new_scene.active).sum(axis=1) == count + change))
    reverse_keys = jax.random.split(jax.random.PRNGKey(seed + 1), num_proposals)
    checked = 0
    for f in np.flatnonzero(chosen)[:max_states]:
        log_r = float(forward.log_proposal_ratio[f])
        assert math.isfinite(log_r), f"forward proposal {f} inside the support with log ratio {log_r}"
        moved = jax.tree.map(lambda a: a[f], forward.new_scene)
        same_slots = lambda slots: np.all(np.asarray(slots) == np.asarray(forward.slots[f]), axis=1)  # noqa: E731
        back = propose(reverse_keys, init_state(ctx, moved), jnp.float32(1.0))
        returns = [r for r in np.flatnonzero(np.asarray(back.valid) & same_slots(back.slots))
                   if _same_objects(jax.tree.map(lambda a: a[r], back.new_scene), scene)]
        np.testing.assert_allclose(np.asarray(back.log_proposal_ratio)[returns], -log_r, rtol=0, atol=atol)
        checked += len(returns)
    return checked


def assert_consistent_state(ctx: MoveContext, states: SceneState) -> None:
    """The carried log prior equals a fresh evaluation (the moves keep ``SceneState`` consistent)."""
    fresh = jax.vmap(lambda s: log_prior(ctx.prior, s, ctx.shape))(states.scene)
    np.testing.assert_allclose(np.asarray(states.log_prior), np.asarray(fresh), rtol=1e-4, atol=1e-3)
    assert math.isfinite(float(np.max(np.asarray(states.log_prior))))


class FullRenderCache(NamedTuple):
    """Likelihood cache of the full-render reference engine (the whole owner map, re-rendered per move)."""

    owner: jax.Array
    stats: ComponentStatistics
    component_log_lik: jax.Array
    log_likelihood: jax.Array


def full_render_init_cache(prior: ScenePrior, scene, image) -> FullRenderCache:
    """``model.window.init_cache`` by a full render."""
    owner = owner_map(prior, scene, image.shape[:2])
    stats = component_statistics(owner, image, scene.active.shape[0] + 1, prior.centre)
    comp = component_log_likelihood(prior, stats)
    return FullRenderCache(owner, stats, comp, jnp.sum(comp))


def full_render_evaluate_change(prior, image, scene, new_scene, cache, slots):
    """``model.window.evaluate_change`` by a full render of ``new_scene``: ``(delta, new cache)``."""
    new = full_render_init_cache(prior, new_scene, image)
    return new.log_likelihood - cache.log_likelihood, new


def full_render_commit(cache, update, accept):
    """``model.window.commit`` for the full-render cache."""
    return jax.tree_util.tree_map(lambda new, old: jnp.where(accept, new, old), update, cache)


def use_full_render_engine(monkeypatch) -> None:
    """Swap the window engine for the full-render reference in every move module (and the shared MH step).

    The window engine is exact (its own tests compare it with full renders) but compiles a large
    program per move; a statistical test of the move ratios on a 16x16 image needs only the density,
    and the full render of 256 pixels compiles in a fraction of the time.
    """
    modules = [kernels.scene_state] + [importlib.import_module(f"kernels.moves.{spec.module}")
                                       for spec in MOVES.values()]
    for module in modules:
        for name, fn in (("init_cache", full_render_init_cache), ("evaluate_change", full_render_evaluate_change),
                         ("commit", full_render_commit)):
            if name in vars(module):
                monkeypatch.setattr(module, name, fn)


def assert_sbc_ranks_uniform(key, prior: ScenePrior, shape, proposal, names: Sequence[str], weights: Sequence[float],
                             options: dict, simulate_image: Callable, statistics: Callable, stat_names: Sequence[str],
                             *, reps: int, num_draws: int, thin: int, burn: int) -> None:
    """Simulation-based calibration (Talts et al. 2018) of the mixture ``names`` / ``weights``.

    Each of ``reps`` replications draws ``theta* ~ p(theta)``, ``y = simulate_image(key, prior, theta*)``,
    runs the mixture from the empty scene on ``y`` for ``burn`` steps and keeps ``num_draws`` draws
    ``thin`` steps apart; ``statistics(scene)`` gives the ranked quantities. If the sampler targets
    ``p(theta | y)``, the rank of ``g(theta*)`` among the draws is uniform on ``0..num_draws``; ties are
    broken uniformly at random, which keeps it uniform. Fails when a rank histogram's chi-square p-value
    is below ``P_MIN``. One move schedule serves every replication (DESIGN.md)."""
    log_w = jnp.log(jnp.asarray(weights, jnp.float32))
    scales = jnp.ones((len(names),), jnp.float32)

    def replication(key, sel_keys):
        k_scene, k_image, k_run = jax.random.split(key, 3)
        truth = sample_scene(k_scene, prior, shape)
        ctx = MoveContext(prior, simulate_image(k_image, prior, truth), shape, proposal)
        with jax.ensure_compile_time_eval():
            moves = [build_move(name, ctx, **options.get(name, {})) for name in names]

        def step(st, ks):
            return mixture_step(ks[0], ks[1], st, moves, log_w, scales)[0], None

        keys = jax.random.split(k_run, burn + num_draws * thin)
        state, _ = jax.lax.scan(step, init_state(ctx, empty_scene(prior.capacity)), (sel_keys[:burn], keys[:burn]))

        def draw(st, ks):
            st, _ = jax.lax.scan(step, st, ks)
            return st, statistics(st.scene)

        blocks = (sel_keys[burn:].reshape(num_draws, thin, -1), keys[burn:].reshape(num_draws, thin, -1))
        _, draws = jax.lax.scan(draw, state, blocks)
        return statistics(truth), draws

    @jax.jit
    def run(key):
        k_sel, k_reps = jax.random.split(key)
        sel_keys = jax.random.split(k_sel, burn + num_draws * thin)
        return jax.vmap(replication, in_axes=(0, None))(jax.random.split(k_reps, reps), sel_keys)

    truth, draws = (np.asarray(a) for a in run(key))
    rng = np.random.default_rng(0)
    for s, name in enumerate(stat_names):
        below = (draws[:, :, s] < truth[:, None, s]).sum(axis=1)
        ties = (draws[:, :, s] == truth[:, None, s]).sum(axis=1)
        ranks = below + rng.integers(0, ties + 1)  # uniform position among the ties
        hist = np.bincount(ranks, minlength=num_draws + 1)
        p = stats.chisquare(hist).pvalue
        assert p > P_MIN, f"{name}: rank histogram not uniform (p = {p:.2g}): {hist.tolist()}"
