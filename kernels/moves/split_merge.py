"""Split/merge move (report §3.1.2): a new object near an existing one, or the removal of a neighbour.

Split (``K -> K+1``, ``K >= 1``): pick an object ``j`` uniformly among the ``K``; draw a new object
``nu*`` whose type, sizes, angle and depth come from the prior (density ``f_0(nu*)``: ``f`` without its
location factor) and whose centre is uniform on ``j``'s bounding box ``box_j`` (the axis-aligned square
of half-width ``r_j``, ``r_j`` the circumradius of ``j``, area ``A_j = (2 r_j)^2``). Merge (``K+1 -> K``):
pick ``j`` uniformly among the ``K+1``; pick ``i`` uniformly among the ``b_j`` OTHER objects centred in
``box_j`` (rejected when ``b_j = 0``); remove ``i``. Object ``j`` is unchanged by both, so ``box_j`` is
the same in the two states, and every merge path ``(j, i)`` from ``theta~`` is the reverse of exactly one
split path ``(j, nu* = nu_i)`` from ``theta~ \\ {nu_i}``: the path-wise ratio below is a valid
Metropolis-Hastings ratio (the choice of ``j`` is part of the proposal).

Derivation. The target on ordered tuples is ``T(K) prod f`` (``kernels.moves.birth_death``: the slot
layout carries no information, so a split may equivalently insert ``nu*`` at a uniform one of the
``K+1`` tuple positions, and a merge deletes ``nu_i`` leaving the others in order). With ``P_s = P_m = 1/2``
the fair coin of the move, the path densities are

    split via j:   P_s * (1/K) * [f_0(nu*) / A_j] * 1/(K+1)      (object, new object, insertion position)
    merge via j:   P_m * (1/(K+1)) * (1/b_j~)                     (object j, neighbour nu* of the b_j~)

where ``b_j~`` is the number of objects other than ``j`` centred in ``box_j`` in the state AFTER the
split (it counts ``nu*``, so ``b_j~ >= 1``). Hence

    A_split = L'/L * [T(K+1) f(nu*) / T(K)] * [(1/(K+1)) (1/b_j~)] / [(1/K) (f_0(nu*)/A_j) (1/(K+1))]
            = L'/L * T(K+1)/T(K) * [f(nu*) / f_0(nu*)] * K A_j / b_j~,

i.e. ``A_split = L'/L * T(K+1)/T(K) * w(x*, y*)/|B|_w * A_j * K / b_j~`` (the location density of the
prior over the box's uniform density, times ``K / b_j~``), and ``A_merge = 1 / A_split`` evaluated with
``K`` the count AFTER the merge, ``nu* = nu_i`` and ``b_j~`` counted in the state BEFORE the merge.
For a homogeneous prior with ``K + 1 <= C``: ``A_split = L'/L * Lambda A_j K / ((K+1) b_j~)``.
The report's eq. 10 (``K/(K+1) * Lambda / ((N_delta+1) b_j)``) drops the box density ``1/A_j`` of the
forward proposal and puts a per-type ``N_delta + 1`` where the single count prior has ``K + 1``.

Capacity and boundaries: a split at ``K = C`` (``T(C+1) = 0``) or ``K = 0`` is invalid, as is a merge with
``K+1 < 2`` or ``b_j = 0``; a split whose new centre leaves the image has prior density 0 (rejected).
``metropolis_hastings_step`` adds ``log T(K+1)/T(K) + log f(nu*)``; the move passes
``log K - log b_j~ + log A_j - log f_0(nu*)`` (and the negative for a merge).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kernels.moves.prior_draws import draw_object_parameters, first_free_slot
from kernels.moves.slot_choice import choose_slot
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import ScenePrior, circumradius, log_location_density, log_object_density
from model.scene import Scene, capacity_of, num_objects
from model.types import Array, PRNGKey


def proposes_split(key: PRNGKey) -> Array:
    """Whether the split/merge step run with ``key`` proposes a split (the fair coin of the move)."""
    return jax.random.uniform(jax.random.split(key, 4)[0]) < 0.5


def capacity_hit(key: PRNGKey, state: SceneState) -> Array:
    """Whether the split/merge step run with ``key`` on ``state`` is a split blocked by the capacity."""
    return proposes_split(key) & (num_objects(state.scene) >= capacity_of(state.scene))


def centred_in_box(scene: Scene, centre_x: Array, centre_y: Array, half_width: Array) -> Array:
    """``(C,)`` bool: active objects whose centre lies in the box ``|x - cx| <= r, |y - cy| <= r``."""
    return scene.active & (jnp.abs(scene.x - centre_x) <= half_width) & (jnp.abs(scene.y - centre_y) <= half_width)


def log_density_without_location(prior: ScenePrior, scene: Scene, slot: Array, shape: tuple[int, int]) -> Array:
    """``log f_0(nu_slot)``: the object density ``f`` without its location factor (type, sizes, angle,
    depth); NaN when the centre is off the image (``f = 0``), which the moves reject."""
    return (log_object_density(prior, scene, shape)[slot]
            - log_location_density(prior, scene.x[slot], scene.y[slot], shape))


def log_box_area(prior: ScenePrior, scene: Scene, slot: Array) -> Array:
    """``log |box_j|``: the area of the square of half width the circumradius of object ``slot``."""
    return 2.0 * jnp.log(2.0 * circumradius(prior, scene.kind[slot], scene.size[slot], scene.size2[slot]))


def build_split_merge_move(ctx: MoveContext) -> Move:
    """The split/merge move (module docstring)."""
    prior, shape = ctx.prior, ctx.shape

    def log_f0(scene: Scene, slot: Array) -> Array:
        return log_density_without_location(prior, scene, slot, shape)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_j, k_new, k_rest = jax.random.split(key, 4)
        k_loc, k_i, k_acc = jax.random.split(k_rest, 3)
        is_split = jax.random.uniform(k_dir) < 0.5  # the same coin as proposes_split(key)
        scene = state.scene
        count = num_objects(scene)
        slot_ids = jnp.arange(capacity_of(scene))

        j, _ = choose_slot(k_j, scene.active)
        r_j = circumradius(prior, scene.kind[j], scene.size[j], scene.size2[j])
        log_area = log_box_area(prior, scene, j)

        # split: nu* from the prior, centred uniformly in box_j, into the first free slot
        free = first_free_slot(scene.active)
        offset = jax.random.uniform(k_loc, (2,), minval=-1.0, maxval=1.0) * r_j
        split = replace_slot(scene, free, x=scene.x[j] + offset[0], y=scene.y[j] + offset[1], active=True,
                             **draw_object_parameters(k_new, prior))
        b_after_split = jnp.sum(centred_in_box(split, scene.x[j], scene.y[j], r_j) & (slot_ids != j))
        log_ratio_split = (jnp.log(count.astype(jnp.float32)) - jnp.log(b_after_split.astype(jnp.float32))
                           + log_area - log_f0(split, free))

        # merge: i uniform among the other objects centred in box_j, removed
        neighbours = centred_in_box(scene, scene.x[j], scene.y[j], r_j) & (slot_ids != j)
        i, b_before_merge = choose_slot(k_i, neighbours)
        merged = replace_slot(scene, i, active=False)
        log_ratio_merge = (jnp.log(b_before_merge.astype(jnp.float32)) - jnp.log((count - 1).astype(jnp.float32))
                           - log_area + log_f0(scene, i))

        # b_after_split >= 1 always holds in exact arithmetic; the guard stops a float32 edge case at the box
        # boundary from giving log(0)
        return split_or_merge(k_acc, is_split, (split, jnp.stack([free, free]), log_ratio_split,
                                                (count >= 1) & (count < capacity_of(scene)) & (b_after_split >= 1)),
                              (merged, jnp.stack([i, i]), log_ratio_merge, b_before_merge >= 1))

    return ProposalMove(ctx, propose)


def split_or_merge(accept_key: PRNGKey, is_split: Array, split: tuple, merge: tuple) -> Proposal:
    """The proposal of a split/merge move: ``split`` or ``merge``, each ``(scene, slots, log proposal ratio,
    valid)``, as the coin ``is_split`` chose (both halves are computed: the choice is traced)."""
    scene, slots, log_ratio, valid = (jax.tree_util.tree_map(lambda a, b: jnp.where(is_split, a, b), s, m)
                                      for s, m in zip(split, merge))
    return Proposal(accept_key, scene, slots.astype(jnp.int32), log_ratio, valid)
