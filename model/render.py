"""Full rendering: which object each pixel shows, per-object sufficient statistics, the log likelihood.

Report eq. 3 with the colour parameters integrated out: given the scene, every pixel is owned by the
front-most active object whose shape covers its centre (smallest ``depth``), or by the background
``nu_0``. Pixels of different owners are independent, and each owner's pixels have a closed-form NIG
marginal, so

    log p(y | scene) = sum_{k = 0..K} log m(n_k, s1_k, s2_k),

a sum over components of the marginal of their sufficient statistics (``model.appearance``).

**Power likelihood.** With ``prior.likelihood_power = beta < 1`` the pixel likelihood is raised to
``beta`` before the colours are integrated out: for a Gaussian owner,
``prod_i N(y_i | mu, s2)^beta = (2 pi s2)^(-beta n / 2) exp(-beta sum_i (y_i - mu)^2 / (2 s2))`` is the
likelihood of ``beta n`` pixels with statistics ``beta (s1, s2)``, so

    log int p(y_k | mu, s2)^beta dNIG(mu, s2) = log m(beta n_k, beta s1_k, beta s2_k)

exactly (and a known-Gaussian background's log likelihood, linear in its statistics, is multiplied by
``beta``). ``beta = 1`` is the model above. Component
``c < capacity`` is slot ``c``; component ``capacity`` is the background. A full render costs
``O(capacity * H * W)``: it is for initialisation and tests; moves use ``model.window``.

**Background tiles.** With ``prior.background_tile = s > 0`` the image is cut into a fixed grid of
``T = ceil(H / s) ceil(W / s)`` tiles and the background pixels of tile ``t`` form their own component
``capacity + t`` with the background prior, so

    log p(y | scene) = sum_{k < capacity} log m(stats_k) + sum_{t < T} log m(stats of background pixels in t).

The owner map is unchanged (a background pixel's owner is ``capacity``); its component is
``capacity + tile(pixel)`` (``background_segments``). ``s = 0`` is one tile: the model above.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from model.appearance import NormalInverseGamma, log_likelihood_known_gaussian, log_marginal_nig
from model.pixel_moments import Observation, PixelMoments, grid_shape
from model.prior import ScenePrior, inside
from model.scene import Scene
from model.types import Array, Image, OwnerMap


class ComponentStatistics(NamedTuple):
    """Sufficient statistics per component (slots ``0..C-1``, background ``C``).

    n : (C + 1,) pixel counts.
    s1 : (C + 1, Ch) sums of ``y - centre``.
    s2 : (C + 1, Ch) sums of ``(y - centre)^2``.
    """

    n: Array
    s1: Array
    s2: Array


def as_channels(image: Image) -> Array:
    """View a grey ``(H, W)`` or colour ``(H, W, Ch)`` image as ``(H, W, Ch)`` float32."""
    image = jnp.asarray(image, jnp.float32)
    return image[..., None] if image.ndim == 2 else image


def pixel_centres(shape: tuple[int, int], row0: Array | int = 0, col0: Array | int = 0) -> tuple[Array, Array]:
    """Centres ``(px, py)`` of the pixels of an ``(h, w)`` block whose top-left pixel is ``(row0, col0)``."""
    h, w = shape
    px = (jnp.arange(w, dtype=jnp.float32) + 0.5 + col0)[None, :]
    py = (jnp.arange(h, dtype=jnp.float32) + 0.5 + row0)[:, None]
    return px, py


def coverage(prior: ScenePrior, scene: Scene, px: Array, py: Array) -> Array:
    """``(C, ...)`` bool: whether each active object covers each pixel centre ``(px, py)``."""
    ca, sa = jnp.cos(scene.angle), jnp.sin(scene.angle)
    expand = (slice(None),) + (None,) * jnp.broadcast_shapes(px.shape, py.shape).__len__()
    dx, dy = px[None] - scene.x[expand], py[None] - scene.y[expand]
    # (u, v) = R(-angle) (p - centre)
    u = ca[expand] * dx + sa[expand] * dy
    v = -sa[expand] * dx + ca[expand] * dy
    hit = inside(prior, scene.kind[expand], u, v, scene.size[expand], scene.size2[expand])
    return hit & scene.active[expand]


def owner_from_coverage(cover: Array, depth: Array) -> Array:
    """Owner index per pixel: the covering slot with the smallest depth, or ``C`` (background)."""
    capacity = cover.shape[0]
    expand = (slice(None),) + (None,) * (cover.ndim - 1)
    keyed = jnp.where(cover, depth[expand], jnp.inf)
    front = jnp.argmin(keyed, axis=0).astype(jnp.int32)
    return jnp.where(jnp.any(cover, axis=0), front, capacity)


def owner_map(prior: ScenePrior, scene: Scene, shape: tuple[int, int]) -> OwnerMap:
    """``(H, W)`` int32 owner of every pixel of the image."""
    px, py = pixel_centres(shape)
    return owner_from_coverage(coverage(prior, scene, px, py), scene.depth)


def background_grid(prior: ScenePrior, shape: tuple[int, int]) -> tuple[int, int]:
    """``(rows, cols)`` of the background tile grid: ``ceil(H / s), ceil(W / s)``, ``(1, 1)`` for ``s = 0``."""
    s = prior.background_tile
    if s <= 0:
        return 1, 1
    return -(-int(shape[0]) // s), -(-int(shape[1]) // s)


def num_background_tiles(prior: ScenePrior, shape: tuple[int, int]) -> int:
    """``T``, the number of background components (1 without tiles)."""
    rows, cols = background_grid(prior, shape)
    return rows * cols


def tile_index(prior: ScenePrior, shape: tuple[int, int], rows: Array, cols: Array) -> Array:
    """``(h, w)`` int32 background tile ``(r // s) * grid_cols + c // s`` of the pixels at ``rows`` (``(h,)``
    int) and ``cols`` (``(w,)`` int) of an image of shape ``shape``; all 0 without tiles."""
    rows, cols = jnp.asarray(rows, jnp.int32), jnp.asarray(cols, jnp.int32)
    s = prior.background_tile
    if s <= 0:
        return jnp.zeros((rows.shape[0], cols.shape[0]), jnp.int32)
    grid_cols = background_grid(prior, shape)[1]
    return (rows // s)[:, None] * grid_cols + (cols // s)[None, :]


def background_segments(prior: ScenePrior, owner: OwnerMap, capacity: int) -> Array:
    """``(H, W)`` int32 component of every pixel: its owner for object pixels, ``capacity + tile`` for
    background pixels (owner ``capacity``), so that ``component_statistics`` over ``capacity + T``
    components gives every tile's background statistics."""
    h, w = owner.shape
    if prior.background_tile <= 0:
        return owner
    tiles = tile_index(prior, (h, w), jnp.arange(h), jnp.arange(w))
    return jnp.where(owner >= capacity, owner + tiles, owner)


