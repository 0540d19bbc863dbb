"""Local resampling of the world map: exchange objects between particles block by block.

Why (report §5, Rebeschini & van Handel 2015)
---------------------------------------------
A particle's weight is a product over the whole world. Once a region has left the field of view its
objects are frozen, yet every later global resampling keeps copying whole particles, so the map of old
regions collapses onto one or two ancestral lines, with the errors those lines happened to make. Where
the likelihood factorises over regions, each region can instead be resampled with its own, *local*
weight (the block particle filter): a particle's region ``b`` may then come from a different ancestor
than its region ``b'``, so the population keeps the best version of every region, and the local
weights, being products over fewer terms, have a far larger ESS.

Blocks and local weights
------------------------
The world is cut into ``G x G`` square blocks of side ``B`` (a fixed grid centred on frame 0). An
object belongs to the block holding its centre; only *retired* blocks are exchanged -- blocks that no
lag frame of any particle touches (their objects are frozen and no future frame sees them) -- and only
objects whose disc lies inside their block (objects crossing a border stay with their particle). With
every colour integrated out, an object ``j`` with accumulated statistics ``S_j`` changes the collapsed
likelihood, against leaving its pixels to the background ``S_0``, by

    e_j = log m(S_j) - [log m(S_0 + S_j) - log m(S_0)]     (its pixels' evidence for "object"),

and its Poisson-process prior by ``log(Lambda f(nu_j))``. Block ``b``'s local log weight of particle ``i``
is the sum of these over its objects in ``b`` (``S_0`` one reference background for all particles, the
cleanest: otherwise an object missing elsewhere inflates a particle's background and leaks into every
block's weight): the log likelihood ratio of the block's pixels under its
objects against an empty block (exact when the block's objects do not overlap other blocks' objects and
``S_0`` is common), plus the block's prior. Per block, ancestors are drawn by systematic resampling from
the local weights and the block's objects (with their statistics) are copied; each particle's
background statistics are then its own total minus its new objects' (pixel totals are the same in
every particle up to its poses).

What it is: the block filter's trade of a small bias (the block approximation; objects' statistics
were accumulated under the donor's poses) for a large gain in variance and diversity, applied where the
factorisation is nearly exact. ``tests/test_local_resampling.py`` shows the gain against plain
resampling: ESS, map F1 and diversity.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from kernels.ess import ess_from_log_weights
from kernels.resampling import systematic
from model.appearance import NormalInverseGamma, log_likelihood_known_gaussian, log_marginal_nig
from model.prior import ScenePrior, circumradius, log_object_density
from model.render import ComponentStatistics
from model.scene import Scene
from model.types import Array, PRNGKey
from model.window import nig_log_marginal_change


class BlockGrid(NamedTuple):
    """A square grid of blocks: ``origin`` (x0, y0) of block (0, 0), ``side`` B, ``count`` G per axis."""

    origin: tuple[float, float]
    side: float
    count: int


class LocalResamplingInfo(NamedTuple):
    """Diagnostics of one local resampling.

    block_ess : (G*G,) ESS of each block's local weights (N where a block holds no exchangeable object).
    exchanged : (G*G,) whether the block took part.
    overflow : some particle's new map did not fit its slots (objects beyond capacity were dropped).
    """

    block_ess: Array
    exchanged: Array
    overflow: Array


def default_grid(shape: tuple[int, int], side: float = 32.0, count: int = 16) -> BlockGrid:
    """``count x count`` blocks of ``side`` centred on frame 0's centre."""
    h, w = shape
    return BlockGrid((w / 2 - side * count / 2, h / 2 - side * count / 2), float(side), int(count))


def block_index(grid: BlockGrid, prior: ScenePrior, scene: Scene) -> Array:
    """(..., C) int32 block of each object's centre, ``-1`` when inactive, outside the grid, or when its
    disc crosses the block's border."""
    x0, y0 = grid.origin
    u = (scene.x - x0) / grid.side
    v = (scene.y - y0) / grid.side
    bx, by = jnp.floor(u), jnp.floor(v)
    r = circumradius(prior, scene.kind, scene.size, scene.size2) / grid.side
    inside = (u - bx >= r) & (bx + 1 - u >= r) & (v - by >= r) & (by + 1 - v >= r)
    ok = scene.active & inside & (bx >= 0) & (bx < grid.count) & (by >= 0) & (by < grid.count)
    return jnp.where(ok, (by * grid.count + bx).astype(jnp.int32), -1)


def object_evidence(prior: ScenePrior, stats: ComponentStatistics, reference: ComponentStatistics) -> Array:
    """(C,) ``e_j = log m(S_j) - [log m(S_0 + S_j) - log m(S_0)]`` per slot (module docstring) with the
    background statistics ``S_0`` of ``reference`` (leaves (C + 1, ...); its last entry is used); the
    bracket is computed cancellation-free (``model.window.nig_log_marginal_change``)."""
    n, s1, s2 = stats.n[:-1, None], stats.s1[:-1], stats.s2[:-1]
    own = jnp.sum(log_marginal_nig(n, s1, s2, prior.appearance, prior.centre), axis=-1)
    bg = prior.background
    if isinstance(bg, NormalInverseGamma):
        as_bg = nig_log_marginal_change(reference.n[-1], reference.s1[-1], reference.s2[-1], n, s1, s2, bg,
                                        prior.centre)
    else:
        as_bg = log_likelihood_known_gaussian(n, s1, s2, bg.mean, bg.sd, prior.centre)
    return jnp.where(stats.n[:-1] > 0, own - jnp.sum(as_bg, axis=-1), 0.0)


