"""Drawing a new object's parameters for the transdimensional moves, and where to put it.

Births (``birth_death``) and splits (``split_merge``) create an object whose type, sizes, angle and depth
are drawn from the prior (report §3.1.2, §3.1.4): type ``m`` with probability ``lambda_m / Lambda``,
``size ~ U(size_range_m)``, ``size2 ~ U(size2_range_m)`` (``size2 = size`` for one-size types),
``angle ~ U[0, period_m)`` (0 for rotation-invariant types), ``depth ~ U(0, 1)``. Their density is the
prior object density ``f`` without its location factor, so a move that also draws the location from
the prior has ``q = f`` and the factor cancels from the acceptance ratio.

Locations come either uniformly from the image rectangle (density ``1/|B|``) or from a per-pixel map
``m`` (``sum m = 1``): a pixel ``(r, c)`` with probability ``m[r, c]``, then a uniform point inside it,
so the density at ``(x, y)`` is ``m[floor(y), floor(x)]`` per pixel^2 (pixels have unit area).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from model.prior import ScenePrior, type_table
from model.types import Array, PRNGKey


def draw_object_parameters(key: PRNGKey, prior: ScenePrior) -> dict[str, Array]:
    """``kind, size, size2, angle, depth`` of one object drawn from the prior (location excluded)."""
    k_type, k_size, k_size2, k_angle, k_depth = jax.random.split(key, 5)
    tab = type_table(prior)
    with np.errstate(divide="ignore"):
        log_type = np.log(prior.type_probabilities).astype(np.float32)
    kind = jax.random.categorical(k_type, jnp.asarray(log_type)).astype(jnp.int32)
    size = jax.random.uniform(k_size, minval=jnp.asarray(tab["size_lo"])[kind], maxval=jnp.asarray(tab["size_hi"])[kind])
    second = jax.random.uniform(k_size2, minval=jnp.asarray(tab["size2_lo"])[kind],
                                maxval=jnp.asarray(tab["size2_hi"])[kind])
    size2 = jnp.where(jnp.asarray(tab["has_size2"])[kind], second, size)
    angle = jax.random.uniform(k_angle) * jnp.asarray(tab["angle_period"])[kind]
    depth = jax.random.uniform(k_depth)
    return {"kind": kind, "size": size, "size2": size2, "angle": angle, "depth": depth}


def draw_uniform_location(key: PRNGKey, shape: tuple[int, int]) -> tuple[Array, Array]:
    """A centre ``(x, y)`` uniform on the image rectangle ``[0, W) x [0, H)``."""
    h, w = shape
    u = jax.random.uniform(key, (2,))
    return u[0] * w, u[1] * h


def draw_location_from_map(key: PRNGKey, log_pixel_probs: Array) -> tuple[Array, Array]:
    """A centre drawn from a per-pixel map: pixel ``~ Categorical(exp(log_pixel_probs))``, then uniform inside.

    The pixel is drawn as a row from the row sums, then a column within that row, which is the same
    law (``P(r, c) = M_r * m[r, c] / M_r``) for ``H + W`` instead of ``H W`` categorical draws.
    """
    k_row, k_col, k_jit = jax.random.split(key, 3)
    log_rows = jax.nn.logsumexp(log_pixel_probs, axis=1)
    row = jax.random.categorical(k_row, log_rows)
    col = jax.random.categorical(k_col, log_pixel_probs[row] - log_rows[row])
    jitter = jax.random.uniform(k_jit, (2,))
    return col.astype(jnp.float32) + jitter[0], row.astype(jnp.float32) + jitter[1]


def log_map_density(log_pixel_probs: Array, x: Array, y: Array) -> Array:
    """Density (per pixel^2) of ``draw_location_from_map`` at ``(x, y)``; ``-inf`` outside the image."""
    h, w = log_pixel_probs.shape
    in_image = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    col = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, w - 1)
    row = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, h - 1)
    return jnp.where(in_image, log_pixel_probs[row, col], -jnp.inf)


def first_free_slot(active: Array) -> Array:
    """Index of the first free slot (arbitrary when every slot is active: callers check ``K < C``)."""
    return jnp.argmin(active).astype(jnp.int32)
