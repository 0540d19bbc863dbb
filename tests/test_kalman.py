"""The Kalman filter against brute-force Gaussian conditioning of the joint (X, Y) distribution."""

import numpy as np
from scipy import stats

from kernels.kalman import kalman_filter, linear_gaussian_model, scalar_ar1_model, simulate_linear_gaussian


def joint_moments(model, num_steps):
    """Mean and covariance of the stacked vector (x_0..x_{T-1}, y_0..y_{T-1}) by direct recursion."""
    d = model.m0.shape[0]
    k = model.H.shape[0]
    # x = A z with z = (x_0, w_1, ..., w_{T-1}) independent Gaussian blocks
    A = np.zeros((num_steps * d, num_steps * d))
    for t in range(num_steps):
        for s in range(t + 1):
            A[t * d:(t + 1) * d, s * d:(s + 1) * d] = np.linalg.matrix_power(model.F, t - s)
    cov_z = np.zeros_like(A)
    cov_z[:d, :d] = model.P0
    for s in range(1, num_steps):
        cov_z[s * d:(s + 1) * d, s * d:(s + 1) * d] = model.Q
    mean_z = np.concatenate([model.m0, np.zeros((num_steps - 1) * d)])
    cov_x = A @ cov_z @ A.T
    mean_x = A @ mean_z
    Hb = np.kron(np.eye(num_steps), model.H)
    cov_y = Hb @ cov_x @ Hb.T + np.kron(np.eye(num_steps), model.R)
    return mean_x, cov_x, Hb @ mean_x, cov_y, cov_x @ Hb.T, d, k


def check_against_brute_force(model, num_steps, seed):
    _, ys = simulate_linear_gaussian(np.random.default_rng(seed), model, num_steps)
    result = kalman_filter(model, ys)
    mean_x, cov_x, mean_y, cov_y, cov_xy, d, k = joint_moments(model, num_steps)
    y = ys.reshape(-1)
    assert np.isclose(result.log_evidence, stats.multivariate_normal(mean_y, cov_y).logpdf(y), atol=1e-8)
    for t in range(num_steps):
        obs = slice(0, (t + 1) * k)
        state = slice(t * d, (t + 1) * d)
        gain = np.linalg.solve(cov_y[obs, obs], cov_xy[state, obs].T).T
        m = mean_x[state] + gain @ (y[obs] - mean_y[obs])
        P = cov_x[state, state] - gain @ cov_xy[state, obs].T
        np.testing.assert_allclose(result.means[t], m, atol=1e-9)
        np.testing.assert_allclose(result.covariances[t], P, atol=1e-9)
    assert np.isclose(result.log_evidence_increments.sum(), result.log_evidence)


def test_scalar_ar1_matches_brute_force():
    check_against_brute_force(scalar_ar1_model(0.9, 1.0, 0.2), 6, seed=0)


def test_two_dimensional_constant_velocity_matches_brute_force():
    model = linear_gaussian_model(m0=[0.0, 1.0], P0=np.diag([1.0, 0.5]), F=[[1.0, 1.0], [0.0, 1.0]],
                                  Q=[[0.1, 0.02], [0.02, 0.05]], H=[[1.0, 0.0]], R=[[0.3]])
    check_against_brute_force(model, 5, seed=1)


def test_two_observations_per_step():
    model = linear_gaussian_model(m0=[0.0, 0.0], P0=np.eye(2), F=[[0.8, 0.1], [0.0, 0.9]], Q=0.2 * np.eye(2),
                                  H=[[1.0, 0.0], [1.0, 1.0]], R=np.diag([0.1, 0.4]))
    check_against_brute_force(model, 4, seed=2)


def test_stationary_prior_of_the_ar1_model():
    model = scalar_ar1_model(0.9, 1.0, 0.2)
    assert np.isclose(model.P0[0, 0], 1 / (1 - 0.81))
