"""The window-local likelihood engine: a cache, the change in log likelihood of a local edit, a commit.

API (stable; moves in ``kernels/`` call only this):

- ``init_cache(prior, scene, image) -> LikelihoodCache`` -- full render (initialisation).
- ``evaluate_change(prior, image, scene, new_scene, cache, slots) -> (delta, CacheUpdate)`` where
  ``new_scene`` differs from ``scene`` only in the slots listed in ``slots`` (int32 ``(2,)``; repeat a
  slot for a one-object change). ``delta = log p(image | new_scene) - log p(image | scene)``.
- ``commit(cache, update, accept) -> LikelihoodCache`` -- the cache of ``new_scene`` where ``accept``,
  else ``cache`` unchanged.
- ``fixed_window_change(prior, image, cache, new_owner_fn, box, shape)`` -- the same delta on one
  fixed-size window for an edit given by its new owners (cheap to compile; no cache update).

How a change is evaluated (report §5, "economizing log likelihood calculations proved vital")
-----------------------------------------------------------------------------------------------
Only pixels inside the bounding box of a changed slot, old or new, can change owner: each changed slot
``s`` has an old box ``B_s`` (in ``scene``) and a new box ``B'_s`` (in ``new_scene``), and every box of
an object the prior allows fits ``window_shape``. The boxes are covered by at most four windows cut
out of the cached owner map and the image with ``lax.dynamic_slice`` (starts clamped into the image, so
borders need no padding):

- one window over the union of all boxes when it fits the largest window size (a near move, a resize,
  a rotation, a two-object change in one place), else
- per changed slot one window over ``B_s`` and ``B'_s`` together when they fit, else one window per box.

Window ``i`` owns the pixels of the boxes inside its rectangle that no earlier window owns, so every
pixel of the union is visited once. A window's side is the smallest of a few fixed sizes that holds
its rectangle (``window_classes``; a ``lax.switch`` picks the compiled size), so a small object costs a
small window. In its pixels the new owner is recomputed: the front-most (smallest depth, then smallest
slot -- the full render's tie rule) of the *candidates*, the active objects of ``new_scene`` whose
boxes meet a changed box. Any object covering such a pixel is one of them. The first
``FRONT_CANDIDATES`` are tested at once, the rest ``CANDIDATE_CHUNK`` at a time in a bounded
``while_loop`` (a crowded window costs another pass; it is never wrong).

Pixels whose owner changes move their statistics ``(1, z, z^2)`` (``z = y - centre``) from the old owner
to the new one. Every component that can gain or lose pixels is a candidate, a changed slot or the
background, so the window sums ``sum (1[new = c] - 1[old = c]) (1, z, z^2)`` for each non-background
component ``c`` of that list (the first ``STATS_COMPONENTS`` at once, the rest in a ``while_loop``);
the background's change is minus their total (pixels and their sums are conserved). With background
tiles (``prior.background_tile > 0``, ``model.render``) the background pixels' moves are summed per tile
instead: the window's pixels are grouped by the tile they lie in (a window meets a few tiles: the
grouping is two small one-hot products, rows then columns), and the sums go to components
``capacity + tile``; the objects' changes are computed as before (``tests/test_window.py`` checks the
committed per-tile statistics against a fresh render). Each is a plain
reduction of a few window-sized arrays: no scatter, no one-hot over all components. The change of each
component's log marginal is computed from the old statistics and their increments in a form that avoids
float32 cancellation (``nig_log_marginal_change``), so the delta is more accurate than the difference of
two float32 full renders. An object larger than the prior allows cannot be evaluated on the windows:
the delta is then NaN (a Metropolis-Hastings step rejects it) and ``CacheUpdate.exact`` is false.

Under ``vmap`` the size switch becomes a select and every size is computed; a single chain pays for
its own window only.

**Moment grids.** Every function that reads ``image`` also takes a moment grid (``model.pixel_moments``:
per pixel the count ``n`` and the sums ``a, b`` of its observations about ``prior.centre``); a pixel that
changes owner then moves ``(n, a, b)`` instead of ``(1, z, z^2)``, and nothing else changes. The image
path is untouched (its programs and figures are the same as before).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.special import gammaln

from model.appearance import LOG_2PI, NormalInverseGamma, log_likelihood_known_gaussian
from model.pixel_moments import Observation, PixelMoments, grid_shape
from model.prior import ScenePrior, circumradius
from model.render import (ComponentStatistics, as_channels, background_grid, coverage,
                          num_background_tiles, owner_log_likelihoods, owner_map, pixel_centres, powered_statistics,
                          tile_index)
from model.scene import Scene
from model.types import Array, OwnerMap

FRONT_CANDIDATES = 2
"""Candidates tested together in a window's first pass (most windows meet one or two objects)."""

