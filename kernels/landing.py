"""Where to crash-land: a Bayes decision from the flight filter's weighted particles.

Report §1: "reason about which obstacles would be least costly to crash into, should a controlled
crash landing become necessary". The decision is taken over the current view (optionally widened by
a margin), in the current frame's pixel coordinates, so the pose uncertainty enters through each
particle's own pose.

Pixel classes and costs
-----------------------
Particle ``i`` (normalised weight ``W_i``) carries a world scene ``X_i`` and a pose ``x_i``. The view
pixel ``p`` (centre ``(c + 0.5, r + 0.5)``) shows, under particle ``i``, the world point
``w_i(p) = (x, y)_i + R(heading_i)(p - c)`` (DESIGN.md); its class ``k_i(p)`` is the type of the
front-most object of ``X_i`` covering ``w_i(p)`` (``0..M-1``), else *background* (``M``) if some frame
has observed ``w_i(p)``, else *unknown* (``M + 1``). With the cost table ``c = (c_0..c_{M-1},
c_bg, c_unknown)`` (``model.landing_costs``) the pixel's cost is ``c_i(p) = c[k_i(p)]`` and the
posterior expected cost map is

    E[c(p)] = sum_i W_i c_i(p).

Landing discs
-------------
A landing at candidate centre ``q`` (a pixel centre) touches the disc ``B_r(q)``: the pixels whose
centres lie within ``r`` of ``q``. Candidates are the pixel centres whose disc fits in the region
(``floor(r)`` pixels from every edge). Per particle the disc's cost is

    D_i(q) = max_{p in B_r(q)} c_i(p)      ("max", default)   or   mean_{p in B_r(q)} c_i(p)  ("mean").

The maximum is the crash semantics: the aircraft touching one house pixel hits the house, whatever
fraction of the disc it covers, so the most costly thing touched is the cost; the mean (an area
cost: damage proportional to what is covered) is offered for comparison. Both come from the per-class
pixel counts of the disc, ``n_{i,k}(q) = #{p in B_r(q): k_i(p) = k}``:
``D_i^max = max_{k: n_{i,k} > 0} c_k`` and ``D_i^mean = sum_k n_{i,k} c_k / |B_r|``. The counts are
disc sums of class indicators, computed exactly with prefix sums along each row: the disc is the union
of ``2 floor(r) + 1`` row chords of half-width ``h(dy) = floor(sqrt(r^2 - dy^2))``, and a chord sum is
the difference of two prefix sums -- ``O((2r + 1) H W)`` per class and particle instead of
``O(r^2 H W)`` for a direct convolution. Then, per candidate,

    expected cost          E[D(q)] = sum_i W_i D_i(q),
    obstacle probability   P(touch) = sum_i W_i 1{sum_{k < M} n_{i,k}(q) > 0},
    CVaR_alpha             = (1 / (1 - alpha)) sum_i W_i^tail D_i(q),

where, with the particles sorted by ``D_i(q)`` ascending and ``F_i`` their cumulative weight,
``W_i^tail = min(W_i, max(0, F_i - alpha))`` is the part of particle ``i``'s weight above the
``alpha``-quantile: CVaR_alpha is the mean cost over the worst ``1 - alpha`` of the posterior mass
(Rockafellar & Uryasev 2000), the risk-averse criterion (``alpha = 0.9``: the worst 10 %).

The choices
-----------
The Bayes choice is ``argmin_q E[D(q)]``; the risk-averse choice ``argmin_q CVaR_alpha(q)``. Open
ground often makes many candidates tie (all zero cost); among candidates within ``tol`` of the minimum
the one deepest inside that set is taken (the most clearance from anything worse), the depth being the
number of erosions it survives, alternately with the 4- and the 8-neighbourhood (an octagonal distance
transform; the region's edge counts as outside, since beyond it nothing is known).

Everything is ``vmap``/``lax.map``-ed over particles with fixed shapes; the erosion is a bounded
``fori_loop``.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from kernels.ess import normalise_log_weights
from model.flight import Pose, frame_to_world, world_visibility
from model.prior import ScenePrior
from model.render import coverage, owner_from_coverage
from model.scene import Scene
from model.types import Array

Aggregate = Literal["max", "mean"]


class LandingChoice(NamedTuple):
    """One chosen landing disc.

    x, y : disc centre in the region's pixel coordinates (the current frame's, shifted by the margin:
        frame ``x = x - margin``); see ``landing_decision``.
    index : ``(row, col)`` of the candidate in the candidate grid.
    expected_cost : ``E[D(q)]``.
    cvar : ``CVaR_alpha`` of ``D(q)``.
    obstacle_probability : posterior probability that the disc touches any object.
    """

    x: Array
    y: Array
    index: Array
    expected_cost: Array
    cvar: Array
    obstacle_probability: Array


class LandingDecision(NamedTuple):
    """The posterior expected cost map, the per-candidate criteria and the two choices.

    cost_map : (H', W') ``E[c(p)]`` over the region's pixels.
    expected_cost : (Gy, Gx) ``E[D(q)]`` per candidate; candidate ``(a, b)`` is centred on region pixel
        ``(a + offset, b + offset)``.
    cvar : (Gy, Gx) ``CVaR_alpha`` per candidate.
    obstacle_probability : (Gy, Gx) ``P(disc touches an object)``.
    offset : ``floor(r)`` (0-d int), the first candidate's row and column in the region.
    best : the ``argmin E[D]`` choice.
    risk_averse : the ``argmin CVaR_alpha`` choice.
    """

    cost_map: Array
    expected_cost: Array
    cvar: Array
    obstacle_probability: Array
    offset: Array
    best: LandingChoice
    risk_averse: LandingChoice


# ------------------------------------------------------------------------------------------------
# Pixel classes from the particles
# ------------------------------------------------------------------------------------------------
def region_world_points(pose: Pose, shape: tuple[int, int], margin: int = 0) -> tuple[Array, Array]:
    """``(H + 2m, W + 2m)`` world points of the pixel centres of the view at ``pose`` widened by
    ``margin`` pixels on every side (region pixel ``(r, c)`` is frame pixel ``(r - m, c - m)``)."""
    h, w = shape
    px = (jnp.arange(w + 2 * margin, dtype=jnp.float32) + 0.5 - margin)[None, :]
    py = (jnp.arange(h + 2 * margin, dtype=jnp.float32) + 0.5 - margin)[:, None]
    px, py = jnp.broadcast_arrays(px, py)
    return frame_to_world(pose, shape, px, py)


def pixel_classes(prior: ScenePrior, world: Scene, wx: Array, wy: Array, observed: Array) -> Array:
    """Class of each world point ``(wx, wy)``: the front-most covering object's type ``0..M-1``, else
    ``M`` (background) where ``observed``, else ``M + 1`` (unknown). One scene, any point shape."""
    owner = owner_from_coverage(coverage(prior, world, wx, wy), world.depth)
    capacity = world.active.shape[0]
    kind = world.kind[jnp.minimum(owner, capacity - 1)]
    m = prior.num_types
    return jnp.where(owner < capacity, kind, jnp.where(observed, m, m + 1)).astype(jnp.int32)


def particle_pixel_classes(prior: ScenePrior, worlds: Scene, poses: Pose, shape: tuple[int, int], margin: int = 0,
                           history: Array | None = None, history_valid: Array | None = None,
                           batch_size: int = 16) -> Array:
    """``(N, H + 2m, W + 2m)`` pixel classes of the region seen by every particle (own pose, own world).

    The current view is observed; outside it (``margin > 0``) a world point is *observed* when one of
    the frames seen so far shows it, ``history`` holding their ``(T, 3)`` poses (``history_valid``,
    ``(T,)`` bool, masks padding rows, so a fixed-length buffer serves a growing flight without
    recompiling); with ``history = None`` only the current view is observed. Particles go through
    ``lax.map`` in batches of ``batch_size``
    (a full ``vmap`` would hold ``N x C x H x W`` coverage at once)."""

    def one(args):
        world, pose = args
        wx, wy = region_world_points(pose, shape, margin)
        h, w = shape
        rows = jnp.arange(h + 2 * margin)[:, None] - margin
        cols = jnp.arange(w + 2 * margin)[None, :] - margin
        # The current view is observed by definition (under the particle's own pose).
        observed = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        if history is not None:
            past = Pose(history[:, 0], history[:, 1], history[:, 2])
            seen = world_visibility(past, shape, wx, wy)
            if history_valid is not None:
                seen = seen & history_valid[:, None, None]
            observed = observed | jnp.any(seen, axis=0)
        return pixel_classes(prior, world, wx, wy, observed)

    return lax.map(one, (worlds, poses), batch_size=min(batch_size, poses.x.shape[0]))


# ------------------------------------------------------------------------------------------------
# Disc sums and the decision
# ------------------------------------------------------------------------------------------------
def disc_chords(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Row offsets ``dy = -R..R`` (``R = floor(r)``) and chord half-widths ``floor(sqrt(r^2 - dy^2))``
    of the pixel disc ``{(dy, dx): dy^2 + dx^2 <= r^2}`` (static NumPy)."""
    reach = int(math.floor(radius))
    dy = np.arange(-reach, reach + 1)
    # A hair of slack so a chord ending exactly on the circle (3-4-5) is not lost to rounding.
    half = np.floor(np.sqrt(np.maximum(radius * radius - dy * dy, 0.0)) + 1e-9).astype(np.int64)
    return dy, half


