"""Data-driven grid-search location move (report §3.1.1).

The local box of the location move finds an object's neighbourhood slowly. This proposal looks at the
whole image at once: tile the image with cells the size of the object's bounding box, score every cell
by the target density the scene would have with the object moved to the cell's centre, draw a cell in
proportion to that score, and jitter uniformly inside it.

Construction. Pick object ``j`` uniformly among the ``K`` active ones (``1/K`` both ways). Let ``r`` be
its circumradius and ``c = max(2r, c_min)`` the cell side (``c_min`` caps the number of cells). The
cells ``g = (a, b)`` are ``[a c, (a+1) c) x [b c, (b+1) c)`` intersected with the image ``B``; write
``B_g`` for that intersection, ``|B_g|`` for its area and ``m_g`` for its centre. The cell scores are

    t_g = p(y | theta with nu_j moved to m_g) * w(m_g)       (w the location prior density),

and the proposal draws ``g' ~ t_g / Z``, ``Z = sum_g t_g``, then ``(x', y') ~ U(B_{g'})``:

    q(x', y' | theta) = (t_{g'} / Z) / |B_{g'}|.

Reverse. The grid depends only on ``nu_j``'s size, which the move keeps, and each ``t_g`` is the target
with ``nu_j`` at ``m_g`` and everything else as it is -- the same scene whether we start from the old or
the new state. So the new state's grid has the same cells, the same scores and the same ``Z``, and the
reverse move picks the cell ``g`` holding the old centre with probability ``t_g / Z``:

    log q(old | new) - log q(new | old) = log t_g - log t_{g'} + log |B_{g'}| - log |B_g|.

The Metropolis-Hastings ratio is the target ratio (likelihood times location prior, other prior terms
cancel) times that. All cells are scored in one ``vmap`` over the window engine, so the move costs one
window evaluation per cell.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import circumradius, log_location_density, type_table
from model.types import Array, PRNGKey
from model.window import evaluate_change


def grid_dimensions(ctx: MoveContext, max_cells_per_axis: int) -> tuple[float, int, int]:
    """``(c_min, NX, NY)``: the smallest cell side and the (static) most cells along x and y."""
    h, w = ctx.shape
    tab = type_table(ctx.prior)
    with jax.ensure_compile_time_eval():  # static grid size, also when the move is built under jit
        r_min = float(jnp.min(circumradius(ctx.prior, jnp.arange(ctx.prior.num_types),
                                           jnp.asarray(tab["size_lo"]), jnp.asarray(tab["size2_lo"]))))
    c_min = max(2.0 * r_min, max(h, w) / max_cells_per_axis)
    return c_min, math.ceil(w / c_min), math.ceil(h / c_min)


def build_grid_search_move(ctx: MoveContext, max_cells_per_axis: int = 32) -> Move:
    """The grid-search location move (ignores ``scale``); at most ``max_cells_per_axis^2`` cells."""
    h, w = ctx.shape
    c_min, nx, ny = grid_dimensions(ctx, max_cells_per_axis)
    col = jnp.arange(nx, dtype=jnp.float32)
    row = jnp.arange(ny, dtype=jnp.float32)

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        k_slot, k_cell, k_jit, k_acc = jax.random.split(key, 4)
        scene = state.scene
        slot, count = choose_slot(k_slot, scene.active)
        r = circumradius(ctx.prior, scene.kind[slot], scene.size[slot], scene.size2[slot])
        c = jnp.maximum(2.0 * r, c_min)
        x_lo, x_hi = col * c, jnp.minimum((col + 1.0) * c, w)
        y_lo, y_hi = row * c, jnp.minimum((row + 1.0) * c, h)
        cell_ok = (x_lo[None, :] < w) & (y_lo[:, None] < h)  # (ny, nx)
        mx = jnp.broadcast_to(0.5 * (x_lo + x_hi)[None, :], (ny, nx)).reshape(-1)
        my = jnp.broadcast_to(0.5 * (y_lo + y_hi)[:, None], (ny, nx)).reshape(-1)
        log_area = (jnp.log(jnp.maximum(y_hi - y_lo, 1e-6))[:, None]
                    + jnp.log(jnp.maximum(x_hi - x_lo, 1e-6))[None, :]).reshape(-1)
        log_t = log_location_density(ctx.prior, mx, my, ctx.shape)
        if ctx.has_likelihood:
            def cell_delta(cx, cy):
                moved = replace_slot(scene, slot, x=cx, y=cy)
                return evaluate_change(ctx.prior, ctx.image, scene, moved, state.cache, slot_pair(slot))[0]

            log_t = log_t + jax.vmap(cell_delta)(mx, my)
        log_t = jnp.where(cell_ok.reshape(-1) & ~jnp.isnan(log_t), log_t, -jnp.inf)
        log_t = log_t - logsumexp(log_t)  # normalise: guards the float32 range of large likelihood gaps
        cell = jax.random.categorical(k_cell, log_t)
        a, b = cell % nx, cell // nx
        u = jax.random.uniform(k_jit, (2,))
        new_x = x_lo[a] + u[0] * (x_hi[a] - x_lo[a])
        new_y = y_lo[b] + u[1] * (y_hi[b] - y_lo[b])
        old_a = jnp.clip(jnp.floor(scene.x[slot] / c), 0, nx - 1).astype(jnp.int32)
        old_b = jnp.clip(jnp.floor(scene.y[slot] / c), 0, ny - 1).astype(jnp.int32)
        old_cell = old_b * nx + old_a
        log_q_ratio = (log_t[old_cell] - log_t[cell]) + (log_area[cell] - log_area[old_cell])
        new_scene = replace_slot(scene, slot, x=new_x, y=new_y)
        return Proposal(k_acc, new_scene, slot_pair(slot), log_q_ratio, count > 0)

    return ProposalMove(ctx, propose)
