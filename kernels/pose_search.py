"""Coarse-to-fine grid search of a pose: the centre of a data-driven pose proposal.

The flight filter's frame-1 pose proposal (``kernels.flight_filter._first_shift_proposal``) is a
Gaussian around a centre ``m`` mixed with the motion prior. Any rule may choose ``m`` as long as it is a
function of what the filter holds before it proposes (the images and the population after frame 0), so
that ``q`` is a fixed density when the importance weights ``p(x_1 | x_0) G_1 / q`` are formed: the
weights stay exact whatever ``m`` is, and only the variance depends on it (a centre far from the
posterior leaves the particles in a wrong basin of a likelihood peaked to ~0.05 px).

``grid_search`` maximises a batched score ``s(x)`` over poses ``x = (x, y, heading)`` level by level:
level ``k`` evaluates ``s`` on the regular grid of ``counts`` points per axis spanning ``m_k +- h_k``
(``m_0`` the given centre), and ``m_{k+1}`` is the best pose seen so far; ``h_{k+1}`` is level ``k``'s
spacing ``2 h_k / (counts - 1)``, so the best cell is refined ``(counts - 1) / 2``-fold per level.
``fallbacks`` are scored at every level too: the search never returns a pose scoring below one it was
given (for the flight filter, the phase-correlation registration).

``first_pose_layout`` is frame 1's: positions over +-3 px of the registration's shift (its error on
flight 6 of ``bench_flight --seed 6`` was 0.7 px and 0.022 rad in heading, with three objects in frame
0, one of them faint and one cut by the edge), headings over +-3 prior sd around the previous heading,
three levels down to 0.014 px and 0.14 mrad (3 x 2,198 poses, each scored under every map).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from model.types import Array


class GridSearch(NamedTuple):
    """A coarse-to-fine search's layout: level 0 spans ``centre +- half`` with ``counts`` points per axis
    (odd), level ``k + 1`` spans ``+-`` level ``k``'s spacing ``2 half_k / (counts - 1)`` with the same
    counts (every level evaluates the same number of poses, so ``score`` compiles once)."""

    half: tuple[float, float, float]
    counts: tuple[int, int, int]
    levels: int

    def halves(self) -> np.ndarray:
        """``(levels, 3)`` half-widths of every level."""
        shrink = 2.0 / (np.asarray(self.counts, np.float64) - 1.0)
        return np.asarray(self.half, np.float64)[None] * shrink[None] ** np.arange(self.levels)[:, None]


def first_pose_layout(heading_half: float) -> GridSearch:
    """Frame 1's layout (module docstring): positions +-3 px at 13 points (0.5 px, then 0.083, then 0.014 px
    apart), headings +-``heading_half`` at 13 points (``heading_half / 6`` apart, then / 36, / 216).
    The likelihood's peaks are ~0.1 px wide, so the first level decides the basin: at 0.6 px and
    ``heading_half / 4`` (11 x 11 x 9 poses) frame 1 of flight 6 was found 0.43 px off, at 0.5 px and
    ``heading_half / 6`` 0.12 px off (the registration: 0.71 px)."""
    return GridSearch((3.0, 3.0, float(heading_half)), (13, 13, 13), 3)


def _offsets(counts: tuple[int, int, int]) -> np.ndarray:
    """``(prod(counts), 3)`` grid offsets in units of the half-widths (``[-1, 1]`` per axis)."""
    axes = [np.linspace(-1.0, 1.0, n) if n > 1 else np.zeros(1) for n in counts]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def grid_search(score: Callable[[Array], Array], centre: Array, layout: GridSearch,
                fallbacks: Array | None = None) -> tuple[Array, Array]:
    """``(best pose (3,), its score)``: the coarse-to-fine maximum of ``score`` (``(G, 3) -> (G,)``; NaN
    counts as ``-inf``) over ``layout`` from ``centre`` (module docstring). Every level also scores
    ``fallbacks`` ``(F, 3)``, and the next level is centred on the best pose seen so far, so the result
    never scores below a fallback. One ``lax.fori_loop`` over levels of equal size: ``score`` is traced
    once; fixed shapes, jit- and ``lax.cond``-friendly."""
    if any(n < 1 or n % 2 == 0 for n in layout.counts):
        raise ValueError(f"grid counts must be odd and positive, got {layout.counts}")
    offsets = jnp.asarray(_offsets(layout.counts), jnp.float32)
    halves = jnp.asarray(layout.halves(), jnp.float32)
    extra = jnp.zeros((0, 3), jnp.float32) if fallbacks is None else jnp.asarray(fallbacks, jnp.float32)

    def level(k, carry):
        best, best_score = carry
        points = jnp.concatenate([best[None, :] + offsets * halves[k][None, :], extra])
        s = score(points)
        s = jnp.where(jnp.isnan(s), -jnp.inf, s)
        i = jnp.argmax(s)
        better = s[i] > best_score
        return jnp.where(better, points[i], best), jnp.where(better, s[i], best_score)

    init = (jnp.asarray(centre, jnp.float32), jnp.float32(-jnp.inf))
    return lax.fori_loop(0, layout.levels, level, init)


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
