"""Moves that propose whole objects from the image-fitted proposal ``q`` (``kernels.moves.object_proposal``).

``q`` is an independence proposal for one object (type, centre, sizes, angle, depth) that depends on the
image only, with ``q > 0`` wherever the prior object density ``f > 0``. Notation as in
``kernels.moves.birth_death``: target on ordered tuples ``T(K) prod_j f(nu_j)`` times the likelihood ``L``;
slot positions carry no information.

Fitted birth/death (``"birth_death_fit"``)
-----------------------------------------
A fair coin picks birth or death (``P_b = P_d = 1/2`` at every ``K``). Birth: ``nu ~ q`` into the first free
slot (equivalently, as a set transition, inserted at a uniform one of ``K + 1`` tuple positions: density
``P_b q(nu) / (K + 1)``); death: a uniform one of the ``K + 1`` objects (``P_d / (K + 1)``). So

    A_birth = L'/L * [T(K+1) f(nu) / T(K)] * [P_d / (K+1)] / [P_b q(nu) / (K+1)]
            = L'/L * T(K+1)/T(K) * f(nu) / q(nu),

and ``A_death(nu) = 1 / A_birth(nu)`` from the state after the deletion. ``q`` is the same in both states
(image-only), so the death evaluates it at the deleted object with no re-fit. A birth at ``K = C``
(``T(C+1) = 0``) or a death at ``K = 0`` is rejected outright. ``metropolis_hastings_step`` adds
``log T(K+1)/T(K) + log f(nu)``; the move passes ``-log q(nu)`` (birth) or ``+log q(nu)`` (death).

Replace (``"replace"``)
-----------------------
Fixed dimension: pick ``j`` uniformly among the ``K >= 1`` objects, draw ``nu' ~ q`` independently of
``nu_j`` and put it in ``j``'s slot. The reverse picks ``j`` with the same ``1/K`` and draws ``nu_j``, so

    A_replace = L'/L * f(nu') / f(nu_j) * q(nu_j) / q(nu'),

``metropolis_hastings_step`` adds ``log f(nu') - log f(nu_j)``; the move passes
``log q(nu_j) - log q(nu')``. It lets a fragment that covers part of an object jump to the whole object in
one step (the other fragments, then hidden, die cheaply), which local moves do only through a long
sequence of improving steps.

Fitted split/merge (``"split_merge_fit"``)
-----------------------------------------
Two overlapping objects that together stand for one (a circle and a square on one square, two squares
each slightly off) need a merge that also refits the survivor. Merge (``K+1 -> K``, ``K + 1 >= 2``): pick
``j`` uniformly among the ``K + 1`` objects, ``i`` uniformly among the ``b_j`` OTHER objects centred in
``box_j`` (the square of half-width ``r_j``, the circumradius of ``nu_j``; area ``A_j = (2 r_j)^2``;
rejected when ``b_j = 0``), delete ``nu_i`` and replace ``nu_j`` by ``nu' ~ q``. Split (``K -> K+1``,
``K >= 1``): pick ``j`` uniformly among the ``K``, replace its ``nu'`` by ``nu_j ~ q``, and add ``nu_i``
with type, sizes, angle and depth from the prior (``f_0``: ``f`` without its location factor) and its
centre uniform in ``box_j`` of the NEW ``nu_j``, in the first free slot. The merge from the split's
result picks the same ``j`` and sees ``nu_i`` among the ``b~_j >= 1`` objects centred in that same box,
so every merge path is the reverse of exactly one split path. Path densities (fair coin ``P_s = P_m``;
tuple insertion at one of ``K + 1`` positions as in ``kernels.moves.split_merge``):

    split:  P_s * (1/K) * q(nu_j) * [f_0(nu_i) / A_j] * 1/(K+1)
    merge:  P_m * (1/(K+1)) * (1/b~_j) * q(nu')

so, with ``pi = T(K) prod f * L``,

    A_split = L'/L * T(K+1)/T(K) * f(nu_j) f(nu_i) / f(nu') * [(1/b~_j) q(nu')] / [(1/K) q(nu_j) f_0(nu_i) / A_j]
            = L'/L * T(K+1)/T(K) * [f(nu_j) f(nu_i) / f(nu')] * K A_j / (b~_j f_0(nu_i)) * q(nu') / q(nu_j),

and ``A_merge = 1 / A_split`` with ``K`` the count after the merge, ``b~_j`` and ``A_j`` from the state
before it (``nu_j`` the object being replaced, ``nu'`` its draw). ``metropolis_hastings_step`` adds the
prior change ``log T(K+1)/T(K) + log f(nu_j) + log f(nu_i) - log f(nu')``; the move passes
``log K - log b~_j + log A_j - log f_0(nu_i) + log q(nu') - log q(nu_j)`` for a split and its negative
for a merge. A split at ``K = C`` or ``K = 0``, or a merge with ``b_j = 0``, is rejected outright.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves import object_proposal
from kernels.moves.object_proposal import ObjectProposal
from kernels.moves.prior_draws import draw_object_parameters, first_free_slot
from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.moves.split_merge import centred_in_box, log_box_area, log_density_without_location, split_or_merge
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import circumradius
from model.scene import Scene, capacity_of, num_objects
from model.types import Array, PRNGKey


def context_proposal(ctx: MoveContext, proposal: ObjectProposal | None = None, p_prior: float = 0.2
                     ) -> ObjectProposal:
    """The proposal the moves use: ``proposal`` if given, else ``ctx.proposal``, else fitted to a concrete
    ``ctx.image`` (``object_proposal.fit_object_proposal``), else ``q = f`` (no image)."""
    if proposal is None:
        proposal = ctx.proposal
    if proposal is None:
        if isinstance(ctx.image, jax.core.Tracer):
            raise ValueError("the fitted-proposal moves need a concrete image, or an ObjectProposal as "
                             "MoveContext.proposal / proposal=... when the image is traced")
        if ctx.image is None:
            proposal = object_proposal.prior_only_proposal(object_proposal.default_num_candidates(ctx.prior))
        else:
            import numpy as np

            proposal = object_proposal.fit_object_proposal(np.asarray(ctx.image), ctx.prior, p_prior=p_prior)
    return ObjectProposal(*(jnp.asarray(a) for a in proposal))


def build_fitted_birth_death_move(ctx: MoveContext, proposal: ObjectProposal | None = None,
                                  p_prior: float = 0.2) -> Move:
    """Births from the fitted ``q``, uniform deaths (module docstring)."""
    prior, shape = ctx.prior, ctx.shape
    prop = context_proposal(ctx, proposal, p_prior)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_new, k_slot, k_acc = jax.random.split(key, 4)
        is_birth = jax.random.uniform(k_dir) < 0.5
        scene = state.scene
        count = num_objects(scene)
        free = first_free_slot(scene.active)
        born = replace_slot(scene, free, active=True, **object_proposal.draw(k_new, prior, prop, shape))
        victim, _ = choose_slot(k_slot, scene.active)
        died = replace_slot(scene, victim, active=False)
        new_scene = jax.tree_util.tree_map(lambda b, d: jnp.where(is_birth, b, d), born, died)
        slot = jnp.where(is_birth, free, victim)
        log_q = object_proposal.log_density(prior, prop, jax.tree_util.tree_map(
            lambda b, o: jnp.where(is_birth, b, o), born, scene), slot, shape)
        log_proposal_ratio = jnp.where(is_birth, -log_q, log_q)
        valid = jnp.where(is_birth, count < capacity_of(scene), count > 0)
        return Proposal(k_acc, new_scene, slot_pair(slot), log_proposal_ratio, valid)

    return ProposalMove(ctx, propose)


def build_replace_move(ctx: MoveContext, proposal: ObjectProposal | None = None, p_prior: float = 0.2) -> Move:
    """Replace a uniform object by an independent draw from the fitted ``q`` (module docstring)."""
    prior, shape = ctx.prior, ctx.shape
    prop = context_proposal(ctx, proposal, p_prior)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_slot, k_new, k_acc = jax.random.split(key, 3)
        scene = state.scene
        j, n = choose_slot(k_slot, scene.active)
        new_scene = replace_slot(scene, j, **object_proposal.draw(k_new, prior, prop, shape))
        log_proposal_ratio = (object_proposal.log_density(prior, prop, scene, j, shape)
                              - object_proposal.log_density(prior, prop, new_scene, j, shape))
        return Proposal(k_acc, new_scene, slot_pair(j), log_proposal_ratio, n > 0)

    return ProposalMove(ctx, propose)


def build_fitted_split_merge_move(ctx: MoveContext, proposal: ObjectProposal | None = None,
                                  p_prior: float = 0.2) -> Move:
    """Split/merge with the survivor refitted from ``q`` (module docstring)."""
    prior, shape = ctx.prior, ctx.shape
    prop = context_proposal(ctx, proposal, p_prior)

    def log_f0(scene: Scene, slot) -> Array:
        return log_density_without_location(prior, scene, slot, shape)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_j, k_q, k_rest = jax.random.split(key, 4)
        k_new, k_loc, k_i, k_acc = jax.random.split(k_rest, 4)
        is_split = jax.random.uniform(k_dir) < 0.5
        scene = state.scene
        count = num_objects(scene)
        capacity = capacity_of(scene)
        slot_ids = jnp.arange(capacity)
        j, _ = choose_slot(k_j, scene.active)
        redrawn = replace_slot(scene, j, **object_proposal.draw(k_q, prior, prop, shape))
        log_q_old = object_proposal.log_density(prior, prop, scene, j, shape)
        log_q_new = object_proposal.log_density(prior, prop, redrawn, j, shape)

        # split: nu_j ~ q replaces nu'; nu_i from f_0, centred uniformly in the new box_j
        r_new = circumradius(prior, redrawn.kind[j], redrawn.size[j], redrawn.size2[j])
        free = first_free_slot(scene.active)
        offset = jax.random.uniform(k_loc, (2,), minval=-1.0, maxval=1.0) * r_new
        split = replace_slot(redrawn, free, x=redrawn.x[j] + offset[0], y=redrawn.y[j] + offset[1], active=True,
                             **draw_object_parameters(k_new, prior))
        b_split = jnp.sum(centred_in_box(split, redrawn.x[j], redrawn.y[j], r_new) & (slot_ids != j))
        log_ratio_split = (jnp.log(count.astype(jnp.float32)) - jnp.log(b_split.astype(jnp.float32))
                           + log_box_area(prior, redrawn, j) - log_f0(split, free) + log_q_old - log_q_new)

        # merge: i among the others centred in the current box_j, deleted; nu_j replaced by nu' ~ q
        r_old = circumradius(prior, scene.kind[j], scene.size[j], scene.size2[j])
        neighbours = centred_in_box(scene, scene.x[j], scene.y[j], r_old) & (slot_ids != j)
        i, b_merge = choose_slot(k_i, neighbours)
        merged = replace_slot(redrawn, i, active=False)
        log_ratio_merge = -(jnp.log((count - 1).astype(jnp.float32)) - jnp.log(b_merge.astype(jnp.float32))
                            + log_box_area(prior, scene, j) - log_f0(scene, i) + log_q_new - log_q_old)

        return split_or_merge(k_acc, is_split, (split, jnp.stack([j, free]), log_ratio_split,
                                                (count >= 1) & (count < capacity) & (b_split >= 1)),
                              (merged, jnp.stack([j, i]), log_ratio_merge, b_merge >= 1))

    return ProposalMove(ctx, propose)
