"""The state a reversible-jump chain carries, and the Metropolis-Hastings step every move shares.

A move is built once from static choices and is then a pure function ``move(key, state, scale) ->
(state, info)`` (BlackJAX's shape); ``scale`` is a positive multiplier of the move's local proposal
width, adapted during warm-up (moves without a tunable width ignore it). Every move proposes a new scene that differs from the current one in at
most two slots, plus the log ratio of reverse to forward proposal densities (including Jacobians);
``metropolis_hastings_step`` adds the change in log prior (``model.prior.log_prior``) and in log
likelihood (``model.window``, evaluated only on the window the edit touches), accepts with probability
``min(1, exp(log_ratio))`` (a NaN ratio is a rejection), and commits the cache only on acceptance.
Such moves are written as a ``Proposal`` function wrapped in ``ProposalMove``, so that a mixture can
share one accept/reject step (and one compiled window engine) among them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from model.pixel_moments import Observation
from model.prior import ScenePrior, log_prior
from model.scene import Scene
from model.types import Array, PRNGKey
from model.window import LikelihoodCache, commit, evaluate_change, init_cache


class SceneState(NamedTuple):
    """State of one reversible-jump chain.

    scene : the current objects (fixed-capacity slots).
    cache : the likelihood cache of ``scene`` (``None`` when sampling the prior: no image).
    log_prior : ``log p(scene)``.
    log_likelihood : ``log p(image | scene)`` (0 without an image).
    """

    scene: Scene
    cache: LikelihoodCache | None
    log_prior: Array
    log_likelihood: Array


class MoveInfo(NamedTuple):
    """Diagnostics of one move.

    move_id : index of the move in the kernel's mixture (set by the mixture).
    log_accept_ratio : the log Metropolis-Hastings ratio (``-inf`` for an impossible proposal).
    accepted : whether the proposal was accepted.
    """

    move_id: Array
    log_accept_ratio: Array
    accepted: Array


@dataclass(frozen=True, eq=False)
class MoveContext:
    """Inputs every move closes over: the prior, the image (or ``None``), the image shape, and the fitted
    object proposal (``kernels.moves.object_proposal.ObjectProposal``; ``None``: fitted from the image by
    the moves that use it). The image and the proposal may be traced arrays: one compiled kernel then
    serves every image of the shape. A caller that only renders and scores scenes (``init_state``,
    ``experiments.greedy_start``'s removals) may give a ``model.pixel_moments.PixelMoments`` grid as the
    image; the moves' data-driven proposals need an image."""

    prior: ScenePrior
    image: Observation | None
    shape: tuple[int, int]
    proposal: Any = None

    @property
    def has_likelihood(self) -> bool:
        """Whether an image is observed (``False`` samples the prior)."""
        return self.image is not None


Move = Callable[[PRNGKey, SceneState, Array], tuple[SceneState, MoveInfo]]


class Proposal(NamedTuple):
    """What a Metropolis-Hastings move proposes, before the accept/reject step.

    accept_key : the key of the accept/reject draw.
    new_scene : the proposed scene (differs from the current one only in ``slots``).
    slots : (2,) int32 changed slots (repeat one slot for a one-slot change).
    log_proposal_ratio : ``log q(current | proposed) - log q(proposed | current)`` (+ log Jacobian).
    valid : ``False`` forces a rejection.
    """

    accept_key: PRNGKey
    new_scene: Scene
    slots: Array
    log_proposal_ratio: Array
    valid: Array


class ProposalMove:
    """A Metropolis-Hastings move given by its proposal ``propose(key, state, scale) -> Proposal``.

    Calling it proposes and then runs ``metropolis_hastings_step``, so it is a ``Move``. A mixture of
    such moves (``kernels.move_mixture.mixture_step``) instead switches over their proposals and runs one
    accept/reject step after the switch: the window engine, most of a kernel's compiled code, is then
    traced and compiled once per mixture instead of once per move. The chain is the same either way.
    """

    def __init__(self, ctx: MoveContext, propose: Callable[[PRNGKey, SceneState, Array], Proposal]):
        self.ctx = ctx
        self._propose = propose

    def propose(self, key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        """The move's proposal, with its fields cast to the types every branch of a switch shares."""
        p = self._propose(key, state, scale)
        return p._replace(slots=jnp.asarray(p.slots, jnp.int32),
                          log_proposal_ratio=jnp.asarray(p.log_proposal_ratio, jnp.float32),
                          valid=jnp.asarray(p.valid, bool))

    def __call__(self, key: PRNGKey, state: SceneState, scale: Array, beta: float | Array = 1.0,
                 count_penalty: float | Array = 0.0) -> tuple[SceneState, MoveInfo]:
        """Propose, then accept or reject for the target of ``beta``, ``count_penalty``
        (``metropolis_hastings_step``; the defaults are the posterior)."""
        return accept_proposal(self.ctx, state, self.propose(key, state, scale), beta, count_penalty)


def accept_proposal(ctx: MoveContext, state: SceneState, proposal: Proposal, beta: float | Array = 1.0,
                    count_penalty: float | Array = 0.0) -> tuple[SceneState, MoveInfo]:
    """``metropolis_hastings_step`` on a ``Proposal`` (``beta``, ``count_penalty``: the warm-up target's
    likelihood power and per-object penalty; 1 and 0 for the posterior)."""
    return metropolis_hastings_step(proposal.accept_key, ctx, state, proposal.new_scene, proposal.slots,
                                    proposal.log_proposal_ratio, proposal.valid, beta, count_penalty)


def init_state(ctx: MoveContext, scene: Scene) -> SceneState:
    """Initial state from a scene: full render of the cache and both densities."""
    lp = log_prior(ctx.prior, scene, ctx.shape)
    if not ctx.has_likelihood:
        return SceneState(scene, None, lp, jnp.zeros((), jnp.float32))
    cache = init_cache(ctx.prior, scene, ctx.image)
    return SceneState(scene, cache, lp, cache.log_likelihood)


def metropolis_hastings_step(key: PRNGKey, ctx: MoveContext, state: SceneState, new_scene: Scene,
                             slots: Array, log_proposal_ratio: Array, valid: Array = True,
                             beta: float | Array = 1.0, count_penalty: float | Array = 0.0
                             ) -> tuple[SceneState, MoveInfo]:
    """Accept or reject ``new_scene`` (which differs from ``state.scene`` only in ``slots``).

    ``log_proposal_ratio = log q(current | proposed) - log q(proposed | current)`` (+ log Jacobian);
    ``valid = False`` forces a rejection (e.g. no object to delete). The MH ratio is

        log r = beta [log p(y | new) - log p(y | old)] + [log p(new) - log p(old)] + log_proposal_ratio
                - gamma (K_new - K_old),

    the ratio for the target ``p(scene) p(y | scene)^beta exp(-gamma K)`` (``gamma = count_penalty``, ``K``
    the object count): ``beta = 1, gamma = 0`` (the defaults) is the posterior; other values are
    ``SceneRJMCMC``'s annealed warm-up. The state keeps the untempered ``log p(y | scene)`` either way.
    """
    new_lp = log_prior(ctx.prior, new_scene, ctx.shape)
    if ctx.has_likelihood:
        delta, update = evaluate_change(ctx.prior, ctx.image, state.scene, new_scene, state.cache, slots)
    else:
        delta, update = jnp.zeros((), jnp.float32), None
    # a Python 1.0 leaves the traced program as it was (no multiply)
    tempered = delta if isinstance(beta, (int, float)) and beta == 1.0 else beta * delta
    log_ratio = tempered + (new_lp - state.log_prior) + log_proposal_ratio
    if not (isinstance(count_penalty, (int, float)) and count_penalty == 0.0):
        dk = jnp.sum(new_scene.active) - jnp.sum(state.scene.active)
        log_ratio = log_ratio - count_penalty * dk.astype(jnp.float32)
    log_ratio = jnp.where(valid & ~jnp.isnan(log_ratio), log_ratio, -jnp.inf)
    accept = jnp.log(jax.random.uniform(key)) < log_ratio
    scene = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new_scene, state.scene)
    cache = commit(state.cache, update, accept) if ctx.has_likelihood else None
    new_state = SceneState(
        scene=scene,
        cache=cache,
        log_prior=jnp.where(accept, new_lp, state.log_prior),
        log_likelihood=jnp.where(accept, state.log_likelihood + delta, state.log_likelihood),
    )
    return new_state, MoveInfo(jnp.int32(-1), log_ratio, accept)


def replace_slot(scene: Scene, slot: Array, **values: Any) -> Scene:
    """``scene`` with the given fields of one slot replaced (traced slot index allowed)."""
    return scene._replace(**{name: getattr(scene, name).at[slot].set(v) for name, v in values.items()})
