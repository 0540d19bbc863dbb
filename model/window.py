"""The likelihood engine moves use: a cache, the change in log likelihood of a local edit, a commit.

API (stable; moves in ``kernels/`` call only this):

- ``init_cache(prior, scene, image) -> LikelihoodCache`` -- full render (initialisation).
- ``evaluate_change(prior, image, scene, new_scene, cache, slots) -> (delta, CacheUpdate)`` where
  ``new_scene`` differs from ``scene`` only in the slots listed in ``slots`` (int32 ``(2,)``; repeat a
  slot for a one-object change). ``delta = log p(image | new_scene) - log p(image | scene)``.
- ``commit(cache, update, accept) -> LikelihoodCache`` -- the cache of ``new_scene`` where ``accept``,
  else ``cache`` unchanged.

THIS FIRST VERSION IS A FULL RE-RENDER behind the final API, so that moves can be written and tested
against it; the window-local version (report §5) replaces the internals without changing the API.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from model.prior import ScenePrior
from model.render import ComponentStatistics, component_log_likelihood, component_statistics, owner_map
from model.scene import Scene
from model.types import Array, Image, OwnerMap


class LikelihoodCache(NamedTuple):
    """What a chain keeps to evaluate local changes.

    owner : (H, W) int32 owner map (slot index, ``capacity`` for background).
    stats : per-component sufficient statistics.
    component_log_lik : (C + 1,) log marginal per component.
    log_likelihood : scalar, the sum of ``component_log_lik``.
    """

    owner: OwnerMap
    stats: ComponentStatistics
    component_log_lik: Array
    log_likelihood: Array


CacheUpdate = LikelihoodCache  # in the full-render version the update is the new cache


def init_cache(prior: ScenePrior, scene: Scene, image: Image) -> LikelihoodCache:
    """Render ``scene`` on ``image`` in full."""
    owner = owner_map(prior, scene, image.shape[:2])
    stats = component_statistics(owner, image, scene.active.shape[0] + 1, prior.centre)
    comp = component_log_likelihood(prior, stats)
    return LikelihoodCache(owner, stats, comp, jnp.sum(comp))


def evaluate_change(prior: ScenePrior, image: Image, scene: Scene, new_scene: Scene, cache: LikelihoodCache,
                    slots: Array) -> tuple[Array, CacheUpdate]:
    """``log p(image | new_scene) - log p(image | scene)`` and the update that ``commit`` applies."""
    new_cache = init_cache(prior, new_scene, image)
    return new_cache.log_likelihood - cache.log_likelihood, new_cache


def commit(cache: LikelihoodCache, update: CacheUpdate, accept: Array) -> LikelihoodCache:
    """The updated cache where ``accept`` is true, else ``cache``."""
    return jax.tree_util.tree_map(lambda new, old: jnp.where(accept, new, old), update, cache)
