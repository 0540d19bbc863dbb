"""The path re-fit (``kernels.path_refit``): the closed-form path prior against its definition, the exact
change of one frame's pose, and the recovery of a perturbed path given the true world."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flight_cases import padded_frames, planted_flight
from kernels.path_moves import path_log_prior, path_precision
from kernels.path_refit import path_precisions, path_rms_error, pose_sweep, prior_change, refit_path
from model.flight import FlightDynamics
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def test_path_precision_inverts_the_constant_velocity_covariance():
    """``Q^{-1}`` equals the covariance of ``x_{1:n} - x_0`` built step by step from the recursion
    ``v_t = v_{t-1} + sigma_v u_t``, ``x_t = x_{t-1} + v_t + sigma_p e_t``, ``v_0 ~ N(0, s_0^2)``."""
    sp, sv, s0, n = 0.05, 0.07, 3.0, 9
    # linear maps of xi = (v_0, u_1..u_n, e_1..e_n) to v_t and x_t - x_0, by the recursion
    v = np.zeros(1 + 2 * n); v[0] = 1.0
    x = np.zeros(1 + 2 * n)
    rows = []
    for t in range(1, n + 1):
        v = v.copy(); v[t] += 1.0
        x = x + v; x[n + t] += 1.0
        rows.append(x.copy())
    a = np.array(rows)
    variances = np.concatenate([[s0 ** 2], np.full(n, sv ** 2), np.full(n, sp ** 2)])
    np.testing.assert_allclose(np.linalg.inv(path_precision(sp, sv, s0, n)), (a * variances) @ a.T, rtol=1e-8, atol=1e-12)


def test_prior_change_is_the_exact_difference_of_the_log_prior():
    rng = np.random.default_rng(0)
    q = path_precisions(FlightDynamics(), 8)
    path = jnp.asarray(np.cumsum(rng.normal(size=(8, 3)) * [1.0, 1.0, 0.01], axis=0), jnp.float32)
    for t in (1, 4, 7):
        delta = jnp.asarray(rng.normal(size=3) * [0.3, 0.3, 0.003], jnp.float32)
        direct = path_log_prior(q, path.at[t].add(delta)) - path_log_prior(q, path)
        np.testing.assert_allclose(float(prior_change(q, path, jnp.int32(t), delta)), float(direct), rtol=2e-3, atol=0.5)


def test_pose_refit_recovers_a_perturbed_path_given_the_true_world():
    """Frames 1..4 of the planted flight moved by 0.3-0.4 px and 3 mrad: three sweeps given the true world bring
    the path back within 0.05 px RMS (frame 0 fixed) and never lower the objective."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    rng = np.random.default_rng(1)
    noise = np.zeros_like(poses)
    noise[1:, :2] = rng.choice([-0.4, -0.3, 0.3, 0.4], size=(4, 2))
    noise[1:, 2] = rng.choice([-0.003, 0.003], size=4)
    start = jnp.asarray(poses + noise)
    assert path_rms_error(np.asarray(start), poses) > 0.3
    _, gains = pose_sweep(config, world, start, padded, path_precisions(config.dynamics, 5))
    assert np.all(np.asarray(gains) >= 0)
    path = refit_path(config, world, start, padded, sweeps=3)
    assert path_rms_error(np.asarray(path), poses) < 0.05
    np.testing.assert_array_equal(np.asarray(path[0]), poses[0])
