"""Existence probabilities of detections as Bayes factors estimated from the reversible-jump output.

Why
---
``kernels.detection_summary`` reports a detection's existence probability as the share of draws holding
one of its members. That frequency counts chains: a chain that never leaves a local mode with (or
without) the object puts all its draws on one side, so with ``M`` chains the frequency is quantised near
multiples of ``1/M`` whatever the posterior mass is. Here the same posterior quantity is estimated from
*local odds*: a draw without the object tells how much the posterior would gain by adding it, a draw
with it how much it would lose by deleting it (Bartolucci, Scaccia & Mira 2006, "Efficient Bayes factor
estimation from the reversible jump output"; Meng & Wong 1996, bridge sampling). Every draw, of any
chain, contributes the odds, and the estimate no longer depends on how many draws sit on each side.

The two models
--------------
A detection ``d`` has a centre ``c = (c_x, c_y, c_s)`` (its cluster's mean position and size) and the
region ``R = {o : [(x_o - c_x)^2 + (y_o - c_y)^2 + (s_o - c_s)^2] / c_s^2 <= gate^2}``, the summary's
matching gate. ``A_1`` is the set of scenes with exactly one object in ``R`` ("present"), ``A_0`` the
scenes with none ("absent"); ``Z_1, Z_0`` their posterior masses, and the existence probability is
``Z_1 / (Z_0 + Z_1)`` (scenes with two objects in ``R`` are copies, which the summary counts once; they
are neither side of the bridge). The draws the summary assigns a member of ``d`` are the present draws,
the others the absent ones; a present draw whose member has another object of its scene in ``R`` beside
it (a stacked copy, which the summary merges), or an absent draw with an object in ``R`` (matched to
another cluster), lies in neither ``A_1`` nor ``A_0`` and is left out of the bridge. The copies come
back as a ratio inside the present side: ``Z(>= 1 in R) = Z_1 * n_present / n_single``, the present
draws' count over those with the member alone (a consistent estimate of ``Z(>= 1) / Z(= 1)``, from draws
that all hold the object, so chains stuck without it do not bias it). Where every present draw holds
copies the bridge has no present side and the frequency is kept.

The bridge between them
-----------------------
The posterior density of the ordered tuple ``x = (nu_1..nu_K)`` is
``pi(x) = T(K) prod_j f(nu_j) L(x) / Z`` (``kernels.moves.birth_death``: ``T`` the truncated Poisson
count, ``f`` the object density, ``L`` the likelihood). A present tuple ``x'`` with ``K + 1`` objects is
uniquely ``(i, x, o)``: its member ``o`` at position ``i`` and the ``K``-tuple ``x`` of the others, with
Jacobian 1. Summing over the ``K + 1`` positions, which the symmetric density does not distinguish,

    Z_1 = sum_K int int (K + 1) pi(x u o) 1[x in A_0, o in R] dx do.

Let ``g`` be a density over one object's marks (the fit below). On the pairs ``(x, o)`` put the two
unnormalised densities

    q_1(x, o) = (K + 1) pi(x u o) 1[x in A_0] 1_R(o)     (mass Z_1; a present draw gives (x' - o_d, o_d)),
    q_0(x, o) = pi(x) 1[x in A_0] g(o)                    (mass Z_0; an absent draw x with o ~ g),

and their log ratio, the only quantity the estimator needs,

    lambda(x, o) = log q_1 - log q_0 = [log L(x u o) - log L(x)] + [log p(x u o) - log p(x)] + log(K + 1)
                   - log g(o) + log 1_R(o),

with ``log p(x u o) - log p(x) = log T(K+1) - log T(K) + log f(o)`` (``model.prior.log_prior`` of both
scenes: the new object's type, location, sizes, angle and a depth ``U(0, 1)``, as a birth draws it;
``T(C + 1) = 0``, so a full scene gives ``-inf``). Where ``o`` joins the scene does not matter: the first
free slot, as births put it; its depth decides what it hides and what hides it, and the likelihood
change is computed on ``o``'s bounding box with the window engine (``model.window.fixed_window_change``,
the owners of the box recomputed among all objects), on a full render of ``x`` (``init_cache``).

The estimator
-------------
With ``n_0`` absent values ``lambda_i`` and ``n_1`` present values ``lambda_j``, Meng & Wong's
optimal bridge ``alpha = 1 / (s_1 q_1 + s_0 r q_0)`` (``s_k = n_k / (n_0 + n_1)``) gives the fixed point

    r = [ (1/n_0) sum_i e^{lambda_i} / (s_1 e^{lambda_i} + s_0 r) ]
        / [ (1/n_1) sum_j 1 / (s_1 e^{lambda_j} + s_0 r) ],          r -> Z_1 / Z_0,

iterated in log space from the geometric-bridge start. With ``n_1 = 0`` it is the importance-sampling
estimate ``r = mean_i e^{lambda_i}`` (a stuck chain without the object still reports the odds of adding
it), with ``n_0 = 0`` the reciprocal one ``1 / mean_j e^{-lambda_j}``. The existence probability is
``r / (1 + r)``.

Consistency: absent draws are draws of ``pi`` restricted to ``A_0``, so ``(x, o)`` with ``o ~ g`` are
draws of ``q_0 / Z_0``; a present draw split into ``(x' - o_d, o_d)`` is a draw of ``q_1 / Z_1``. Each
sum converges (ergodic averages) whatever the numbers of draws on each side, so the estimate does not
depend on the share of draws with the object, the frequency, which stuck chains get wrong. It needs the
two sides to overlap: ``g`` covers the members (widened fit), and the likelihood ratio of adding the
object to an absent scene is not negligible. It is when the absent scenes explain the same pixels by
another object (an alternative explanation, another cluster); then both averages are small and
dominated by rare draws, and ``ExistenceOdds.overlap`` (the bridge's effective share, below) says so.

Measured: not the detector's probability
----------------------------------------
``python -m experiments.bench_detection --existence-odds`` (40 scenes, seed 0) scores this estimate and the
share of draws from the same run. Default prior: F1 0.962 (0.979 with the frequency), largest calibration
gap 0.671 (0.462), ECE 0.048 (0.036), middle bins 0.1-0.9 pooled 16 detections at mean p 0.439 with 0.188
real (38 at 0.243 / 0.105). Under the scenes' own prior: F1 0.945 (0.969), gap 0.878 (0.507), ECE 0.075
(0.049), middle 10 at 0.450 / 0.300 (35 at 0.333 / 0.229). On 120 scenes (``--scenes 120``): default
prior F1 0.953 (0.965), gap 0.671 (0.876, a one-detection bin), ECE 0.056 (0.036), middle 32 at 0.349 /
0.125 (98 at 0.247 / 0.122); scenes' prior F1 0.950 (0.965), gap 0.677 (0.518), ECE 0.063 (0.034),
middle 25 at 0.497 / 0.280 (109 at 0.336 / 0.220). The estimate is decisive -- the local odds of
one object are ``e^{+-5}`` or more -- and moves the frequency's middle detections to ~0 or ~1, but its
choice is often wrong: of the detections with frequency < 0.5 it puts at >= 0.5, 25% are real (default
prior, 12) and 42% (simulation prior, 19). Why: the bridge needs draws of ``pi`` restricted to each side,
and a chain stuck in a local mode gives draws of a local mode of one side, where the *other* objects
differ (the region explained by one object in three chains, by two in the fourth). Adding ``o`` to the
three chains' scenes gains little (its pixels are explained), deleting it from the fourth's loses a lot
(its context was built around it), so both sides are right about their own context and the bridge
(overlap 0.05-0.3 for most of them) reports the context of whichever side it weighs more. The frequency
fails the same way, but its errors are bounded by ``1/M`` steps; these are not. Gating on the overlap
(the frequency below a threshold) did not beat the frequency at any threshold 0.1-0.7 under the
simulation prior. Where the two sides do overlap (>= 0.5) the estimate is the better one: of the
frequency's middle detections, default prior 13 at mean frequency 0.195 get mean p 0.089 with 0.077 real
(10 put below 0.1, one of them real); simulation prior 8 at 0.175 get 0.229, 0.250 real -- too few to
ship a rule on. Below 0.5: 25 at 0.268 -> 0.461, 0.120 real; 27 at 0.380 -> 0.585, 0.222 real. And the
exact cases of ``tests/test_existence_odds.py`` hold (stuck chains, frequency 0.25, exact 0.64).

The proposal ``g``
------------------
Fitted to the detection's members: type probabilities ``(n_m + 1/2) / (n + M/2)``; per type, Gaussians
in ``x, y`` (pooled over types), ``size``, ``size2`` (two-size types) and the angle (a normal wrapped
onto the type's period, its mean the circular mean), each sd the members' sd times ``WIDEN`` and at
least a floor (``MIN_SD`` in pixels, ``MIN_ANGLE_SD`` radians); a type without members takes the
pooled sizes, or the middle of its range; depth ``U(0, 1)``, as ``f``.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.stats import norm
from scipy.special import expit, logsumexp

from kernels.detection_summary import DEFAULT_GATE, PosteriorSummary
from model.prior import ScenePrior, log_prior, type_table
from model.render import coverage, owner_from_coverage
from model.scene import SLOT_FIELDS, Scene
from model.types import Array, Image, PRNGKey
from model.window import LikelihoodCache, bounding_boxes, fixed_window_change, init_cache

POOL_DRAWS = 64
"""Draws (evenly spaced over the chains) on which every detection is evaluated."""
MIN_SIDE_DRAWS = 32
"""Each side of a detection gets at least this many draws (more of its own, when the pool has fewer)."""
BATCH = 128
"""Evaluations per compiled call (one compilation serves every image of a shape)."""
RENDER_BATCH = 32
"""Draws rendered per compiled call."""
WIDEN = 1.5
"""Factor on the members' sds in ``g`` (covers the members' tails)."""
MIN_SD = 0.5
"""Floor of ``g``'s sds of position and sizes, in pixels."""
MIN_ANGLE_SD = 0.05
"""Floor of ``g``'s angle sd, in radians."""
MAX_BRIDGE_ITERATIONS = 100


