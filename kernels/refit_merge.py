"""The likelihood-refitted merge proposal: a stack of fragments -> one object at a local mode.

A mode-jumping proposal (Tjelmeland & Hegstad 2001): the merged object's continuous parameters
``theta = (x, y, size, angle)`` (frame coordinates) are drawn as

    theta ~ N(mu(stack), diag(S^2)),     mu(stack) = ascent of a score from start(stack),

where ``mu`` is a DETERMINISTIC function of the stack, of the rest of the world (the objects the move
does not touch, the same before and after) and of the data, so its density ``q_merge(theta | stack)``
can be evaluated from either side of the move: the merge evaluates it at the object it draws, the
reverse split at the object it removes, with ``mu`` recomputed from the pieces it draws. The ascent
needs no Jacobian and no exactness of its own (any deterministic map gives a valid proposal); what
makes it useful is that it lands within the likelihood's sharp peak (~0.05 px at contrast / noise ~25),
which a draw from the birth proposal (centre sd 0.6 px) almost never does.

The score (``window_score``) is, on the newest frame only, the change of the collapsed NIG marginals
(``model.window``) of the candidate's component and the background's when the candidate takes the
background pixels it covers, given the rest of the world's owner map and the background's statistics
over the frozen frames and the newest one: two components, on the candidate's window only.

The ascent (``refit``) is a compass search: from ``start`` with step ``h`` (``STEP`` per coordinate),
the ``2 d`` points ``theta +- h e_k`` are scored, the best is taken if it improves, else ``h`` halves;
``ITERATIONS`` rounds (a fixed count: the same work for every particle under ``vmap``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from model.prior import ScenePrior, circumradius, inside, type_table
from model.render import ComponentStatistics, pixel_centres
from model.types import Array
from model.window import component_log_likelihood_change, window_shape

STEP = (1.0, 1.0, 1.0, 0.25)
"""First compass step per coordinate: px, px, size units, rad."""
ITERATIONS = 16
"""Compass rounds of ``refit`` (each scores ``2 d`` points on one window)."""
PERTURBATION_SD = (0.03, 0.03, 0.03, 0.005)
"""``S``: the default sd of the Gaussian around the refitted mode (px, px, size units, rad)."""


class RefitContext(NamedTuple):
    """What the score of a candidate object needs (fixed for one move: the rest of the world).

    background : (H, W) bool, the newest frame's pixels the rest of the world leaves to the background.
    stats : the background's statistics (frozen frames plus the rest's newest frame), leaves ``(1, ...)``.
    frame : (H, W, Ch) the newest frame minus the prior's centre.
    """

    background: Array
    stats: ComponentStatistics
    frame: Array


def window_score(prior: ScenePrior, context: RefitContext, kind: Array, theta: Array) -> Array:
    """``log m(d) - log m(0) + log m(B - d) - log m(B)``: the candidate ``(kind, theta)`` takes the background
    pixels it covers (``d`` their ``(1, z, z^2)`` sums, its own component starting from the prior, ``B``
    the background's statistics); ``-inf`` outside the type's size support.

    Pixels the rest's objects own stay theirs (the candidate is scored as behind all of them): a stack's
    neighbourhood is background once the stack is removed, and two components' marginals are all a
    candidate costs, no per-component scatter. The candidate's window (``model.window.window_shape``,
    clipped inside the frame, so it holds every frame pixel the object can cover) is all that is read."""
    h, w = context.background.shape
    lh, lw = window_shape(prior, (h, w))
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    fx, fy, size, angle = theta[0], theta[1], theta[2], theta[3]
    reach = circumradius(prior, kind, size, size) + 1.0
    row0 = jnp.clip(jnp.floor(fy - reach), 0, h - lh).astype(jnp.int32)
    col0 = jnp.clip(jnp.floor(fx - reach), 0, w - lw).astype(jnp.int32)
    free = lax.dynamic_slice(context.background, (row0, col0), (lh, lw))
    ch = context.frame.shape[-1]
    z = lax.dynamic_slice(context.frame, (row0, col0, 0), (lh, lw, ch))
    px, py = pixel_centres((lh, lw), row0, col0)
    dx, dy = px - fx, py - fy
    ca, sa = jnp.cos(angle), jnp.sin(angle)
    moved = (inside(prior, kind, ca * dx + sa * dy, -sa * dx + ca * dy, size, size) & free).astype(jnp.float32)
    d = [jnp.sum(moved), jnp.sum(moved[..., None] * z, axis=(0, 1)), jnp.sum(moved[..., None] * z * z, axis=(0, 1))]
    zero = jnp.zeros_like(context.stats.s1)
    stats = ComponentStatistics(jnp.concatenate([jnp.zeros((1,), jnp.float32), context.stats.n]),
                                jnp.concatenate([zero, context.stats.s1]), jnp.concatenate([zero, context.stats.s2]))
    change = jnp.sum(component_log_likelihood_change(prior, stats, jnp.stack([d[0], -d[0]]), jnp.stack([d[1], -d[1]]),
                                                     jnp.stack([d[2], -d[2]])))
    ok = (size >= tab["size_lo"][kind]) & (size <= tab["size_hi"][kind]) & ~jnp.isnan(change)
    return jnp.where(ok, change, -jnp.inf)


def stack_start(prior: ScenePrior, kind: Array, fx: Array, fy: Array, kinds: Array, sizes: Array,
                angles: Array) -> Array:
    """``start(stack)``, symmetric in the pieces (frame coordinates, ``(k,)`` arrays): the centre is the
    area-weighted mean of the pieces' centres, the size that of type ``kind`` whose equal-area radius is
    the pieces' enclosing radius ``max_p (|c - c_p| + r_p)`` (``r_p`` the pieces' equal-area radii),
    clipped to the type's support; the angle that of the largest piece with one (0 if none)."""
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    factors = equal_area_factors(prior)
    radii = sizes / factors[kinds]
    area = radii * radii
    cx, cy = jnp.sum(area * fx) / jnp.sum(area), jnp.sum(area * fy) / jnp.sum(area)
    enclosing = jnp.max(jnp.hypot(fx - cx, fy - cy) + radii)
    size = jnp.clip(enclosing * factors[kind], tab["size_lo"][kind], tab["size_hi"][kind])
    turnable = tab["angle_period"][kinds] > 0
    largest = jnp.argmax(jnp.where(turnable, area, -1.0))
    angle = jnp.where(jnp.any(turnable) & (tab["angle_period"][kind] > 0), angles[largest], 0.0)
    return jnp.stack([cx, cy, size, angle])


