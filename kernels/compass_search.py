"""Compass search: the deterministic ascent inside the mode-jumping refits and the plug-in re-fits.

A coordinate pattern search (Torczon 1997; "compass search", Kolda, Lewis & Torczon 2003) of a score
``s(x)``, ``x`` in ``R^d``: from ``x_0`` with per-coordinate steps ``h`` and scale ``a_0 = 1``, round ``r``
scores the ``2 d`` points ``x_r +- a_r h_j e_j`` (those marked usable), moves to the best if it beats
``s(x_r)`` by more than ``tolerance`` (``a_{r+1} = a_r``), else stays and halves the scale. A fixed number
of rounds, so every particle under ``vmap`` does the same work. It never lowers the score and needs no
gradient -- the collapsed likelihood is piecewise constant in the marks and poses (a pixel belongs to
an object when its centre is inside), so gradients are zero almost everywhere -- and it is a
deterministic function of its arguments, which is what a mode-jumping proposal's centre must be
(``kernels.refit_merge``).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from model.types import Array


class CompassResult(NamedTuple):
    """The search's end point ``x``, its score ``value`` and ``aux``, and the start's score ``start_value``."""

    x: Array
    value: Array
    aux: Any
    start_value: Array


def compass_ascent(score: Callable[[Array], tuple[Array, Any]], start: Array, steps: tuple[float, ...] | Array,
                   iterations: int, tolerance: float, usable: Array | None = None) -> CompassResult:
    """``(x, s(x), aux, s(start))`` after ``iterations`` rounds of the compass search (module docstring) from ``start``
    ``(d,)`` with first steps ``steps`` ``(d,)``. ``score(x)`` returns ``(value, aux)``: ``aux`` (any pytree,
    e.g. statistics rendered on the way) is kept for the returned point. ``usable`` ``(2 d,)`` masks the
    directions ``+e_1 .. +e_d, -e_1 .. -e_d`` (a coordinate a type lacks)."""
    d = start.shape[0]
    eye = jnp.eye(d, dtype=jnp.float32) * jnp.asarray(steps, jnp.float32)
    directions = jnp.concatenate([eye, -eye])
    value0, aux0 = score(start)

    def body(_, carry):
        x, value, scale, aux = carry
        candidates = x + scale * directions
        values, auxes = jax.vmap(score)(candidates)
        if usable is not None:
            values = jnp.where(usable, values, -jnp.inf)
        k = jnp.argmax(values)
        better = values[k] > value + tolerance
        return (jnp.where(better, candidates[k], x), jnp.where(better, values[k], value),
                jnp.where(better, scale, 0.5 * scale), jax.tree.map(lambda a, b: jnp.where(better, a[k], b), auxes, aux))

    x, value, _, aux = lax.fori_loop(0, iterations, body, (start, value0, jnp.float32(1.0), aux0))
    return CompassResult(x, value, aux, value0)


def without_aux(score: Callable[[Array], Array]) -> Callable[[Array], tuple[Array, None]]:
    """``score`` as ``compass_ascent`` takes it, with no auxiliary output."""
    return lambda x: (score(x), None)
