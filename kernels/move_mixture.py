"""A mixture of moves as one Markov kernel.

Each step draws the move type from the step's key and runs only that move (``lax.switch``). Under
``vmap`` over chains the key that picks the move must be shared by all chains, or the switch index is
batched and every branch runs every step (DESIGN.md); ``mixture_step`` therefore takes a separate
``select_key`` that the caller keeps unbatched. A mixture of kernels each invariant for the target is
invariant for the target.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from kernels.scene_state import Move, MoveInfo, SceneState
from model.types import Array, PRNGKey


def mixture_step(select_key: PRNGKey, move_key: PRNGKey, state: SceneState, moves: Sequence[Move],
                 log_weights: Array, scales: Array) -> tuple[SceneState, MoveInfo]:
    """Pick move ``m ~ Categorical(weights)`` with ``select_key``; apply it with ``move_key``, ``scales[m]``."""
    move_id = jax.random.categorical(select_key, log_weights)
    branches = [lambda k, s, c, mv=mv: mv(k, s, c) for mv in moves]
    new_state, info = jax.lax.switch(move_id, branches, move_key, state, scales[move_id])
    return new_state, info._replace(move_id=move_id.astype(jnp.int32))
