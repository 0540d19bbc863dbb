"""The occupancy map: the posterior probability that each pixel is covered by some object.

A label-invariant summary (no slot identities needed): for pixel ``p``,

    occupancy(p) = P(some object covers p | image) ~= (1/S) sum_s 1[ exists active j in draw s : p in nu_j ],

estimated from ``S`` posterior draws (evenly thinned to at most ``max_draws``). Rendering every draw's
full coverage would cost ``O(S C H W)``; instead each active object is rasterised on a fixed window of
side ``2 R + 2`` around its centre (``R`` the largest circumradius the prior allows, so the window
always holds the object) and OR-ed into that draw's map. Free slots are skipped with an unbatched
``lax.cond``, so the cost is ``O(sum_s K_s R^2 + S H W)``.
"""

from __future__ import annotations

import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from model.prior import ScenePrior
from model.render import coverage, pixel_centres
from model.scene import Scene

DEFAULT_MAX_DRAWS = 1000


def occupancy_map(prior: ScenePrior, samples: Mapping[str, np.ndarray], shape: tuple[int, int], *,
                  max_draws: int = DEFAULT_MAX_DRAWS) -> np.ndarray:
    """``(H, W)`` float32 fraction of posterior draws in which each pixel is covered by an object.

    ``samples`` holds ``num_objects`` ``(...,)`` and the compacted slot arrays ``kind, x, y, size,
    size2, angle`` ``(..., C)`` (``model.scene.scene_to_sites`` per draw; leading axes flattened).
    """
    height, width = int(shape[0]), int(shape[1])
    counts = np.asarray(samples["num_objects"]).reshape(-1)
    num_draws = counts.shape[0]
    if num_draws == 0:
        raise ValueError("no posterior draws")
    capacity = np.asarray(samples["x"]).shape[-1]
    keep = np.unique(np.linspace(0, num_draws - 1, min(num_draws, max_draws)).round().astype(int))
    fields = {}
    for name in ("kind", "x", "y", "size", "size2", "angle"):
        source = samples[name] if name in samples or name != "size2" else samples["size"]
        fields[name] = jnp.asarray(np.asarray(source).reshape(num_draws, capacity)[keep])
    fields["kind"] = fields["kind"].astype(jnp.int32)
    active = jnp.asarray(np.arange(capacity)[None, :] < counts[keep, None])
    half = int(math.ceil(prior.max_circumradius())) + 1
    total = _occupancy_sum_fn(prior, height, width, half)(fields, active)
    return np.asarray(total, np.float32) / len(keep)


def _occupancy_sum_fn(prior: ScenePrior, height: int, width: int, half: int):
    side = 2 * half
    # the map is padded by a window on every side, so windows of objects near the edge stay in bounds
    padded = (height + 2 * side, width + 2 * side)

    def object_window(kind, x, y, size, size2, angle):
        row0 = jnp.floor(y).astype(jnp.int32) - half
        col0 = jnp.floor(x).astype(jnp.int32) - half
        px, py = pixel_centres((side, side), row0, col0)
        one = Scene(kind=kind[None], x=x[None], y=y[None], size=size[None], size2=size2[None], angle=angle[None],
                    depth=jnp.zeros(1, jnp.float32), active=jnp.ones(1, bool))
        return coverage(prior, one, px, py)[0], row0 + side, col0 + side

    def draw_map(fields, active):
        def add_slot(covered, slot):
            values, on = slot

            def paint(covered):
                window, r0, c0 = object_window(*values)
                old = jax.lax.dynamic_slice(covered, (r0, c0), (side, side))
                return jax.lax.dynamic_update_slice(covered, old | window, (r0, c0))

            return jax.lax.cond(on, paint, lambda c: c, covered), None

        slots = tuple(fields[name] for name in ("kind", "x", "y", "size", "size2", "angle"))
        covered, _ = jax.lax.scan(add_slot, jnp.zeros(padded, bool), (slots, active))
        return covered[side:side + height, side:side + width]

    @jax.jit
    def occupancy_sum(fields, active):
        def add_draw(total, draw):
            f, a = draw
            return total + draw_map(f, a).astype(jnp.float32), None

        total, _ = jax.lax.scan(add_draw, jnp.zeros((height, width), jnp.float32), (fields, active))
        return total

    return occupancy_sum
