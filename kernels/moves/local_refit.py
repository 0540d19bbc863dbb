"""Moves that refit objects from the fitted candidates NEAR them: a local replace, and a pair merge/split.

Why. Started empty on 128 x 128 scenes, chains settle on pairs of slightly-off copies of one true object
(or two fragments of it): deleting either copy costs likelihood while the other is off, and the moves
that could fix the pair -- ``replace`` and ``split_merge_fit`` -- draw the new object from the WHOLE
fitted proposal ``q`` (``kernels.moves.object_proposal``), whose ~100 rows make a hit on the one right
candidate a ~1 % event. The moves here draw from the candidates near the object(s) they act on.

The local proposal
------------------
For anchor objects ``a`` (one, or a pair), ``N(a)`` is the set of candidate rows ``c`` of ``q`` whose centre
is within ``r_a + REACH`` (Euclidean, px) of some anchor's centre (``r_a`` its circumradius). Each row of
``N(a)`` gets the weight ``v_c = w_c * max_a exp(-d_ca^2 / (2 SIGMA^2)) * (1 if kind_c is an anchor's kind
else TYPE_OTHER)`` (``d_ca`` the distance of the candidate's centre from anchor ``a``'s): the candidate of
the object a pair of copies stands for sits at (nearly) their centre, a neighbour's a few px away; and
``W_N = sum_{c in N} v_c``. With ``g_c`` the candidate densities of ``q`` (``q = p f + (1 - p) sum w_c g_c``),

    q_N(nu | a) = sum_{c in N(a)} v_c g_c(nu) / W_N                          (when W_N > 0),
    j(nu | a)   = [kind = kind_a] N(x; x_a, s_l^2) N(y; y_a, s_l^2) N(size; size_a, s_s^2)
                  [N(size2; size2_a, s_s^2) if the type has two sizes] [WN_P(angle; angle_a, s_a^2) if P > 0]
                  * 1[0 <= depth < 1]                                      (a jitter of the first anchor),
    Q(nu | a)   = (e_N 1[W_N > 0] q_N(nu | a) + e_j j(nu | a) + e_q q(nu)) / (e_N 1[W_N > 0] + e_j + e_q).

Each part is a normalised density on one object's space (type, centre, sizes, angle when the type has
one, depth), so ``Q`` is one, and ``log_local_density`` evaluates it exactly at any object. ``Q`` depends
on the anchors (the chain's state), so every ratio below evaluates the reverse move's ``Q`` at the
reverse move's own anchors. The ``e_q q`` part keeps ``Q > 0`` wherever ``f > 0`` (``q`` contains ``f``), so
any object can be reached and reversed. ``WN_P`` is the normal wrapped onto ``[0, P)``, as in ``q``.

Local replace (``"replace_local"``)
-----------------------------------
Fixed dimension: pick ``j`` uniformly among the ``K >= 1`` objects, draw ``nu' ~ Q(. | nu_j)`` into ``j``'s
slot. The reverse picks ``j`` with the same ``1/K`` (the count is unchanged) and draws ``nu_j ~ Q(. | nu')``:

    A = L'/L * f(nu') / f(nu_j) * Q(nu_j | nu') / Q(nu' | nu_j).

``metropolis_hastings_step`` adds ``log f(nu') - log f(nu_j)``; the move passes
``log Q(nu_j | nu') - log Q(nu' | nu_j)``.

Pair merge/split (``"split_merge_pair"``)
-----------------------------------------
Merge (``K+1 -> K``, ``K + 1 >= 2``): pick ``j`` uniformly among the ``K + 1`` objects, ``i`` uniformly among
the ``b_j`` OTHER objects centred in ``box_j`` (the square of half-width ``r_j``, area ``A_j = (2 r_j)^2``,
as ``kernels.moves.split_merge``; rejected when ``b_j = 0``); delete ``nu_i`` and replace ``nu_j`` by
``nu' ~ Q(. | nu_j, nu_i)`` (anchored at both: the candidate of the object the pair stands for is near
one of them). Split (``K -> K+1``, ``1 <= K < C``): pick ``j`` uniformly among the ``K``, replace its ``nu'`` by
``nu_j ~ Q(. | nu')``, and add ``nu_i`` with type, sizes, angle and depth from the prior (``f_0``: ``f``
without its location factor) and centre uniform in ``box_j`` of the NEW ``nu_j``, in the first free slot.
The merge from the split's result picks the same ``j``, finds ``nu_i`` among the ``b~_j >= 1`` others centred
in that same box and proposes ``nu'`` from ``Q(. | nu_j, nu_i)`` -- computable from the split's result, so
every merge path is the reverse of exactly one split path. Path densities (fair coin ``P_s = P_m``; the
split inserts ``nu_i`` at one of ``K + 1`` tuple positions, as in ``kernels.moves.split_merge``; the target
on ordered tuples is ``pi = T(K) prod f * L``):

    split:  P_s * (1/K) * Q(nu_j | nu') * [f_0(nu_i) / A_j] * 1/(K+1)
    merge:  P_m * (1/(K+1)) * (1/b~_j) * Q(nu' | nu_j, nu_i)

so

    A_split = L'/L * T(K+1)/T(K) * [f(nu_j) f(nu_i) / f(nu')]
              * [(1/(K+1)) (1/b~_j) Q(nu' | nu_j, nu_i)] / [(1/K) Q(nu_j | nu') (f_0(nu_i)/A_j) (1/(K+1))]
            = L'/L * T(K+1)/T(K) * [f(nu_j) f(nu_i) / f(nu')] * K A_j / (b~_j f_0(nu_i))
              * Q(nu' | nu_j, nu_i) / Q(nu_j | nu'),

and ``A_merge = 1 / A_split`` with ``K`` the count AFTER the merge and ``b~_j``, ``A_j`` from the state before
it. ``metropolis_hastings_step`` adds the prior change; the move passes, for a split,
``log K - log b~_j + log A_j - log f_0(nu_i) + log Q(nu' | nu_j, nu_i) - log Q(nu_j | nu')`` and for a
merge its negative. A split at ``K = 0`` or ``K = C``, or a merge with ``b_j = 0``, is rejected outright; a
split whose ``nu_i`` leaves the image has ``f = 0`` (NaN/-inf ratio: rejected).

Close-pair merge/split (``"split_merge_close"``)
-----------------------------------------------
The pair move above picks the merge's ``j`` uniformly among all ``K + 1`` objects, so a chain with one pair
of near-duplicate copies among ``K + 1 ~ 9`` objects proposes merging THAT pair rarely (measured ~0.003 per
iteration on the accuracy study's scene 6 of seed 2, where the merge into the right candidate gains ~15
nats). This variant aims the merge at close pairs. Merge (``K+1 -> K``): draw the ORDERED pair ``(j, i)``
with probability ``w_ji / W`` among the ordered pairs of distinct objects with ``i`` centred in ``box_j``,

    w_ji = exp(-d_ji^2 / (2 (s r_j)^2)),        W = sum_{(j, i) valid} w_ji,        s = PAIR_SCALE,

``d_ji`` the centres' distance, ``r_j`` the circumradius of ``j`` (rejected when no pair is valid); delete
``nu_i`` and replace ``nu_j`` by ``nu' ~ Q(. | nu_j, nu_i)``. Split (``K -> K+1``, ``1 <= K < C``): pick ``j``
uniformly among the ``K``, replace its ``nu'`` by ``nu_j ~ Q(. | nu')``, and add ``nu_i`` with type, sizes,
angle and depth from the prior (``f_0``) and centre ``c_j + s r_j (t_x, t_y)``, ``t`` iid standard normals
truncated to ``[-1/s, 1/s]`` (so ``nu_i`` is centred in the new ``box_j``; offset density
``h(o) = prod_k phi(o_k / (s r_j)) / (s r_j (Phi(1/s) - Phi(-1/s)))``), in the first free slot. The merge
from the split's result can pick the same ``(j, i)`` and regenerate ``nu'`` from ``Q(. | nu_j, nu_i)``, so
every merge path is the reverse of exactly one split path. Path densities (fair coin; the split inserts
``nu_i`` at one of ``K + 1`` tuple positions; ``w~``, ``W~`` in the state with ``K + 1`` objects):

    split:  P_s * (1/K) * Q(nu_j | nu') * f_0(nu_i) h(o) * 1/(K+1)
    merge:  P_m * (w~_ji / W~) * Q(nu' | nu_j, nu_i)

so

    A_split = L'/L * T(K+1)/T(K) * [f(nu_j) f(nu_i) / f(nu')]
              * K (K+1) (w~_ji / W~) Q(nu' | nu_j, nu_i) / (f_0(nu_i) h(o) Q(nu_j | nu')),

and ``A_merge = 1 / A_split`` with ``K`` the count AFTER the merge and ``w~``, ``W~``, ``h(o)`` from the state
before it. (With equal weights on all ``(K+1) K`` ordered pairs, ``K (K+1) w~/W~ = 1``, as the uniform pair
choice's ``K / b~_j`` with ``b~_j = K``.) The move passes, for a split, ``log K + log(K+1) + log w~_ji -
log W~ - log f_0(nu_i) - log h(o) + log Q(nu' | nu_j, nu_i) - log Q(nu_j | nu')``, for a merge its negative.

Compared with ``split_merge_fit`` (the same path structure with ``q`` in place of both ``Q``), a merge of
two copies of one object now lands on that object's candidate with probability ``~e_N / |N|`` instead of
``~1 / rows``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from kernels.moves import object_proposal
from kernels.moves.fitted_objects import context_proposal
from kernels.moves.object_proposal import NUM_WRAPS, ObjectProposal
from kernels.moves.prior_draws import draw_object_parameters, first_free_slot
from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.moves.split_merge import centred_in_box, log_box_area, log_density_without_location, split_or_merge
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import ScenePrior, circumradius, type_table
from model.scene import Scene, capacity_of, num_objects
from model.types import Array, PRNGKey

REACH = 3.0
"""Candidates centred within ``r_a + REACH`` px of an anchor are ``N(a)`` (a fragment's centre may sit a few
px off its object's)."""
SIGMA = 2.0
"""Distance scale (px) of the near rows' weights."""
TYPE_OTHER = 0.25
"""Relative weight of near rows whose type is no anchor's (a fragment may be of another type than its object)."""
MIX = (0.8, 0.1, 0.1)
"""``(e_N, e_j, e_q)``: weights of the near candidates, the jitter and the global ``q`` in ``Q``."""
JITTER = (0.15, 0.15, 0.03)
"""``(s_l, s_s, s_a)``: the jitter's centre (px), size (px) and angle (rad) sds. The reverse of a merge
regenerates the surviving copy by this jitter around the merged object, and a copy that is right sits within
~0.2 px of it: at (0.3, 0.3, 0.05) the accuracy study got 6/10 scenes, at these widths 7/10."""
PAIR_SCALE = 0.35
"""``s``: the close-pair merge's pair weights fall off over ``s r_j`` px (``r_j`` the first object's
circumradius): copies of one object ~1 px apart get ~``e^0`` each, a neighbour whose centre is at the box's
edge ``~e^{-4}`` -- and the split's offsets are drawn at this scale."""


def _log_normal(v: Array, m: Array, s: float | Array) -> Array:
    return -0.5 * ((v - m) / s) ** 2 - jnp.log(s) - 0.5 * math.log(2.0 * math.pi)


def near_log_weights(prior: ScenePrior, prop: ObjectProposal, scene: Scene, anchors: Array, use: Array) -> Array:
    """``(N,)`` ``log v_c`` of the candidate rows near the anchor slots (``-inf`` off ``N(a)``; ``use`` masks
    anchors): module docstring."""
    kind = scene.kind[anchors]
    r = circumradius(prior, kind, scene.size[anchors], scene.size2[anchors])  # (A,)
    d = jnp.hypot(prop.x[:, None] - scene.x[anchors][None], prop.y[:, None] - scene.y[anchors][None])  # (N, A)
    near = jnp.any((d <= r[None] + REACH) & use[None], axis=1) & jnp.isfinite(prop.log_weight)
    log_k = jnp.max(jnp.where(use[None], -0.5 * (d / SIGMA) ** 2, -jnp.inf), axis=1)
    same_type = jnp.any((prop.kind[:, None] == kind[None]) & use[None], axis=1)
    log_v = prop.log_weight + log_k + jnp.where(same_type, 0.0, math.log(TYPE_OTHER))
    return jnp.where(near, log_v, -jnp.inf)


def _log_jitter(prior: ScenePrior, obj: dict[str, Array], anchor: dict[str, Array]) -> Array:
    """``log j(obj | anchor)`` (module docstring)."""
    tab = type_table(prior)
    s_l, s_s, s_a = JITTER
    kind = anchor["kind"]
    has2 = jnp.asarray(tab["has_size2"])[kind]
    period = jnp.asarray(tab["angle_period"])[kind]
    lj = (_log_normal(obj["x"], anchor["x"], s_l) + _log_normal(obj["y"], anchor["y"], s_l)
          + _log_normal(obj["size"], anchor["size"], s_s))
    lj = lj + jnp.where(has2, _log_normal(obj["size2"], anchor["size2"], s_s),
                        jnp.where(obj["size2"] == obj["size"], 0.0, -jnp.inf))
    safe_p = jnp.where(period > 0, period, 1.0)
    wraps = jnp.arange(-NUM_WRAPS, NUM_WRAPS + 1, dtype=jnp.float32) * safe_p
    la = jax.nn.logsumexp(_log_normal(obj["angle"] + wraps, anchor["angle"], s_a))
    la = jnp.where((obj["angle"] >= 0) & (obj["angle"] < safe_p), la, -jnp.inf)
    lj = lj + jnp.where(period > 0, la, jnp.where(obj["angle"] == 0, 0.0, -jnp.inf))
    lj = lj + jnp.where((obj["depth"] >= 0) & (obj["depth"] < 1), 0.0, -jnp.inf)
    return jnp.where(obj["kind"] == kind, lj, -jnp.inf)


def _draw_jitter(key: PRNGKey, prior: ScenePrior, anchor: dict[str, Array]) -> dict[str, Array]:
    tab = type_table(prior)
    s_l, s_s, s_a = JITTER
    k_z, k_depth = jax.random.split(key)
    z = jax.random.normal(k_z, (5,))
    kind = anchor["kind"]
    size = anchor["size"] + s_s * z[2]
    size2 = jnp.where(jnp.asarray(tab["has_size2"])[kind], anchor["size2"] + s_s * z[3], size)
    period = jnp.asarray(tab["angle_period"])[kind]
    safe_p = jnp.where(period > 0, period, 1.0)
    angle = jnp.mod(anchor["angle"] + s_a * z[4], safe_p)
    angle = jnp.where((period > 0) & (angle < safe_p), angle, 0.0)
    return {"kind": kind, "x": anchor["x"] + s_l * z[0], "y": anchor["y"] + s_l * z[1], "size": size,
            "size2": size2, "angle": angle, "depth": jax.random.uniform(k_depth)}


def _slot_object(scene: Scene, slot: Array) -> dict[str, Array]:
    return {name: getattr(scene, name)[slot] for name in ("kind", "x", "y", "size", "size2", "angle", "depth")}


def _mixture_log_weights(log_v: Array) -> tuple[Array, Array]:
    """``log`` of the normalised ``(e_N 1[W_N>0], e_j, e_q)`` and the near rows' ``log v_c / W_N``."""
    log_wn = jax.nn.logsumexp(log_v)
    has_near = jnp.isfinite(log_wn)
    e = jnp.asarray(MIX, jnp.float32) * jnp.stack([has_near.astype(jnp.float32), 1.0, 1.0])
    log_e = jnp.log(e) - jnp.log(jnp.sum(e))
    return log_e, jnp.where(jnp.isfinite(log_v), log_v - jnp.where(has_near, log_wn, 0.0), -jnp.inf)


def log_local_density(prior: ScenePrior, prop: ObjectProposal, anchor_scene: Scene, anchors: Array, use: Array,
                      scene: Scene, slot: Array, shape: tuple[int, int]) -> Array:
    """``log Q(nu | a)`` of the object in ``slot`` of ``scene``, anchors ``anchor_scene[anchors]`` (``use``:
    which anchors count for ``N(a)``; the jitter is around ``anchors[0]``)."""
    log_v = near_log_weights(prior, prop, anchor_scene, anchors, use)
    log_e, log_wn = _mixture_log_weights(log_v)
    near = jnp.isfinite(log_v)
    obj = _slot_object(scene, slot)
    terms = object_proposal._type_log_terms(prior, prop, obj["kind"], obj["x"], obj["y"], obj["size"],
                                            obj["size2"], obj["angle"])  # log w_c + log g_c
    # depth: g_c's factor is 1 on [0, 1); off it the object has f = 0 and the move is rejected anyway
    log_near = jax.nn.logsumexp(jnp.where(near, terms - prop.log_weight + log_wn, -jnp.inf))
    log_jit = _log_jitter(prior, obj, _slot_object(anchor_scene, anchors[0]))
    log_q = object_proposal.log_density(prior, prop, scene, slot, shape)
    return jax.nn.logsumexp(jnp.stack([log_e[0] + log_near, log_e[1] + log_jit, log_e[2] + log_q]))


def draw_local(key: PRNGKey, prior: ScenePrior, prop: ObjectProposal, anchor_scene: Scene, anchors: Array,
               use: Array, shape: tuple[int, int]) -> dict[str, Array]:
    """One object ``nu ~ Q(. | a)`` (module docstring)."""
    k_part, k_near, k_jit, k_q = jax.random.split(key, 4)
    log_e, log_wn = _mixture_log_weights(near_log_weights(prior, prop, anchor_scene, anchors, use))
    part = jax.random.categorical(k_part, log_e)
    from_near = object_proposal.draw_candidate(k_near, prior, prop, log_wn)
    from_jitter = _draw_jitter(k_jit, prior, _slot_object(anchor_scene, anchors[0]))
    from_q = object_proposal.draw(k_q, prior, prop, shape)
    return {name: jnp.select([part == 0, part == 1], [from_near[name], from_jitter[name]], from_q[name])
            for name in from_q}


def build_local_replace_move(ctx: MoveContext, proposal: ObjectProposal | None = None, p_prior: float = 0.2) -> Move:
    """Replace a uniform object by a draw from the candidates near it (module docstring)."""
    prior, shape = ctx.prior, ctx.shape
    prop = context_proposal(ctx, proposal, p_prior)
    one = jnp.ones((1,), bool)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_slot, k_new, k_acc = jax.random.split(key, 3)
        scene = state.scene
        j, n = choose_slot(k_slot, scene.active)
        anchor = j[None]
        new_scene = replace_slot(scene, j, **draw_local(k_new, prior, prop, scene, anchor, one, shape))
        log_proposal_ratio = (log_local_density(prior, prop, new_scene, anchor, one, scene, j, shape)
                              - log_local_density(prior, prop, scene, anchor, one, new_scene, j, shape))
        return Proposal(k_acc, new_scene, slot_pair(j), log_proposal_ratio, n > 0)

    return ProposalMove(ctx, propose)


def _split_slot(k_refit: PRNGKey, k_new: PRNGKey, prior: ScenePrior, prop: ObjectProposal, scene: Scene,
                j: Array, unit_offset: Array, shape) -> tuple[Scene, Scene, Array, Array, Array]:
    """The split side shared by the pair moves: ``nu_j ~ Q(. | nu')`` replaces ``nu' = scene[j]`` (``refit``),
    then a new object from ``f_0`` goes into the first free slot, centred at ``offset = unit_offset r_new``
    from ``nu_j``'s centre (``r_new``: ``nu_j``'s circumradius). Returns ``(refit, split, free, r_new,
    offset)``."""
    one = jnp.ones((1,), bool)
    refit = replace_slot(scene, j, **draw_local(k_refit, prior, prop, scene, j[None], one, shape))
    r_new = circumradius(prior, refit.kind[j], refit.size[j], refit.size2[j])
    free = first_free_slot(scene.active)
    offset = unit_offset * r_new
    split = replace_slot(refit, free, x=refit.x[j] + offset[0], y=refit.y[j] + offset[1], active=True,
                         **draw_object_parameters(k_new, prior))
    return refit, split, free, r_new, offset


def _merge_slots(key: PRNGKey, prior: ScenePrior, prop: ObjectProposal, scene: Scene, j: Array, i: Array,
                 shape) -> Scene:
    """The merge side shared by the pair moves: ``nu' ~ Q(. | nu_j, nu_i)`` replaces ``nu_j``, ``nu_i`` deleted."""
    pair = jnp.stack([j, i])
    merged = replace_slot(scene, j, **draw_local(key, prior, prop, scene, pair, jnp.ones((2,), bool), shape))
    return replace_slot(merged, i, active=False)


def _log_pair_refit_ratio(prior: ScenePrior, prop: ObjectProposal, two: Scene, pair: Array, one_scene: Scene,
                          j: Array, shape) -> Array:
    """``log Q(nu'_j | two[pair]) - log Q(two[j] | nu'_j)``, with ``nu'_j = one_scene[j]``: the pair moves'
    refit densities, split side (``two`` after, ``one_scene`` before) and merge side (before and after
    swapped, the ratio negated)."""
    return (log_local_density(prior, prop, two, pair, jnp.ones((2,), bool), one_scene, j, shape)
            - log_local_density(prior, prop, one_scene, j[None], jnp.ones((1,), bool), two, j, shape))


def _pair_move_parts(ctx: MoveContext, proposal: ObjectProposal | None, p_prior: float):
    """``(prior, shape, prop, log_f0)``: what both pair moves close over; ``log_f0(scene, slot)`` is the new
    object's prior density without its location (``split_merge.log_density_without_location``)."""
    prior, shape = ctx.prior, ctx.shape

    def log_f0(scene: Scene, slot) -> Array:
        return log_density_without_location(prior, scene, slot, shape)

    return prior, shape, context_proposal(ctx, proposal, p_prior), log_f0


def build_pair_split_merge_move(ctx: MoveContext, proposal: ObjectProposal | None = None,
                                p_prior: float = 0.2) -> Move:
    """Merge a pair into one object drawn from the candidates near the pair, or the reverse split (module
    docstring)."""
    prior, shape, prop, log_f0 = _pair_move_parts(ctx, proposal, p_prior)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_j, k_i, k_rest = jax.random.split(key, 4)
        k_split_j, k_new, k_loc, k_merge, k_acc = jax.random.split(k_rest, 5)
        is_split = jax.random.uniform(k_dir) < 0.5
        scene = state.scene
        count = num_objects(scene)
        capacity = capacity_of(scene)
        slot_ids = jnp.arange(capacity)
        j, _ = choose_slot(k_j, scene.active)

        # split: nu_j ~ Q(. | nu') replaces nu' = scene[j]; nu_i from f_0, centred uniformly in the new box_j
        unit = jax.random.uniform(k_loc, (2,), minval=-1.0, maxval=1.0)
        refit, split, free, r_new, _ = _split_slot(k_split_j, k_new, prior, prop, scene, j, unit, shape)
        b_split = jnp.sum(centred_in_box(split, refit.x[j], refit.y[j], r_new) & (slot_ids != j))
        pair_after = jnp.stack([j, free])
        log_ratio_split = (jnp.log(count.astype(jnp.float32)) - jnp.log(b_split.astype(jnp.float32))
                           + log_box_area(prior, refit, j) - log_f0(split, free)
                           + _log_pair_refit_ratio(prior, prop, split, pair_after, scene, j, shape))

        # merge: i among the others centred in box_j; nu' ~ Q(. | nu_j, nu_i) replaces nu_j, nu_i deleted
        r_old = circumradius(prior, scene.kind[j], scene.size[j], scene.size2[j])
        neighbours = centred_in_box(scene, scene.x[j], scene.y[j], r_old) & (slot_ids != j)
        i, b_merge = choose_slot(k_i, neighbours)
        merged = _merge_slots(k_merge, prior, prop, scene, j, i, shape)
        log_ratio_merge = -(jnp.log((count - 1).astype(jnp.float32)) - jnp.log(b_merge.astype(jnp.float32))
                            + log_box_area(prior, scene, j) - log_f0(scene, i)
                            + _log_pair_refit_ratio(prior, prop, scene, jnp.stack([j, i]), merged, j, shape))

        return split_or_merge(k_acc, is_split, (split, jnp.stack([j, free]), log_ratio_split,
                                                (count >= 1) & (count < capacity) & (b_split >= 1)),
                              (merged, jnp.stack([j, i]), log_ratio_merge, b_merge >= 1))

    return ProposalMove(ctx, propose)


def close_pair_log_weights(prior: ScenePrior, scene: Scene) -> Array:
    """``(C, C)`` ``log w_ji`` (row ``j``, column ``i``) of the close-pair merge: ``-(d_ji / (s r_j))^2 / 2``
    for distinct active objects with ``i`` centred in ``box_j``, ``-inf`` elsewhere (module docstring)."""
    r = circumradius(prior, scene.kind, scene.size, scene.size2)  # (C,)
    dx = scene.x[None, :] - scene.x[:, None]
    dy = scene.y[None, :] - scene.y[:, None]
    capacity = capacity_of(scene)
    valid = (scene.active[:, None] & scene.active[None, :] & ~jnp.eye(capacity, dtype=bool)
             & (jnp.abs(dx) <= r[:, None]) & (jnp.abs(dy) <= r[:, None]))
    scale = PAIR_SCALE * jnp.where(scene.active, r, 1.0)[:, None]
    return jnp.where(valid, -0.5 * (dx ** 2 + dy ** 2) / scale ** 2, -jnp.inf)


def _log_offset_density(offset: Array, radius: Array) -> Array:
    """``log h(o)``: the split's centre offset, iid normals of sd ``s r`` truncated to ``[-r, r]``."""
    s = PAIR_SCALE * radius
    mass = math.erf(1.0 / (PAIR_SCALE * math.sqrt(2.0)))  # Phi(1/s) - Phi(-1/s)
    inside = jnp.all(jnp.abs(offset) <= radius)
    log_h = jnp.sum(_log_normal(offset, 0.0, s)) - 2.0 * math.log(mass)
    return jnp.where(inside, log_h, -jnp.inf)


def build_close_pair_split_merge_move(ctx: MoveContext, proposal: ObjectProposal | None = None,
                                      p_prior: float = 0.2) -> Move:
    """Merge a close pair (drawn by proximity) into one object drawn from the candidates near it, or the reverse
    split with the new object's centre near the old one's (module docstring, "Close-pair merge/split")."""
    prior, shape, prop, log_f0 = _pair_move_parts(ctx, proposal, p_prior)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_j, k_pair, k_rest = jax.random.split(key, 4)
        k_split_j, k_new, k_loc, k_merge, k_acc = jax.random.split(k_rest, 5)
        is_split = jax.random.uniform(k_dir) < 0.5
        scene = state.scene
        count = num_objects(scene)
        capacity = capacity_of(scene)
        k_f = count.astype(jnp.float32)

        # split: nu_j ~ Q(. | nu') replaces nu' = scene[j]; nu_i from f_0, centred at a truncated-normal offset
        j, _ = choose_slot(k_j, scene.active)
        unit = PAIR_SCALE * jax.random.truncated_normal(k_loc, -1.0 / PAIR_SCALE, 1.0 / PAIR_SCALE, (2,))
        _, split, free, r_new, offset = _split_slot(k_split_j, k_new, prior, prop, scene, j, unit, shape)
        lw_split = close_pair_log_weights(prior, split)
        log_w_split = lw_split[j, free] - jax.nn.logsumexp(lw_split)
        pair_after = jnp.stack([j, free])
        log_ratio_split = (jnp.log(k_f) + jnp.log(k_f + 1.0) + log_w_split - log_f0(split, free)
                           - _log_offset_density(offset, r_new)
                           + _log_pair_refit_ratio(prior, prop, split, pair_after, scene, j, shape))

        # merge: (j, i) ~ w_ji / W; nu' ~ Q(. | nu_j, nu_i) replaces nu_j, nu_i deleted
        lw = close_pair_log_weights(prior, scene)
        log_total = jax.nn.logsumexp(lw)
        has_pair = jnp.isfinite(log_total)
        flat = jax.random.categorical(k_pair, jnp.where(has_pair, lw, 0.0).reshape(-1))
        mj, mi = (flat // capacity).astype(jnp.int32), (flat % capacity).astype(jnp.int32)
        pair = jnp.stack([mj, mi])
        merged = _merge_slots(k_merge, prior, prop, scene, mj, mi, shape)
        r_old = circumradius(prior, scene.kind[mj], scene.size[mj], scene.size2[mj])
        old_offset = jnp.stack([scene.x[mi] - scene.x[mj], scene.y[mi] - scene.y[mj]])
        log_ratio_merge = -(jnp.log(k_f - 1.0) + jnp.log(k_f) + lw[mj, mi] - log_total - log_f0(scene, mi)
                            - _log_offset_density(old_offset, r_old)
                            + _log_pair_refit_ratio(prior, prop, scene, pair, merged, mj, shape))

        return split_or_merge(k_acc, is_split, (split, pair_after, log_ratio_split,
                                                (count >= 1) & (count < capacity) & jnp.isfinite(log_w_split)),
                              (merged, pair, log_ratio_merge, has_pair & (count >= 2)))

    return ProposalMove(ctx, propose)
