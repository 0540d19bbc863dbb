"""Birth/death of nearly invisible objects (``"birth_death_hidden"``): births behind existing objects, deaths
that pick the objects that show few pixels.

Why. An object hidden behind another one explains a handful of pixels at most, so the posterior mass of
such a piece is small, yet a chain that holds one keeps it for hundreds of iterations: the other deaths pick
a uniform object (the piece is one of ``K``) and their reverse births rarely propose an object there, so the
death's ratio carries a small ``q(nu)/f(nu)``. This move raises both: its births put mass behind the
existing objects, and its deaths choose by visibility. Measured (session 15, the detector's default
mixture, ``bench_detection`` seed 0, default prior) at every kept draw holding one of the pieces of scenes
5, 26 and 28 (circles of radius 2.7-5.8 behind a correct disc, 0-10 pixels visible, one chain each for
67-100% of its draws): the fitted birth/death proposes the piece's death at ``3/14 * 1/2 * 1/K`` = 0.007-0.015
per iteration (``K`` 7-15), and its ratio carries ``q/f = 0.2`` exactly (the fitted proposal's prior
floor ``p_prior``: no candidate there), so ``log A`` = -3.9 / -2.1 / -1.6 and the expected wait for the
death is 3400 / 710 / 710 iterations (the kept phase is 1000). With this move's reverse birth
(``p_0 = 0.5``) ``log q/f`` = 1.7 / 1.1 / 0.6 at those draws, and with uniform deaths ``log A`` =
-0.55 / +0.58 / +0.60: the last two are always accepted, so the choice of the victim (``P(j | X) ~ 1`` for a
piece, against ``1/K``) is what then limits the rate. (Where ``A < 1`` the choice cancels: the rate
``P(j | X) min(1, A_death)`` is ``L'/L T(K-1)/T(K) q/f / K`` whatever ``P``.) In the detector's mixture it
removed some pieces but opened local traps at low noise, so it is not in the default mixture
(``experiments.detect.kernel_moves`` has the figures).

Notation as in ``kernels.moves.birth_death``: target on ordered tuples ``T(K) prod_j f(nu_j)`` times the
likelihood ``L``; slot positions carry no information; ``X`` the current state with ``K`` objects.

Birth proposal (state-dependent)
--------------------------------
``q(nu | X) = p_0 f(nu) + (1 - p_0) (1/K) sum_a g_a(nu)`` for ``K >= 1`` and ``q = f`` for ``K = 0``. ``g_a``:
type, sizes and angle from the prior (``f_0``: ``f`` without its location and depth factors, ``depth ~
U(0, 1)`` having density 1), centre uniform on ``box_a`` (the square of half-width the circumradius ``r_a``
of anchor ``a``, area ``A_a = (2 r_a)^2``), depth uniform on ``(d_a, 1)`` (behind the anchor). So

    q(nu | X) / f(nu) = p_0 + (1 - p_0) (1/K) sum_a 1[centre in box_a] 1[d > d_a] / (A_a (1 - d_a) l(x, y)),

``l(x, y)`` the prior's location density (``1/|B|`` for a homogeneous prior). Where ``f = 0`` (a centre off
the image) the prior rejects the birth.

Death choice (state-dependent)
------------------------------
``P(j | X) = w_j / sum_{k in X} w_k``, ``w_j = eps + exp(-n_j / tau)``, with ``n_j`` the pixels object ``j``
owns in ``X`` (the likelihood cache's per-component counts; an owner map render without an image). An
object that shows few pixels is proposed for death up to ``1/eps`` times as often as a visible one.

Acceptance ratios
-----------------
A fair coin (``P_b = P_d = 1/2`` at every ``K``). The birth of ``nu`` from ``X`` (``K`` objects) into
``X+`` inserts it at a uniform one of ``K + 1`` tuple positions (density ``P_b q(nu | X) / (K + 1)``); its
reverse, the death from ``X+``, picks ``nu`` with ``P(nu | X+)``, evaluated in the state AFTER the birth
(the new object's own pixels, and the pixels it takes from the objects behind it). So

    A_birth = L'/L * [T(K+1) f(nu) / T(K)] * [P_d P(nu | X+)] / [P_b q(nu | X) / (K + 1)]
            = L'/L * T(K+1)/T(K) * f(nu) / q(nu | X) * (K + 1) P(nu | X+),

and the death of ``nu_j`` from ``X`` (``K >= 1`` objects) to ``X- = X \\ nu_j`` has, with the same algebra
read backwards (the birth from ``X-`` has ``K - 1`` anchors and inserts at one of ``K`` positions),

    A_death = L'/L * T(K-1)/T(K) * q(nu_j | X-) / f(nu_j) / (K P(j | X)).

With ``P = 1/(K + 1)`` (uniform deaths) and ``q = f`` this is ``kernels.moves.birth_death``'s ratio. A birth
at ``K = C`` (``T(C+1) = 0``) and a death at ``K = 0`` are rejected outright. ``metropolis_hastings_step``
adds ``log T(K+1)/T(K) + log f(nu)`` (birth) or its negative (death); the move passes
``log(K+1) + log P(nu | X+) - log q(nu | X)`` and ``log q(nu_j | X-) - log K - log P(j | X)``.

The counts after a birth come without the window engine: an added object only takes the pixels inside it
where it is in front of the current owner (the owner map's rule: smallest depth, then smallest slot), so
one window of the current owner map around its box gives ``n'_nu`` and what each other object loses.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.prior_draws import draw_object_parameters, draw_uniform_location, first_free_slot
from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.moves.split_merge import log_density_without_location
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import ScenePrior, circumradius, log_location_density, log_object_density
from model.render import coverage, owner_map, pixel_centres
from model.scene import Scene, capacity_of, num_objects
from model.types import Array, OwnerMap, PRNGKey
from model.window import bounding_boxes, window_shape

DEFAULT_TAU = 8.0
"""Pixels at which an object's death-choice weight has fallen by ``e``."""
DEFAULT_EPS = 0.01
"""Floor of the death-choice weight: a visible object's weight against a hidden one's ``1 + eps``."""
DEFAULT_P_PRIOR = 0.5
"""Weight ``p_0`` of the prior in the birth proposal (the rest puts births behind existing objects)."""


