"""A mixture of moves as one Markov kernel.

Each step draws the move type from the step's key and runs only that move (``lax.switch``). Under
``vmap`` over chains the key that picks the move must be shared by all chains, or the switch index is
batched and every branch runs every step (DESIGN.md); ``mixture_step`` therefore takes a separate
``select_key`` that the caller keeps unbatched. A mixture of kernels each invariant for the target is
invariant for the target.

Metropolis-Hastings moves written as ``ProposalMove`` (sharing one ``MoveContext``) are grouped: the
switch picks among their proposals and one ``metropolis_hastings_step`` follows it, so the window
engine is compiled once for the group rather than once per move (a mixture of nine moves compiled its
engine nine times). Other moves (slice sampling, grid search: they evaluate the likelihood themselves)
are branches of their own. Each step still applies exactly the move drawn, so the kernel is unchanged.

``beta`` (default 1) and ``count_penalty`` (default 0) change the Metropolis-Hastings moves' target to
``p(scene) p(y | scene)^beta exp(-count_penalty K)`` (``kernels.scene_state.metropolis_hastings_step``);
the other moves ignore them. Only the defaults give a kernel invariant for the posterior;
``SceneRJMCMC`` uses other values during an annealed warm-up only.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from kernels.scene_state import Move, MoveInfo, ProposalMove, SceneState, accept_proposal
from model.types import Array, PRNGKey


def mixture_step(select_key: PRNGKey, move_key: PRNGKey, state: SceneState, moves: Sequence[Move],
                 log_weights: Array, scales: Array, beta: float | Array = 1.0,
                 count_penalty: float | Array = 0.0) -> tuple[SceneState, MoveInfo]:
    """Pick move ``m ~ Categorical(weights)`` with ``select_key``; apply it with ``move_key``, ``scales[m]``
    (Metropolis-Hastings moves for the warm-up target of ``beta``, ``count_penalty``: module docstring)."""

    def apply(mv: Move):
        if isinstance(mv, ProposalMove):
            return lambda k, s, c: mv(k, s, c, beta, count_penalty)
        return lambda k, s, c: mv(k, s, c)

    move_id = jax.random.categorical(select_key, log_weights)
    scale = scales[move_id]
    proposing = [mv for mv in moves if isinstance(mv, ProposalMove)]
    ctx = proposing[0].ctx if proposing else None
    grouped = [i for i, mv in enumerate(moves) if isinstance(mv, ProposalMove) and mv.ctx is ctx]
    if len(grouped) < 2:
        branches = [apply(mv) for mv in moves]
        new_state, info = jax.lax.switch(move_id, branches, move_key, state, scale)
        return new_state, info._replace(move_id=move_id.astype(jnp.int32))

    others = [i for i in range(len(moves)) if i not in grouped]
    # move index -> (branch, index within the proposal group); branch 0 is the group
    branch_of = jnp.asarray([0 if i in grouped else 1 + others.index(i) for i in range(len(moves))], jnp.int32)
    member_of = jnp.asarray([grouped.index(i) if i in grouped else 0 for i in range(len(moves))], jnp.int32)
    proposers = [lambda k, s, c, mv=moves[i]: mv.propose(k, s, c) for i in grouped]

    def group(k, s, c):
        proposal = jax.lax.switch(member_of[move_id], proposers, k, s, c)
        return accept_proposal(ctx, s, proposal, beta, count_penalty)

    branches = [group] + [apply(moves[i]) for i in others]
    new_state, info = jax.lax.switch(branch_of[move_id], branches, move_key, state, scale)
    return new_state, info._replace(move_id=move_id.astype(jnp.int32))