class ObjectProposals(NamedTuple):
    """Per detection ``d`` (leading axis ``D``) and type ``m``, the parameters of ``g_d``.

    log_type : (D, M) log type probabilities.
    x, y, x_sd, y_sd : (D,) Gaussian location.
    size, size_sd, size2, size2_sd : (D, M) Gaussian sizes (``size2`` ignored for one-size types).
    angle, angle_sd : (D, M) wrapped normal angle (ignored for rotation-invariant types).
    """

    log_type: np.ndarray
    x: np.ndarray
    y: np.ndarray
    x_sd: np.ndarray
    y_sd: np.ndarray
    size: np.ndarray
    size_sd: np.ndarray
    size2: np.ndarray
    size2_sd: np.ndarray
    angle: np.ndarray
    angle_sd: np.ndarray


class ExistenceOdds(NamedTuple):
    """Bridge estimates per detection.

    log_odds : (D,) ``log Z_1 / Z_0``.
    probability : (D,) ``Z_1 / (Z_0 + Z_1)``.
    frequency : (D,) share of draws with a member (the summary's probability).
    num_absent, num_present : (D,) draws evaluated on each side.
    overlap : (D,) the bridge's overlap, the mean over the draws of both sides of
        ``4 s_0 s_1 x / (s_1 x + s_0)^2``, ``x = e^lambda / r``: in [0, 1] (1 at ``x = s_0 / s_1``), near 0
        when every draw's ``lambda`` lies far from ``log r`` on either side (no draw of one side is
        plausible under the other); 0 with one side empty.
    """

    log_odds: np.ndarray
    probability: np.ndarray
    frequency: np.ndarray
    num_absent: np.ndarray
    num_present: np.ndarray
    overlap: np.ndarray


