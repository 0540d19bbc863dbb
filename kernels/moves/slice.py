"""Slice-sampling moves for an object's location, size and angle (report §3.1.1).

Each move picks one object ``j`` uniformly among the eligible active ones -- a choice that does not
depend on the parameter being updated -- and replaces one coordinate ``z`` of ``nu_j`` by a draw from a
1-D slice sampler (Neal 2003, ``kernels.slice_sampler.slice_sample_1d``: stepping out, then shrinkage)
whose target is the full conditional

    pi(z) ∝ p(y | theta with nu_j's z) * p(theta with nu_j's z),

evaluated as ``log_prior(scene') + [log p(y | scene') - log p(y | scene)]`` through the window engine
(``model.window.evaluate_change``, one call per density evaluation). A slice-sampling update leaves its
1-D conditional invariant and is reversible, so there is no accept/reject step: the info reports
``accepted = True`` and ``log_accept_ratio = 0``. After the update the cache is brought to the new scene
with one more ``evaluate_change`` and a ``commit``, so the state stays consistent.

- location: ``x`` then ``y``, or ``y`` then ``x`` (a fair coin; two 1-D updates), on ``[0, W)`` / ``[0, H)``.
- size: ``size`` on the type's range (``size2`` tied to it for one-size types), then ``size2`` for
  two-size types.
- angle: on the circle ``[0, P)``, ``P`` the type's period (circles are never picked). The sampler runs
  on the real line on the periodic extension of the conditional and the result is wrapped mod ``P``;
  stepping-out and shrinkage commute with shifts by ``P``, so the wrapped chain is reversible on the
  circle.

``scale`` multiplies the initial slice width. Each update costs
``num_evaluations`` window evaluations (the sampler reports them), typically 4-8, against one for an
MH move -- the report's "considerably more expensive than a MH update".
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.scene_state import Move, MoveContext, MoveInfo, SceneState, replace_slot
from kernels.slice_sampler import slice_sample_1d
from model.prior import log_prior, type_table
from model.scene import Scene
from model.types import Array, PRNGKey
from model.window import commit, evaluate_change


def _conditional(ctx: MoveContext, state: SceneState, slot: Array,
                 edit: Callable[[Scene, Array], Scene]) -> Callable[[Array], Array]:
    """``z -> log pi(z)`` up to a constant, for the scene ``edit(state.scene, z)`` (one slot changed)."""

    def log_density(z: Array) -> Array:
        new_scene = edit(state.scene, z)
        lp = log_prior(ctx.prior, new_scene, ctx.shape)
        if ctx.has_likelihood:
            delta, _ = evaluate_change(ctx.prior, ctx.image, state.scene, new_scene, state.cache, slot_pair(slot))
            lp = lp + delta
        return lp

    return log_density


def _finish(ctx: MoveContext, state: SceneState, new_scene: Scene, slot: Array, valid: Array
            ) -> tuple[SceneState, MoveInfo]:
    """The state of ``new_scene`` (cache committed) where ``valid``, else ``state``; the slice info."""
    new_scene = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), new_scene, state.scene)
    lp = log_prior(ctx.prior, new_scene, ctx.shape)
    if ctx.has_likelihood:
        delta, update = evaluate_change(ctx.prior, ctx.image, state.scene, new_scene, state.cache, slot_pair(slot))
        cache, log_lik = commit(state.cache, update, valid), state.log_likelihood + jnp.where(valid, delta, 0.0)
    else:
        cache, log_lik = None, state.log_likelihood
    info = MoveInfo(jnp.int32(-1), jnp.zeros((), jnp.float32), jnp.asarray(valid))
    return SceneState(new_scene, cache, lp, log_lik), info


def _slice_field(key: PRNGKey, ctx: MoveContext, state: SceneState, slot: Array, edit: Callable[[Scene, Array], Scene],
                 z0: Array, width: Array, lower: Array, upper: Array, max_steps_out: int, max_shrink: int) -> Scene:
    """One 1-D slice update of the coordinate ``z`` that ``edit`` writes; the edited scene (not committed)."""
    z_new, _, _ = slice_sample_1d(key, z0, _conditional(ctx, state, slot, edit), width, max_steps_out=max_steps_out,
                                  max_shrink=max_shrink, lower=lower, upper=upper,
                                  log_density_x0=state.log_prior)  # the likelihood change at z0 is 0
    return edit(state.scene, z_new)


def build_slice_location_move(ctx: MoveContext, width: float = 4.0, max_steps_out: int = 8,
                              max_shrink: int = 32) -> Move:
    """Slice sampling of an object's centre: ``x`` then ``y`` or ``y`` then ``x`` (a fair coin).

    The random order makes the composition reversible (``(K_x K_y + K_y K_x) / 2`` is self-adjoint),
    which the forward/backward SBC test relies on. ``width`` (pixels) is the initial slice width.
    """
    h, w = ctx.shape
    extent = jnp.array([w, h], jnp.float32)

    def move(key: PRNGKey, state: SceneState, scale: Array) -> tuple[SceneState, MoveInfo]:
        k_slot, k_order, k_first, k_second = jax.random.split(key, 4)
        slot, count = choose_slot(k_slot, state.scene.active)
        first = jax.random.bernoulli(k_order).astype(jnp.int32)  # 0: x first, 1: y first

        def update(k: PRNGKey, st: SceneState, axis: Array) -> tuple[SceneState, MoveInfo]:
            def edit(scene: Scene, z: Array) -> Scene:
                return replace_slot(scene, slot, x=jnp.where(axis == 0, z, scene.x[slot]),
                                    y=jnp.where(axis == 1, z, scene.y[slot]))

            z0 = jnp.where(axis == 0, st.scene.x[slot], st.scene.y[slot])
            new_scene = _slice_field(k, ctx, st, slot, edit, z0, width * scale, 0.0, extent[axis],
                                     max_steps_out, max_shrink)
            return _finish(ctx, st, new_scene, slot, count > 0)

        mid, _ = update(k_first, state, first)
        return update(k_second, mid, 1 - first)

    return move


def build_slice_size_move(ctx: MoveContext, width: float = 1.5, max_steps_out: int = 8,
                          max_shrink: int = 32) -> Move:
    """Slice sampling of an object's ``size`` (``size2`` tied to it for one-size types) on its prior
    range, then of ``size2`` for two-size types (a fixed-order composition: invariant, and reversible
    for one-size types)."""
    tab = type_table(ctx.prior)
    lo, hi = jnp.asarray(tab["size_lo"]), jnp.asarray(tab["size_hi"])
    lo2, hi2 = jnp.asarray(tab["size2_lo"]), jnp.asarray(tab["size2_hi"])
    has_size2 = jnp.asarray(tab["has_size2"])
    any_size2 = bool(np.any(tab["has_size2"]))

    def move(key: PRNGKey, state: SceneState, scale: Array) -> tuple[SceneState, MoveInfo]:
        k_slot, k_s, k_s2 = jax.random.split(key, 3)
        slot, count = choose_slot(k_slot, state.scene.active)
        kind = state.scene.kind[slot]

        def edit_size(scene: Scene, z: Array) -> Scene:
            return replace_slot(scene, slot, size=z, size2=jnp.where(has_size2[kind], scene.size2[slot], z))

        scene1 = _slice_field(k_s, ctx, state, slot, edit_size, state.scene.size[slot], width * scale, lo[kind],
                              hi[kind], max_steps_out, max_shrink)
        new_state, info = _finish(ctx, state, scene1, slot, count > 0)
        if any_size2:  # static: only priors with a two-size type pay for the second update
            edit_size2 = lambda scene, z: replace_slot(scene, slot, size2=z)  # noqa: E731
            scene2 = _slice_field(k_s2, ctx, new_state, slot, edit_size2, new_state.scene.size2[slot], width * scale,
                                  lo2[kind], hi2[kind], max_steps_out, max_shrink)
            new_state, info = _finish(ctx, new_state, scene2, slot, (count > 0) & has_size2[kind])
            info = info._replace(accepted=count > 0)
        return new_state, info

    return move


def build_slice_angle_move(ctx: MoveContext, width: float = 0.3, max_steps_out: int = 8,
                           max_shrink: int = 32) -> Move:
    """Slice sampling of a rotatable object's angle on the circle ``[0, period)``."""
    period = jnp.asarray(type_table(ctx.prior)["angle_period"])

    def move(key: PRNGKey, state: SceneState, scale: Array) -> tuple[SceneState, MoveInfo]:
        k_slot, k_a = jax.random.split(key)
        p_all = period[state.scene.kind]
        slot, count = choose_slot(k_slot, state.scene.active & (p_all > 0))
        p = jnp.where(p_all[slot] > 0, p_all[slot], 1.0)

        def edit(scene: Scene, z: Array) -> Scene:
            wrapped = jnp.mod(z, p)
            # float32 mod can round up to exactly P; the support is [0, P)
            return replace_slot(scene, slot, angle=jnp.where(wrapped >= p, 0.0, wrapped))

        new_scene = _slice_field(k_a, ctx, state, slot, edit, state.scene.angle[slot], jnp.minimum(width * scale, p),
                                 -jnp.inf, jnp.inf, max_steps_out, max_shrink)
        return _finish(ctx, state, new_scene, slot, count > 0)

    return move