def block_log_weights(grid: BlockGrid, prior: ScenePrior, scene: Scene, stats: ComponentStatistics,
                      blocks: Array, reference: ComponentStatistics) -> Array:
    """(G*G,) one particle's local log weight per block: ``sum_{j in b} e_j + log Lambda f(nu_j)``."""
    # the marks' log density (type, sizes, angle, depth): log_object_density on a unit box, whose
    # location term is 0 there; the location's intensity is the rate Lambda
    prior_terms = log_object_density(prior, scene._replace(x=jnp.full_like(scene.x, 0.5),
                                                           y=jnp.full_like(scene.y, 0.5)), (1, 1))
    terms = object_evidence(prior, stats, reference) + prior_terms + math.log(prior.total_rate)
    num_blocks = grid.count * grid.count
    onehot = blocks[:, None] == jnp.arange(num_blocks)[None, :]
    return jnp.sum(jnp.where(onehot, terms[:, None], 0.0), axis=0)


def local_resample(key: PRNGKey, grid: BlockGrid, prior: ScenePrior, world: Scene, stats: ComponentStatistics,
                   retired: Array) -> tuple[Scene, ComponentStatistics, Array, LocalResamplingInfo]:
    """Exchange the objects of retired blocks between particles (module docstring).

    Parameters
    ----------
    world : (N, C) the particles' worlds.
    stats : the particles' frozen component statistics, leaves (N, C + 1, ...); the exchanged objects'
        statistics must all be frozen (retired blocks: no lag frame sees them).
    retired : (G*G,) bool, blocks no lag frame of any particle touches.

    Returns the new worlds, statistics, ``source`` (N, C, 2) the (particle, slot) each new slot came from
    (``-1`` for empty slots; apply it to any other per-slot leaf) and diagnostics.
    """
    num, cap = world.active.shape
    blocks = jax.vmap(lambda s: block_index(grid, prior, s))(world)
    blocks = jnp.where((blocks >= 0) & retired[jnp.maximum(blocks, 0)], blocks, -1)
    # One background for everybody: a particle missing an object elsewhere has a background inflated by
    # its pixels, which would leak into every block's weight; the cleanest background (smallest
    # per-pixel variance) is the common reference, so block weights depend on the block only.
    n0 = jnp.maximum(stats.n[:, -1], 1.0)
    var0 = jnp.sum(stats.s2[:, -1], axis=-1) / n0 - jnp.sum((stats.s1[:, -1] / n0[:, None]) ** 2, axis=-1)
    reference = jax.tree.map(lambda a: a[jnp.argmin(var0)], stats)
    logw = jax.vmap(lambda s, st, b: block_log_weights(grid, prior, s, st, b, reference))(world, stats, blocks)
    num_blocks = grid.count * grid.count
    keys = jax.random.split(key, num_blocks)
    ancestors = jax.vmap(lambda k, lw: systematic(k, jax.nn.softmax(lw), num), in_axes=(0, 1), out_axes=1)(keys, logw)
    block_ess = jax.vmap(ess_from_log_weights, in_axes=1)(logw)
    # object (k, j) goes to particle i iff it is i's own and not exchangeable, or exchangeable in block b
    # and particle i's ancestor for b is k
    own = (blocks < 0) & world.active  # (N, C)
    donor = ancestors[:, jnp.maximum(blocks, 0)]  # (N_i, N_k, C): ancestor of particle i for (k, j)'s block
    take = ((jnp.arange(num)[:, None, None] == jnp.arange(num)[None, :, None]) & own[None]) | (
        (blocks >= 0)[None] & (donor == jnp.arange(num)[None, :, None]))
    flat = take.reshape(num, num * cap)
    order = jnp.argsort(~flat, axis=1, stable=True)[:, :cap]  # first C selected sources, in source order
    selected = jnp.take_along_axis(flat, order, axis=1)
    overflow = jnp.any(jnp.sum(flat, axis=1) > cap)
    src_k, src_j = order // cap, order % cap
    new_world = jax.tree.map(lambda leaf: leaf[src_k, src_j], world)
    new_world = new_world._replace(active=selected)
    obj_stats = jax.tree.map(lambda leaf: jnp.where(
        selected.reshape(selected.shape + (1,) * (leaf.ndim - 2)), leaf[src_k, src_j], 0.0), stats)
    # background: own total minus the new objects' pixels
    total = jax.tree.map(lambda leaf: jnp.sum(leaf, axis=1), stats)
    bg = jax.tree.map(lambda tot, ob: tot - jnp.sum(ob, axis=1), total, obj_stats)
    new_stats = jax.tree.map(lambda ob, b: jnp.concatenate([ob, b[:, None]], axis=1), obj_stats, bg)
    source = jnp.where(selected[..., None], jnp.stack([src_k, src_j], axis=-1), -1)
    exchanged = jnp.any(blocks[:, :, None] == jnp.arange(num_blocks)[None, None, :], axis=(0, 1))
    info = LocalResamplingInfo(jnp.where(exchanged, block_ess, num), exchanged, overflow)
    return new_world, new_stats, source, info


def plain_resample(key: PRNGKey, world: Scene, stats: ComponentStatistics, log_weights: Array
                   ) -> tuple[Scene, ComponentStatistics]:
    """The baseline: whole particles resampled by their global weights (systematic)."""
    idx = systematic(key, jax.nn.softmax(log_weights), log_weights.shape[0])
    return jax.tree.map(lambda a: a[idx], world), jax.tree.map(lambda a: a[idx], stats)
