"""Coarse-to-fine grid search of a pose: the centre of a data-driven pose proposal.

The flight filter's frame-1 pose proposal (``kernels.flight_filter._first_shift_proposal``) is a
Gaussian around a centre ``m`` mixed with the motion prior. Any rule may choose ``m`` as long as it is a
function of what the filter holds before it proposes (the images and the population after frame 0), so
that ``q`` is a fixed density when the importance weights ``p(x_1 | x_0) G_1 / q`` are formed: the
weights stay exact whatever ``m`` is, and only the variance depends on it (a centre far from the
posterior leaves the particles in a wrong basin of a likelihood peaked to ~0.05 px).

``grid_search`` maximises a batched score ``s(x)`` over poses ``x = (x, y, heading)``: level ``k``
evaluates ``s`` on the regular grid of ``counts_k`` points per axis spanning ``centre_k +- half_k``,
and the best point of level ``k`` is ``centre_{k+1}``. With the level spacing ``2 half_k / (counts_k - 1)``
at most ``half_{k+1}``, every level's best point lies inside the next level's box, so the search is a
bracketing refinement of the best cell. ``fallbacks`` are scored too and kept when they beat the grid:
the search never returns a point scoring below a candidate it was given (for the flight filter, the
phase-correlation registration).

``FIRST_POSE_LEVELS`` are frame 1's levels: positions over +-3 px of the registration's shift (its error
on flight 6 of ``bench_flight --seed 6`` was 0.7 px and 0.022 rad in heading, with three objects in
frame 0, one of them faint and one cut by the edge) and headings over +-3 prior sd around the
previous heading (``first_pose_levels``), then two refinements to 0.03 px and 0.75 mrad.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from model.types import Array


class GridLevel(NamedTuple):
    """One level of the search: the box ``centre +- half`` (3 axes) sampled at ``counts`` points per axis."""

    half: tuple[float, float, float]
    counts: tuple[int, int, int]


FIRST_POSE_LEVELS = (GridLevel((3.0, 3.0, 0.0), (13, 13, 1)),  # heading axis set by first_pose_levels
                     GridLevel((0.5, 0.5, 0.006), (9, 9, 9)),
                     GridLevel((0.125, 0.125, 0.0015), (9, 9, 5)))
"""Frame 1's levels (module docstring); the first level's heading axis comes from ``first_pose_levels``."""


def first_pose_levels(heading_half: float) -> tuple[GridLevel, ...]:
    """``FIRST_POSE_LEVELS`` with the first level's heading axis spanning ``+- heading_half`` at the fewest
    points (at least 13) whose spacing the second level's heading box still covers."""
    first, second = FIRST_POSE_LEVELS[0], FIRST_POSE_LEVELS[1]
    count = max(13, int(np.ceil(2 * heading_half / second.half[2])) + 1)
    levels = (GridLevel((first.half[0], first.half[1], heading_half), (first.counts[0], first.counts[1], count)),
              ) + FIRST_POSE_LEVELS[1:]
    check_levels(levels)
    return levels


def check_levels(levels: Sequence[GridLevel]) -> None:
    """Each level's spacing must be at most the next level's half-width (the bracketing of the docstring)."""
    for a, b in zip(levels[:-1], levels[1:]):
        for axis in range(3):
            spacing = 2 * a.half[axis] / (a.counts[axis] - 1) if a.counts[axis] > 1 else 0.0
            if spacing > b.half[axis] + 1e-12:
                raise ValueError(f"grid level spacing {spacing} exceeds the next level's half-width {b.half[axis]}")


def level_grid(centre: Array, level: GridLevel) -> Array:
    """``(prod(counts), 3)`` points of one level's box around ``centre`` (3,)."""
    offsets = [np.linspace(-h, h, n) if n > 1 else np.zeros(1) for h, n in zip(level.half, level.counts)]
    mesh = np.stack(np.meshgrid(*offsets, indexing="ij"), axis=-1).reshape(-1, 3)
    return centre[None, :] + jnp.asarray(mesh, jnp.float32)


def grid_search(score: Callable[[Array], Array], centre: Array, levels: Sequence[GridLevel],
                fallbacks: Array | None = None) -> tuple[Array, Array]:
    """``(best pose (3,), its score)``: the coarse-to-fine maximum of ``score`` (``(G, 3) -> (G,)``; NaN
    counts as ``-inf``) over ``levels`` starting at ``centre``, or the best of ``fallbacks`` ``(F, 3)``
    where that scores higher (module docstring). Fixed shapes: jit- and ``lax.cond``-friendly."""

    def clean(s: Array) -> Array:
        return jnp.where(jnp.isnan(s), -jnp.inf, s)

    best, best_score = centre, jnp.float32(-jnp.inf)
    for level in levels:
        points = level_grid(best, level)
        s = clean(score(points))
        i = jnp.argmax(s)
        better = s[i] >= best_score
        best = jnp.where(better, points[i], best)
        best_score = jnp.where(better, s[i], best_score)
    if fallbacks is not None:
        s = clean(score(fallbacks))
        i = jnp.argmax(s)
        better = s[i] > best_score
        best = jnp.where(better, fallbacks[i], best)
        best_score = jnp.where(better, s[i], best_score)
    return best, best_score


def mixture_score(log_likelihoods: Callable[[Array], Array], log_prior: Callable[[Array], Array],
                  chunk: int = 64) -> Callable[[Array], Array]:
    """``s(x) = log sum_i exp(l_i(x)) + log p(x)``: the log pose posterior (up to a constant) under an
    equally weighted mixture of maps ``i`` (``log_likelihoods``: ``(3,) -> (M,)``, one pose), evaluated
    ``chunk`` poses at a time (``lax.map`` over ``vmap``-ed chunks keeps the renders' working set small)."""

    def score(points: Array) -> Array:
        g = points.shape[0]
        pad = (-g) % chunk
        padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))]) if pad else points
        ll = lax.map(jax.vmap(log_likelihoods), padded.reshape(-1, chunk, 3))  # (G / chunk, chunk, M)
        ll = ll.reshape(g + pad, ll.shape[-1])[:g]
        ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
        return jax.scipy.special.logsumexp(ll, axis=-1) + log_prior(points)

    return score
