"""The 1-D interval model (model.interval): pixel convention, likelihoods, and the NumPyro densities."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy import integrate, stats

from model.appearance import NormalInverseGamma
from model.interval import (IntervalPrior, IntervalTruth, collapsed_log_likelihood, full_log_likelihood,
                            interval_mask, interval_model_collapsed, interval_model_full, simulate_interval)

PRIOR = IntervalPrior()


@pytest.fixture(scope="module")
def image():
    return simulate_interval(jax.random.PRNGKey(4), PRIOR)


def test_mask_uses_pixel_centres():
    mask = np.asarray(interval_mask(50.0, 5.0, 100))
    assert np.flatnonzero(mask).tolist() == list(range(45, 55))  # centres 45.5 .. 54.5
    assert np.asarray(interval_mask(jnp.array([10.0, 10.2]), jnp.array([0.5, 0.2]), 20)).sum(1).tolist() == [2.0, 0.0]


def test_simulator_draws_the_truth(image):
    y = np.asarray(image)
    truth = IntervalTruth()
    inside, outside = y[45:55], np.concatenate([y[:45], y[55:]])
    assert y.shape == (100,)
    assert abs(inside.mean() - truth.mean) < 4 * truth.sd / math.sqrt(10)
    assert abs(outside.mean() - PRIOR.background.mean) < 4 * PRIOR.background.sd / math.sqrt(90)


def test_full_likelihood_is_eq3(image):
    y = np.asarray(image, dtype=np.float64)
    got = float(full_log_likelihood(image, 50.3, 4.9, 0.85, 0.12, PRIOR))
    inside = np.abs(np.arange(100) + 0.5 - 50.3) <= 4.9
    want = (stats.norm.logpdf(y[inside], 0.85, 0.12).sum()
            + stats.norm.logpdf(y[~inside], PRIOR.background.mean, PRIOR.background.sd).sum())
    assert got == pytest.approx(want, rel=1e-5)


def test_collapsed_likelihood_integrates_the_colour_out(image):
    y = np.asarray(image, dtype=np.float64)
    nig = PRIOR.appearance
    got = float(collapsed_log_likelihood(image, 49.0, 6.2, PRIOR))
    inside = np.abs(np.arange(100) + 0.5 - 49.0) <= 6.2
    yi, n = y[inside], inside.sum()
    # Given the variance, the inside pixels are jointly Gaussian with the mean integrated out exactly
    # (covariance s2 (I + 11'/kappa)); the variance is integrated by quadrature.
    def log_integrand(log_s2):
        s2 = math.exp(log_s2)
        cov = s2 * (np.eye(n) + np.ones((n, n)) / nig.kappa)
        return (stats.multivariate_normal(np.full(n, nig.mean), cov).logpdf(yi)
                + stats.invgamma.logpdf(s2, nig.alpha, scale=nig.beta) + log_s2)

    offset = max(log_integrand(t) for t in np.linspace(-12, 2, 200))
    value, _ = integrate.quad(lambda t: math.exp(log_integrand(t) - offset), -14, 4, epsrel=1e-10, limit=200)
    want = math.log(value) + offset + stats.norm.logpdf(y[~inside], PRIOR.background.mean, PRIOR.background.sd).sum()
    assert got == pytest.approx(want, abs=1e-3)


def test_numpyro_densities_are_prior_plus_likelihood(image):
    params = {"center": 50.3, "radius": 4.9, "mean": 0.85, "sd": 0.12}
    nig = PRIOR.appearance
    log_prior_loc = -math.log(100.0) - math.log(9.0)
    got, _ = log_density(interval_model_full, (image, PRIOR), {}, params)
    sd = params["sd"]
    log_prior_colour = (stats.invgamma.logpdf(sd ** 2, nig.alpha, scale=nig.beta) + math.log(2 * sd)
                        + stats.norm.logpdf(params["mean"], nig.mean, sd / math.sqrt(nig.kappa)))
    want = log_prior_loc + log_prior_colour + float(full_log_likelihood(image, 50.3, 4.9, 0.85, 0.12, PRIOR))
    assert float(got) == pytest.approx(want, rel=1e-5)
    got, _ = log_density(interval_model_collapsed, (image, PRIOR), {}, {"center": 50.3, "radius": 4.9})
    want = log_prior_loc + float(collapsed_log_likelihood(image, 50.3, 4.9, PRIOR))
    assert float(got) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("kwargs", [{"num_pixels": 0}, {"center": (5.0, 5.0)}, {"radius": (-1.0, 3.0)},
                                    {"radius": (1.0, float("inf"))}])
def test_invalid_prior_is_rejected(kwargs):
    with pytest.raises(ValueError, match="IntervalPrior"):
        IntervalPrior(**kwargs)


def test_default_prior_matches_the_report_setting():
    assert PRIOR.num_pixels == 100 and IntervalTruth().center == 50.0 and IntervalTruth().radius == 5.0
    assert PRIOR.background.sd > IntervalTruth().sd  # the background is the noisy component
    assert isinstance(PRIOR.appearance, NormalInverseGamma)