def fit_proposals(prior: ScenePrior, objects: Mapping[str, np.ndarray], member_slots: np.ndarray) -> ObjectProposals:
    """``g_d`` for every detection from its members (module docstring).

    ``objects``: flattened compacted slot arrays ``(S, C)`` (``kind, x, y, size, size2, angle``);
    ``member_slots``: ``(D, S)`` member slot per draw, -1 for none.
    """
    tab = type_table(prior)
    num_types = prior.num_types
    periods = tab["angle_period"].astype(np.float64)
    lo, hi = tab["size_lo"].astype(np.float64), tab["size_hi"].astype(np.float64)
    lo2, hi2 = tab["size2_lo"].astype(np.float64), tab["size2_hi"].astype(np.float64)
    num = member_slots.shape[0]
    out = {name: np.zeros((num, num_types)) for name in ("log_type", "size", "size_sd", "size2", "size2_sd",
                                                          "angle", "angle_sd")}
    loc = {name: np.zeros(num) for name in ("x", "y", "x_sd", "y_sd")}
    for d in range(num):  # detections, not draws: a few dozen per image
        draws = np.nonzero(member_slots[d] >= 0)[0]
        slots = member_slots[d, draws]
        member = {name: np.asarray(objects[name])[draws, slots].astype(np.float64)
                  for name in ("kind", "x", "y", "size", "size2", "angle")}
        kind = member["kind"].astype(np.int64)
        counts = np.bincount(kind, minlength=num_types).astype(np.float64)
        out["log_type"][d] = np.log((counts + 0.5) / (counts.sum() + 0.5 * num_types))
        for name in ("x", "y"):
            loc[name][d] = member[name].mean()
            loc[name + "_sd"][d] = max(WIDEN * member[name].std(), MIN_SD)
        for m in range(num_types):
            mine = kind == m
            pool = mine if mine.any() else np.ones_like(mine)
            for name, a, b in (("size", lo[m], hi[m]), ("size2", lo2[m], hi2[m])):
                values = np.clip(member[name][pool], a, b)
                out[name][d, m] = values.mean() if mine.any() else 0.5 * (a + b)
                out[name + "_sd"][d, m] = (max(WIDEN * values.std(), MIN_SD) if mine.any()
                                           else max((b - a) / 4.0, MIN_SD))
            if periods[m] > 0 and mine.any():
                phase = np.exp(2j * math.pi * member["angle"][mine] / periods[m]).mean()
                resultant = min(abs(phase), 1.0)
                out["angle"][d, m] = (periods[m] / (2 * math.pi) * np.angle(phase)) % periods[m]
                sd = (periods[m] / (2 * math.pi) * math.sqrt(-2.0 * math.log(resultant)) if resultant > 1e-12
                      else math.inf)
                out["angle_sd"][d, m] = min(max(WIDEN * sd, MIN_ANGLE_SD), periods[m] / 3.0)
            else:
                out["angle_sd"][d, m] = periods[m] / 3.0 if periods[m] > 0 else 1.0
    return ObjectProposals(**{k: v.astype(np.float32) for k, v in {**out, **loc}.items()})


