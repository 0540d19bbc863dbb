"""Occlusion-order move: swap the depth keys of two overlapping objects.

Where two objects overlap, which one is in front (the smaller ``depth``) decides who owns the shared
pixels. Moving one object's depth past the other's with a random walk would be slow when other objects
sit between them in depth, so this move exchanges the two keys directly.

Pick ``j`` uniformly among the ``K`` active objects, then ``i`` uniformly among the ``n_j`` active
objects ``!= j`` whose bounding discs meet ``j``'s (``|c_i - c_j| < r_i + r_j``, circumradii ``r``);
``n_j = 0`` rejects. Swap ``depth_i <-> depth_j``. The unordered pair ``{i, j}`` is proposed with

    q = (1/K) (1/n_j + 1/n_i),

and since the swap changes neither locations nor sizes, the overlap sets, ``K`` and therefore ``q`` are
the same for the reverse swap. The depth prior is ``U(0,1)`` per object, a product that a permutation
leaves unchanged, so

    A = p(y | theta') / p(y | theta).

The move is its own inverse, so it is reversible; together with moves that refresh depths (birth/death)
the chain visits every occlusion order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.slot_choice import choose_slot
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import circumradius
from model.scene import Scene
from model.types import Array, PRNGKey


def overlapping(ctx: MoveContext, scene: Scene, slot: Array) -> Array:
    """``(C,)`` bool: active objects other than ``slot`` whose bounding discs meet ``slot``'s."""
    r = circumradius(ctx.prior, scene.kind, scene.size, scene.size2)
    dist2 = (scene.x - scene.x[slot]) ** 2 + (scene.y - scene.y[slot]) ** 2
    meet = dist2 < (r + r[slot]) ** 2
    return meet & scene.active & (jnp.arange(scene.active.shape[0]) != slot)


def build_depth_swap_move(ctx: MoveContext) -> Move:
    """The depth-swap move (ignores ``scale``)."""

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        k_first, k_second, k_acc = jax.random.split(key, 3)
        scene = state.scene
        first, count = choose_slot(k_first, scene.active)
        second, n_first = choose_slot(k_second, overlapping(ctx, scene, first))
        new_scene = replace_slot(replace_slot(scene, first, depth=scene.depth[second]), second,
                                 depth=scene.depth[first])
        slots = jnp.stack([first, second]).astype(jnp.int32)
        return Proposal(k_acc, new_scene, slots, jnp.zeros((), jnp.float32), (count > 0) & (n_first > 0))

    return ProposalMove(ctx, propose)
