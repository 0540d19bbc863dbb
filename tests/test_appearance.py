"""The collapsed appearance core: NIG marginal likelihood from sufficient statistics (model.appearance)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

LOG_2PI = math.log(2 * math.pi)

from model.appearance import (NormalInverseGamma, centred_statistics, log_likelihood_known_gaussian,
                              log_marginal_nig)


def nig_log_joint(y: np.ndarray, mu: float, log_s2: float, prior: NormalInverseGamma) -> float:
    """log [prod N(y|mu,s2) N(mu|m0,s2/kappa) InvGamma(s2|alpha,beta) s2] (the last factor: d s2 = s2 d log s2).

    Written out (not scipy.stats) because the quadrature calls it ~1e5 times.
    """
    s2 = math.exp(log_s2)
    n = y.size
    sq = float(np.dot(y - mu, y - mu))
    log_lik = -0.5 * n * (LOG_2PI + log_s2) - 0.5 * sq / s2
    log_mu = -0.5 * (LOG_2PI + log_s2 - math.log(prior.kappa)) - 0.5 * prior.kappa * (mu - prior.mean) ** 2 / s2
    log_s2_prior = (prior.alpha * math.log(prior.beta) - math.lgamma(prior.alpha)
                    - (prior.alpha + 1.0) * log_s2 - prior.beta / s2)
    return log_lik + log_mu + log_s2_prior + log_s2


def numerical_log_marginal(y: np.ndarray, prior: NormalInverseGamma) -> float:
    """log of the double integral over the colour mean and log variance, by adaptive quadrature."""
    n = y.size
    kappa_n = prior.kappa + n
    mean_n = (prior.kappa * prior.mean + y.sum()) / kappa_n
    beta_n = prior.beta + 0.5 * (((y - y.mean()) ** 2).sum() + prior.kappa * n * (y.mean() - prior.mean) ** 2 / kappa_n)
    mode_log_s2 = math.log(beta_n / (prior.alpha + 0.5 * n + 1.5))
    offset = nig_log_joint(y, mean_n, mode_log_s2, prior)
    value, _ = integrate.dblquad(
        lambda mu, t: math.exp(nig_log_joint(y, mu, t, prior) - offset),
        mode_log_s2 - 12.0, mode_log_s2 + 8.0,
        lambda t: mean_n - 12.0 * math.sqrt(math.exp(t) / kappa_n),
        lambda t: mean_n + 12.0 * math.sqrt(math.exp(t) / kappa_n),
        epsabs=0.0, epsrel=1e-9)
    return math.log(value) + offset


def test_log_joint_is_the_scipy_density():
    y, prior = np.array([0.3, 0.5, 0.61]), NormalInverseGamma(mean=0.4, kappa=0.5, alpha=3.0, beta=0.02)
    mu, log_s2 = 0.45, math.log(0.03)
    s2 = math.exp(log_s2)
    want = (stats.norm.logpdf(y, mu, math.sqrt(s2)).sum() + stats.norm.logpdf(mu, 0.4, math.sqrt(s2 / 0.5))
            + stats.invgamma.logpdf(s2, 3.0, scale=0.02) + log_s2)
    assert nig_log_joint(y, mu, log_s2, prior) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("n, prior, centre", [
    (1, NormalInverseGamma(), 0.5),
    (6, NormalInverseGamma(), 0.5),
    (6, NormalInverseGamma(mean=0.3, kappa=0.5, alpha=3.0, beta=0.02), 0.5),
    (15, NormalInverseGamma(mean=0.8, kappa=0.05, alpha=2.0, beta=0.01), 0.2),
])
def test_marginal_matches_numerical_integration(n, prior, centre):
    rng = np.random.default_rng(n)
    y = rng.normal(0.65, 0.08, size=n).astype(np.float32)
    count, s1, s2 = centred_statistics(jnp.asarray(y), jnp.ones(n), centre)
    got = float(log_marginal_nig(count, s1, s2, prior, centre))
    want = numerical_log_marginal(y.astype(np.float64), prior)
    assert got == pytest.approx(want, abs=2e-4 + 2e-6 * abs(want))


def float64_reference(y: np.ndarray, prior: NormalInverseGamma) -> float:
    """The closed form in float64 from the raw pixels (two-pass sums)."""
    n = y.size
    kappa_n, alpha_n = prior.kappa + n, prior.alpha + 0.5 * n
    ybar = y.mean()
    beta_n = prior.beta + 0.5 * (((y - ybar) ** 2).sum() + prior.kappa * n * (ybar - prior.mean) ** 2 / kappa_n)
    return (math.lgamma(alpha_n) - math.lgamma(prior.alpha) + prior.alpha * math.log(prior.beta)
            - alpha_n * math.log(beta_n) + 0.5 * (math.log(prior.kappa) - math.log(kappa_n))
            - 0.5 * n * math.log(2 * math.pi))


@pytest.mark.parametrize("mean, sd", [(0.5, 0.05), (0.9, 0.02), (0.1, 0.2)])
def test_float32_large_n_matches_float64_reference(mean, sd):
    n = 100_000
    y32 = np.random.default_rng(7).normal(mean, sd, size=n).astype(np.float32)
    prior = NormalInverseGamma()
    count, s1, s2 = centred_statistics(jnp.asarray(y32), jnp.ones(n, jnp.float32))
    got = float(log_marginal_nig(count, s1, s2, prior))
    want = float64_reference(y32.astype(np.float64), prior)
    # |log p| is about 1e5 here; float32 keeps about 7 significant digits.
    assert abs(got - want) <= 2e-6 * abs(want), (got, want)


@pytest.mark.parametrize("prior", [NormalInverseGamma(), NormalInverseGamma(mean=0.2, kappa=3.0, alpha=0.7, beta=2.0)])
@pytest.mark.parametrize("centre", [0.5, 0.0, 0.73])
def test_empty_set_is_exactly_zero(prior, centre):
    assert float(log_marginal_nig(0, 0.0, 0.0, prior, centre)) == 0.0
    assert float(log_likelihood_known_gaussian(0, 0.0, 0.0, 0.3, 0.1, centre)) == 0.0
    batch = log_marginal_nig(jnp.zeros(3), jnp.zeros(3), jnp.zeros(3), prior, centre)
    assert np.array_equal(np.asarray(batch), np.zeros(3))


def test_batching_and_broadcasting_match_elementwise_calls():
    rng = np.random.default_rng(3)
    n = rng.integers(0, 50, size=(4, 1)).astype(np.float32)
    s1 = rng.normal(0, 1, size=(4, 3)).astype(np.float32) * n / 10
    s2 = (s1 ** 2 / np.maximum(n, 1) + rng.uniform(0, 1, size=(4, 3)) * n / 10).astype(np.float32)
    prior = NormalInverseGamma()
    batched = np.asarray(log_marginal_nig(jnp.asarray(n), jnp.asarray(s1), jnp.asarray(s2), prior))
    assert batched.shape == (4, 3)
    for i, j in [(0, 0), (1, 2), (3, 1)]:
        single = float(log_marginal_nig(jnp.float32(n[i, 0]), jnp.float32(s1[i, j]), jnp.float32(s2[i, j]), prior))
        assert batched[i, j] == pytest.approx(single, rel=1e-6, abs=1e-5)
    vmapped = jax.vmap(lambda a, b, c: log_marginal_nig(a, b, c, prior))(n[:, 0], s1[:, 0], s2[:, 0])
    np.testing.assert_allclose(np.asarray(vmapped), batched[:, 0], rtol=1e-6, atol=1e-5)


def test_multichannel_statistics_are_per_channel():
    rng = np.random.default_rng(5)
    values = rng.uniform(0, 1, size=(40, 3)).astype(np.float32)
    weights = (rng.uniform(size=40) < 0.5).astype(np.float32)
    prior = NormalInverseGamma()
    n, s1, s2 = centred_statistics(jnp.asarray(values), jnp.asarray(weights))
    assert s1.shape == (3,) and s2.shape == (3,) and n.shape == ()
    total = float(jnp.sum(log_marginal_nig(n, s1, s2, prior)))
    per_channel = 0.0
    for ch in range(3):
        chosen = values[weights > 0, ch].astype(np.float64)
        per_channel += float64_reference(chosen, prior)
    assert total == pytest.approx(per_channel, rel=1e-5)


def test_known_gaussian_matches_scipy():
    y = np.random.default_rng(2).normal(0.4, 0.3, size=25).astype(np.float32)
    n, s1, s2 = centred_statistics(jnp.asarray(y), jnp.ones(25))
    got = float(log_likelihood_known_gaussian(n, s1, s2, 0.45, 0.25))
    assert got == pytest.approx(stats.norm.logpdf(y.astype(np.float64), 0.45, 0.25).sum(), rel=1e-5)


@pytest.mark.parametrize("field, value", [("kappa", 0.0), ("alpha", -1.0), ("beta", float("nan"))])
def test_invalid_prior_values_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        NormalInverseGamma(**{field: value})
