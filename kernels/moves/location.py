"""Location move with the report's mixture proposal (§3.1.1): a small box around the object, or the image.

Pick one object ``j`` uniformly among the ``K`` active ones and propose a new centre from

    q(x', y' | x, y) = p_local * 1{|x' - x| <= a, |y' - y| <= a} / (2a)^2 + (1 - p_local) / |B|,

``a = local_width * scale`` (the box half-width, adapted in warm-up), ``|B| = H W`` (uniform over the
image's rectangle; a box proposal that leaves the image has prior density 0 and is rejected). Both
mixture components are symmetric in ``(x, y) <-> (x', y')`` -- the box indicator depends only on
``|x' - x|, |y' - y|`` and the uniform term is constant -- so ``q(old | new) = q(new | old)``; the
object choice has probability ``1/K`` both ways (K is unchanged). The Metropolis-Hastings ratio is then

    A = [p(y | theta') / p(y | theta)] * [w(x', y') / w(x, y)],

the likelihood ratio times the ratio of location prior densities (1 for a homogeneous process, 0 when
the new centre leaves the image); type, size, angle and depth terms cancel. (The report mixes a local
move with a uniform "over the space of new pixels"; within one frame that space is the image.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.types import Array, PRNGKey


def build_location_move(ctx: MoveContext, local_width: float = 2.0, p_local: float = 0.5) -> Move:
    """The local-box / uniform-image mixture location move.

    Parameters
    ----------
    ctx : the move context.
    local_width : half-width ``a`` of the local box in pixels at ``scale = 1``.
    p_local : probability of the local component.
    """
    if not (local_width > 0):
        raise ValueError(f"local_width must be positive, got {local_width!r}")
    if not (0.0 <= p_local <= 1.0):
        raise ValueError(f"p_local must be in [0, 1], got {p_local!r}")
    h, w = ctx.shape

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        k_slot, k_mix, k_box, k_uni, k_acc = jax.random.split(key, 5)
        scene = state.scene
        slot, count = choose_slot(k_slot, scene.active)
        half = local_width * scale
        box = jnp.stack([scene.x[slot], scene.y[slot]]) + jax.random.uniform(k_box, (2,), minval=-half, maxval=half)
        uniform = jax.random.uniform(k_uni, (2,)) * jnp.array([w, h], jnp.float32)
        new_xy = jnp.where(jax.random.uniform(k_mix) < p_local, box, uniform)
        new_scene = replace_slot(scene, slot, x=new_xy[0], y=new_xy[1])
        # symmetric mixture proposal: log q(old | new) - log q(new | old) = 0
        return Proposal(k_acc, new_scene, slot_pair(slot), jnp.zeros((), jnp.float32), count > 0)

    return ProposalMove(ctx, propose)
