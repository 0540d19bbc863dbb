"""Re-type each world object on ALL frames: the other types at equal area, refitted, kept when they win.

Why
---
The final map's objects come from a detector run on one noisy mosaic (``experiments.mosaic_remap``), and
``kernels.object_refit`` only moves an object's marks inside its type. At the TRUE path (the nine saved
``bench_flight`` states, after steps 1-3 of ``experiments.mosaic_remap``) the largest single-object gains
left are objects of the wrong type: flight 0's true square of half side 5.5 held as a circle of radius 7.8
(replacing it by the true object: +7,758 nats), its square of 6.0 as a circle of 6.8 (+1,111); the
object refit cannot cross types, and what the likelihood then prefers are pieces at the corners the
wrong shape leaves out (a residual-driven birth search on all frames added them: F1 .903 -> .824).

The step
--------
For object ``i`` (type ``k``, marks ``theta``) and every other type ``k'``: the size ``s'`` of equal area
(``model.prior.object_area``; a one-size type's area goes as its size squared, so ``s'`` is the equal-area
radius times ``kernels.refit_merge.equal_area_factors``, clipped to ``k'``'s size range), angles ``angle_i + m
P_{k'} / ANGLES`` for ``m = 0 .. ANGLES - 1`` (``P`` the type's angle period; one angle for a type without
one), each start refitted on all frames (``kernels.object_refit.refit_object``: the compass ascent of
``sum_c log m``, the rest of the world and the path held). The best is kept when it raises

    log PP(X) + sum_c log m,     d log PP = log f(k', theta') - log f(k, theta)

(the Poisson process density with respect to the unit-rate process: only the object's mark density ``f``,
``kernels.flight_filter.log_mark_density``, changes). ``retype_objects`` visits every active object in
turn (Gauss-Seidel, one compiled ``lax.scan`` over the slots) and never lowers the objective.

Measured (``experiments.mosaic_remap``'s docstring, session 16): at the true path it re-typed 0-6 objects a
flight and raised the map F1 after step 3 from a mean of .894 to .911; in the product's stage the map F1 after
the pass rose on four of the nine flights and fell on one. The search is local like the object refit's: a
start at the equal-area size and a spread of angles, then the compass ascent.

What it is: a deterministic coordinate ascent over each object's type, a plug-in optimisation step like
``kernels.object_refit`` (not an MCMC move: the exact final pass, ``kernels.map_smoothing``, with its
equal-area morph move, comes after it).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from kernels import flight_filter as ff
from kernels.object_refit import flight_log_likelihood, refit_object
from kernels.refit_merge import equal_area_factors
from kernels.scene_state import replace_slot
from model.prior import object_area, type_table
from model.scene import Scene
from model.types import Array

ANGLES = 4
"""Start angles per type with an angle period (spread over the period)."""


def equal_area_size(prior, kind: int, area: Array) -> Array:
    """The size of a one-size object of type ``kind`` with ``area`` (clipped to the type's size range): every
    one-size type's area goes as ``size^2``, so it is the equal-area radius ``sqrt(area / pi)`` times the type's
    ``kernels.refit_merge.equal_area_factors``."""
    table = type_table(prior)
    size = jnp.sqrt(area / jnp.pi) * equal_area_factors(prior)[kind]
    return jnp.clip(size, jnp.float32(table["size_lo"][kind]), jnp.float32(table["size_hi"][kind]))


def log_mark_sum(config: ff.FlightFilterConfig, world: Scene, per_object: float = 0.0) -> Array:
    """``sum_i (per_object + log f(nu_i))`` over the active objects (``kernels.flight_filter.log_mark_density``).
    Re-typing keeps the count, so its objective needs only ``per_object = 0``; ``kernels.structure_refit``'s
    ``log PP`` is ``per_object = log Lambda``."""
    value = per_object + ff.log_mark_density(config, world.kind, world.size, world.size2, world.angle)
    return jnp.sum(jnp.where(world.active, value, 0.0))


def _retyped(world: Scene, slot: Array, kind: int, size: Array, angle: Array) -> Scene:
    return replace_slot(world, slot, kind=kind, size=size, size2=size, angle=angle)


def retype_object(config: ff.FlightFilterConfig, world: Scene, slot: Array, path: Array, padded: Array
                  ) -> tuple[Scene, Array]:
    """The best re-typed, refitted version of object ``slot`` (module docstring) and its objective
    ``sum_c log m + sum_i log f(nu_i)`` (``-inf`` when no other type is valid); traceable."""
    prior = config.prior
    table = type_table(prior)
    area = object_area(prior, world.kind[slot], world.size[slot], world.size2[slot])
    best_world, best_value = world, jnp.float32(-jnp.inf)
    for kind in range(len(prior.types)):
        if bool(table["has_size2"][kind]):
            continue  # a two-size type has no single equal-area size; the pass's morph covers it
        period = float(table["angle_period"][kind])
        size = equal_area_size(prior, kind, area)
        spread = jnp.asarray(period * np.arange(ANGLES) / ANGLES if period > 0 else np.zeros(1), jnp.float32)
        angles = jnp.mod(world.angle[slot] + spread, period) if period > 0 else spread

        def refitted(angle, kind=kind, size=size):
            start = _retyped(world, slot, kind, size, angle)
            theta, value = refit_object(config, start, slot, path, padded)
            candidate = _retyped(start, slot, kind, theta[2], theta[3])._replace(
                x=world.x.at[slot].set(theta[0]), y=world.y.at[slot].set(theta[1]))
            return candidate, value + log_mark_sum(config, candidate)

        def ascents(_, refitted=refitted, angles=angles):
            candidates, values = jax.vmap(refitted)(angles)  # the starts' ascents side by side
            k = jnp.argmax(values)
            return jax.tree.map(lambda a: a[k], candidates), values[k]

        # the object's own type is skipped (lax.cond on an unbatched index runs one branch)
        candidate, value = jax.lax.cond(world.kind[slot] == kind, lambda _: (world, jnp.float32(-jnp.inf)),
                                        ascents, None)
        better = value > best_value
        best_world = jax.tree.map(lambda new, old: jnp.where(better, new, old), candidate, best_world)
        best_value = jnp.where(better, value, best_value)
    return best_world, best_value


@partial(jax.jit, static_argnums=(0,))
def retype_objects(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array) -> tuple[Scene, Array]:
    """Every active object re-typed in turn where that raises the objective (module docstring); the world and
    how many objects changed type."""

    def objective(w):
        return flight_log_likelihood(config, w, path, padded) + log_mark_sum(config, w)

    def visit(carry, slot):
        def retype(c):
            world, current, changed = c
            new, value = retype_object(config, world, slot, path, padded)
            better = value > current + 1e-3
            chosen = jax.tree.map(lambda a, b: jnp.where(better, a, b), new, world)
            return chosen, jnp.where(better, value, current), changed + better.astype(jnp.int32)

        return jax.lax.cond(carry[0].active[slot], retype, lambda c: c, carry), None

    (world, _, changed), _ = jax.lax.scan(visit, (world, objective(world), jnp.zeros((), jnp.int32)),
                                          jnp.arange(world.active.shape[0]))
    return world, changed
