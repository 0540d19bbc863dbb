"""Re-fit a flight's pose path given a world map: per-frame compass ascent of the path's posterior.

The target
----------
With the world ``X`` held, the filter's joint target (``kernels.flight_filter``, "The filtering
target") as a function of the pose path ``x_{1:T-1}`` (frame 0's pose is fixed by definition) is

    log p(x_{1:T-1} | X, y_{0:T-1}) = sum_c log m(S_c(0:T-1)) + log p(x_{1:T-1} | x_0) + const,

``S_c`` the component statistics of ``X`` seen along the path over all frames. The path prior is the
constant-velocity model (``model.flight``): ``v_t = v_{t-1} + sigma_v u_t``, ``x_t = x_{t-1} + v_t +
sigma_p e_t`` per position axis (``omega``, ``sigma_omega``, ``sigma_h`` for the heading), ``u, e`` standard
normal, ``v_0 ~ N(0, s_0^2)``. Then ``z = x_{1:n} - x_0`` (``n = T - 1``) is Gaussian, ``z = A xi`` with
``xi = (v_0, u_{1:n}, e_{1:n})`` and ``z_t = t v_0 + sum_{s<=t} sum_{r<=s} sigma_v u_r + sum_{s<=t} sigma_p
e_s``: covariance ``A D A^T`` (``D`` the variances of ``xi``), precision ``Q = (A D A^T)^{-1}``, so the
velocities are integrated out in closed form (``path_precision``): ``log p(z) = -z^T Q z / 2 + const``.
Moving frame ``t``'s pose by ``delta`` along one axis changes it by ``-delta (Q z)_t - Q_tt delta^2 / 2``
(``prior_change``), exactly.

The ascent
----------
``pose_sweep`` is one Gauss-Seidel sweep over frames ``1 .. T-1``: frame ``t``'s pose moves by a compass
search (the six moves ``+- h_a e_a``, the best taken when it raises the objective by more than ``1e-3``
nats, else ``h`` halves; ``ITERATIONS`` steps from ``h = (0.1 px, 0.1 px, 1e-3 rad)``) of the change of
``sum_c log m`` -- only frame ``t``'s statistics change, so it is the other frames' summed statistics
plus frame ``t``'s re-rendered ones -- plus ``prior_change``. Every accepted step raises the objective,
so a sweep never lowers it. A deterministic optimiser: its result is a plug-in estimate of the path (a
local mode of the path's conditional given ``X``), not a draw. Measured on the nine saved final filter
states of ``bench_flight`` (session 13): given the TRUE world, two sweeps bring the filter's paths
(0.06-0.25 px RMS error) to 0.02-0.03 px; given a map with compensating pieces they barely move
(``kernels.map_smoothing``, "Joint climb").
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from kernels import flight_filter as ff
from kernels.compass_search import compass_ascent
from kernels.map_smoothing import render_flight_statistics
from kernels.path_moves import path_precision
from model.flight import FlightDynamics
from model.scene import Scene
from model.types import Array

ITERATIONS = 22
"""Compass steps per frame and sweep (the step halves on failure: ``0.1 * 2^-22`` px at the end)."""
INITIAL_STEP = (0.1, 0.1, 1e-3)
"""First compass step of ``(x, y, heading)``: px, px, rad."""
VELOCITY_SD0 = 3.0
"""``s_0``, the prior sd of the initial velocity (px / frame): vague against the flights' 1-3 px/frame."""
TURN_SD0 = 0.005
"""The prior sd of the initial turn rate (rad / frame)."""


def path_precisions(dynamics: FlightDynamics, num_frames: int) -> Array:
    """``(3, T - 1, T - 1)`` float32 precisions of the x, y and heading paths (``path_precision``)."""
    n = num_frames - 1
    position = path_precision(dynamics.position_sd, dynamics.velocity_sd, VELOCITY_SD0, n)
    heading = path_precision(dynamics.heading_sd, dynamics.turn_sd, TURN_SD0, n)
    return jnp.asarray(np.stack([position, position, heading]), jnp.float32)


def prior_change(precisions: Array, path: Array, t: Array, delta: Array) -> Array:
    """Exact change of ``path_log_prior`` when frame ``t >= 1``'s pose moves by ``delta`` ``(3,)``."""
    z = path[1:] - path[0]
    q_row = precisions[:, t - 1]  # (3, T - 1)
    gradient = jnp.sum(q_row * z.T, axis=1)
    return jnp.sum(-delta * gradient - 0.5 * precisions[:, t - 1, t - 1] * delta ** 2)


@partial(jax.jit, static_argnums=(0,))
def pose_sweep(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array, precisions: Array
               ) -> tuple[Array, Array]:
    """One Gauss-Seidel sweep (module docstring) over frames ``1 .. T-1`` of ``path`` ``(T, 3)`` given
    ``world``, the frames padded by ``flight_filter.pad_frame`` ``(T, H + 2P, W + 2P, Ch)`` and the path
    prior's ``precisions`` (``path_precisions``). Returns the new path and ``(T - 1,)`` per-frame gains of
    the objective (nats, >= 0)."""
    prior = config.prior
    stats, _ = render_flight_statistics(config, world, path, padded)
    total = jax.tree.map(lambda s: jnp.sum(s, axis=0), stats)

    def frame(carry, t):
        path, total = carry
        rest = jax.tree.map(lambda a, s: a - s[t], total, stats)
        start = path[t]

        def score(pose):
            new, overflow = ff.render_frame_statistics(config, world, ff._pose_of(pose), padded[t])
            value = ff.log_marginal_change(prior, rest, new) + prior_change(precisions, path, t, pose - start)
            return jnp.where(overflow, -jnp.inf, value), new

        found = compass_ascent(score, start, INITIAL_STEP, ITERATIONS, 1e-3)
        total = jax.tree.map(lambda r, s: r + s, rest, found.aux)
        return (path.at[t].set(found.x), total), found.value - found.start_value

    (path, _), gains = jax.lax.scan(frame, (path, total), jnp.arange(1, path.shape[0]))
    return path, gains


def refit_path(config: ff.FlightFilterConfig, world: Scene, path: Array, padded: Array, sweeps: int = 3) -> Array:
    """``sweeps`` ``pose_sweep``s of ``path`` ``(T, 3)`` given ``world`` (module docstring)."""
    precisions = path_precisions(config.dynamics, int(path.shape[0]))
    for _ in range(sweeps):
        path, _ = pose_sweep(config, world, path, padded, precisions)
    return path


def path_rms_error(path: np.ndarray, reference: np.ndarray) -> float:
    """RMS position error (px) of ``path`` against ``reference`` over frames ``1 .. T-1``."""
    d = np.asarray(path, np.float64)[1:, :2] - np.asarray(reference, np.float64)[1:, :2]
    return float(math.sqrt(np.mean(np.sum(d ** 2, axis=1))))
