"""Birth and death of objects BEHIND another object (``"birth_death_behind"``): fast mixing of hidden objects.

Why. An object wholly behind another one changes no pixel, so its likelihood is flat and the posterior
holds it with the prior's odds, spread over every place, size and type it could hide in: under the
detector's default prior (~15 objects expected in 128 x 128) a radius-11 disc hides one with posterior
probability ~0.03, and no single place gets a noticeable share. The fitted moves mix this part of the
posterior badly. ``birth_death_fit`` proposes its births from the image-fitted ``q``, which puts almost
nothing behind objects. Its death of a hidden object ``nu`` is accepted with ``~ q(nu) / f(nu) ...``, and that
ratio is small there: ``A_death = pi(without) q(nu) / pi(with)``, and ``pi(with)/pi(without) = T(K+1)/T(K)
f(nu)``. So a hidden object that does get in (from a split, a merge's leftover, a birth during the annealed
warm-up) stays for hundreds of iterations. Session 14's diagnosis: on the detection benchmark's 40
scenes, 13 of the default prior's 39 not-real detections with p >= 0.1 were such pieces inside a correct
object (10 of them in one chain). Scenes 5, 26 and 28 were probed: each piece was a circle
behind a correctly placed disc (the disc's parameters were the same to 0.01 px with or without it). The
piece was held for one spell of 44-61% of the chain's draws, 10-20 nats of log joint below the chain's
draws without it, nearly all of that its ``log f``. So it was reported as a detection at p 0.11-0.25,
never real. This move proposes exactly such objects, so they are born and die often and their share of
draws spreads over the whole hidden region, as the posterior's does.

The proposal. For a state ``s`` with ``K >= 1`` objects, an *anchor* ``j`` is drawn uniformly; the new object
``nu`` gets its type, sizes and angle from the prior (``f_0``, as ``kernels.moves.prior_draws``), its centre
uniform in ``box_j`` (the square of half width ``r_j``, the circumradius of ``nu_j``, area ``A_j = (2 r_j)^2``,
as ``kernels.moves.split_merge``) and its depth uniform on ``(d_j, 1)``, behind the anchor. Its density
(the mixture over the anchors that could have drawn it) is

    q_b(nu | s) = (1/K) sum_{j in s} 1[nu centred in box_j] 1[d_nu > d_j] f_0(nu) / (A_j (1 - d_j)),

where ``f_0`` is ``f`` without its location factor (its depth factor is 1 on ``[0, 1)``, replaced by
``1/(1 - d_j)``). It is a normalised density on one object's space, and it depends on ``s`` only (not on
``nu``'s own slot). Only objects that can hide are kept: ``nu`` must lie in

    H(s) = {nu : some j in s has nu centred in box_j, d_nu > d_j and r_nu <= r_j}

(``r`` the circumradius: no larger than an object it is behind, so wholly or nearly hidden). A draw outside
``H(s)`` is rejected on the spot, which is a proposal that stays put with the probability ``1 - q_b(H(s))``;
the reverse death of ``nu`` is allowed only when ``nu`` is in ``H`` of the other objects, the same set, so
the pair of moves is proposed from both sides or from neither and the ratio below is unchanged. (The move
without the size condition was measured: it bore large, mostly visible objects behind small ones, which
the fitted deaths then could not remove either: 16 background detections with p >= 0.1 against 6.)
Birth (``K -> K+1``, ``1 <= K < C``): ``nu ~ q_b(. | s)`` in the first free slot (as a set
transition, inserted at a uniform one of ``K + 1`` tuple positions: density ``P_b q_b(nu | s) / (K + 1)``).
Death (``K+1 -> K``): a uniform one of the ``K + 1`` objects (``P_d / (K + 1)``), with ``q_b`` evaluated on
the state after the deletion (the other ``K`` objects are the anchors), which is the birth's ``s``.
With a fair coin (``P_b = P_d``) and the target ``pi = T(K) prod f L`` on ordered tuples,

    A_birth = L'/L * T(K+1)/T(K) * f(nu) / q_b(nu | s),        A_death(nu) = 1 / A_birth(nu)

(exactly ``birth_death_fit``'s ratio with ``q_b`` in place of ``q``; ``kernels.moves.fitted_objects.
birth_or_death`` makes both). ``metropolis_hastings_step`` adds ``log T(K+1)/T(K) + log f(nu)``; the move
passes ``-log q_b`` (birth) or ``+log q_b`` (death). A birth at ``K = 0`` or ``K = C``, and a death of an
object outside ``H`` of the others, are rejected outright. The move is irreducible only with others (it
never empties the scene or adds the first object). A born object that is not wholly hidden is scored by
the likelihood like any birth: the move is exact whatever it proposes, and useful where the posterior
puts hidden objects.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.fitted_objects import birth_or_death
from kernels.moves.prior_draws import draw_object_parameters
from kernels.moves.slot_choice import choose_slot
from kernels.moves.split_merge import log_density_without_location
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState
from model.prior import ScenePrior, circumradius
from model.scene import Scene
from model.types import Array, PRNGKey


def log_behind_density(prior: ScenePrior, anchors: Scene, scene: Scene, slot: Array,
                       shape: tuple[int, int]) -> Array:
    """``log q_b(nu | anchors)`` of object ``slot`` of ``scene`` where ``nu`` is in ``H(anchors)``, else ``-inf``
    (module docstring): the active objects of ``anchors`` (which must not hold ``nu`` itself) are the anchors.
    NaN when the centre is off the image (``f_0`` undefined)."""
    r = circumradius(prior, anchors.kind, anchors.size, anchors.size2)  # (C,)
    x, y, depth = scene.x[slot], scene.y[slot], scene.depth[slot]
    drawable = (anchors.active & (jnp.abs(x - anchors.x) <= r) & (jnp.abs(y - anchors.y) <= r)
                & (depth > anchors.depth))
    hideable = drawable & (circumradius(prior, scene.kind[slot], scene.size[slot], scene.size2[slot]) <= r)
    log_terms = jnp.where(drawable, -2.0 * jnp.log(2.0 * r) - jnp.log1p(-anchors.depth), -jnp.inf)
    count = jnp.sum(anchors.active).astype(jnp.float32)
    log_mix = jnp.where(jnp.any(hideable), jax.nn.logsumexp(log_terms), -jnp.inf)
    return log_density_without_location(prior, scene, slot, shape) + log_mix - jnp.log(jnp.maximum(count, 1.0))


def draw_behind(key: PRNGKey, prior: ScenePrior, scene: Scene) -> dict[str, Array]:
    """One object from ``q_b(. | scene)``: anchor uniform among the active objects, centre uniform in its box,
    depth uniform behind it, type, sizes and angle from the prior. Arbitrary when ``scene`` is empty."""
    k_anchor, k_params, k_loc, k_depth = jax.random.split(key, 4)
    j, _ = choose_slot(k_anchor, scene.active)
    r = circumradius(prior, scene.kind[j], scene.size[j], scene.size2[j])
    offset = jax.random.uniform(k_loc, (2,), minval=-1.0, maxval=1.0) * r
    params = draw_object_parameters(k_params, prior)
    depth = scene.depth[j] + (1.0 - scene.depth[j]) * jax.random.uniform(k_depth)
    return {**params, "x": scene.x[j] + offset[0], "y": scene.y[j] + offset[1], "depth": depth}


def build_behind_birth_death_move(ctx: MoveContext) -> Move:
    """Births behind a uniform anchor object, uniform deaths (module docstring)."""
    prior, shape = ctx.prior, ctx.shape

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        # the anchors are the objects other than nu: the state before a birth, after a death
        return birth_or_death(key, state.scene, lambda k: draw_behind(k, prior, state.scene),
                              lambda others, scene, slot: log_behind_density(prior, others, scene, slot, shape),
                              min_count=1)

    return ProposalMove(ctx, propose)