CANDIDATE_CHUNK = 2
"""Candidates per further pass over a window (a crowded window)."""

STATS_COMPONENTS = 2
"""Non-background components whose moved statistics a window sums in its first pass."""

STATS_CHUNK = 2
"""Components per further statistics pass."""

NUM_WINDOWS = 4
"""Old and new boxes of at most two changed slots."""

_EMPTY = (1 << 28, -(1 << 28), 1 << 28, -(1 << 28))  # an empty box that unions and overlap tests ignore


class LikelihoodCache(NamedTuple):
    """What a chain keeps to evaluate local changes.

    owner : (H, W) int32 owner map (slot index, ``capacity`` for background).
    stats : per-component sufficient statistics (``C + T`` components: slots, then the ``T`` background
        tiles, ``T = 1`` without tiles).
    component_log_lik : (C + T,) log marginal per component.
    log_likelihood : scalar, the sum of ``component_log_lik``.
    """

    owner: OwnerMap
    stats: ComponentStatistics
    component_log_lik: Array
    log_likelihood: Array


class CacheUpdate(NamedTuple):
    """What ``commit`` writes into the cache if the change is accepted.

    stats : per-component statistics of ``new_scene``.
    component_log_lik : (C + T,) log marginals of ``new_scene``.
    log_likelihood : scalar log likelihood of ``new_scene``.
    starts : (4, 2) int32 top-left ``(row, col)`` of each window's block (blocks of the largest window
        size ``(Mh, Mw)`` of ``window_classes``, inside the image).
    region : (4, Mh, Mw) bool, the block pixels this update owns (disjoint across windows).
    owner : (4, Mh, Mw) int32 new owners in each block where ``region``, -1 elsewhere.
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


def changed_boxes(prior: ScenePrior, scene: Scene, new_boxes: Array, slots: Array, shape: tuple[int, int]) -> Array:
    """``(4, 4)`` boxes ``B_a, B_b, B'_a, B'_b``: the old (in ``scene``) and new (rows of ``new_boxes``, the
    new scene's ``bounding_boxes``) box of each changed slot; slot ``b``'s are empty for a one-object change."""
    slots = jnp.asarray(slots, jnp.int32).reshape(2)
    two = slots[0] != slots[1]
    old = bounding_boxes(prior, Scene(*(field[slots] for field in scene)), shape)
    new = new_boxes[slots]
    empty = jnp.array([1, 0, 1, 0], jnp.int32)
    return jnp.stack([old[0], jnp.where(two, old[1], empty), new[0], jnp.where(two, new[1], empty)])


def _box_is_empty(box: Array) -> Array:
    return (box[..., 0] > box[..., 1]) | (box[..., 2] > box[..., 3])


def _in_boxes(boxes: Array, rows: Array, cols: Array) -> Array:
    """``(B, Lh, Lw)``: whether each window pixel lies in each box."""
    rin = (rows[None] >= boxes[:, 0:1]) & (rows[None] <= boxes[:, 1:2])
    cin = (cols[None] >= boxes[:, 2:3]) & (cols[None] <= boxes[:, 3:4])
    return rin[:, :, None] & cin[:, None, :]


def window_classes(prior: ScenePrior, shape: tuple[int, int]) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Window sizes ``(h, w)``: for windows that may hold a union of boxes, and for single-box windows.

    Sides grow by 8 pixels (by a quarter above 64) from 8 to one step beyond the largest box
    (``window_shape``), clipped to the image; the last is the largest window. A window holding a single
    box (the new box of a far move, windows 1 and 3) is rarer: it gets two sizes, 24 and the largest
    box, which keeps the compiled program small.
    """
    lh, lw = window_shape(prior, shape)
    side = max(lh, lw)
    sides, s = [], 8
    while True:
        sides.append(s)
        if s >= side + 8:
            break
        s = s + 8 if s < 64 else int(math.ceil(s * 1.25 / 8) * 8)
    box_side = next(s for s in sides if s >= side)

    def clip(values):
        out = []
        for v in values:
            c = (min(v, shape[0]), min(v, shape[1]))
            if c not in out:
                out.append(c)
        return out

    return clip(sides), clip(sorted({min(24, box_side), box_side}))


def _normalised(boxes: Array) -> Array:
    """Empty boxes replaced by ``_EMPTY`` (so a union ignores them and they overlap nothing)."""
    return jnp.where(_box_is_empty(boxes)[..., None], jnp.array(_EMPTY, jnp.int32), boxes)


def _union(a: Array, b: Array) -> Array:
    return jnp.stack([jnp.minimum(a[0], b[0]), jnp.maximum(a[1], b[1]), jnp.minimum(a[2], b[2]), jnp.maximum(a[3], b[3])])


def _fits(box: Array, shape: tuple[int, int]) -> Array:
    return (box[0] > box[1]) | ((box[1] - box[0] + 1 <= shape[0]) & (box[3] - box[2] + 1 <= shape[1]))


def _window_rectangles(boxes: Array, largest: tuple[int, int]) -> Array:
    """``(4, 4)`` rectangles of the windows covering the four (normalised) changed boxes.

    ``boxes`` are ``B_a, B_b, B'_a, B'_b``. All in one window if their union fits ``largest``; else per
    slot ``B_s`` with ``B'_s`` when they fit together; else each box alone. Unused windows are empty.
    """
    ua, ub = _union(boxes[0], boxes[2]), _union(boxes[1], boxes[3])
    uall = _union(ua, ub)
    fa, fb, fall = _fits(ua, largest), _fits(ub, largest), _fits(uall, largest)
    empty = jnp.array(_EMPTY, jnp.int32)
    return jnp.stack([jnp.where(fall, uall, jnp.where(fa, ua, boxes[0])),
                      jnp.where(fall | fa, empty, boxes[2]),
                      jnp.where(fall, empty, jnp.where(fb, ub, boxes[1])),
                      jnp.where(fall | fb, empty, boxes[3])])


def _class_index(rect: Array, classes: list[tuple[int, int]]) -> Array:
    """1 + the index of the smallest size in ``classes`` holding ``rect``; 0 for an empty rectangle."""
    rh, rw = rect[1] - rect[0] + 1, rect[3] - rect[2] + 1
    index = jnp.int32(0)
    for q in range(len(classes) - 1, -1, -1):
        index = jnp.where((rh <= classes[q][0]) & (rw <= classes[q][1]), q + 1, index)
    return jnp.where((rh <= 0) | (rw <= 0), 0, index)


def _front(prior: ScenePrior, scene: Scene, ids: Array, px: Array, py: Array, best_depth: Array,
           best_slot: Array) -> tuple[Array, Array]:
    """Fold the objects ``ids`` (ascending slots; ``capacity`` pads) into the front-most owner so far.

    A strict ``<`` on depth keeps the earlier, smaller slot on ties: the full render's argmin rule.
    """
    sub = Scene(*(field[ids] for field in scene))
    cover = coverage(prior, sub, px, py)
    for q in range(ids.shape[0]):  # a few candidates, unrolled at trace time
        better = cover[q] & (sub.depth[q] < best_depth)
        best_depth = jnp.where(better, sub.depth[q], best_depth)
        best_slot = jnp.where(better, ids[q], best_slot)
    return best_depth, best_slot


def _moved_statistics(ids: Array, old: Array, new: Array, z: Array) -> Array:
    """``(len(ids), 1 + 2 Ch)``: ``sum (1[new = c] - 1[old = c]) (1, z, z^2)`` for each component ``c``.

    One reduction per statistic over the window: XLA on CPU runs separate plain sums faster than one
    one-hot matrix product, scatter or multi-output reduction.
    """
    channels = [z[..., c] for c in range(z.shape[-1])]
    rows = []
    for q in range(ids.shape[0]):
        d = (new == ids[q]).astype(z.dtype) - (old == ids[q]).astype(z.dtype)
        # scalar sums, one per statistic and channel (a reduction to a channel vector runs slower)
        rows.append(jnp.stack([jnp.sum(d)] + [jnp.sum(d * zc) for zc in channels]
                              + [jnp.sum(d * zc * zc) for zc in channels]))
    return jnp.stack(rows)


def _moved_moments(ids: Array, old: Array, new: Array, m: Array) -> Array:
    """``(len(ids), S)``: ``sum (1[new = c] - 1[old = c]) m`` for each component ``c``, ``m`` the window's
    ``(h, w, S)`` per-pixel moments ``(n, a, b)`` (``_moved_statistics`` with ``(1, z, z^2)`` replaced)."""
    rows = []
    for q in range(ids.shape[0]):
        d = (new == ids[q]).astype(m.dtype) - (old == ids[q]).astype(m.dtype)
        rows.append(jnp.stack([jnp.sum(d * m[..., k]) for k in range(m.shape[-1])]))
    return jnp.stack(rows)


def _moment_stack(moments: PixelMoments) -> Array:
    """``(H, W, 1 + 2 Ch)``: a moment grid's ``(n, a, b)`` stacked per pixel, the windows' slicing source."""
    return jnp.concatenate([moments.count[..., None], moments.s1, moments.s2], axis=-1).astype(jnp.float32)


def _moved_background(prior: ScenePrior, shape: tuple[int, int], rows: Array, cols: Array, old: Array, new: Array,
                      z: Array, capacity: int, moments: bool = False) -> Array:
    """``(T, 1 + 2 Ch)``: ``sum (1[new = bg] - 1[old = bg]) (1, z, z^2)`` over the window's pixels of each
    background tile (``rows``/``cols``: the window's ``(h,)``/``(w,)`` image rows and columns, consecutive);
    with ``moments``, ``z`` is the window's ``(h, w, 1 + 2 Ch)`` moment stack and those are summed.

    A window of ``h`` rows meets at most ``(h - 1) // s + 2`` tile rows (``s`` the tile side), so the sums
    are grouped by local tile row and column with two small one-hot products and scattered into the
    ``T`` tiles (local tiles past the grid's edge are dropped).
    """
    s = prior.background_tile
    grid_rows, grid_cols = background_grid(prior, shape)
    tiles = grid_rows * grid_cols
    kr = min((rows.shape[0] - 1) // s + 2, grid_rows)
    kc = min((cols.shape[0] - 1) // s + 2, grid_cols)
    tr0, tc0 = rows[0] // s, cols[0] // s
    row_hot = jax.nn.one_hot(rows // s - tr0, kr, dtype=z.dtype)  # (h, kr)
    col_hot = jax.nn.one_hot(cols // s - tc0, kc, dtype=z.dtype)  # (w, kc)
    d = (new == capacity).astype(z.dtype) - (old == capacity).astype(z.dtype)
    if moments:
        values = jnp.moveaxis(d[..., None] * z, -1, 0)  # (1 + 2 Ch, h, w)
    else:
        values = jnp.concatenate([d[None], jnp.moveaxis(d[..., None] * z, -1, 0),
                                  jnp.moveaxis(d[..., None] * z * z, -1, 0)])  # (1 + 2 Ch, h, w)
    grouped = jnp.einsum("ra,src,cb->abs", row_hot, values, col_hot).reshape(kr * kc, -1)
    tr = tr0 + jnp.arange(kr)[:, None]
    tc = tc0 + jnp.arange(kc)[None, :]
    ids = jnp.where((tr < grid_rows) & (tc < grid_cols), tr * grid_cols + tc, tiles).reshape(-1)
    return jnp.zeros((tiles, grouped.shape[-1]), z.dtype).at[ids].add(grouped, mode="drop")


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
                                    ds2: Array, background_rows: int = 1) -> Array:
    """``(C + T,)`` change of each component's log marginal when its statistics change by ``(dn, ds1, ds2)``,
    the last ``T = background_rows`` being background components, under the prior's likelihood power
    (``model.render.powered_statistics``: statistics and changes scale alike)."""
    power = prior.likelihood_power
    if power != 1.0:
        stats = powered_statistics(prior, stats)
        dn, ds1, ds2 = dn * power, ds1 * power, ds2 * power
    n, ddn = stats.n[:, None], dn[:, None]
    k = stats.n.shape[0] - int(background_rows)
    obj = nig_log_marginal_change(n[:k], stats.s1[:k], stats.s2[:k], ddn[:k], ds1[:k], ds2[:k],
                                  prior.appearance, prior.centre)
    bg = prior.background
    if isinstance(bg, NormalInverseGamma):
        back = nig_log_marginal_change(n[k:], stats.s1[k:], stats.s2[k:], ddn[k:], ds1[k:], ds2[k:], bg, prior.centre)
    else:
        # The known-Gaussian log likelihood is linear in the statistics: its change is its value at the change.
        back = log_likelihood_known_gaussian(ddn[k:], ds1[k:], ds2[k:], bg.mean, bg.sd, prior.centre)
    return jnp.concatenate([jnp.sum(obj, axis=-1), jnp.sum(back, axis=-1)])


def fixed_window_change(prior: ScenePrior, image: Observation, cache: LikelihoodCache, new_owner_fn, box: Array,
                        shape: tuple[int, int]) -> Array:
    """``log p(image | new) - log p(image | old)`` for an edit whose pixels all lie in ``box``, on one window.

    One fixed-size window (``window_shape``, which holds the box of any object the prior allows) is cut
    out around ``box`` (``(4,)`` int32 ``r0, r1, c0, c1``); its old owners come from ``cache.owner`` and its
    new ones from ``new_owner_fn(px, py, old_owner)`` (pixel centres and old owners of the window, each
    ``(Lh, Lw)``). Owners outside ``box`` must not change, so

        delta = sum_c [log m(stats_c + d_c) - log m(stats_c)],
        d_c = sum_{pixels p of the window} (1[new_p = c] - 1[old_p = c]) (1, z_p, z_p^2),

    with ``component_log_likelihood_change`` (no float32 cancellation). Unlike ``evaluate_change`` (a
    ``lax.switch`` over window sizes and culled candidate loops, costly to compile) this is one window size
    and plain reductions over a one-hot of all components: it compiles in about a second, for callers that
    score many edits of one scene (``experiments.greedy_start``). NaN if ``box`` does not fit the window.
    A moment grid moves ``(n, a, b)`` (module docstring).
    """
    moments = isinstance(image, PixelMoments)
    img = _moment_stack(image) if moments else as_channels(image)
    h, w = shape
    lh, lw = window_shape(prior, shape)
    r0, r1, c0, c1 = box[0], box[1], box[2], box[3]
    fits = (r1 - r0 < lh) & (c1 - c0 < lw)
    row0, col0 = jnp.clip(r0, 0, h - lh), jnp.clip(c0, 0, w - lw)
    old = lax.dynamic_slice(cache.owner, (row0, col0), (lh, lw)).reshape(-1)
    px, py = pixel_centres((lh, lw), row0, col0)
    new = new_owner_fn(px, py, old.reshape(lh, lw)).reshape(-1)
    z = lax.dynamic_slice(img, (row0, col0, 0), (lh, lw, img.shape[-1])).reshape(lh * lw, -1)
    if not moments:
        z = z - prior.centre
    components = cache.stats.n.shape[0]
    tiles = num_background_tiles(prior, shape)
    if tiles > 1:  # background pixels belong to their tile's component
        capacity = components - tiles
        tile = tile_index(prior, shape, row0 + jnp.arange(lh), col0 + jnp.arange(lw)).reshape(-1)
        old = jnp.where(old >= capacity, capacity + tile, old)
        new = jnp.where(new >= capacity, capacity + tile, new)
    moved = (jax.nn.one_hot(new, components, dtype=jnp.float32) - jax.nn.one_hot(old, components, dtype=jnp.float32)).T
    if moments:
        ch = (img.shape[-1] - 1) // 2
        summed = moved @ z
        change = component_log_likelihood_change(prior, cache.stats, summed[:, 0], summed[:, 1:1 + ch],
                                                 summed[:, 1 + ch:], tiles)
    else:
        change = component_log_likelihood_change(prior, cache.stats, jnp.sum(moved, axis=1), moved @ z,
                                                 moved @ (z * z), tiles)
    return jnp.where(fits, jnp.sum(change), jnp.nan)


def init_cache(prior: ScenePrior, scene: Scene, image: Observation) -> LikelihoodCache:
    """Render ``scene`` on ``image`` (or a moment grid) in full."""
    owner = owner_map(prior, scene, grid_shape(image))
    stats, comp = owner_log_likelihoods(prior, owner, image, scene.active.shape[0])
    return LikelihoodCache(owner, stats, comp, jnp.sum(comp))


def evaluate_change(prior: ScenePrior, image: Observation, scene: Scene, new_scene: Scene, cache: LikelihoodCache,
                    slots: Array) -> tuple[Array, CacheUpdate]:
    """``log p(image | new_scene) - log p(image | scene)`` on windows, and the update ``commit`` applies.

    ``new_scene`` must differ from ``scene`` only in ``slots`` (``(2,)`` int32; ``slots[0] == slots[1]``
    for a one-object change). Cost: one to four windows, each the smallest size class holding its boxes,
    with culled candidates; independent of the image size and of the number of objects. A moment grid
    moves ``(n, a, b)`` (module docstring).
    """
    moments = isinstance(image, PixelMoments)
    img = _moment_stack(image) if moments else as_channels(image)
    shape = img.shape[:2]
    h, w = shape
    ch = (img.shape[-1] - 1) // 2 if moments else img.shape[-1]
    num_stats = 1 + 2 * ch
    lh, lw = window_shape(prior, shape)
    classes, single_classes = window_classes(prior, shape)
    mh, mw = classes[-1]
    capacity = scene.active.shape[0]
    num_components = capacity + 1
    tiles = num_background_tiles(prior, shape)
    slots = jnp.asarray(slots, jnp.int32).reshape(2)

    new_boxes = bounding_boxes(prior, new_scene, shape)
    boxes = changed_boxes(prior, scene, new_boxes, slots, shape)
    is_empty = _box_is_empty(boxes)
    fits = is_empty | ((boxes[:, 1] - boxes[:, 0] + 1 <= lh) & (boxes[:, 3] - boxes[:, 2] + 1 <= lw))
    exact = jnp.all(fits)
    boxes = _normalised(boxes)
    rects = _window_rectangles(boxes, (mh, mw))

    # Candidates: active objects of new_scene whose boxes meet a changed box (ascending slots, padded
    # with ``capacity``, an inactive row). Components: those and the changed slots (old owners).
    all_boxes = _normalised(new_boxes)
    meets = jnp.any((all_boxes[:, None, 0] <= boxes[None, :, 1]) & (all_boxes[:, None, 1] >= boxes[None, :, 0])
                    & (all_boxes[:, None, 2] <= boxes[None, :, 3]) & (all_boxes[:, None, 3] >= boxes[None, :, 2]),
                    axis=1)
    slot_index = jnp.arange(capacity)
    candidate = new_scene.active & meets
    component = candidate | (slot_index == slots[0]) | (slot_index == slots[1])
    num_candidates, num_listed = jnp.sum(candidate), jnp.sum(component)
    pad = max(CANDIDATE_CHUNK, STATS_CHUNK)
    candidate_ids = jnp.nonzero(candidate, size=capacity + pad, fill_value=capacity)[0].astype(jnp.int32)
    # padding one past the background: matches no owner and is dropped by the scatter
    component_ids = jnp.nonzero(component, size=capacity + pad, fill_value=num_components)[0].astype(jnp.int32)
    padded = Scene(*(jnp.concatenate([field, field[:1]]) for field in new_scene[:-1]),
                   active=jnp.concatenate([new_scene.active, jnp.zeros((1,), bool)]))

    def window(i: int, wh: int, ww: int):
        r0 = jnp.clip(rects[i, 0], 0, h - wh)
        c0 = jnp.clip(rects[i, 2], 0, w - ww)
        rows = r0 + jnp.arange(wh, dtype=jnp.int32)
        cols = c0 + jnp.arange(ww, dtype=jnp.int32)
        in_rect = _in_boxes(rects[:i + 1], rows, cols)
        region = jnp.any(_in_boxes(boxes, rows, cols), axis=0) & in_rect[i]
        if i:
            region = region & ~jnp.any(in_rect[:i], axis=0)
        cached = lax.dynamic_slice(cache.owner, (r0, c0), (wh, ww))
        px, py = pixel_centres((wh, ww), r0, c0)

        first = FRONT_CANDIDATES
        best = _front(prior, padded, candidate_ids[:first], px, py, jnp.full((wh, ww), jnp.inf, jnp.float32),
                      jnp.full((wh, ww), capacity, jnp.int32))

        def more_candidates(carry):
            j, best_depth, best_slot = carry
            ids = lax.dynamic_slice(candidate_ids, (first + j * CANDIDATE_CHUNK,), (CANDIDATE_CHUNK,))
            return (j + 1, *_front(prior, padded, ids, px, py, best_depth, best_slot))

        _, _, owner = lax.while_loop(lambda c: first + c[0] * CANDIDATE_CHUNK < num_candidates, more_candidates,
                                     (jnp.int32(0), *best))
        owner = jnp.where(region, owner, cached)
        if moments:
            z = lax.dynamic_slice(img, (r0, c0, 0), (wh, ww, num_stats))
            moved_of = lambda ids: _moved_moments(ids, cached, owner, z)  # noqa: E731
        else:
            z = lax.dynamic_slice(img, (r0, c0, 0), (wh, ww, ch)) - prior.centre
            moved_of = lambda ids: _moved_statistics(ids, cached, owner, z)  # noqa: E731

        listed = STATS_COMPONENTS
        ids = component_ids[:listed]
        moved = jnp.zeros((num_components, num_stats), jnp.float32).at[ids].add(moved_of(ids), mode="drop")

        def more_components(carry):
            j, moved = carry
            ids = lax.dynamic_slice(component_ids, (listed + j * STATS_CHUNK,), (STATS_CHUNK,))
            return j + 1, moved.at[ids].add(moved_of(ids), mode="drop")

        _, moved = lax.while_loop(lambda c: listed + c[0] * STATS_CHUNK < num_listed, more_components,
                                  (jnp.int32(0), moved))
        moved_tiles = (_moved_background(prior, shape, rows, cols, cached, owner, z, capacity, moments) if tiles > 1
                       else jnp.zeros((tiles, num_stats), jnp.float32))
        # Store the window in a block of the largest size, placed inside the image.
        br, bc = jnp.minimum(r0, h - mh), jnp.minimum(c0, w - mw)
        block = lax.dynamic_update_slice(jnp.full((mh, mw), -1, jnp.int32), jnp.where(region, owner, -1),
                                         (r0 - br, c0 - bc))
        return jnp.stack([br, bc]), block, moved, moved_tiles

    def skipped():
        return (jnp.zeros((2,), jnp.int32), jnp.full((mh, mw), -1, jnp.int32),
                jnp.zeros((num_components, num_stats), jnp.float32), jnp.zeros((tiles, num_stats), jnp.float32))

    results = []
    for i in range(NUM_WINDOWS):  # unrolled at trace time; each window switches on its size class
        # Window 0 may hold a union of boxes; window 2 one of slot b's (rarer: two slots apart); 1 and 3 a box.
        sizes = classes if i == 0 else single_classes
        if i == 2 and classes[-1] not in sizes:
            sizes = sizes + classes[-1:]
        index = jnp.where(exact, _class_index(rects[i], sizes), 0)
        results.append(lax.switch(index, [skipped] + [lambda i=i, s=s: window(i, *s) for s in sizes]))
    starts = jnp.stack([r[0] for r in results])
    owners = jnp.stack([r[1] for r in results])
    moved = sum(r[2] for r in results)
    if tiles > 1:
        moved = jnp.concatenate([moved[:capacity], sum(r[3] for r in results)])
    else:
        # The background gains what the objects lose: pixels and their sums are conserved.
        moved = moved.at[capacity].set(-jnp.sum(moved[:capacity], axis=0))
    dn, ds1, ds2 = moved[:, 0], moved[:, 1:1 + ch], moved[:, 1 + ch:]
    comp_change = component_log_likelihood_change(prior, cache.stats, dn, ds1, ds2, tiles)
    delta = jnp.where(exact, jnp.sum(comp_change), jnp.nan)
    stats = ComponentStatistics(cache.stats.n + dn, cache.stats.s1 + ds1, cache.stats.s2 + ds2)
    update = CacheUpdate(stats=stats, component_log_lik=cache.component_log_lik + comp_change,
                         log_likelihood=cache.log_likelihood + delta, starts=starts, region=owners >= 0,
                         owner=owners, exact=exact)
    return delta, update


def commit(cache: LikelihoodCache, update: CacheUpdate, accept: Array) -> LikelihoodCache:
    """The updated cache where ``accept`` (and the update is exact), else ``cache``."""
    ok = jnp.asarray(accept) & update.exact
    owner = cache.owner
    mh, mw = update.owner.shape[-2:]
    for i in range(update.starts.shape[0]):  # the four windows, unrolled at trace time; regions are disjoint
        start = (update.starts[i, 0], update.starts[i, 1])
        current = lax.dynamic_slice(owner, start, (mh, mw))
        owner = lax.dynamic_update_slice(owner, jnp.where(ok & update.region[i], update.owner[i], current), start)
    pick = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
    return LikelihoodCache(owner=owner, stats=jax.tree_util.tree_map(pick, update.stats, cache.stats),
                           component_log_lik=pick(update.component_log_lik, cache.component_log_lik),
                           log_likelihood=pick(update.log_likelihood, cache.log_likelihood))
