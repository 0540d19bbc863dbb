"""The window-local likelihood engine: a cache, the change in log likelihood of a local edit, a commit.

API (stable; moves in ``kernels/`` call only this):

- ``init_cache(prior, scene, image) -> LikelihoodCache`` -- full render (initialisation).
- ``evaluate_change(prior, image, scene, new_scene, cache, slots) -> (delta, CacheUpdate)`` where
  ``new_scene`` differs from ``scene`` only in the slots listed in ``slots`` (int32 ``(2,)``; repeat a
  slot for a one-object change). ``delta = log p(image | new_scene) - log p(image | scene)``.
- ``commit(cache, update, accept) -> LikelihoodCache`` -- the cache of ``new_scene`` where ``accept``,
  else ``cache`` unchanged.

How a change is evaluated (report §5, "economizing log likelihood calculations proved vital")
-----------------------------------------------------------------------------------------------
Only pixels inside the bounding box of a changed slot, old or new, can change owner. Each changed slot
``s`` has an old box ``B_s`` (in ``scene``) and a new box ``B'_s`` (in ``new_scene``); every box fits a
fixed ``Lh x Lw`` window (``window_shape``: the largest object the prior allows), cut out of the cached
owner map and the image with ``lax.dynamic_slice`` (the start is clamped into the image, so borders
need no padding). The four boxes are processed in the order ``B_a, B_b, B'_a, B'_b``; a window only owns
the pixels of its box not owned by an earlier box, so every pixel of the union is visited once.

- In an old box the new owner is recomputed from scratch: the front-most (smallest depth, then smallest
  slot index -- the full render's tie rule) of the active objects of ``new_scene`` whose boxes meet the
  window. Those candidates are culled from all slots by box overlap and tested ``WINDOW_CANDIDATES`` at
  a time in a bounded ``while_loop``: a crowded window costs another pass, it is never wrong.
- In a new box outside the old boxes the old owner ``o(p)`` is not a changed slot, so it is still the
  front-most unchanged object there and the new owner is the front-most of ``o(p)`` and the two
  changed objects -- two inside-tests per pixel.

Pixels whose owner changes move their statistics ``(1, z, z^2)`` (``z = y - centre``) from the old
owner's component to the new one (segment sums over the window). The change of each component's log
marginal is then computed from the old statistics and their increments in a form that avoids float32
cancellation (``nig_log_marginal_change``), so the delta is more accurate than the difference of two
float32 full renders. An object larger than the prior allows cannot be evaluated on the window: the
delta is then NaN (a Metropolis-Hastings step rejects it) and ``CacheUpdate.exact`` is false.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.special import gammaln

from model.appearance import LOG_2PI, NormalInverseGamma, log_likelihood_known_gaussian
from model.prior import ScenePrior, circumradius
from model.render import (ComponentStatistics, as_channels, component_log_likelihood, component_statistics,
                          coverage, owner_map, pixel_centres)
from model.scene import Scene
from model.types import Array, Image, OwnerMap

WINDOW_CANDIDATES = 4
"""Objects tested together in one pass over an old-box window (more passes run when more overlap)."""

NUM_WINDOWS = 4
"""Old and new boxes of at most two changed slots."""


class LikelihoodCache(NamedTuple):
    """What a chain keeps to evaluate local changes.

    owner : (H, W) int32 owner map (slot index, ``capacity`` for background).
    stats : per-component sufficient statistics.
    component_log_lik : (C + 1,) log marginal per component.
    log_likelihood : scalar, the sum of ``component_log_lik``.
    """

    owner: OwnerMap
    stats: ComponentStatistics
    component_log_lik: Array
    log_likelihood: Array


class CacheUpdate(NamedTuple):
    """What ``commit`` writes into the cache if the change is accepted.

    stats : per-component statistics of ``new_scene``.
    component_log_lik : (C + 1,) log marginals of ``new_scene``.
    log_likelihood : scalar log likelihood of ``new_scene``.
    starts : (4, 2) int32 top-left ``(row, col)`` of each window.
    region : (4, Lh, Lw) bool, the window pixels this update owns (disjoint across windows).
    owner : (4, Lh, Lw) int32 new owners in each window (valid where ``region``).
    exact : bool, every changed object fits its window (else ``delta`` is NaN and commit is a no-op).
    """

    stats: ComponentStatistics
    component_log_lik: Array
    log_likelihood: Array
    starts: Array
    region: Array
    owner: Array
    exact: Array


def window_shape(prior: ScenePrior, shape: tuple[int, int]) -> tuple[int, int]:
    """``(Lh, Lw)``: a window holding the bounding box of any object the prior allows.

    A box spans the pixels whose centres lie within ``r`` (circumradius) of the centre, widened by one
    pixel each side against rounding: at most ``floor(2 r) + 3`` pixels; one more for safety.
    """
    side = int(math.floor(2.0 * prior.max_circumradius())) + 4
    return min(side, shape[0]), min(side, shape[1])


def bounding_boxes(prior: ScenePrior, scene: Scene, shape: tuple[int, int]) -> Array:
    """``(..., 4)`` int32 ``[row0, row1, col0, col1]`` (inclusive, clipped to the image) per slot.

    Inactive slots and objects entirely off the image get an empty box (``row0 > row1``).
    """
    h, w = shape
    big = 1.0e6  # keeps the int32 casts defined for absurd (prior-impossible) values
    r = circumradius(prior, scene.kind, scene.size, scene.size2)
    r = jnp.where(jnp.isfinite(r) & (r >= 0), jnp.minimum(r, big), big)
    x = jnp.where(jnp.isfinite(scene.x), jnp.clip(scene.x, -big, big), -big)
    y = jnp.where(jnp.isfinite(scene.y), jnp.clip(scene.y, -big, big), -big)
    c0 = jnp.maximum(jnp.floor(x - r - 0.5).astype(jnp.int32), 0)
    c1 = jnp.minimum(jnp.floor(x + r - 0.5).astype(jnp.int32) + 1, w - 1)
    r0 = jnp.maximum(jnp.floor(y - r - 0.5).astype(jnp.int32), 0)
    r1 = jnp.minimum(jnp.floor(y + r - 0.5).astype(jnp.int32) + 1, h - 1)
    nonempty = scene.active & (c0 <= c1) & (r0 <= r1)
    box = jnp.stack([r0, r1, c0, c1], axis=-1)
    return jnp.where(nonempty[..., None], box, jnp.array([1, 0, 1, 0], jnp.int32))


def _box_is_empty(box: Array) -> Array:
    return (box[..., 0] > box[..., 1]) | (box[..., 2] > box[..., 3])


def _in_boxes(boxes: Array, rows: Array, cols: Array) -> Array:
    """``(B, Lh, Lw)``: whether each window pixel lies in each box."""
    rin = (rows[None] >= boxes[:, 0:1]) & (rows[None] <= boxes[:, 1:2])
    cin = (cols[None] >= boxes[:, 2:3]) & (cols[None] <= boxes[:, 3:4])
    return rin[:, :, None] & cin[:, None, :]


def _front_of_candidates(prior: ScenePrior, scene: Scene, candidate: Array, px: Array, py: Array) -> Array:
    """Owner of each window pixel among the ``candidate`` slots (background ``C`` where none covers).

    The front-most object is the smallest ``(depth, slot)`` pair, as in the full render's argmin.
    Candidates are visited in slot order, ``WINDOW_CANDIDATES`` per pass, until all are tested.
    """
    capacity = candidate.shape[0]
    k = min(WINDOW_CANDIDATES, capacity)
    passes = -(-capacity // k)
    pad = passes * k - capacity
    order = jnp.argsort(~candidate, stable=True).astype(jnp.int32)
    valid = jnp.concatenate([candidate[order], jnp.zeros((pad,), bool)])
    order = jnp.concatenate([order, jnp.zeros((pad,), jnp.int32)])
    count = jnp.sum(candidate)
    win = jnp.broadcast_shapes(px.shape, py.shape)

    def body(carry):
        j, best_depth, best_slot = carry
        idx = lax.dynamic_slice(order, (j * k,), (k,))
        ok = lax.dynamic_slice(valid, (j * k,), (k,))
        sub = Scene(*(field[idx] for field in scene[:-1]), active=ok)
        cover = coverage(prior, sub, px, py)
        depth = jnp.where(cover, sub.depth[:, None, None], jnp.inf)
        front_depth = jnp.min(depth, axis=0)
        front_slot = jnp.min(jnp.where(cover & (depth == front_depth), idx[:, None, None], capacity), axis=0)
        better = (front_depth < best_depth) | ((front_depth == best_depth) & (front_slot < best_slot))
        return j + 1, jnp.where(better, front_depth, best_depth), jnp.where(better, front_slot, best_slot)

    init = (jnp.int32(0), jnp.full(win, jnp.inf, jnp.float32), jnp.full(win, capacity, jnp.int32))
    _, _, owner = lax.while_loop(lambda c: c[0] * k < count, body, init)
    return owner


def _front_of_cached(prior: ScenePrior, scene: Scene, slots: Array, cached: Array, px: Array, py: Array) -> Array:
    """Owner where the cached owner is unchanged: the front-most of it and the changed objects."""
    depth_ext = jnp.concatenate([scene.depth, jnp.full((1,), jnp.inf, scene.depth.dtype)])
    best_depth, best_slot = depth_ext[cached], cached
    sub = Scene(*(field[slots] for field in scene))
    cover = coverage(prior, sub, px, py)
    for j in range(slots.shape[0]):  # two changed slots, unrolled at trace time
        d = sub.depth[j]
        better = cover[j] & ((d < best_depth) | ((d == best_depth) & (slots[j] < best_slot)))
        best_depth, best_slot = jnp.where(better, d, best_depth), jnp.where(better, slots[j], best_slot)
    return best_slot


def _moved_statistics(old: Array, new: Array, z: Array, num_components: int) -> Array:
    """``(C + 1, 1 + 2 Ch)`` change of ``(n, s1, s2)`` when pixels move from owner ``old`` to ``new``."""
    moved = (old != new).astype(z.dtype)[..., None]
    feats = jnp.concatenate([jnp.ones_like(z[..., :1]), z, z * z], axis=-1) * moved
    feats = feats.reshape(-1, feats.shape[-1])
    seg = jnp.concatenate([old.reshape(-1), new.reshape(-1)])
    return jax.ops.segment_sum(jnp.concatenate([-feats, feats]), seg, num_segments=num_components)


def _gammaln_change(a: Array, h: Array) -> Array:
    """``lgamma(a + h) - lgamma(a)`` without float32 cancellation at large ``a``.

    For ``a, a + h >= 8`` Stirling's series gives ``(a - 1/2) log1p(h/a) + h log(a + h) - h`` plus the
    ``1/(12 z) - 1/(360 z^3)`` corrections (truncation error < 1e-7); below that, lgamma directly.
    """
    big = jnp.minimum(a, a + h) >= 8.0
    a_s = jnp.where(big, a, 8.0)
    b_s = jnp.where(big, a + h, 8.0)
    h_s = b_s - a_s

    def corr(z):
        return 1.0 / (12.0 * z) - 1.0 / (360.0 * z * z * z)

    stirling = (a_s - 0.5) * jnp.log1p(h_s / a_s) + h_s * jnp.log(b_s) - h_s + (corr(b_s) - corr(a_s))
    direct = gammaln(a + h) - gammaln(a)
    return jnp.where(h == 0, 0.0, jnp.where(big, stirling, direct))


def nig_log_marginal_change(n: Array, s1: Array, s2: Array, dn: Array, ds1: Array, ds2: Array,
                            prior: NormalInverseGamma, centre: float) -> Array:
    """``log m(n + dn, s1 + ds1, s2 + ds2) - log m(n, s1, s2)`` for the NIG marginal (``model.appearance``).

    With statistics ``t1, t2`` about ``m0``, ``kappa_n = kappa + n`` and ``mu = t1 / kappa_n``, the change
    of ``quad = t2 - t1^2 / kappa_n`` is

        dquad = e2 - e1^2 / kappa_n',   e1 = dt1 - mu dn,   e2 = dt2 - 2 mu dt1 + mu^2 dn,

    the moved pixels' signed sum and sum of squares about ``mu``: they are of the size of the moved
    pixels' own spread, so no large sums cancel (and ``e1`` is small where ``kappa_n'`` is). Then

        d log m = dlgamma(alpha_n, dn/2) - alpha_n' log1p(dquad / (2 beta_n)) - (dn/2) log beta_n
                  - log1p(dn / kappa_n) / 2 - (dn/2) log(2 pi).
    """
    d = centre - prior.mean
    t1 = s1 + n * d
    t2 = s2 + 2.0 * d * s1 + n * d * d
    dt1 = ds1 + dn * d
    dt2 = ds2 + 2.0 * d * ds1 + dn * d * d
    kappa_n = prior.kappa + n
    kappa_new = kappa_n + dn
    mu = t1 / kappa_n
    # e1, e2: the moved pixels' signed sum and sum of squares about mu, formed before anything is divided.
    e1 = dt1 - mu * dn
    e2 = (dt2 - mu * dt1) - mu * e1
    dquad = e2 - e1 * e1 / kappa_new
    alpha_n = prior.alpha + 0.5 * n
    beta_n = prior.beta + 0.5 * jnp.maximum(t2 - t1 * t1 / kappa_n, 0.0)
    dlog_beta = jnp.log1p(jnp.maximum(dquad / (2.0 * beta_n), -1.0 + 1e-7))
    change = (_gammaln_change(alpha_n, 0.5 * dn) - (alpha_n + 0.5 * dn) * dlog_beta - 0.5 * dn * jnp.log(beta_n)
              - 0.5 * jnp.log1p(dn / kappa_n) - 0.5 * dn * LOG_2PI)
    return change


def component_log_likelihood_change(prior: ScenePrior, stats: ComponentStatistics, dn: Array, ds1: Array,
                                    ds2: Array) -> Array:
    """``(C + 1,)`` change of each component's log marginal when its statistics change by ``(dn, ds1, ds2)``."""
    n, ddn = stats.n[:, None], dn[:, None]
    obj = nig_log_marginal_change(n[:-1], stats.s1[:-1], stats.s2[:-1], ddn[:-1], ds1[:-1], ds2[:-1],
                                  prior.appearance, prior.centre)
    bg = prior.background
    if isinstance(bg, NormalInverseGamma):
        back = nig_log_marginal_change(n[-1], stats.s1[-1], stats.s2[-1], ddn[-1], ds1[-1], ds2[-1], bg, prior.centre)
    else:
        # The known-Gaussian log likelihood is linear in the statistics: its change is its value at the change.
        back = log_likelihood_known_gaussian(ddn[-1], ds1[-1], ds2[-1], bg.mean, bg.sd, prior.centre)
    return jnp.concatenate([jnp.sum(obj, axis=-1), jnp.sum(back, axis=-1, keepdims=True)])


