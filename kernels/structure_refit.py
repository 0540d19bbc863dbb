"""The structural climb on ALL frames: two world objects replaced by one (merge), one by two (split).

Why
---
``kernels.object_refit`` moves one object's marks and ``kernels.type_refit`` changes one object's type; neither
changes the number of objects. At the TRUE path (the nine saved ``bench_flight`` states, after steps 1-3 of
``experiments.mosaic_remap``) the errors left after them are mostly of two kinds that need it: a duplicate
beside a found object, where replacing the pair by ONE object refitted on all frames gains +917 / +2,342 nats,
and one map object spanning two touching true objects, where TWO objects refitted on all frames gain +1,851 /
+1,360 nats (session 16's diagnosis).

The objective
-------------
With the path ``x`` held, the log posterior of the world is, up to a constant,

    J(X) = log PP(X) + sum_c log m(S_c(0:T-1)),     log PP(X) = sum_{i active} (log Lambda + log f(nu_i)),

``PP`` the Poisson process density with respect to the unit-rate process (``Lambda`` the prior's total rate per
unit area, ``f`` the mark density without the location, ``kernels.flight_filter.log_mark_density``: the
count's ``Poisson(Lambda |B|)`` and the uniform location's ``1 / |B|`` leave ``Lambda`` per object, the rest is a
constant), ``m`` the
collapsed marginals of every component over all frames (``kernels.object_refit.flight_log_likelihood``). A
merge changes ``log PP`` by ``-log Lambda + log f(nu) - log f(nu_i) - log f(nu_j)``, a split by ``+log Lambda +
log f(nu_a) + log f(nu_b) - log f(nu_i)``; the count's prior is in these terms, so a replacement wins only when
the pixels pay for the object it adds (about ``log Lambda + log f = -10`` nats here) or it removes.

The step
--------
``restructure_objects`` is one Gauss-Seidel sweep, one compiled ``lax.scan`` over a fixed candidate list (fixed
work per candidate, skipped by ``lax.cond`` when its objects are gone):

- **merge** (2 -> 1): the ``MAX_MERGES`` pairs of active objects whose bounding discs (``circumradius``) overlap
  or come within ``TOUCH`` px, most overlapping first. For every one-size type ``k``, the start is
  ``kernels.refit_merge.stack_start(k, pair)`` (the area-weighted centre, the size whose equal-area radius
  encloses both, the larger turnable piece's angle) in the front object's place (its slot and the smaller depth),
  the other removed; each start is refitted on all frames (``kernels.object_refit.refit_object``, ``REFITS``
  times: each ascent restarts the compass step) and kept when ``J`` rises; the types in turn, so the first
  type whose merge raises ``J`` is kept (``kernels.type_refit``, after this step, may change it).
- **split** (1 -> 2): the ``MAX_SPLITS`` largest one-size objects whose equal-area radius ``r`` is at least
  ``r_min / HALF_RADIUS`` (``r_min`` the smallest equal-area radius the prior allows, so both halves are in its
  support). On ``SPLIT_AXES`` axes ``phi = angle + a pi / SPLIT_AXES`` two objects of the parent's type, at
  ``c +- r / 2 (cos phi, sin phi)`` with equal-area radius ``HALF_RADIUS r`` and the parent's angle, the second
  in a free slot just in front of the first; the axis of the largest unrefitted ``J`` is refitted (the first
  half, the second, the first again, each on all frames) and kept when ``J`` rises and the halves' centres
  are at least the smaller half's equal-area radius apart. That last condition is no part of ``J``: the
  compass refit stalls ~0.2 px off an object's mode (``kernels.object_refit``), and there two nearly
  coincident copies of the object fit its rim better than one (on the planted flight of
  ``tests/test_structure_refit.py``, +700 nats): the duplicates the merge removes, not the two objects the
  split is for (touching or overlapping ones, whose centres lie apart). ``kernels.type_refit``, after this
  step in ``experiments.mosaic_remap``, may re-type the halves.

Measured (``experiments.mosaic_remap``'s docstring, session 17): at the true path the map F1 after step 3 on
flights 2 4 6 8 rose from .833 .800 .941 .833 to .917 .889 1.00 .833; in the product's stage on the nine saved
states the mean map F1 after the pass rose from .921 to .936 (better on two flights, worse by one object on one);
two sweeps cost ~14 s a flight compiled on the loaded machine.

Every kept change raises ``J``, so a sweep never lowers it. What it is: a deterministic climb like the rest of
step 3 of ``experiments.mosaic_remap`` (a plug-in optimisation of the map given the path, not an MCMC move: the
exact final pass, ``kernels.map_smoothing``, with its reversible split/merge, comes after it).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from kernels import flight_filter as ff
from kernels.object_refit import flight_log_likelihood, refit_object
from kernels.refit_merge import equal_area_factors, stack_start
from kernels.scene_state import replace_slot
from kernels.type_refit import log_mark_sum
from model.prior import circumradius, type_table
from model.scene import Scene
from model.types import Array

MAX_MERGES = 6
"""Candidate pairs per sweep (the most overlapping)."""
MAX_SPLITS = 6
"""Candidate objects per sweep (the largest that can hold two)."""
TOUCH = 1.0
"""A pair is a merge candidate when its bounding discs are less than this far apart (px)."""
SPLIT_AXES = 4
"""Axes screened per split candidate (the best one is refitted)."""
HALF_RADIUS = 0.6
"""A split half's equal-area radius, as a fraction of the parent's."""


def log_process_density(config: ff.FlightFilterConfig, world: Scene) -> Array:
    """``log PP(X) = sum_i (log Lambda + log f(nu_i))`` over the active objects (module docstring)."""
    return log_mark_sum(config, world, math.log(config.prior.total_rate))


def world_objective(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array) -> Array:
    """``J(X) = log PP(X) + sum_c log m`` (module docstring)."""
    return flight_log_likelihood(config, world, path, padded) + log_process_density(config, world)


def _place(world: Scene, slot: Array, kind: Array, theta: Array, depth: Array) -> Scene:
    """``world`` with a one-size object ``(kind, theta = (x, y, size, angle), depth)`` active in ``slot``."""
    return replace_slot(world, slot, kind=kind, x=theta[0], y=theta[1], size=theta[2], size2=theta[2], angle=theta[3],
                        depth=depth, active=True)


def _equal_area_radius(config: ff.FlightFilterConfig, world: Scene, slots) -> Array:
    """The equal-area radius of one-size objects ``slots``: size over the type's ``equal_area_factors``."""
    return world.size[slots] / equal_area_factors(config.prior)[world.kind[slots]]


