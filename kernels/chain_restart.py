"""Warm-up restarts of stuck chains from the best chain of their image.

Started empty, a chain of ``SceneRJMCMC`` can settle for its whole run in a local mode of the scene
posterior far below the others: on the accuracy study's 128 x 128 scenes (``experiments.accuracy_rjmcmc``,
seeds 0-2) single chains sat 35-600 nats below the best chain of their image (an object covered by two
off copies, two objects explained by one wrong-sized one), and the count's posterior mode then follows
whichever chains got stuck. No move of the mixture leaves such a mode within a run: every way out first
loses tens of nats.

During warm-up any rule may choose where a chain continues (nothing of warm-up is kept; the kept draws
are the exact kernel's from wherever warm-up ends), so at a few warm-up iterations each chain whose log
joint ``log p(scene) + log p(y | scene)`` is more than ``gap`` nats below the best chain of its image
continues from a copy of that chain's state (its own random key, scales and counters kept, so the copies
diverge afterwards). A chain within ``gap`` of the best is left alone: the posterior's own spread of the
log joint is small here (the likelihood is piecewise constant, objects sit on plateaus a few hundredths
of a pixel wide: kept draws of a chain span 1-8 nats), so 10 nats separates "stuck" from "elsewhere in
the same mode"; a chain restarted needlessly only loses diversity, never exactness (the kept draws are
the exact kernel's whatever warm-up did). The stuck chains seen were 16-600 nats down (two copies of one
object: 16-30). A region of scenes ``gap`` nats below the best carries posterior mass
``~ e^-gap`` times the best region's, times the ratio of their volumes; it is dropped, which is the
approximation made here (a chain that never visits it would drop it too).

The diagnostic cost: restarted chains share their start, so between-chain R-hat then measures mixing
from that start, not agreement among independent starts; the restart is therefore done well before the
end of warm-up so that the copies decorrelate while warm-up lasts.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from model.types import Array

DEFAULT_GAP = 10.0
"""Nats below the best chain beyond which a chain is restarted (module docstring)."""


def restart_sources(log_joint: Array, gap: float = DEFAULT_GAP) -> Array:
    """``(..., C)`` index of the chain each chain continues from: the best chain of its row
    (``argmax log_joint``) where ``log_joint < max - gap``, else itself. A non-finite log joint counts as
    stuck."""
    best = jnp.argmax(jnp.where(jnp.isfinite(log_joint), log_joint, -jnp.inf), axis=-1)
    top = jnp.take_along_axis(log_joint, best[..., None], axis=-1)
    stuck = ~(log_joint >= top - gap)
    own = jnp.broadcast_to(jnp.arange(log_joint.shape[-1]), log_joint.shape)
    return jnp.where(stuck, best[..., None], own)


def restart_stuck_chains(chains: Any, log_joint: Array, gap: float = DEFAULT_GAP) -> tuple[Any, Array]:
    """Copy the best chain's state into every chain more than ``gap`` nats below it.

    ``chains``: a pytree whose leaves have leading axes ``log_joint.shape`` (``(..., C)``: e.g. images and
    chains), the part of the chain state to copy (the scene with its likelihood cache and densities: not
    the random key, so the copies diverge). Returns the new pytree and the ``(..., C)`` source indices.
    """
    src = restart_sources(log_joint, gap)
    lead = log_joint.ndim

    def take(a: Array) -> Array:
        idx = src.reshape(src.shape + (1,) * (a.ndim - lead))
        return jnp.take_along_axis(a, jnp.broadcast_to(idx, src.shape + a.shape[lead:]), axis=lead - 1)

    return jax.tree_util.tree_map(take, chains), src