def init_cache(prior: ScenePrior, scene: Scene, image: Image) -> LikelihoodCache:
    """Render ``scene`` on ``image`` in full."""
    owner = owner_map(prior, scene, image.shape[:2])
    stats = component_statistics(owner, image, scene.active.shape[0] + 1, prior.centre)
    comp = component_log_likelihood(prior, stats)
    return LikelihoodCache(owner, stats, comp, jnp.sum(comp))


def evaluate_change(prior: ScenePrior, image: Image, scene: Scene, new_scene: Scene, cache: LikelihoodCache,
                    slots: Array) -> tuple[Array, CacheUpdate]:
    """``log p(image | new_scene) - log p(image | scene)`` on windows, and the update ``commit`` applies.

    ``new_scene`` must differ from ``scene`` only in ``slots`` (``(2,)`` int32; ``slots[0] == slots[1]``
    for a one-object change). Cost: two old-box windows with culled candidates and two new-box windows
    with two inside-tests per pixel, independent of the image size and of the number of objects.
    """
    img = as_channels(image)
    shape = img.shape[:2]
    h, w = shape
    lh, lw = window_shape(prior, shape)
    capacity = scene.active.shape[0]
    num_components = capacity + 1
    slots = jnp.asarray(slots, jnp.int32).reshape(2)
    two = slots[0] != slots[1]

    new_boxes = bounding_boxes(prior, new_scene, shape)
    old_changed = bounding_boxes(prior, Scene(*(field[slots] for field in scene)), shape)
    new_changed = new_boxes[slots]
    empty = jnp.array([1, 0, 1, 0], jnp.int32)
    boxes = jnp.stack([old_changed[0], jnp.where(two, old_changed[1], empty),
                       new_changed[0], jnp.where(two, new_changed[1], empty)])
    is_empty = _box_is_empty(boxes)
    fits = is_empty | ((boxes[:, 1] - boxes[:, 0] + 1 <= lh) & (boxes[:, 3] - boxes[:, 2] + 1 <= lw))
    exact = jnp.all(fits)
    starts = jnp.stack([jnp.clip(boxes[:, 0], 0, h - lh), jnp.clip(boxes[:, 2], 0, w - lw)], axis=-1)

    def window(i: int, recompute: bool):
        r0, c0 = starts[i, 0], starts[i, 1]
        rows = r0 + jnp.arange(lh, dtype=jnp.int32)
        cols = c0 + jnp.arange(lw, dtype=jnp.int32)
        in_box = _in_boxes(boxes, rows, cols)
        region = in_box[i] & ~jnp.any(in_box[:i], axis=0) if i else in_box[i]
        cached = lax.dynamic_slice(cache.owner, (r0, c0), (lh, lw))
        px, py = pixel_centres((lh, lw), r0, c0)
        if recompute:
            box = boxes[i]
            meets = ((new_boxes[:, 0] <= box[1]) & (new_boxes[:, 1] >= box[0])
                     & (new_boxes[:, 2] <= box[3]) & (new_boxes[:, 3] >= box[2]))
            fresh = _front_of_candidates(prior, new_scene, new_scene.active & meets, px, py)
        else:
            fresh = _front_of_cached(prior, new_scene, slots, cached, px, py)
        fresh = jnp.where(region, fresh, cached)
        z = lax.dynamic_slice(img, (r0, c0, 0), (lh, lw, img.shape[-1])) - prior.centre
        return fresh, region, _moved_statistics(cached, fresh, z, num_components)

    def skipped(i: int):
        return (jnp.zeros((lh, lw), jnp.int32), jnp.zeros((lh, lw), bool),
                jnp.zeros((num_components, 1 + 2 * img.shape[-1]), jnp.float32))

    results = [lax.cond(is_empty[i], lambda i=i: skipped(i), lambda i=i: window(i, i < 2))
               for i in range(NUM_WINDOWS)]
    owners = jnp.stack([r[0] for r in results])
    regions = jnp.stack([r[1] for r in results])
    moved = sum(r[2] for r in results)
    ch = img.shape[-1]
    dn, ds1, ds2 = moved[:, 0], moved[:, 1:1 + ch], moved[:, 1 + ch:]
    comp_change = component_log_likelihood_change(prior, cache.stats, dn, ds1, ds2)
    delta = jnp.where(exact, jnp.sum(comp_change), jnp.nan)
    stats = ComponentStatistics(cache.stats.n + dn, cache.stats.s1 + ds1, cache.stats.s2 + ds2)
    update = CacheUpdate(stats=stats, component_log_lik=cache.component_log_lik + comp_change,
                         log_likelihood=cache.log_likelihood + delta, starts=starts, region=regions,
                         owner=owners, exact=exact)
    return delta, update


def commit(cache: LikelihoodCache, update: CacheUpdate, accept: Array) -> LikelihoodCache:
    """The updated cache where ``accept`` (and the update is exact), else ``cache``."""
    ok = jnp.asarray(accept) & update.exact
    owner = cache.owner
    lh, lw = update.owner.shape[-2:]
    for i in range(update.starts.shape[0]):  # the four windows, unrolled at trace time; regions are disjoint
        start = (update.starts[i, 0], update.starts[i, 1])
        current = lax.dynamic_slice(owner, start, (lh, lw))
        owner = lax.dynamic_update_slice(owner, jnp.where(ok & update.region[i], update.owner[i], current), start)
    pick = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
    return LikelihoodCache(owner=owner, stats=jax.tree_util.tree_map(pick, update.stats, cache.stats),
                           component_log_lik=pick(update.component_log_lik, cache.component_log_lik),
                           log_likelihood=pick(update.log_likelihood, cache.log_likelihood))