def _wrapped_log_normal(theta: Array, mean: Array, sd: Array, period: Array) -> Array:
    """Log density on ``[0, period)`` of ``N(mean, sd)`` wrapped modulo ``period`` (5 wraps; sd <= period/3)."""
    p = jnp.where(period > 0, period, 1.0)
    shifts = jnp.arange(-2, 3, dtype=jnp.float32) * p
    return jax.scipy.special.logsumexp(norm.logpdf(theta + shifts, mean, sd))


def _log_proposal(prior: ScenePrior, g: ObjectProposals, kind: Array, x: Array, y: Array, size: Array,
                  size2: Array, angle: Array) -> Array:
    """``log g(o)`` for one detection's parameters ``g`` (leaves of shape ``(M,)`` / scalars)."""
    tab = type_table(prior)
    period = jnp.asarray(tab["angle_period"])[kind]
    lp = g.log_type[kind] + norm.logpdf(x, g.x, g.x_sd) + norm.logpdf(y, g.y, g.y_sd)
    lp = lp + norm.logpdf(size, g.size[kind], g.size_sd[kind])
    lp = lp + jnp.where(jnp.asarray(tab["has_size2"])[kind], norm.logpdf(size2, g.size2[kind], g.size2_sd[kind]), 0.0)
    return lp + jnp.where(period > 0, _wrapped_log_normal(angle, g.angle[kind], g.angle_sd[kind], period), 0.0)


