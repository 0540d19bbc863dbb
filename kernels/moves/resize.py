"""Resize move (report §3.1.1): a symmetric random walk on an object's size(s).

Pick one object ``j`` uniformly among the ``K`` active ones and propose

    size' = size + sigma * scale * e1,     size2' = size2 + sigma * scale * e2   (two-size types),
    size2' = size'                                                           (one-size types),

with ``e1, e2 ~ N(0, 1)``. The Gaussian increments are symmetric, the map is a translation (Jacobian 1)
and the object choice is ``1/K`` both ways, so ``log q(old | new) - log q(new | old) = 0`` and

    A = [p(y | theta') / p(y | theta)] * [p_d(size', size2') / p_d(size, size2)],

where the size prior is uniform on the type's ranges: the ratio is 1 inside and 0 outside (a proposal
outside the range is rejected through the prior's ``-inf``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import type_table
from model.types import Array, PRNGKey


def build_resize_move(ctx: MoveContext, step: float = 0.75) -> Move:
    """The Gaussian random-walk resize move; ``step`` is the increment sd in pixels at ``scale = 1``."""
    if not (step > 0):
        raise ValueError(f"step must be positive, got {step!r}")
    has_size2 = jnp.asarray(type_table(ctx.prior)["has_size2"])

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        k_slot, k_step, k_acc = jax.random.split(key, 3)
        scene = state.scene
        slot, count = choose_slot(k_slot, scene.active)
        e = jax.random.normal(k_step, (2,)) * (step * scale)
        new_size = scene.size[slot] + e[0]
        new_size2 = jnp.where(has_size2[scene.kind[slot]], scene.size2[slot] + e[1], new_size)
        new_scene = replace_slot(scene, slot, size=new_size, size2=new_size2)
        return Proposal(k_acc, new_scene, slot_pair(slot), jnp.zeros((), jnp.float32), count > 0)

    return ProposalMove(ctx, propose)
