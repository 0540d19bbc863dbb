"""Rotate move (report §3.1.1): a wrapped random walk on an object's angle.

Only types with an angle (``angle_period P > 0``: squares ``pi/2``, rectangles and ellipses ``pi``)
can rotate; circles are rotation-invariant and are never picked. Pick one object ``j`` uniformly among
the ``K_rot`` rotatable active objects and propose

    angle' = (angle + sigma * scale * e) mod P,      e ~ N(0, 1).

Angles live on the circle ``[0, P)``: a square turned by 90 degrees is the same square, so the walk
wraps modulo the type's period instead of rejecting at ``0`` or ``P``. The wrapped-normal density
``q(angle' | angle) = sum_k N(angle' - angle + k P; 0, sigma^2)`` is symmetric in the two angles, and
``K_rot`` does not change (types do not change), so the proposal terms cancel:

    A = p(y | theta') / p(y | theta)

(the angle prior is uniform on ``[0, P)`` and the wrapped value stays inside it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import type_table
from model.types import Array, PRNGKey


def build_rotate_move(ctx: MoveContext, step: float = 0.2) -> Move:
    """The wrapped-normal rotate move; ``step`` is the increment sd in radians at ``scale = 1``."""
    if not (step > 0):
        raise ValueError(f"step must be positive, got {step!r}")
    period = jnp.asarray(type_table(ctx.prior)["angle_period"])

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        k_slot, k_step, k_acc = jax.random.split(key, 3)
        scene = state.scene
        p_all = period[scene.kind]
        slot, count = choose_slot(k_slot, scene.active & (p_all > 0))
        p = jnp.where(p_all[slot] > 0, p_all[slot], 1.0)
        new_angle = jnp.mod(scene.angle[slot] + jax.random.normal(k_step) * (step * scale), p)
        # float32 mod can return exactly P for tiny negative inputs; the prior's support is [0, P)
        new_angle = jnp.where(new_angle >= p, 0.0, new_angle)
        new_scene = replace_slot(scene, slot, angle=new_angle)
        return Proposal(k_acc, new_scene, slot_pair(slot), jnp.zeros((), jnp.float32), count > 0)

    return ProposalMove(ctx, propose)