def _one_size_kinds(config: ff.FlightFilterConfig) -> np.ndarray:
    return np.flatnonzero(~type_table(config.prior)["has_size2"]).astype(np.int32)


def merge_candidates(config: ff.FlightFilterConfig, world: Scene) -> tuple[Array, Array, Array]:
    """``(first, second, valid)`` ``(MAX_MERGES,)``: the pairs of active objects whose bounding discs overlap or
    come within ``TOUCH`` px, most overlapping first (``first`` the one in front)."""
    radius = circumradius(config.prior, world.kind, world.size, world.size2)
    gap = jnp.hypot(world.x[:, None] - world.x[None], world.y[:, None] - world.y[None]) - radius[:, None] - radius[None]
    n = world.active.shape[0]
    upper = jnp.triu(jnp.ones((n, n), bool), 1) & world.active[:, None] & world.active[None] & (gap < TOUCH)
    score, flat = jax.lax.top_k(jnp.where(upper, -gap, -jnp.inf).ravel(), MAX_MERGES)
    i, j = flat // n, flat % n
    front = world.depth[i] <= world.depth[j]
    return jnp.where(front, i, j), jnp.where(front, j, i), jnp.isfinite(score)


def split_candidates(config: ff.FlightFilterConfig, world: Scene) -> tuple[Array, Array]:
    """``(slot, valid)`` ``(MAX_SPLITS,)``: the largest active one-size objects whose equal-area radius is at least
    ``r_min / HALF_RADIUS`` (module docstring)."""
    table = type_table(config.prior)
    r_min = min(t.size_range[0] * math.sqrt(float(t.area(1.0, 1.0)) / math.pi) for t in config.prior.types)
    radius = _equal_area_radius(config, world, slice(None))
    ok = world.active & ~jnp.asarray(table["has_size2"])[world.kind] & (radius >= r_min / HALF_RADIUS)
    score, slot = jax.lax.top_k(jnp.where(ok, radius, -jnp.inf), MAX_SPLITS)
    return slot, jnp.isfinite(score)


REFITS = 3
"""Refits per candidate: a merge's object three times (each ascent restarts the compass step), a split's first
half, second half, first half again."""


def _merge_start(config: ff.FlightFilterConfig, world: Scene, first: Array, second: Array, kind: Array
                 ) -> tuple[Scene, Array]:
    """A merge's start (module docstring): the pair replaced by one ``kind`` object in ``first``'s slot; and the
    slots to refit."""
    pair = jnp.stack([first, second])
    theta = stack_start(config.prior, kind, world.x[pair], world.y[pair], world.kind[pair], world.size[pair],
                        world.angle[pair])
    rest = world._replace(active=world.active.at[second].set(False))
    start = _place(rest, first, kind, theta, jnp.minimum(world.depth[first], world.depth[second]))
    return start, jnp.full((REFITS,), first)