def equal_area_factors(prior: ScenePrior) -> Array:
    """Per type, the size whose area equals a unit circle's (equal-area radius ``r`` -> size ``r a_k``)."""
    return jnp.asarray([math.sqrt(math.pi / float(t.area(1.0, 1.0))) for t in prior.types], jnp.float32)


def refit(prior: ScenePrior, context: RefitContext, kind: Array, start: Array) -> Array:
    """``mu``: the compass ascent of ``window_score`` from ``start`` (module docstring); the angle is
    searched only for types with one. Deterministic in its arguments."""
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    turnable = tab["angle_period"][kind] > 0
    eye = jnp.eye(4, dtype=jnp.float32) * jnp.asarray(STEP, jnp.float32)
    directions = jnp.concatenate([eye, -eye])
    usable = jnp.concatenate([jnp.asarray([True, True, True]), turnable[None]] * 2)

    def score(theta):
        return window_score(prior, context, kind, theta)

    def body(_, carry):
        theta, current, h = carry
        candidates = theta + h * directions
        scores = jnp.where(usable, jax.vmap(score)(candidates), -jnp.inf)
        best = jnp.argmax(scores)
        better = scores[best] > current + 1e-4
        return (jnp.where(better, candidates[best], theta), jnp.where(better, scores[best], current),
                jnp.where(better, h, 0.5 * h))

    theta, _, _ = lax.fori_loop(0, ITERATIONS, body, (start, score(start), jnp.float32(1.0)))
    return theta


def log_perturbation_density(prior: ScenePrior, kind: Array, theta: Array, mu: Array,
                             sd: tuple[float, float, float, float]) -> Array:
    """``log N(theta; mu, S^2)`` over the coordinates type ``kind`` has (the angle, for a type with one,
    as the nearest of its wraps modulo the period: the other wraps weigh ``exp(-(period/2)^2 / 2 S^2)``,
    below float precision at ``S`` this small against a period of ``pi/2``)."""
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    period = tab["angle_period"][kind]
    safe = jnp.where(period > 0, period, 1.0)
    diff = theta - mu
    diff = diff.at[3].set(jnp.mod(diff[3] + 0.5 * safe, safe) - 0.5 * safe)
    sd = jnp.asarray(sd, jnp.float32)
    terms = -0.5 * (diff / sd) ** 2 - jnp.log(sd) - 0.5 * math.log(2 * math.pi)
    return jnp.sum(terms[:3]) + jnp.where(period > 0, terms[3], 0.0)


def draw_perturbation(key: Array, prior: ScenePrior, kind: Array, mu: Array,
                      sd: tuple[float, float, float, float]) -> Array:
    """``theta ~ N(mu, S^2)`` (the angle wrapped into ``[0, period)``, 0 for a type without one)."""
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    period = tab["angle_period"][kind]
    theta = mu + jnp.asarray(sd, jnp.float32) * jax.random.normal(key, (4,))
    return theta.at[3].set(jnp.where(period > 0, jnp.mod(theta[3], jnp.where(period > 0, period, 1.0)), 0.0))
