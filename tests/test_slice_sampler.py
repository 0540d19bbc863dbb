"""Slice sampling (kernels.slice_sampler): the pure core on known densities, the NumPyro kernel on the
interval posterior against a brute-force grid. Tolerances are 4 Monte Carlo standard errors (ArviZ ESS)."""

from __future__ import annotations

import math

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest
from jax.scipy.special import logsumexp

from kernels.slice_sampler import SliceSampler, slice_sample_1d, slice_sample_direction, slice_sweep
from model.interval import (IntervalPrior, collapsed_log_likelihood, grid_posterior, interval_model_collapsed,
                            simulate_interval)

# A product of three known densities, one per coordinate:
#   x0 ~ N(1, 2^2);  x1 ~ Gamma(shape 3, rate 2) on x1 > 0 (the support bound is the sampler's);
#   x2 ~ 0.3 N(-2, 0.5^2) + 0.7 N(2, 0.5^2) (bimodal).
MOMENTS = {  # coordinate -> (mean, variance)
    0: (1.0, 4.0),
    1: (1.5, 0.75),
    2: (0.3 * -2 + 0.7 * 2, 0.25 + 4.0 - (0.3 * -2 + 0.7 * 2) ** 2),
}


def product_log_density(x):
    normal = -0.5 * ((x[0] - 1.0) / 2.0) ** 2
    gamma = 2.0 * jnp.log(x[1]) - 2.0 * x[1]  # NaN for x1 < 0: the bound must keep it out
    bimodal = logsumexp(jnp.array([math.log(0.3) - 2.0 * (x[2] + 2.0) ** 2, math.log(0.7) - 2.0 * (x[2] - 2.0) ** 2]))
    return normal + gamma + bimodal


def within_4_mcse(draws: np.ndarray, truth: float) -> tuple[bool, float, float]:
    """``draws`` (chains, draws) of a statistic; is its mean within 4 ArviZ MCSE of ``truth``?"""
    mcse = float(az.mcse(draws))
    estimate = float(draws.mean())
    return abs(estimate - truth) < 4 * mcse, estimate, mcse


@pytest.fixture(scope="module")
def product_draws():
    num_chains, num_draws = 8, 1500
    lower = jnp.array([-jnp.inf, 0.0, -jnp.inf])

    def chain(key):
        def step(carry, k):
            x, logp = carry
            x, logp, n = slice_sweep(k, x, product_log_density, jnp.array([3.0, 1.5, 2.0]), lower=lower,
                                     log_density_x0=logp)
            return (x, logp), (x, n)

        x0 = jnp.array([0.0, 1.0, 0.0])
        _, (xs, n) = jax.lax.scan(step, (x0, product_log_density(x0)), jax.random.split(key, num_draws))
        return xs, n

    xs, n = jax.jit(jax.vmap(chain))(jax.random.split(jax.random.PRNGKey(42), num_chains))
    return np.asarray(xs, dtype=np.float64), np.asarray(n)


@pytest.mark.slow
@pytest.mark.parametrize("coordinate", [0, 1, 2])
def test_sweep_recovers_mean_and_variance(product_draws, coordinate):
    xs, _ = product_draws
    x = xs[:, 100:, coordinate]  # drop a short burn-in
    mean, var = MOMENTS[coordinate]
    ok, est, mcse = within_4_mcse(x, mean)
    assert ok, f"mean {est:.4f} vs {mean} (MCSE {mcse:.4f})"
    ok, est, mcse = within_4_mcse((x - mean) ** 2, var)
    assert ok, f"variance {est:.4f} vs {var} (MCSE {mcse:.4f})"


def test_sweep_respects_bounds_and_counts_evaluations(product_draws):
    xs, n = product_draws
    assert xs[:, :, 1].min() > 0.0
    assert np.isfinite(xs).all()
    # Each of the 3 coordinate updates costs at least 2 step-out evaluations and 1 shrinkage draw.
    assert n.min() >= 9 and n.max() <= 3 * (32 + 1 + 64)
    # Both modes of the bimodal coordinate are visited by every chain.
    assert ((xs[:, :, 2] < 0).mean(axis=1) > 0.1).all()


def test_exhausted_shrinkage_returns_the_start():
    log_density = lambda x: -0.5 * x * x  # noqa: E731
    x, logp, n = slice_sample_1d(jax.random.PRNGKey(0), 0.7, log_density, 1.0, max_shrink=0)
    assert float(x) == pytest.approx(0.7) and float(logp) == pytest.approx(-0.245)
    assert int(n) >= 3  # x0, and the two initial ends


def test_univariate_update_is_vmappable_and_stays_in_bounds():
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    x0 = jnp.full(64, 0.5)
    update = jax.vmap(lambda k, x: slice_sample_1d(k, x, lambda t: jnp.log(t) * 3.0, 0.3, lower=0.0, upper=1.0))
    x, logp, n = jax.jit(update)(keys, x0)
    assert x.shape == (64,) and bool(jnp.all((x > 0) & (x <= 1)))
    np.testing.assert_allclose(np.asarray(logp), 3.0 * np.log(np.asarray(x)), rtol=1e-5)
    assert len(set(np.asarray(x).tolist())) > 60  # the chains moved independently


def test_direction_update_moves_along_the_line():
    d = jnp.array([1.0, -1.0])
    x, _, _ = slice_sample_direction(jax.random.PRNGKey(3), jnp.array([0.2, 0.4]),
                                     lambda v: -jnp.sum(v * v), d, 2.0)
    t = float(x[0] - 0.2)
    np.testing.assert_allclose(np.asarray(x), [0.2 + t, 0.4 - t], rtol=1e-6)


@pytest.mark.slow
def test_slice_kernel_matches_grid_posterior_of_the_interval():
    prior = IntervalPrior()
    image = simulate_interval(jax.random.PRNGKey(11), prior)
    kernel = SliceSampler(interval_model_collapsed, width=0.5, width_factor=8.0, num_random_directions=6)
    mcmc = numpyro.infer.MCMC(kernel, num_warmup=200, num_samples=500, num_chains=4, chain_method="vectorized",
                              progress_bar=False)
    mcmc.run(jax.random.PRNGKey(5), image, prior)
    idata = az.from_numpyro(mcmc)
    grid = grid_posterior(image, prior)
    summary = az.summary(idata, var_names=["center", "radius"])
    for name in ("center", "radius"):
        mean, sd = grid.mean[name], grid.sd[name]
        row = summary.loc[name]
        draws = idata.posterior[name].values
        assert abs(draws.mean() - mean) < 4 * float(az.mcse(idata, var_names=[name])[name]), (name, row, mean)
        assert abs(draws.std() - sd) < 4 * float(az.mcse(idata, var_names=[name], method="sd")[name]), (name, row, sd)
        assert float(row["r_hat"]) < 1.02
    # The deterministic site carries the collapsed likelihood of every draw.
    s = mcmc.get_samples()
    np.testing.assert_allclose(np.asarray(s["log_lik"][:5]),
                               np.asarray(collapsed_log_likelihood(image, s["center"][:5], s["radius"][:5], prior)),
                               rtol=1e-5)
