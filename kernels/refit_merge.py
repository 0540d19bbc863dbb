"""The likelihood-refitted proposals: a stack of fragments (or one object) -> one object at a local mode.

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

The score (``window_score``) is the change of the collapsed NIG marginals (``model.window``) of the
candidate's component and the background's when the candidate takes the background pixels it covers,
given the rest of the world's owner map and the background's statistics: two components, on the
candidate's window only. It is scored on ``F`` frames at once (``RefitContext``: each frame's free
pixels, data and pose; ``theta`` is given in the coordinates of a *reference* frame and carried into
frame ``f`` by the rigid map ``world_to_frame(pose_f, frame_to_world(ref, .))``): the candidate's and
the background's changes ``d = sum_f d_f`` are summed over the frames before the two marginals, so
with ``F`` the lag frames (or, in the final pass, all ``T`` frames) the score is the all-frames change
of ``sum_c log m`` for a candidate behind the rest, at the cost of ``F`` windows (``vmap``-ed over
frames; no frame is re-rendered per compass point). ``F = 1`` with the newest frame is the filter's
original, newest-frame-only score.

The ascent (``refit``) is a compass search: from ``start`` with step ``h`` (``STEP`` per coordinate),
the ``2 d`` points ``theta +- h e_k`` are scored, the best is taken if it improves, else ``h`` halves;
``ITERATIONS`` rounds (a fixed count: the same work for every particle under ``vmap``).

The moves use it through ``typed_modes``: one ascent per object type from the stack's start, on the
stack's ``focus`` frames (at most ``FOCUS_FRAMES`` of those that see it, so the cost does not grow with
the flight), and a type choice from the ascents' scores mixed with ``TYPE_FLOOR / M`` (so the reverse
move's type always has probability >= ``TYPE_FLOOR / M``): the merge of two pieces and its split
reverse, and the one-object refit (a stack of one, its reverse the same move from the new object),
whose ratios are derived in ``kernels.flight_filter._explore_step``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from kernels.compass_search import compass_ascent, without_aux
from model.flight import Pose, frame_to_world, world_to_frame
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
    """What the score of a candidate object needs (fixed for one move: the rest of the world), on ``F``
    frames.

    background : (F, H, W) bool, each frame's pixels the rest of the world leaves to the background.
    stats : the background's statistics (frozen frames plus the rest's free pixels of the ``F`` frames),
        leaves ``(1, ...)``.
    frame : (F, H, W, Ch) the frames minus the prior's centre.
    poses : (F, 3) each frame's pose ``(x, y, heading)``.
    reference : (3,) the pose of the frame whose coordinates ``theta`` is given in.
    weight : (F,) each frame's weight in the candidate's sums: 1 for a frame that counts, 0 for one that
        does not (a lag frame before frame 0), ``n / K`` for the ``K`` frames ``focus`` keeps of ``n``.
    """

    background: Array
    stats: ComponentStatistics
    frame: Array
    poses: Array
    reference: Array
    weight: Array


def _covered_sums(prior: ScenePrior, background: Array, frame: Array, kind: Array, fx: Array, fy: Array,
                  size: Array, angle: Array) -> tuple[Array, Array, Array]:
    """``(n, sum z, sum z^2)`` of one frame's free pixels that the candidate (frame coordinates) covers,
    read on its window (``model.window.window_shape``, clipped inside the frame: it holds every frame
    pixel the object can cover)."""
    h, w = background.shape
    lh, lw = window_shape(prior, (h, w))
    reach = circumradius(prior, kind, size, size) + 1.0
    row0 = jnp.clip(jnp.floor(fy - reach), 0, h - lh).astype(jnp.int32)
    col0 = jnp.clip(jnp.floor(fx - reach), 0, w - lw).astype(jnp.int32)
    free = lax.dynamic_slice(background, (row0, col0), (lh, lw))
    ch = frame.shape[-1]
    z = lax.dynamic_slice(frame, (row0, col0, 0), (lh, lw, ch))
    px, py = pixel_centres((lh, lw), row0, col0)
    dx, dy = px - fx, py - fy
    ca, sa = jnp.cos(angle), jnp.sin(angle)
    moved = (inside(prior, kind, ca * dx + sa * dy, -sa * dx + ca * dy, size, size) & free).astype(jnp.float32)
    return jnp.sum(moved), jnp.sum(moved[..., None] * z, axis=(0, 1)), jnp.sum(moved[..., None] * z * z, axis=(0, 1))


def window_score(prior: ScenePrior, context: RefitContext, kind: Array, theta: Array) -> Array:
    """``log m(d) - log m(0) + log m(B - d) - log m(B)``: the candidate ``(kind, theta)`` (``theta`` in the
    reference frame's coordinates) takes the background pixels it covers in the context's frames (``d``
    their ``(1, z, z^2)`` sums over the frames, weighted, its own component starting from the prior, ``B``
    the background's statistics); ``-inf`` outside the type's size support.

    Pixels the rest's objects own stay theirs (the candidate is scored as behind all of them): a stack's
    neighbourhood is background once the stack is removed, and two components' marginals are all a
    candidate costs, no per-component scatter. Each frame reads the candidate's window only."""
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    h, w = context.background.shape[1:]
    ref = context.reference
    wx, wy = frame_to_world(Pose(ref[0], ref[1], ref[2]), (h, w), theta[0], theta[1])
    size = theta[2]

    def one(background, frame, pose):
        fx, fy = world_to_frame(Pose(pose[0], pose[1], pose[2]), (h, w), wx, wy)
        return _covered_sums(prior, background, frame, kind, fx, fy, size, theta[3] + ref[2] - pose[2])

    n, s1, s2 = jax.vmap(one)(context.background, context.frame, context.poses)
    on = context.weight
    d = [jnp.sum(on * n), jnp.sum(on[:, None] * s1, axis=0), jnp.sum(on[:, None] * s2, axis=0)]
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


def refit(prior: ScenePrior, context: RefitContext, kind: Array, start: Array) -> tuple[Array, Array]:
    """``(mu, window_score at mu)``: the compass ascent of ``window_score`` from ``start`` (module docstring);
    the angle is searched only for types with one. Deterministic in its arguments."""
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    turnable = tab["angle_period"][kind] > 0
    usable = jnp.concatenate([jnp.asarray([True, True, True]), turnable[None]] * 2)
    found = compass_ascent(without_aux(lambda th: window_score(prior, context, kind, th)), start, STEP, ITERATIONS,
                           1e-4, usable)
    return found.x, found.value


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


FOCUS_FRAMES = 10
"""``K``: frames an ascent scores (``focus``); the window sums of the others are represented by theirs."""


def focus(prior: ScenePrior, context: RefitContext, fx: Array, fy: Array, kinds: Array, sizes: Array
          ) -> RefitContext:
    """The context cut to at most ``K = FOCUS_FRAMES`` frames where a stack (``(k,)`` arrays, reference
    coordinates) can be seen: of the ``n`` weighted frames whose rectangle, dilated by the prior's largest
    circumradius plus 2 px, holds the stack's area-weighted centre, the ``K`` at evenly spaced ranks in
    frame order (all of them if ``n <= K``), each weighted ``n / min(n, K)`` so the candidate's sums stand
    for the ``n`` frames'. A deterministic function of the pieces, the context and the data, so a move and
    its reverse use the same one from their own sides; the ascent's cost no longer grows with ``F``."""
    num = context.frame.shape[0]
    if num <= FOCUS_FRAMES:
        return context
    h, w = context.background.shape[1:]
    radii = sizes / equal_area_factors(prior)[kinds]
    area = radii * radii
    cx, cy = jnp.sum(area * fx) / jnp.sum(area), jnp.sum(area * fy) / jnp.sum(area)
    ref = context.reference
    wx, wy = frame_to_world(Pose(ref[0], ref[1], ref[2]), (h, w), cx, cy)
    px, py = world_to_frame(Pose(context.poses[:, 0], context.poses[:, 1], context.poses[:, 2]), (h, w), wx, wy)
    reach = prior.max_circumradius() + 2.0
    seen = ((px >= -reach) & (px <= w + reach) & (py >= -reach) & (py <= h + reach) & (context.weight > 0))
    count = jnp.sum(seen)
    order = jnp.argsort(~seen, stable=True)  # the frames that see the stack first, in frame order
    slots = jnp.arange(FOCUS_FRAMES)
    ranks = jnp.where(count <= FOCUS_FRAMES, slots, jnp.floor((slots + 0.5) * count / FOCUS_FRAMES).astype(jnp.int32))
    pick = order[jnp.clip(ranks, 0, num - 1)]
    kept = slots < count
    scale = count.astype(jnp.float32) / jnp.maximum(jnp.minimum(count, FOCUS_FRAMES), 1).astype(jnp.float32)
    return RefitContext(context.background[pick], context.stats, context.frame[pick], context.poses[pick], ref,
                        jnp.where(kept, scale * context.weight[pick], 0.0))


TYPE_FLOOR = 0.1
"""``e``: the share of the one-object refit's type choice spread uniformly over the types (``typed_modes``),
so the reverse move's type, whatever the scores, has probability at least ``e / M``."""


def typed_modes(prior: ScenePrior, context: RefitContext, fx: Array, fy: Array, kinds: Array, sizes: Array,
                angles: Array) -> tuple[Array, Array]:
    """The refits' proposal from a stack of pieces (``(k,)`` arrays, reference-frame coordinates; one piece
    for the one-object refit): for every type ``m``, ``mu_m``, the ascent (``refit``) from
    ``stack_start(m, pieces)``, and the type choice

        p(m | pieces) = (1 - e) softmax_m(window_score(m, mu_m)) + e / M      (``e = TYPE_FLOOR``).

    The ascents score the stack's ``focus`` frames. Returns ``mu`` ``(M, 4)`` and ``log p`` ``(M,)``:
    deterministic in the pieces, the context and the
    data, so a reverse move recomputes both from its own side."""
    types = jnp.arange(prior.num_types, dtype=jnp.int32)
    context = focus(prior, context, fx, fy, kinds, sizes)

    def mode(m):
        return refit(prior, context, m, stack_start(prior, m, fx, fy, kinds, sizes, angles))

    mu, scores = jax.vmap(mode)(types)
    choice = (1.0 - TYPE_FLOOR) * jax.nn.softmax(scores) + TYPE_FLOOR / prior.num_types
    return mu, jnp.log(choice)