def disc_sums(values: Array, radius: float) -> Array:
    """``(..., H - 2R, W - 2R)``: the sum of ``values`` (``(..., H, W)``) over the pixel disc of radius
    ``r`` around every pixel at least ``R = floor(r)`` from the edges, by row-chord prefix sums."""
    dy, half = disc_chords(radius)
    reach = int(dy[-1])
    h, w = values.shape[-2:]
    gy, gx = h - 2 * reach, w - 2 * reach
    if gy < 1 or gx < 1:
        raise ValueError(f"a disc of radius {radius} does not fit in a {h} x {w} region")
    prefix = jnp.cumsum(values, axis=-1)
    prefix = jnp.concatenate([jnp.zeros(values.shape[:-1] + (1,), prefix.dtype), prefix], axis=-1)
    rows = (np.arange(gy) + reach)[None, :] + dy[:, None]  # (K, Gy)
    centre = (np.arange(gx) + reach)[None, :]
    hi, lo = centre + half[:, None] + 1, centre - half[:, None]  # (K, Gx)
    chords = prefix[..., rows[:, :, None], hi[:, None, :]] - prefix[..., rows[:, :, None], lo[:, None, :]]
    return jnp.sum(chords, axis=-3)


def weighted_cvar(values: Array, weights: Array, alpha: float) -> Array:
    """``CVaR_alpha`` over the leading (particle) axis of ``values`` (``(N, ...)``) with normalised
    ``weights`` (``(N,)``): the weighted mean of the worst ``1 - alpha`` of the mass (module docstring)."""
    order = jnp.argsort(values, axis=0)
    sorted_values = jnp.take_along_axis(values, order, axis=0)
    w = weights.reshape((-1,) + (1,) * (values.ndim - 1))
    sorted_w = jnp.take_along_axis(jnp.broadcast_to(w, values.shape), order, axis=0)
    cumulative = jnp.cumsum(sorted_w, axis=0)
    tail = jnp.clip(cumulative - alpha * cumulative[-1:], 0.0, sorted_w)
    return jnp.sum(tail * sorted_values, axis=0) / jnp.maximum(jnp.sum(tail, axis=0), 1e-30)


