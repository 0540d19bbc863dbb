"""Prior importance sampling (kernels.importance_sampling): exact conjugate answers and the §4.1 methods."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from scipy import stats

from kernels.ess import ess_from_normalised, normalise_log_weights
from kernels.importance_sampling import prior_importance_sampling
from kernels.smc import weighted_mean
from model.interval import (IntervalPrior, collapsed_log_likelihood, full_log_likelihood, grid_posterior,
                            interval_model_collapsed, interval_model_full, simulate_interval)

Y = np.array([0.9, 1.4, 0.3, 1.1, 0.7])
NOISE_SD, PRIOR_SD = 0.5, 1.0


def conjugate_model(y):
    mu = numpyro.sample("mu", dist.Normal(0.0, PRIOR_SD))
    numpyro.sample("y", dist.Normal(mu, NOISE_SD), obs=y)


def test_normalised_weights_are_stable_and_sum_to_one():
    log_w = jnp.array([1000.0, 999.0, -jnp.inf, 998.0])
    log_normalised, log_total = normalise_log_weights(log_w)
    w = jnp.exp(log_normalised)
    assert float(w.sum()) == pytest.approx(1.0, rel=1e-6) and float(w[2]) == 0.0
    want = np.exp([0.0, -1.0, -2.0]) / np.exp([0.0, -1.0, -2.0]).sum()
    np.testing.assert_allclose(np.asarray(w)[[0, 1, 3]], want, rtol=1e-4)
    assert float(log_total) == pytest.approx(1000 + math.log(np.exp([0.0, -1.0, -2.0]).sum()), rel=1e-6)


def test_effective_sample_size_limits_and_weighted_mean():
    assert float(ess_from_normalised(jnp.log(jnp.full(50, 1 / 50)))) == pytest.approx(50.0, rel=1e-5)
    assert float(ess_from_normalised(jnp.log(jnp.eye(50)[3]))) == pytest.approx(1.0)
    values = jnp.arange(8.0).reshape(4, 2)
    mean = weighted_mean(jnp.log(jnp.array([0.5, 0.5, 0.0, 0.0])), values)
    np.testing.assert_allclose(np.asarray(mean), [1.0, 2.0])


@pytest.mark.slow
def test_conjugate_posterior_mean_and_evidence():
    n = 20_000
    res = jax.jit(lambda k: prior_importance_sampling(k, conjugate_model, n, jnp.asarray(Y)))(jax.random.PRNGKey(0))
    post_var = 1.0 / (1.0 / PRIOR_SD ** 2 + Y.size / NOISE_SD ** 2)
    post_mean = post_var * Y.sum() / NOISE_SD ** 2
    ess = float(res.ess)
    assert 1.0 <= ess <= n
    mcse = math.sqrt(post_var / ess)
    assert abs(float(res.means["mu"]) - post_mean) < 4 * mcse
    cov = NOISE_SD ** 2 * np.eye(Y.size) + PRIOR_SD ** 2 * np.ones((Y.size, Y.size))
    log_evidence = stats.multivariate_normal(np.zeros(Y.size), cov).logpdf(Y)
    # sd of log(mean w) ~ sqrt(1/ESS - 1/N) (delta method on the weight average).
    assert abs(float(res.log_evidence) - log_evidence) < 4 * math.sqrt(1 / ess - 1 / n)


@pytest.fixture(scope="module")
def interval_ensembles():
    prior = IntervalPrior()
    image = simulate_interval(jax.random.PRNGKey(2), prior)
    out = {}
    for name, model in (("full", interval_model_full), ("collapsed", interval_model_collapsed)):
        fn = jax.jit(lambda k, m=model: prior_importance_sampling(k, m, 10_000, image, prior))
        out[name] = fn(jax.random.PRNGKey(3))
    return image, prior, out


def test_interval_log_weights_are_the_model_likelihoods(interval_ensembles):
    image, prior, res = interval_ensembles
    full, collapsed = res["full"], res["collapsed"]
    assert set(full.particles) == {"center", "radius", "mean", "sd"}
    assert set(collapsed.particles) == {"center", "radius"}
    p = full.particles
    expected = jax.vmap(lambda c, r, m, s: full_log_likelihood(image, c, r, m, s, prior))(
        p["center"][:20], p["radius"][:20], p["mean"][:20], p["sd"][:20])
    np.testing.assert_allclose(np.asarray(full.log_weights[:20]), np.asarray(expected), rtol=1e-5, atol=1e-4)
    q = collapsed.particles
    np.testing.assert_allclose(np.asarray(collapsed.log_weights[:20]), np.asarray(
        collapsed_log_likelihood(image, q["center"][:20], q["radius"][:20], prior)), rtol=1e-5, atol=1e-4)


def test_collapsing_keeps_more_effective_particles(interval_ensembles):
    """The report's finding: the 4-D weights collapse, the collapsed 2-D ensemble keeps several times more."""
    _, _, res = interval_ensembles
    assert float(res["full"].ess) < 10.0
    assert float(res["collapsed"].ess) > 2.0 * float(res["full"].ess)
    assert abs(float(res["collapsed"].means["center"]) - 50.0) < 2.0


def test_collapsed_ess_matches_the_grid_expectation(interval_ensembles):
    """Method 2's ESS over repeated runs agrees with ``N (E w)^2 / E w^2`` from the exact grid posterior."""
    image, prior, _ = interval_ensembles
    n, runs = 10_000, 16
    run = jax.jit(jax.vmap(lambda k: prior_importance_sampling(k, interval_model_collapsed, n, image, prior).ess))
    ess = np.asarray(run(jax.random.split(jax.random.PRNGKey(8), runs)), np.float64)
    expected = n * grid_posterior(image, prior, spacing=0.05).ess_fraction
    assert abs(ess.mean() - expected) < 4 * ess.std(ddof=1) / math.sqrt(runs), (ess, expected)
