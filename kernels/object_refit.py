"""Re-fit each world object to the pixels of ALL frames, the pose path and the other objects held.

For object ``i`` of type ``k`` with marks ``theta = (x, y, size, angle)`` and the rest of the world and
the path fixed, the log posterior of ``theta`` is ``sum_c log m(S_c(0:T-1))`` (every frame re-rendered,
``kernels.map_smoothing.render_flight_statistics``) plus the log mark density, which is uniform in
``theta`` inside the type's ranges (``model.prior``): so on its support the conditional is the all-frames
collapsed likelihood. ``refit_object`` climbs it by a compass search (the eight moves ``+- h_j e_j``;
the best taken when it raises ``sum_c log m`` by more than ``1e-3`` nats, else ``h`` halves;
``ITERATIONS`` steps from ``h = INITIAL_STEP``; sizes outside the type's range score ``-inf``).
``refit_objects`` does it for every active object in turn (Gauss-Seidel), keeping a refit only when it
raised the flight's log likelihood: it never lowers it.

The search is local: the collapsed likelihood is piecewise constant in the marks (a pixel belongs to an
object when its centre is inside), so coordinate steps stall on plateaus and ridges. On the planted
flight of ``tests/test_object_refit.py`` (5 frames, true path), from errors of 0.3-0.4 px in centre and
size it closes most of the gap to the true world's log likelihood but stops ~0.2 px off.

What it is: a deterministic coordinate ascent of the map's conditional given the path, a plug-in
*optimisation* step (the session-13 diagnosis, ``kernels.map_smoothing`` "Joint climb": one object
refitted over all frames is the largest single gain on the filter's maps; there, from maps holding
compensating pieces). Here it polishes a map re-detected from the flight's mosaic
(``kernels.flight_mosaic``), whose objects were fitted to one equal-noise image, not to the frames.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from kernels import flight_filter as ff
from kernels.compass_search import compass_ascent, without_aux
from kernels.map_smoothing import render_flight_statistics, statistics_log_likelihood
from model.prior import type_table
from model.scene import Scene
from model.types import Array

ITERATIONS = 24
"""Compass steps per object (the step halves on failure)."""
INITIAL_STEP = (0.5, 0.5, 0.5, 0.1)
"""First compass step of ``(x, y, size, angle)``: px, px, px, rad."""


@partial(jax.jit, static_argnums=(0,))
def flight_log_likelihood(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array) -> Array:
    """``sum_c log m(S_c(0:T-1))`` of ``world`` seen along ``path`` ``(T, 3)`` in the padded frames
    (``-inf`` if some frame shows more than ``config.max_visible`` objects)."""
    stats, overflow = render_flight_statistics(config, world, path, padded)
    return jnp.where(overflow, -jnp.inf, statistics_log_likelihood(config.prior, stats))


def with_marks(world: Scene, slot: Array, theta: Array) -> Scene:
    """``world`` with object ``slot``'s ``(x, y, size, angle)`` set to ``theta`` (a one-size type's
    ``size2`` follows ``size``; a two-size type keeps its ``size2``)."""
    one_size = world.size2[slot] == world.size[slot]
    return world._replace(x=world.x.at[slot].set(theta[0]), y=world.y.at[slot].set(theta[1]),
                          size=world.size.at[slot].set(theta[2]),
                          size2=world.size2.at[slot].set(jnp.where(one_size, theta[2], world.size2[slot])),
                          angle=world.angle.at[slot].set(theta[3]))


def refit_object(config: ff.FlightFilterConfig, world: Scene, slot: Array, path: Array, padded: Array
                 ) -> tuple[Array, Array]:
    """``(theta (4,), sum_c log m at theta)``: the compass ascent (module docstring) of object ``slot``'s
    marks from their current values (traceable: ``refit_objects`` runs it inside its scan)."""
    table = type_table(config.prior)
    kind = world.kind[slot]
    lo, hi = jnp.asarray(table["size_lo"])[kind], jnp.asarray(table["size_hi"])[kind]

    def score(theta):
        value = flight_log_likelihood(config, with_marks(world, slot, theta), path, padded)
        return jnp.where((theta[2] >= lo) & (theta[2] <= hi), value, -jnp.inf)

    theta0 = jnp.stack([world.x[slot], world.y[slot], world.size[slot], world.angle[slot]])
    theta, value, _, _ = compass_ascent(without_aux(score), theta0, INITIAL_STEP, ITERATIONS, 1e-3)
    period = jnp.asarray(table["angle_period"])[kind]  # the mark density's support: [0, period) (0: any)
    angle = jnp.where(period > 0, jnp.mod(theta[3], jnp.where(period > 0, period, 1.0)), theta[3])
    return theta.at[3].set(angle), value


@partial(jax.jit, static_argnums=(0,))
def refit_objects(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array) -> tuple[Scene, Array]:
    """Every active object refitted in turn, slot by slot (module docstring), one compiled ``lax.scan`` over
    the slots (inactive ones skipped by ``lax.cond``); returns the world and how many refits were kept."""

    def visit(carry, slot):
        def refit(c):
            world, current, kept = c
            theta, value = refit_object(config, world, slot, path, padded)
            better = value > current
            chosen = jax.tree.map(lambda new, old: jnp.where(better, new, old), with_marks(world, slot, theta), world)
            return chosen, jnp.where(better, value, current), kept + better.astype(jnp.int32)

        return jax.lax.cond(carry[0].active[slot], refit, lambda c: c, carry), None

    start = (world, flight_log_likelihood(config, world, path, padded), jnp.zeros((), jnp.int32))
    (world, _, kept), _ = jax.lax.scan(visit, start, jnp.arange(world.active.shape[0]))
    return world, kept