def _erode(mask: Array, eight: Array) -> Array:
    """One erosion step with the 4-neighbourhood, or the 8-neighbourhood when ``eight``; outside the
    grid counts as outside the set."""
    p = jnp.pad(mask, 1, constant_values=False)
    cross = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    diagonal = p[:-2, :-2] & p[:-2, 2:] & p[2:, :-2] & p[2:, 2:]
    return mask & cross & jnp.where(eight, diagonal, True)


def deepest_minimiser(score: Array, tol: Array) -> Array:
    """Flat index of the candidate minimising ``score`` (``(Gy, Gx)``): among those within ``tol`` of
    the minimum, the one surviving the most alternating 4/8-neighbourhood erosions (module docstring)."""
    near = score <= jnp.min(score) + tol
    steps = (max(score.shape) + 1) // 2 + 1

    def body(k, carry):
        mask, depth = carry
        mask = _erode(mask, k % 2 == 1)
        return mask, depth + mask.astype(jnp.int32)

    _, depth = lax.fori_loop(0, steps, body, (near, near.astype(jnp.int32)))
    return jnp.argmax(jnp.where(near, depth, -1))


@partial(jax.jit, static_argnames=("radius", "alpha", "aggregate"))
def landing_decision(log_weights: Array, classes: Array, levels: Array, radius: float, alpha: float = 0.9,
                     aggregate: Aggregate = "max") -> LandingDecision:
    """The landing decision from particles' pixel classes (module docstring).

    Parameters
    ----------
    log_weights : (N,) particle log weights (normalised here).
    classes : (N, H', W') int pixel classes ``0..K-1`` (``particle_pixel_classes``).
    levels : (K,) non-negative cost of each class (``LandingCosts.level_table``).
    radius : disc radius ``r`` in pixels (static); ``2 floor(r) + 1`` must fit in the region.
    alpha : CVaR level (static), in (0, 1).
    aggregate : ``"max"`` (touching anything costs it) or ``"mean"`` (area cost) over the disc.

    Returns
    -------
    LandingDecision; the choices' ``(x, y)`` are region pixel coordinates of the disc centre.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    if aggregate not in ("max", "mean"):
        raise ValueError(f"aggregate must be 'max' or 'mean', got {aggregate!r}")
    levels = jnp.asarray(levels, jnp.float32)
    num_classes = levels.shape[0]
    log_w, _ = normalise_log_weights(log_weights)
    weights = jnp.exp(log_w)
    cost_map = jnp.einsum("n,nhw->hw", weights, levels[classes])
    onehot = (classes[:, None] == jnp.arange(num_classes)[None, :, None, None]).astype(jnp.int32)
    counts = disc_sums(onehot, radius)  # (N, K, Gy, Gx), exact integers
    present = counts > 0
    if aggregate == "max":
        disc = jnp.max(jnp.where(present, levels[None, :, None, None], -jnp.inf), axis=1)
    else:
        disc = jnp.einsum("nkab,k->nab", counts.astype(jnp.float32), levels) / jnp.sum(counts[0], axis=0)
    # Classes 0..K-3 are object types (the last two: background, unknown).
    touches = jnp.any(present[:, :num_classes - 2], axis=1)
    expected = jnp.einsum("n,nab->ab", weights, disc)
    cvar = weighted_cvar(disc, weights, alpha)
    obstacle = jnp.einsum("n,nab->ab", weights, touches.astype(jnp.float32))
    offset = int(math.floor(radius))
    tol = 1e-4 * jnp.maximum(jnp.max(levels), 1e-6)

    def choice(score: Array) -> LandingChoice:
        flat = deepest_minimiser(score, tol)
        row, col = jnp.divmod(flat, score.shape[1])
        return LandingChoice(x=(col + offset).astype(jnp.float32) + 0.5, y=(row + offset).astype(jnp.float32) + 0.5,
                             index=jnp.stack([row, col]), expected_cost=expected[row, col], cvar=cvar[row, col],
                             obstacle_probability=obstacle[row, col])

    return LandingDecision(cost_map=cost_map, expected_cost=expected, cvar=cvar, obstacle_probability=obstacle,
                           offset=offset, best=choice(expected), risk_averse=choice(cvar))


@partial(jax.jit, static_argnames=("prior", "shape", "radius", "margin", "alpha", "aggregate"))
def decide_landing(prior: ScenePrior, levels: Array, worlds: Scene, poses: Pose, log_weights: Array,
                   shape: tuple[int, int], radius: float, margin: int = 0, history: Array | None = None,
                   history_valid: Array | None = None, alpha: float = 0.9, aggregate: Aggregate = "max"
                   ) -> LandingDecision:
    """``landing_decision`` over the region of the current view (``shape`` widened by ``margin``) from
    particles' worlds ``(N, C)`` and poses ``(N,)``; choices in region pixel coordinates (frame
    coordinates plus ``margin``). ``history``/``history_valid`` as in ``particle_pixel_classes``."""
    classes = particle_pixel_classes(prior, worlds, poses, shape, margin, history, history_valid)
    return landing_decision(log_weights, classes, levels, radius, alpha, aggregate)