def _split_start(config: ff.FlightFilterConfig, world: Scene, slot: Array, path: Array, padded: Array
                 ) -> tuple[Scene, Array]:
    """A split's start (module docstring): of the ``SPLIT_AXES`` pairs of halves the one of the largest ``J``; and
    the slots to refit (the free slot holds the second half)."""
    factors = equal_area_factors(config.prior)
    kind = world.kind[slot]
    radius = world.size[slot] / factors[kind]
    free = jnp.argmin(world.active)
    axes = world.angle[slot] + jnp.pi * jnp.arange(SPLIT_AXES, dtype=jnp.float32) / SPLIT_AXES
    size = HALF_RADIUS * radius * factors[kind]
    depth = world.depth[slot]

    def halves(phi):
        dx, dy = 0.5 * radius * jnp.cos(phi), 0.5 * radius * jnp.sin(phi)
        first = jnp.stack([world.x[slot] + dx, world.y[slot] + dy, size, world.angle[slot]])
        second = jnp.stack([world.x[slot] - dx, world.y[slot] - dy, size, world.angle[slot]])
        new = _place(_place(world, slot, kind, first, depth), free, kind, second,
                     jnp.nextafter(depth, jnp.float32(-1.0)))
        return new, world_objective(config, new, path, padded)

    starts, values = jax.vmap(halves)(axes)
    start = jax.tree.map(lambda a: a[jnp.argmax(values)], starts)
    return start, jnp.stack([slot, free, slot])


def _apart(config: ff.FlightFilterConfig, world: Scene, slots: Array) -> Array:
    """Whether a split's refitted halves (slots ``slots[0]``, ``slots[1]``) are two objects, not two copies of one:
    their centres at least the smaller equal-area radius apart (module docstring)."""
    pair = slots[:2]
    radius = _equal_area_radius(config, world, pair)
    return jnp.hypot(world.x[pair[0]] - world.x[pair[1]], world.y[pair[0]] - world.y[pair[1]]) >= jnp.min(radius)


def candidates(config: ff.FlightFilterConfig, world: Scene) -> tuple[Array, Array, Array, Array, Array]:
    """The sweep's candidate list ``(op, a, b, kind, valid)``, each ``(C,)``: ``op`` 0 a merge of the pair
    ``(a, b)`` (``a`` in front) into a ``kind`` object, for each pair of ``merge_candidates`` and each one-size
    type; ``op`` 1 a split of object ``a`` (``split_candidates``)."""
    first, second, merge_ok = merge_candidates(config, world)
    slots, split_ok = split_candidates(config, world)
    kinds = jnp.asarray(_one_size_kinds(config))
    m, k = MAX_MERGES, kinds.shape[0]
    op = jnp.concatenate([jnp.zeros((m * k,), jnp.int32), jnp.ones((MAX_SPLITS,), jnp.int32)])
    a = jnp.concatenate([jnp.repeat(first, k), slots])
    b = jnp.concatenate([jnp.repeat(second, k), slots])
    kind = jnp.concatenate([jnp.tile(kinds, m), jnp.zeros((MAX_SPLITS,), jnp.int32)])
    return op, a, b, kind, jnp.concatenate([jnp.repeat(merge_ok, k), split_ok])


@partial(jax.jit, static_argnums=(0,))
def restructure_objects(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array
                        ) -> tuple[Scene, Array]:
    """One sweep over the candidates (module docstring: the merges, then the splits), one compiled ``lax.scan``;
    the world and ``(merges kept, splits kept)``."""
    op, a, b, kind, valid = candidates(config, world)

    def refit_slot(w, slot):
        theta, _ = refit_object(config, w, slot, path, padded)
        return _place(w, slot, w.kind[slot], theta, w.depth[slot]), None

    def visit(carry, item):
        op, a, b, kind, ok = item

        def attempt(c):
            world, current = c
            start, slots = jax.lax.cond(op == 0, lambda w: _merge_start(config, w, a, b, kind),
                                        lambda w: _split_start(config, w, a, path, padded), world)
            new, _ = jax.lax.scan(refit_slot, start, slots)
            value = world_objective(config, new, path, padded)
            better = (value > current + 1e-3) & ((op == 0) | (~world.active[slots[1]] & _apart(config, new, slots)))
            return (jax.tree.map(lambda x, y: jnp.where(better, x, y), new, world), jnp.where(better, value, current),
                    better)

        alive = carry[0].active[a] & carry[0].active[b]
        world, current, better = jax.lax.cond(ok & alive, attempt, lambda c: (*c, jnp.bool_(False)), carry)
        return (world, current), (better & (op == 0), better & (op == 1))

    (world, _), (merges, splits) = jax.lax.scan(visit, (world, world_objective(config, world, path, padded)),
                                                (op, a, b, kind, valid))
    return world, jnp.stack([jnp.sum(merges), jnp.sum(splits)]).astype(jnp.int32)
