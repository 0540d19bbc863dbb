"""Where a chain starts: an empty scene, or a "saturated" one (report §3.1).

A chain started empty must find every object by births. A saturated start instead fills many slots with
objects drawn independently from the per-object prior -- type ``m`` with probability
``lambda_m / Lambda``, centre from the location density ``w / |B|_w``, sizes and angle uniform, depth
``U(0, 1)`` -- so that the death and within-model moves only need to remove or refine the wrong ones.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from model.prior import ScenePrior, type_table
from model.scene import Scene, empty_scene
from model.types import Array, PRNGKey


def draw_objects(key: PRNGKey, prior: ScenePrior, shape: tuple[int, int], num: int | Array) -> Scene:
    """A scene whose first ``num`` slots hold independent draws from the per-object prior ``f(nu)``."""
    h, w = shape
    c = prior.capacity
    tab = type_table(prior)
    k_kind, k_pix, k_xy, k_s, k_s2, k_a, k_d = jax.random.split(key, 7)
    kind = jax.random.categorical(k_kind, jnp.asarray(tab["log_type_prob"]), shape=(c,)).astype(jnp.int32)
    if prior.intensity is None:
        xy = jax.random.uniform(k_xy, (c, 2)) * jnp.array([w, h], jnp.float32)
    else:
        with np.errstate(divide="ignore"):
            log_w = jnp.asarray(np.log(prior.intensity).reshape(-1), jnp.float32)
        pix = jax.random.categorical(k_pix, log_w, shape=(c,))
        corner = jnp.stack([pix % w, pix // w], axis=-1).astype(jnp.float32)
        xy = corner + jax.random.uniform(k_xy, (c, 2))
    lo, hi = jnp.asarray(tab["size_lo"])[kind], jnp.asarray(tab["size_hi"])[kind]
    size = lo + jax.random.uniform(k_s, (c,)) * (hi - lo)
    lo2, hi2 = jnp.asarray(tab["size2_lo"])[kind], jnp.asarray(tab["size2_hi"])[kind]
    size2 = jnp.where(jnp.asarray(tab["has_size2"])[kind], lo2 + jax.random.uniform(k_s2, (c,)) * (hi2 - lo2), size)
    angle = jax.random.uniform(k_a, (c,)) * jnp.asarray(tab["angle_period"])[kind]
    depth = jax.random.uniform(k_d, (c,))
    return Scene(kind=kind, x=xy[:, 0], y=xy[:, 1], size=size, size2=size2, angle=angle, depth=depth,
                 active=jnp.arange(c) < num)


def saturated_count(prior: ScenePrior, shape: tuple[int, int]) -> int:
    """How many objects a saturated start holds: twice the prior mean plus ten, at most half the slots
    (and at least one), so that births remain possible."""
    mean = prior.expected_count(shape)
    return int(max(1, min(prior.capacity // 2 if prior.capacity > 1 else 1, round(2 * mean + 10))))


def draw_from_candidates(key: PRNGKey, prior: ScenePrior, table, capacity: int, num_draws: int) -> Scene:
    """A start scene built from an image-fitted candidate table (``kernels.moves.object_proposal``).

    ``num_draws`` objects are drawn from the table's candidate mixture ``g`` in turn (``object_proposal.draw``
    with its prior share switched off); a draw is kept when no kept object's centre lies within the larger of
    the two circumradii (the table holds each object several times: one candidate per segmentation, type and
    width), and at most ``capacity`` are kept. A starting point for MCMC (report §3.1's saturated start, made
    data-driven), not a draw from any target: the chain that follows corrects it.
    """
    from kernels.moves import object_proposal
    from model.prior import circumradius

    table = object_proposal.as_arrays(table)._replace(log_p_prior=jnp.float32(-jnp.inf))
    any_candidate = jnp.any(jnp.isfinite(table.log_weight))
    start = empty_scene(capacity)

    def body(scene, k):
        obj = object_proposal.draw(k, prior, table, (1, 1))
        r_new = circumradius(prior, obj["kind"], obj["size"], obj["size2"])
        r_old = circumradius(prior, scene.kind, scene.size, scene.size2)
        near = scene.active & (jnp.hypot(scene.x - obj["x"], scene.y - obj["y"]) < jnp.maximum(r_old, r_new))
        slot = jnp.argmin(scene.active.astype(jnp.int32))
        keep = any_candidate & ~jnp.any(near) & ~scene.active[slot]
        new = Scene(**{name: getattr(scene, name).at[slot].set(obj[name]) for name in
                       ("kind", "x", "y", "size", "size2", "angle", "depth")}, active=scene.active.at[slot].set(True))
        return jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, scene), None

    scene, _ = jax.lax.scan(body, start, jax.random.split(key, num_draws))
    return scene