def log_choice_probabilities(counts: Array, active: Array, tau: float, eps: float) -> Array:
    """``(C,)`` ``log P(j | X) = log w_j - log sum_k w_k`` over the active slots (``-inf`` elsewhere),
    ``w_j = eps + exp(-n_j / tau)``."""
    log_w = jnp.logaddexp(jnp.log(eps), -counts.astype(jnp.float32) / tau)
    log_w = jnp.where(active, log_w, -jnp.inf)
    total = jax.nn.logsumexp(jnp.where(jnp.any(active), log_w, 0.0))
    return log_w - total


def counts_after_birth(prior: ScenePrior, owner: OwnerMap, counts: Array, scene: Scene, slot: Array,
                       shape: tuple[int, int]) -> Array:
    """``(C,)`` pixels each slot owns once the (active) object in ``slot`` of ``scene`` is added to the state
    whose owner map is ``owner`` and per-slot counts ``counts`` (``scene`` otherwise that state's scene)."""
    h, w = shape
    capacity = scene.active.shape[0]
    lh, lw = window_shape(prior, shape)
    box = bounding_boxes(prior, scene, shape)[slot]
    r0 = jnp.clip(box[0], 0, h - lh)
    c0 = jnp.clip(box[2], 0, w - lw)
    own = jax.lax.dynamic_slice(owner, (r0, c0), (lh, lw))
    px, py = pixel_centres((lh, lw), r0, c0)
    one = Scene(*(jnp.asarray(field)[slot][None] for field in scene))
    inside = coverage(prior, one, px, py)[0]
    is_object = own < capacity
    behind_depth = jnp.where(is_object, scene.depth[jnp.minimum(own, capacity - 1)], jnp.inf)
    front = (scene.depth[slot] < behind_depth) | ((scene.depth[slot] == behind_depth) & (slot < own))
    taken = inside & (~is_object | front)
    lost = jnp.zeros((capacity + 1,), jnp.float32).at[jnp.minimum(own, capacity)].add(taken.astype(jnp.float32))
    after = counts.astype(jnp.float32) - lost[:capacity]
    return after.at[slot].set(jnp.sum(taken).astype(jnp.float32))


def log_behind_ratio(prior: ScenePrior, scene: Scene, slot: Array, anchors: Array, p_prior: float,
                     shape: tuple[int, int]) -> Array:
    """``log q(nu | X) - log f(nu)`` for the object in ``slot`` and the anchor set ``anchors`` ``(C,)`` (the
    active objects of ``X``; ``q = f`` when there is none). Module docstring."""
    r = circumradius(prior, scene.kind, scene.size, scene.size2)
    x, y, d = scene.x[slot], scene.y[slot], scene.depth[slot]
    hit = anchors & (jnp.abs(x - scene.x) <= r) & (jnp.abs(y - scene.y) <= r) & (d > scene.depth)
    log_l = log_location_density(prior, x, y, shape)
    log_terms = jnp.where(hit, -jnp.log((2.0 * r) ** 2) - jnp.log1p(-scene.depth), -jnp.inf)
    k = jnp.sum(anchors)
    log_mix = jax.nn.logsumexp(log_terms) - jnp.log(jnp.maximum(k, 1).astype(jnp.float32)) - log_l
    behind = jnp.logaddexp(jnp.log(p_prior), jnp.log1p(-p_prior) + log_mix)
    # no anchors: q = f; a centre off the image (log_l = -inf) has f = 0 and is rejected by the prior
    return jnp.where((k > 0) & jnp.isfinite(log_l), behind, 0.0)