def _draw_proposal(key: PRNGKey, prior: ScenePrior, g: ObjectProposals) -> dict[str, Array]:
    """One object ``o ~ g`` (marks of one detection's proposal)."""
    tab = type_table(prior)
    k_type, k_x, k_y, k_s, k_s2, k_a, k_d = jax.random.split(key, 7)
    kind = jax.random.categorical(k_type, g.log_type).astype(jnp.int32)
    size = g.size[kind] + g.size_sd[kind] * jax.random.normal(k_s)
    second = g.size2[kind] + g.size2_sd[kind] * jax.random.normal(k_s2)
    period = jnp.asarray(tab["angle_period"])[kind]
    angle = jnp.where(period > 0, jnp.mod(g.angle[kind] + g.angle_sd[kind] * jax.random.normal(k_a),
                                          jnp.where(period > 0, period, 1.0)), 0.0)
    return {"kind": kind, "x": g.x + g.x_sd * jax.random.normal(k_x), "y": g.y + g.y_sd * jax.random.normal(k_y),
            "size": size, "size2": jnp.where(jnp.asarray(tab["has_size2"])[kind], second, size), "angle": angle,
            "depth": jax.random.uniform(k_d)}


def _in_region(centre: Array, gate: float, x: Array, y: Array, size: Array) -> Array:
    cost = ((x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (size - centre[2]) ** 2) / centre[2] ** 2
    return cost <= gate * gate


def log_bridge_ratio(key: PRNGKey, prior: ScenePrior, image: Image | None, shape: tuple[int, int], scene: Scene,
                     cache: LikelihoodCache | None, g: ObjectProposals, centre: Array, member: Array,
                     gate: float) -> tuple[Array, Array]:
    """``lambda`` (module docstring) of one draw ``scene`` for one detection: with ``member = -1`` (an
    absent draw) at ``(scene, o)``, ``o ~ g``; else at ``(scene - o_member, o_member)``; and whether the draw
    lies in its side (``A_0``: no object in ``R``; ``A_1``: the member alone in ``R``)."""
    capacity = scene.active.shape[0]
    present = member >= 0
    free = jnp.argmin(scene.active).astype(jnp.int32)
    slot = jnp.where(present, member, free)
    drawn = _draw_proposal(key, prior, g)
    o = {name: jnp.where(present, getattr(scene, name)[slot], drawn[name]) for name in SLOT_FIELDS}
    with_o = scene._replace(**{name: getattr(scene, name).at[slot].set(o[name]) for name in SLOT_FIELDS},
                            active=scene.active.at[slot].set(True))
    without_o = scene._replace(active=scene.active.at[slot].set(False))
    count = jnp.sum(without_o.active)  # K, the objects besides o
    others = without_o.active & _in_region(centre, gate, scene.x, scene.y, scene.size)
    log_prior_change = log_prior(prior, with_o, shape) - log_prior(prior, without_o, shape)
    if image is None:
        log_lik_change = jnp.zeros((), jnp.float32)
    else:
        box = bounding_boxes(prior, with_o, shape)[slot]
        after = jnp.where(present, without_o.active, with_o.active)
        edited = with_o._replace(active=after)

        def new_owner(px, py, old_owner):
            del old_owner  # every owner of the box is recomputed among all objects
            return owner_from_coverage(coverage(prior, edited, px, py), edited.depth)

        change = fixed_window_change(prior, image, cache, new_owner, box, shape)
        log_lik_change = jnp.where(present, -change, change)  # log L(x u o) - log L(x)
    lam = (log_lik_change + log_prior_change + jnp.log(count + 1.0)
           - _log_proposal(prior, g, o["kind"], o["x"], o["y"], o["size"], o["size2"], o["angle"]))
    inside = _in_region(centre, gate, o["x"], o["y"], o["size"])
    lam = jnp.where((count < capacity) & inside & ~jnp.isnan(lam), lam, -jnp.inf)
    # the draw is a draw of its side's q only when no other object lies in R (and a member does)
    return lam, ~jnp.any(others) & (inside | ~present)


def bridge_log_odds(absent: np.ndarray, present: np.ndarray, iterations: int = MAX_BRIDGE_ITERATIONS,
                    tolerance: float = 1e-10) -> tuple[float, float]:
    """Meng & Wong's optimal bridge ``log r`` (``r -> Z_1 / Z_0``) from the ``lambda`` values of the absent
    and present draws (module docstring), and the bridge's overlap in [0, 1]."""
    l0 = np.asarray(absent, np.float64)
    l1 = np.asarray(present, np.float64)
    n0, n1 = l0.size, l1.size
    if n0 == 0 and n1 == 0:
        raise ValueError("no draws to estimate the odds from")
    if n1 == 0:
        return float(logsumexp(l0) - math.log(n0)), 0.0
    if n0 == 0:
        return float(math.log(n1) - logsumexp(-l1)), 0.0
    log_s0, log_s1 = math.log(n0 / (n0 + n1)), math.log(n1 / (n0 + n1))
    # start: the geometric bridge alpha = (q_0 q_1)^(-1/2)
    log_r = float(logsumexp(0.5 * l0) - math.log(n0) - (logsumexp(-0.5 * l1) - math.log(n1)))
    if not math.isfinite(log_r):
        log_r = float(logsumexp(l0) - math.log(n0)) if np.isfinite(l0).any() else -math.inf
        if not math.isfinite(log_r):
            return log_r, 0.0
    for _ in range(iterations):
        den0 = np.logaddexp(log_s1 + l0, log_s0 + log_r)
        den1 = np.logaddexp(log_s1 + l1, log_s0 + log_r)
        new = float(logsumexp(l0 - den0) - math.log(n0) - (logsumexp(-den1) - math.log(n1)))
        done = abs(new - log_r) < tolerance
        log_r = new
        if done:
            break
    lam = np.concatenate([l0, l1])
    den = np.logaddexp(log_s1 + lam, log_s0 + log_r)
    overlap = float(np.mean(np.exp(math.log(4.0) + log_s0 + log_s1 + log_r + lam - 2 * den)))
    return log_r, overlap


def _choose_draws(member_slots: np.ndarray, pool: int, min_side: int) -> list[np.ndarray]:
    """Per detection, the draws it is evaluated on: ``pool`` evenly spaced draws (the same for all), plus
    evenly spaced draws of a side that has fewer than ``min_side`` in the pool."""
    num_draws = member_slots.shape[1]
    shared = np.unique(np.linspace(0, num_draws - 1, min(pool, num_draws)).round().astype(np.int64))
    chosen = []
    for members in member_slots:
        picks = [shared]
        for side in (members >= 0, members < 0):
            have = int(side[shared].sum())
            if have < min_side:
                own = np.nonzero(side)[0]
                if own.size:
                    picks.append(own[np.unique(np.linspace(0, own.size - 1, min(min_side, own.size)).round()
                                               .astype(np.int64))])
        chosen.append(np.unique(np.concatenate(picks)))
    return chosen


def existence_odds(key: PRNGKey, prior: ScenePrior, image: Image | None, samples: Mapping[str, np.ndarray],
                   member_slots: np.ndarray, centres: np.ndarray, *, gate: float = DEFAULT_GATE,
                   shape: tuple[int, int] | None = None,
                   pool: int = POOL_DRAWS, min_side: int = MIN_SIDE_DRAWS) -> ExistenceOdds:
    """Bridge-sampling existence probabilities of detections (module docstring).

    Parameters
    ----------
    key : PRNG key of the proposals ``o ~ g``.
    prior, image : the model (``image = None``: the likelihood off, then ``shape`` is required).
    samples : ``num_objects`` and the compacted slot arrays (``kind, x, y, size, size2, angle, depth``) of
        shape ``(..., C)``, leading axes flattened to ``S`` draws (the summary's order).
    member_slots, centres : ``(D, S)`` and ``(D, 3)``, as ``PosteriorSummary`` gives them.
    gate : the region's radius in units of the centre's size (the summary's matching gate).
    pool, min_side : draws evaluated (``POOL_DRAWS``, ``MIN_SIDE_DRAWS``).
    """
    shape = tuple(image.shape[:2]) if image is not None else tuple(shape)
    counts = np.asarray(samples["num_objects"]).reshape(-1)
    num_draws = counts.size
    capacity = np.asarray(samples["x"]).shape[-1]
    flat = {name: np.asarray(samples[name]).reshape(num_draws, capacity) for name in SLOT_FIELDS}
    member_slots = np.asarray(member_slots, np.int64).reshape(-1, num_draws)
    num = member_slots.shape[0]
    frequency = (member_slots >= 0).mean(axis=1) if num else np.zeros(0)
    if num == 0:
        empty = np.zeros(0)
        return ExistenceOdds(empty, empty, empty, empty.astype(int), empty.astype(int), empty)
    g = fit_proposals(prior, flat, member_slots)
    chosen = _choose_draws(member_slots, pool, min_side)
    det_of = np.concatenate([np.full(c.size, d) for d, c in enumerate(chosen)])
    draw_of = np.concatenate(chosen)
    lam, in_side = _evaluate(key, prior, image, shape, flat, counts, g, np.asarray(centres, np.float32), gate,
                             det_of, draw_of, member_slots[det_of, draw_of])
    log_odds, overlap = np.full(num, np.nan), np.zeros(num)
    num_absent, num_present = np.zeros(num, int), np.zeros(num, int)
    for d in range(num):
        mine = det_of == d
        present = member_slots[d, draw_of[mine]] >= 0
        absent_ok, present_ok = in_side[mine] & ~present, in_side[mine] & present
        num_absent[d], num_present[d] = int(absent_ok.sum()), int(present_ok.sum())
        if num_present[d] == 0 and present.any() or num_absent[d] + num_present[d] == 0:
            continue  # every present draw holds copies (or no draw is on a side): the frequency stands
        log_odds[d], overlap[d] = bridge_log_odds(lam[mine][absent_ok], lam[mine][present_ok])
        # Z(>= 1 in R) / Z(1 in R): the present draws' share with copies, a ratio within the present side
        log_odds[d] += math.log(present.sum() / num_present[d]) if num_present[d] else 0.0
    probability = np.where(np.isnan(log_odds), frequency, expit(np.nan_to_num(log_odds)))
    return ExistenceOdds(log_odds, probability, frequency, num_absent, num_present, overlap)


def _evaluate(key: PRNGKey, prior: ScenePrior, image: Image | None, shape: tuple[int, int],
              flat: Mapping[str, np.ndarray], counts: np.ndarray, g: ObjectProposals, centres: np.ndarray,
              gate: float, det_of: np.ndarray, draw_of: np.ndarray, member: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """``lambda`` of every (detection, draw) pair and whether the draw lies in its side: each draw rendered once (``init_cache``, shared by the
    detections evaluated on it), then the pairs in fixed-size compiled batches."""
    capacity = flat["x"].shape[1]
    img = None if image is None else jnp.asarray(image, jnp.float32)
    render, step = _compiled(prior, shape, capacity, img is None, gate)
    draws, position = np.unique(draw_of, return_inverse=True)

    def batches(rows: np.ndarray, size: int):
        padded = np.concatenate([rows, np.repeat(rows[:1], -rows.size % size)])
        return [padded[i:i + size] for i in range(0, padded.size, size)]

    def sites(rows: np.ndarray) -> dict:
        scene = {name: flat[name][rows] for name in SLOT_FIELDS}
        scene["active"] = np.arange(capacity)[None, :] < counts[rows][:, None]
        return scene

    caches = None
    if img is not None:  # batches of draws (a few per image), one compiled call each
        parts = [jax.device_get(render(img, sites(rows))) for rows in batches(draws, RENDER_BATCH)]
        caches = jax.tree_util.tree_map(lambda *a: np.concatenate(a)[:draws.size], *parts)
    total = det_of.size
    keys = np.asarray(jax.random.split(key, -(-total // BATCH) * BATCH))
    out = []
    for b, idx in enumerate(batches(np.arange(total), BATCH)):
        cache = None if caches is None else jax.tree_util.tree_map(lambda a: a[position[idx]], caches)
        params = ObjectProposals(*(np.asarray(p)[det_of[idx]] for p in g))
        out.append(jax.device_get(step(keys[b * BATCH:(b + 1) * BATCH], img, sites(draw_of[idx]), cache, params,
                                       centres[det_of[idx]], member[idx].astype(np.int32))))
    lam = np.concatenate([o[0] for o in out])[:total].astype(np.float64)
    return lam, np.concatenate([o[1] for o in out])[:total]


_COMPILED: dict = {}


def _compiled(prior: ScenePrior, shape: tuple[int, int], capacity: int, no_image: bool, gate: float):
    """The compiled batch render and evaluation for a (prior, shape, capacity) (kept: the benchmark's
    scenes share them)."""
    cache_key = (id(prior), shape, capacity, no_image, gate)
    if cache_key in _COMPILED and _COMPILED[cache_key][0] is prior:
        return _COMPILED[cache_key][1:]

    def scene_of(sites):
        return Scene(**{name: jnp.asarray(sites[name], jnp.int32 if name == "kind" else jnp.float32)
                        for name in SLOT_FIELDS}, active=jnp.asarray(sites["active"]))

    def one(key, image, sites, cache, params, centre, member):
        return log_bridge_ratio(key, prior, image, shape, scene_of(sites), cache, params, centre, member, gate)

    render = jax.jit(jax.vmap(lambda image, sites: init_cache(prior, scene_of(sites), image), in_axes=(None, 0)))
    step = jax.jit(jax.vmap(one, in_axes=(0, None, 0, 0, 0, 0, 0)))
    _COMPILED[cache_key] = (prior, render, step)
    return render, step


def with_existence_odds(key: PRNGKey, prior: ScenePrior, image: Image, samples: Mapping[str, np.ndarray],
                        summary: PosteriorSummary, gate: float = DEFAULT_GATE) -> PosteriorSummary:
    """``summary`` with every detection's ``probability`` the bridge estimate (``existence_odds``; the
    frequency stays in ``Detection.frequency``), detections re-sorted by it. ``samples`` are the ones the
    summary was made from."""
    if not summary.detections:
        return summary
    odds = existence_odds(key, prior, image, samples, summary.member_slots, summary.centres, gate=gate)
    updated = [d._replace(probability=float(p), overlap=float(v))
               for d, p, v in zip(summary.detections, odds.probability, odds.overlap)]
    order = sorted(range(len(updated)), key=lambda k: (-updated[k].probability, updated[k].x, updated[k].y))
    return summary._replace(detections=[updated[k] for k in order], member_slots=summary.member_slots[order],
                            centres=summary.centres[order])