def component_statistics(owner: OwnerMap, image: Observation, num_components: int, centre: float) -> ComponentStatistics:
    """Per-owner ``(n, s1, s2)`` via segment sums over the flattened image; for a moment grid
    (``model.pixel_moments``, accumulated about ``centre``) the sums of its pixels' moments."""
    seg = owner.reshape(-1)
    if isinstance(image, PixelMoments):
        ch = image.s1.shape[-1]
        return ComponentStatistics(
            jax.ops.segment_sum(image.count.reshape(-1), seg, num_segments=num_components),
            jax.ops.segment_sum(image.s1.reshape(-1, ch), seg, num_segments=num_components),
            jax.ops.segment_sum(image.s2.reshape(-1, ch), seg, num_segments=num_components))
    y = as_channels(image)
    z = y.reshape(-1, y.shape[-1]) - centre
    n = jax.ops.segment_sum(jnp.ones_like(seg, jnp.float32), seg, num_segments=num_components)
    s1 = jax.ops.segment_sum(z, seg, num_segments=num_components)
    s2 = jax.ops.segment_sum(z * z, seg, num_segments=num_components)
    return ComponentStatistics(n, s1, s2)


def powered_statistics(prior: ScenePrior, stats: ComponentStatistics) -> ComponentStatistics:
    """``beta (n, s1, s2)`` with ``beta = prior.likelihood_power``: the statistics whose plain marginal is the
    power likelihood's (module docstring); ``stats`` itself for ``beta = 1``."""
    power = prior.likelihood_power
    if power == 1.0:
        return stats
    return ComponentStatistics(stats.n * power, stats.s1 * power, stats.s2 * power)


def component_log_likelihood(prior: ScenePrior, stats: ComponentStatistics, background_rows: int = 1) -> Array:
    """``(C + T,)`` log marginal of each component's pixels (channels summed); the ``T = background_rows``
    background tiles last; under the prior's likelihood power (module docstring)."""
    stats = powered_statistics(prior, stats)
    n = stats.n[:, None]
    k = stats.n.shape[0] - int(background_rows)
    obj = jnp.sum(log_marginal_nig(n[:k], stats.s1[:k], stats.s2[:k], prior.appearance, prior.centre), axis=-1)
    bg = prior.background
    if isinstance(bg, NormalInverseGamma):
        back = log_marginal_nig(n[k:], stats.s1[k:], stats.s2[k:], bg, prior.centre)
    else:
        back = log_likelihood_known_gaussian(n[k:], stats.s1[k:], stats.s2[k:], bg.mean, bg.sd, prior.centre)
    return jnp.concatenate([obj, jnp.sum(back, axis=-1)])


def owner_log_likelihoods(prior: ScenePrior, owner: OwnerMap, image: Observation,
                          capacity: int) -> tuple[ComponentStatistics, Array]:
    """The statistics and ``(C + T,)`` log marginals of the components of ``owner`` (slots, then the ``T``
    background tiles: ``background_segments``) on an image or a moment grid."""
    tiles = num_background_tiles(prior, grid_shape(image))
    stats = component_statistics(background_segments(prior, owner, capacity), image, capacity + tiles, prior.centre)
    return stats, component_log_likelihood(prior, stats, tiles)


def log_likelihood(prior: ScenePrior, scene: Scene, image: Observation) -> Array:
    """``log p(image | scene)`` by a full render (report eq. 3, colour parameters integrated out), raised to
    the prior's likelihood power; of a moment grid's observations (``model.pixel_moments``) for one."""
    owner = owner_map(prior, scene, grid_shape(image))
    return jnp.sum(owner_log_likelihoods(prior, owner, image, scene.active.shape[0])[1])