def build_hidden_birth_death_move(ctx: MoveContext, p_prior: float = DEFAULT_P_PRIOR, tau: float = DEFAULT_TAU,
                                  eps: float = DEFAULT_EPS) -> Move:
    """Births behind existing objects (or from the prior), visibility-weighted deaths (module docstring).

    Parameters
    ----------
    ctx : the move context.
    p_prior : weight ``p_0`` of the prior in the birth proposal, in ``(0, 1]``.
    tau : pixel scale of the death choice's weights (``> 0``).
    eps : floor of the death choice's weights (``> 0``).
    """
    if not (0.0 < p_prior <= 1.0) or not tau > 0 or not eps > 0:
        raise ValueError(f"need 0 < p_prior <= 1, tau > 0, eps > 0; got {p_prior!r}, {tau!r}, {eps!r}")
    prior, shape = ctx.prior, ctx.shape

    def owners(state: SceneState) -> tuple[Array, Array]:
        """The owner map and per-slot pixel counts of the state (cached with an image, rendered without)."""
        capacity = capacity_of(state.scene)
        if ctx.has_likelihood:
            return state.cache.owner, state.cache.stats.n[:capacity]
        own = owner_map(prior, state.scene, shape)
        return own, jnp.zeros((capacity + 1,), jnp.float32).at[own].add(1.0)[:capacity]

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_mix, k_anchor, k_loc, k_box, k_par, k_depth, k_slot, k_acc = jax.random.split(key, 9)
        is_birth = jax.random.uniform(k_dir) < 0.5
        scene = state.scene
        count = num_objects(scene)
        capacity = capacity_of(scene)
        own, counts = owners(state)

        # birth: nu ~ q(. | X) into the first free slot
        free = first_free_slot(scene.active)
        anchor, _ = choose_slot(k_anchor, scene.active)
        r_a = circumradius(prior, scene.kind[anchor], scene.size[anchor], scene.size2[anchor])
        from_anchor = (jax.random.uniform(k_mix) >= p_prior) & (count > 0)
        ux, uy = draw_uniform_location(k_loc, shape)
        offset = jax.random.uniform(k_box, (2,), minval=-1.0, maxval=1.0) * r_a
        d_anchor = scene.depth[anchor]
        depth = jax.random.uniform(k_depth)
        params = dict(draw_object_parameters(k_par, prior),
                      depth=jnp.where(from_anchor, d_anchor + (1.0 - d_anchor) * depth, depth))
        born = replace_slot(scene, free, active=True,
                            x=jnp.where(from_anchor, scene.x[anchor] + offset[0], ux),
                            y=jnp.where(from_anchor, scene.y[anchor] + offset[1], uy), **params)
        log_q_over_f_born = log_behind_ratio(prior, born, free, scene.active, p_prior, shape)
        log_choice_born = log_choice_probabilities(
            counts_after_birth(prior, own, counts, born, free, shape), born.active, tau, eps)[free]
        log_ratio_birth = (jnp.log((count + 1).astype(jnp.float32)) + log_choice_born
                           - log_object_density(prior, born, shape)[free] - log_q_over_f_born)

        # death: j ~ P(. | X); the reverse birth from X- has the other objects as anchors
        log_choice = log_choice_probabilities(counts, scene.active, tau, eps)
        victim = jax.random.categorical(k_slot, jnp.where(count > 0, log_choice, 0.0)).astype(jnp.int32)
        died = replace_slot(scene, victim, active=False)
        log_q_over_f_died = log_behind_ratio(prior, scene, victim, died.active, p_prior, shape)
        log_ratio_death = (log_object_density(prior, scene, shape)[victim] + log_q_over_f_died
                           - jnp.log(jnp.maximum(count, 1).astype(jnp.float32)) - log_choice[victim])

        new_scene = jax.tree_util.tree_map(lambda b, d: jnp.where(is_birth, b, d), born, died)
        slot = jnp.where(is_birth, free, victim)
        log_proposal_ratio = jnp.where(is_birth, log_ratio_birth, log_ratio_death)
        valid = jnp.where(is_birth, count < capacity, count > 0)
        return Proposal(k_acc, new_scene, slot_pair(slot), log_proposal_ratio, valid)

    return ProposalMove(ctx, propose)
