"""The exact Kalman filter for linear-Gaussian state-space models (NumPy, float64): the reference that
the particle filters are checked against.

Model (time-invariant matrices)::

    X_0 ~ N(m_0, P_0),   X_t = F X_{t-1} + N(0, Q),   Y_t = H X_t + N(0, R),   t = 0..T-1.

Recursion with predictive ``(m^-, P^-)`` (``m^-_0 = m_0``, ``P^-_0 = P_0``)::

    S_t = H P^-_t H' + R,   K_t = P^-_t H' S_t^{-1},   e_t = y_t - H m^-_t
    m_t = m^-_t + K_t e_t,  P_t = (I - K_t H) P^-_t (I - K_t H)' + K_t R K_t'   (Joseph form: stays PSD)
    m^-_{t+1} = F m_t,      P^-_{t+1} = F P_t F' + Q
    log p(y_t | y_{0:t-1}) = log N(e_t; 0, S_t)

and ``log p(y_{0:T-1})`` is the sum of the increments.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class LinearGaussianModel(NamedTuple):
    """``X_0 ~ N(m0, P0)``, ``X_t = F X_{t-1} + N(0, Q)``, ``Y_t = H X_t + N(0, R)`` (all float64 arrays).

    m0 : (d,); P0 : (d, d); F : (d, d); Q : (d, d); H : (k, d); R : (k, k).
    """

    m0: np.ndarray
    P0: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray


class KalmanResult(NamedTuple):
    """Filtering moments and evidence.

    means : (T, d) ``E[X_t | y_{0:t}]``.
    covariances : (T, d, d) ``Cov[X_t | y_{0:t}]``.
    log_evidence_increments : (T,) ``log p(y_t | y_{0:t-1})``.
    log_evidence : ``log p(y_{0:T-1})``.
    """

    means: np.ndarray
    covariances: np.ndarray
    log_evidence_increments: np.ndarray
    log_evidence: float


def linear_gaussian_model(m0, P0, F, Q, H, R) -> LinearGaussianModel:
    """Build a model from scalars or arrays (scalars become 1x1 matrices)."""
    m0 = np.atleast_1d(np.asarray(m0, np.float64))
    d = m0.shape[0]
    P0, F, Q = (np.asarray(a, np.float64).reshape(d, d) for a in (P0, F, Q))
    H = np.asarray(H, np.float64)
    H = H.reshape(-1, d)
    R = np.asarray(R, np.float64).reshape(H.shape[0], H.shape[0])
    return LinearGaussianModel(m0, P0, F, Q, H, R)


def scalar_ar1_model(rho: float, sigma_x: float, sigma_y: float) -> LinearGaussianModel:
    """``X_0 ~ N(0, sigma_x^2 / (1 - rho^2))`` (stationary), ``X_t = rho X_{t-1} + N(0, sigma_x^2)``,
    ``Y_t = X_t + N(0, sigma_y^2)``."""
    return linear_gaussian_model(0.0, sigma_x ** 2 / (1.0 - rho ** 2), rho, sigma_x ** 2, 1.0, sigma_y ** 2)


def kalman_filter(model: LinearGaussianModel, observations: np.ndarray) -> KalmanResult:
    """Exact filtering means, covariances and log evidence (module docstring) for ``observations`` of
    shape ``(T, k)`` (or ``(T,)`` when ``k = 1``)."""
    y = np.asarray(observations, np.float64)
    k, d = model.H.shape
    y = y.reshape(y.shape[0], k)
    num_steps = y.shape[0]
    means = np.empty((num_steps, d))
    covs = np.empty((num_steps, d, d))
    incs = np.empty(num_steps)
    m, P = model.m0.copy(), model.P0.copy()
    eye = np.eye(d)
    for t in range(num_steps):
        if t > 0:
            m = model.F @ m
            P = model.F @ P @ model.F.T + model.Q
        S = model.H @ P @ model.H.T + model.R
        e = y[t] - model.H @ m
        chol = np.linalg.cholesky(S)
        z = np.linalg.solve(chol, e)
        incs[t] = -0.5 * (z @ z) - np.log(np.diag(chol)).sum() - 0.5 * k * np.log(2 * np.pi)
        K = np.linalg.solve(S, model.H @ P).T  # P H' S^{-1}; S and P symmetric
        m = m + K @ e
        A = eye - K @ model.H
        P = A @ P @ A.T + K @ model.R @ K.T
        means[t], covs[t] = m, P
    return KalmanResult(means, covs, incs, float(incs.sum()))


def simulate_linear_gaussian(rng: np.random.Generator, model: LinearGaussianModel,
                             num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``(states (T, d), observations (T, k))`` from the model."""
    k, d = model.H.shape
    xs = np.empty((num_steps, d))
    ys = np.empty((num_steps, k))
    x = rng.multivariate_normal(model.m0, model.P0)
    for t in range(num_steps):
        if t > 0:
            x = model.F @ x + rng.multivariate_normal(np.zeros(d), model.Q)
        xs[t] = x
        ys[t] = model.H @ x + rng.multivariate_normal(np.zeros(k), model.R)
    return xs, ys
