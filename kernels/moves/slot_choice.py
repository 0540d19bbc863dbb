"""Choosing the object a move acts on: a uniformly random slot among those a mask allows.

Every fixed-dimension move starts by picking one object uniformly among the ``n`` eligible ones, so its
forward selection probability is ``1/n``. When the move leaves the eligible set unchanged (a location
move keeps every object active, a rotation keeps every object's type) the reverse move picks the same
object with the same ``1/n`` and the factor cancels from the acceptance ratio.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from model.types import Array, PRNGKey


def choose_slot(key: PRNGKey, eligible: Array) -> tuple[Array, Array]:
    """A uniform draw among the ``True`` entries of ``eligible`` ``(C,)``, and their number ``n``.

    Returns ``(slot, n)``; when ``n == 0`` the slot is arbitrary (callers pass ``valid = n > 0``).
    """
    n = jnp.sum(eligible).astype(jnp.int32)
    logits = jnp.where(eligible, 0.0, -jnp.inf)
    logits = jnp.where(n > 0, logits, 0.0)  # keep categorical well defined when nothing is eligible
    return jax.random.categorical(key, logits).astype(jnp.int32), n


def slot_pair(slot: Array) -> Array:
    """The ``(2,)`` slot list ``model.window`` wants for a one-object change (the slot repeated)."""
    return jnp.stack([slot, slot]).astype(jnp.int32)
