"""Metropolis moves of a flight's pose path given its world: the constant-velocity path prior in closed
form, one frame (or a run of frames) re-rendered per move.

The path prior
--------------
The motion model (``model.flight``) per position axis: ``v_t = v_{t-1} + sigma_v u_t``, ``x_t = x_{t-1} +
v_t + sigma_p e_t`` (``omega``, ``sigma_omega``, ``sigma_h`` for the heading), ``u, e`` standard normal, and
the filter's prior of frame 0's velocity ``v_0 ~ N(0, s_0^2)`` (``FlightFilterConfig.initial_speed_sd``,
``initial_turn_sd`` for the turn rate; frame 0's pose is fixed by definition of world coordinates). Then
``z = x_{1:n} - x_0`` (``n = T - 1``) is Gaussian, ``z = A xi`` with ``xi = (v_0, u_{1:n}, e_{1:n})`` and
``z_t = t v_0 + sum_{r<=t} (t - r + 1) sigma_v u_r + sum_{s<=t} sigma_p e_s``: covariance ``A D A^T`` (``D``
the variances of ``xi``), precision ``Q = (A D A^T)^{-1}`` (``path_precision``). The velocities are
integrated out: ``log p(x_{1:n} | x_0) = -sum_a z_a^T Q_a z_a / 2 + const`` (``path_log_prior``), the
marginal of the filter's ``p(x_0) prod_s p(x_s | x_{s-1})`` over the velocities and turn rates. Moving
the frames ``t in B`` (a run of ``K`` consecutive frames) by the same ``delta`` on axis ``a`` changes it by

    -delta_a 1_B^T (Q_a z_a) - delta_a^2 1_B^T Q_a 1_B / 2                    (``block_prior_change``),

exactly (``K = 1``: ``kernels.path_refit.prior_change``).

The target and the move
-----------------------
With ``X`` the world's objects relevant to the path (``D(x)``: a disc of the object's circumradius meets
some frame, ``flight_filter._relevant`` with the lag over the whole flight), the joint smoothing target is

    pi(x_{1:n}, X) propto p(x_{1:n} | x_0) PP_Lambda(X ; D(x)) prod_c m(S_c(0:n ; x, X)),

``PP_Lambda(X ; D) = exp(-Lambda |D|) prod_j lambda f(nu_j)`` the Poisson process restricted to ``D`` (the
objects outside it touch no pixel and integrate out; ``Lambda |D|`` is the measure of ``D`` over centres
and marks). ``path_block_move`` proposes ``x' = x + delta 1_B``, ``delta ~ N(0, diag(s^2))`` (symmetric;
the scale ``s`` from a fixed mixture, drawn independently of the state), re-renders the ``K`` frames of
``B`` only (the other frames' statistics are unchanged) and accepts with probability

    alpha = min(1, r) 1[X subset D(x')] 1[no point of Pi falls in D(x') \\ D(x)],
    log r = sum_c [log m(S'_c) - log m(S_c)] + block_prior_change,

``Pi`` a fresh Poisson process of intensity ``Lambda f(nu)`` (``newly_relevant_prior_object``). The factor
``exp(-Lambda |D|)`` never has to be computed: the second indicator has probability ``exp(-Lambda |D' \\ D|)``,
and with ``a = r`` (``r`` holds everything but the region term), ``min(1, a) / min(1, 1/a) = a``,

    pi(x) q(x'|x) alpha(x -> x') / (pi(x') q(x|x') alpha(x' -> x))
      = exp(-Lambda |D| + Lambda |D'|) exp(-Lambda |D' \\ D| + Lambda |D \\ D'|) = 1

as ``|D| + |D' \\ D| = |D cup D'| = |D'| + |D \\ D'|``: detailed balance, so ``pi`` is invariant. (The same
reading as an auxiliary variable: the implicit prior objects outside ``D(x)`` are refreshed from their
conditional, the prior, and the move is rejected when one of them would start to touch the frames.) ``Pi``
is drawn on a superset: the boxes ``[-R, W + R] x [-R, H + R]`` of the moved frames (in their new
coordinates; ``R`` the largest circumradius), box ``k``'s points counted only outside boxes ``j < k`` (so
the union carries intensity ``Lambda`` once), ``IMPLICIT_SLOTS`` points per box at most (the count is
Poisson with mean ``Lambda (W + 2R) (H + 2R)``, about 5 on bench_flight's frames: the cap's truncation has
probability below ``1e-20``). The filter's truncations carry over: a move that makes a frame show more than
``max_visible`` objects is rejected, and the truncation of the count at ``C`` slots does not depend on ``x``
up to ``P(N > C)``'s change with ``|D|`` (negligible, as in the filter). ``NaN`` ratios reject.

Sweeps: ``frame_sweep`` moves frames ``1 .. n`` one at a time in order (a composition of invariant kernels,
``n`` frame renders: about one map move's cost, which renders all ``T`` frames); ``block_sweep`` runs
``n // K`` moves of a run of ``K`` frames from a uniform start (a state-independent mixture). The scale
mixture and the run starts are drawn from the move's own key.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from kernels import flight_filter as ff
from kernels.initial_scene import draw_objects
from model.flight import frame_to_world, world_to_frame
from model.prior import circumradius
from model.render import ComponentStatistics
from model.scene import Scene
from model.types import Array, PRNGKey

POSE_STEP = (0.01, 0.01, 1.5e-4)
"""Base random-walk sd of ``(x, y, heading)`` (px, px, rad): the pose posterior's width given a map (a 0.1 px
path error costs the true world tens of thousands of nats over a flight)."""
STEP_FACTORS = (0.25, 1.0, 4.0)
"""The proposal scale is ``POSE_STEP`` times one of these, uniformly (as the filter's pose moves)."""
IMPLICIT_SLOTS = 48
"""Points of the implicit prior process drawn per moved frame's box (module docstring)."""


def path_precision(position_sd: float, velocity_sd: float, initial_sd: float, num: int) -> np.ndarray:
    """``(num, num)`` precision ``Q`` of ``z = x_{1:num} - x_0`` under the constant-velocity model with the
    velocity integrated out (module docstring), float64."""
    if num < 1:
        return np.zeros((0, 0))
    t = np.arange(1, num + 1)
    lower = (t[:, None] >= t[None, :]).astype(np.float64)
    a_u = lower * (t[:, None] - t[None, :] + 1.0)
    cov = (initial_sd ** 2) * np.outer(t, t) + velocity_sd ** 2 * a_u @ a_u.T + position_sd ** 2 * lower @ lower.T
    return np.linalg.inv(cov)


def filter_path_precisions(config: ff.FlightFilterConfig, num_frames: int) -> Array:
    """``(3, T - 1, T - 1)`` float32 precisions of the x, y and heading paths under the filter's own prior
    (its dynamics and ``initial_speed_sd`` / ``initial_turn_sd``)."""
    dyn, n = config.dynamics, num_frames - 1
    position = path_precision(dyn.position_sd, dyn.velocity_sd, config.initial_speed_sd, n)
    heading = path_precision(dyn.heading_sd, dyn.turn_sd, config.initial_turn_sd, n)
    return jnp.asarray(np.stack([position, position, heading]), jnp.float32)


def path_log_prior(precisions: Array, path: Array) -> Array:
    """``log p(x_{1:T-1} | x_0)`` up to a constant: ``-sum_a z_a^T Q_a z_a / 2`` for ``path`` ``(T, 3)``."""
    z = path[1:] - path[0]
    return -0.5 * jnp.einsum("at,ats,sa->", z.T, precisions, z)


def block_prior_change(precisions: Array, path: Array, start: Array, size: int, delta: Array) -> Array:
    """Exact change of ``path_log_prior`` when frames ``start .. start + size - 1`` (``>= 1``) all move by
    ``delta`` ``(3,)`` (module docstring)."""
    z = path[1:] - path[0]
    n = z.shape[0]
    block = ((jnp.arange(n) >= start - 1) & (jnp.arange(n) < start - 1 + size)).astype(precisions.dtype)
    q_block = jnp.einsum("ats,s->at", precisions, block)  # Q_a 1_B
    gradient = jnp.sum(q_block * z.T, axis=1)
    curvature = q_block @ block
    return jnp.sum(-delta * gradient - 0.5 * curvature * delta ** 2)


def _relevant_to(config: ff.FlightFilterConfig, path: Array, wx: Array, wy: Array, radius: Array) -> Array:
    """Whether discs (centre, radius) meet some frame of ``path`` ``(T, 3)``: membership of ``D(x)``."""
    meets = jax.vmap(lambda pose: ff.disc_meets_frame(config, ff._pose_of(pose), wx, wy, radius))(path)
    return jnp.any(meets, axis=0)


def newly_relevant_prior_object(key: PRNGKey, config: ff.FlightFilterConfig, path: Array, new_path: Array,
                                start: Array, size: int) -> Array:
    """Whether a fresh Poisson process of prior objects (intensity ``Lambda f(nu)``) has a point in
    ``D(new_path) \\ D(path)`` when frames ``start .. start + size - 1`` moved (module docstring)."""
    (h, w), r = config.shape, config.dilation
    box = (h + 2.0 * r, w + 2.0 * r)
    prior = dataclasses.replace(config.prior, capacity=IMPLICIT_SLOTS)
    moved = lax.dynamic_slice_in_dim(new_path, start, size)  # (K, 3)

    def in_box(pose, wx, wy):
        fx, fy = world_to_frame(ff._pose_of(pose), (h, w), wx, wy)
        return (fx >= -r) & (fx <= w + r) & (fy >= -r) & (fy <= h + r)

    def points(k, pose_k):
        k_n, k_o = jax.random.split(jax.random.fold_in(key, k))
        count = jnp.minimum(jax.random.poisson(k_n, prior.total_rate * box[0] * box[1]), IMPLICIT_SLOTS)
        obj = draw_objects(k_o, prior, (box[0], box[1]), count)
        wx, wy = frame_to_world(ff._pose_of(pose_k), (h, w), obj.x - r, obj.y - r)
        earlier = jax.vmap(lambda j, pose: (j < k) & in_box(pose, wx, wy))(jnp.arange(size), moved)
        counted = obj.active & ~jnp.any(earlier, axis=0)
        radius = circumradius(config.prior, obj.kind, obj.size, obj.size2)
        new = _relevant_to(config, new_path, wx, wy, radius) & ~_relevant_to(config, path, wx, wy, radius)
        return jnp.any(counted & new)

    return jnp.any(jax.vmap(points)(jnp.arange(size), moved))


def block_move_log_ratio(config: ff.FlightFilterConfig, precisions: Array, world: Scene, path: Array,
                         stats: ComponentStatistics, padded: Array, start: Array, size: int, delta: Array
                         ) -> tuple[Array, ComponentStatistics, Array]:
    """``log r`` (module docstring: the likelihood's and the path prior's change, not the region term) of
    moving frames ``start .. start + size - 1`` of ``path`` ``(T, 3)`` by ``delta`` ``(3,)`` given ``world``,
    from the per-frame statistics ``stats`` ``(T, C + 1, ...)`` and the padded frames ``(T, H + 2P, W + 2P, Ch)``
    (only the moved frames are rendered). Returns it, the moved frames' statistics and whether one of them
    overflowed ``max_visible``."""
    old_rows = lax.dynamic_slice_in_dim(path, start, size)
    frames = lax.dynamic_slice_in_dim(padded, start, size)
    new_stats, overflow = jax.vmap(lambda p, f: ff.render_frame_statistics(config, world, ff._pose_of(p), f))(
        old_rows + delta, frames)
    old_stats = jax.tree.map(lambda s: lax.dynamic_slice_in_dim(s, start, size), stats)
    total = jax.tree.map(lambda s: jnp.sum(s, axis=0), stats)
    old_sum = jax.tree.map(lambda s: jnp.sum(s, axis=0), old_stats)
    new_sum = jax.tree.map(lambda s: jnp.sum(s, axis=0), new_stats)
    # against the other frames' sum, so float32 does not cancel the flight's totals
    rest = jax.tree.map(lambda a, b: a - b, total, old_sum)
    log_ratio = (ff.log_marginal_change(config.prior, rest, new_sum) - ff.log_marginal_change(config.prior, rest, old_sum)
                 + block_prior_change(precisions, path, start, size, delta))
    return log_ratio, new_stats, jnp.any(overflow)


def path_block_move(key: PRNGKey, config: ff.FlightFilterConfig, precisions: Array, world: Scene, path: Array,
                    stats: ComponentStatistics, padded: Array, start: Array, size: int,
                    step: tuple[float, float, float] = POSE_STEP) -> tuple[Array, ComponentStatistics, Array]:
    """One Metropolis move of frames ``start .. start + size - 1`` (``>= 1``) of ``path`` ``(T, 3)`` given
    ``world`` (module docstring), with the path's per-frame statistics ``stats`` ``(T, C + 1, ...)`` and the
    padded frames ``(T, H + 2P, W + 2P, Ch)``; ``step`` the base sd of ``(x, y, heading)`` (times one of
    ``STEP_FACTORS``). Returns the path, the statistics and whether it accepted."""
    k_scale, k_step, k_region, k_acc = jax.random.split(key, 4)
    factor = jnp.asarray(STEP_FACTORS, jnp.float32)[jax.random.randint(k_scale, (), 0, len(STEP_FACTORS))]
    delta = factor * jnp.asarray(step, jnp.float32) * jax.random.normal(k_step, (3,))
    log_ratio, new_stats, overflow = block_move_log_ratio(config, precisions, world, path, stats, padded, start, size,
                                                          delta)
    new_path = lax.dynamic_update_slice_in_dim(path, lax.dynamic_slice_in_dim(path, start, size) + delta, start, axis=0)
    radius = circumradius(config.prior, world.kind, world.size, world.size2)
    stays = jnp.all(~world.active | _relevant_to(config, new_path, world.x, world.y, radius))
    hit = newly_relevant_prior_object(k_region, config, path, new_path, start, size)
    ok = stays & ~hit & ~overflow & ~jnp.isnan(log_ratio)
    accept = ok & (jnp.log(jax.random.uniform(k_acc)) < log_ratio)
    out_path = jnp.where(accept, new_path, path)
    out_stats = jax.tree.map(lambda s, n: jnp.where(accept, lax.dynamic_update_slice_in_dim(s, n, start, axis=0), s),
                             stats, new_stats)
    return out_path, ComponentStatistics(*out_stats), accept


def frame_sweep(key: PRNGKey, config: ff.FlightFilterConfig, precisions: Array, world: Scene, path: Array,
                stats: ComponentStatistics, padded: Array, step: tuple[float, float, float] = POSE_STEP
                ) -> tuple[Array, ComponentStatistics, Array]:
    """``path_block_move`` of frame ``t`` alone for ``t = 1 .. T-1`` in turn; returns the path, the
    statistics and the acceptance rate."""

    def one(carry, t):
        path, stats = carry
        path, stats, accepted = path_block_move(jax.random.fold_in(key, t), config, precisions, world, path, stats,
                                                padded, t, 1, step)
        return (path, stats), accepted

    (path, stats), accepted = lax.scan(one, (path, stats), jnp.arange(1, path.shape[0]))
    return path, stats, jnp.mean(accepted.astype(jnp.float32))


def block_sweep(key: PRNGKey, config: ff.FlightFilterConfig, precisions: Array, world: Scene, path: Array,
                stats: ComponentStatistics, padded: Array, size: int, step: tuple[float, float, float] = POSE_STEP
                ) -> tuple[Array, ComponentStatistics, Array]:
    """``(T - 1) // size`` moves of a run of ``size`` frames, each from a uniform start in ``1 .. T - size``;
    returns the path, the statistics and the acceptance rate."""
    num_frames = path.shape[0]

    def one(carry, i):
        path, stats = carry
        k_start, k_move = jax.random.split(jax.random.fold_in(key, i))
        start = jax.random.randint(k_start, (), 1, num_frames - size + 1)
        path, stats, accepted = path_block_move(k_move, config, precisions, world, path, stats, padded, start, size,
                                                step)
        return (path, stats), accepted

    (path, stats), accepted = lax.scan(one, (path, stats), jnp.arange(max((num_frames - 1) // size, 1)))
    return path, stats, jnp.mean(accepted.astype(jnp.float32))

