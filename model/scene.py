"""The scene state: a fixed-capacity pytree of object slots.

Under ``jit`` shapes are static, so a scene is ``capacity`` slots, each either active (an object) or
free. Active slots need not be contiguous; ``compact`` sorts them first (the order the NumPyro model's
sites use, where slot ``i`` is active iff ``i < num_objects``). The prior is exchangeable, so the slot
order carries no information. ``depth`` fixes occlusion: of the active objects covering a pixel the one
with the smallest depth is visible (report §2: "if i < j then nu_i obscures nu_j").
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from model.types import Array


class Scene(NamedTuple):
    """Objects in fixed-capacity slots (every field has shape ``(capacity,)``).

    kind : int32 index into ``ScenePrior.types``.
    x, y : centre in pixel coordinates (x the column, y the row).
    size : first size (circle radius, square half side, ...).
    size2 : second size (equal to ``size`` for one-size types).
    angle : rotation in radians.
    depth : occlusion key in [0, 1); smaller is in front.
    active : whether the slot holds an object.
    """

    kind: Array
    x: Array
    y: Array
    size: Array
    size2: Array
    angle: Array
    depth: Array
    active: Array


SLOT_FIELDS = ("kind", "x", "y", "size", "size2", "angle", "depth")


def empty_scene(capacity: int) -> Scene:
    """A scene with ``capacity`` free slots."""
    z = jnp.zeros((capacity,), jnp.float32)
    return Scene(kind=jnp.zeros((capacity,), jnp.int32), x=z, y=z, size=jnp.ones_like(z), size2=jnp.ones_like(z),
                 angle=z, depth=z, active=jnp.zeros((capacity,), bool))


def capacity_of(scene: Scene) -> int:
    """Number of slots."""
    return scene.active.shape[-1]


def num_objects(scene: Scene) -> Array:
    """``K``, the number of active slots."""
    return jnp.sum(scene.active, axis=-1).astype(jnp.int32)


def counts_by_type(scene: Scene, num_types: int) -> Array:
    """``N_m`` for each type ``m``: shape ``(..., num_types)``."""
    onehot = scene.kind[..., None] == jnp.arange(num_types)
    return jnp.sum(onehot & scene.active[..., None], axis=-2).astype(jnp.int32)


def compact_order(active: Array) -> Array:
    """The slot permutation of ``compact``: the active slots first, in their original order (stable)."""
    return jnp.argsort(~active, stable=True)


def compact(scene: Scene) -> Scene:
    """The same objects with the active slots first, in their original order (stable)."""
    order = compact_order(scene.active)
    return Scene(*(field[order] for field in scene))


def scene_from_lists(capacity: int, kind, x, y, size, size2=None, angle=None, depth=None) -> Scene:
    """Build a scene from per-object Python/NumPy lists (the first ``len(x)`` slots active).

    ``size2`` defaults to ``size``, ``angle`` to 0, and ``depth`` to evenly spaced keys in list order
    (the first object in front).
    """
    k = len(x)
    if k > capacity:
        raise ValueError(f"capacity: {k} objects do not fit in {capacity} slots")
    size2 = size if size2 is None else size2
    angle = [0.0] * k if angle is None else angle
    depth = [(i + 0.5) / max(k, 1) for i in range(k)] if depth is None else depth

    def pad(values, dtype, fill):
        arr = jnp.full((capacity,), fill, dtype)
        return arr.at[:k].set(jnp.asarray(values, dtype)) if k else arr

    return Scene(kind=pad(kind, jnp.int32, 0), x=pad(x, jnp.float32, 0.0), y=pad(y, jnp.float32, 0.0),
                 size=pad(size, jnp.float32, 1.0), size2=pad(size2, jnp.float32, 1.0),
                 angle=pad(angle, jnp.float32, 0.0), depth=pad(depth, jnp.float32, 0.0),
                 active=jnp.arange(capacity) < k)


def scene_to_sites(scene: Scene) -> dict[str, Array]:
    """The NumPyro sample-site values of a scene: ``num_objects`` and the compacted slot arrays.

    ``scene_model``'s sites are ``num_objects`` and, under the ``slots`` plate, ``kind, x, y, size,
    size2, angle, depth``, with slot ``i`` active iff ``i < num_objects``.
    """
    c = compact(scene)
    sites = {name: getattr(c, name) for name in SLOT_FIELDS}
    sites["num_objects"] = num_objects(scene)
    return sites


def sites_to_scene(sites: dict[str, Array]) -> Scene:
    """Inverse of ``scene_to_sites``."""
    capacity = sites["x"].shape[-1]
    active = jnp.arange(capacity) < jnp.asarray(sites["num_objects"])[..., None]
    return Scene(**{name: jnp.asarray(sites[name]) for name in SLOT_FIELDS}, active=active)
