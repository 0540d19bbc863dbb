"""Importance sampling from the prior: the one-step particle filter of the report's §4.1.

Draw particles ``theta_i ~ p(theta)`` (i = 1..N) from a NumPyro model's prior and weight each by its
likelihood, the model's observed / ``factor`` sites:

    log w_i = log p(y | theta_i),       W_i = w_i / sum_j w_j,
    ESS = 1 / sum_i W_i^2  (Kong's effective sample size, 1 <= ESS <= N),
    E[h(theta) | y] ~= sum_i W_i h(theta_i),    log p(y) ~= log (1/N) sum_i w_i.

Method 1 of §4.1 runs this on the 4-D interval model (centre, radius, colour mean and sd), method 2 on
the collapsed 2-D model; the ESS measures how many particles the ensemble is worth. The weights stay in
log space until normalised so that likelihoods of hundreds of nats neither underflow nor overflow.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from numpyro.handlers import seed, trace

from kernels.ess import ess_from_normalised, normalise_log_weights
from kernels.smc import weighted_mean
from model.types import Array, PRNGKey


class ImportanceResult(NamedTuple):
    """A weighted particle ensemble."""

    particles: dict  #: latent site name -> (N, ...) prior draws
    log_weights: Array  #: (N,) unnormalised log weights ``log p(y | theta_i)``
    weights: Array  #: (N,) normalised weights, summing to 1
    ess: Array  #: effective sample size ``1 / sum W_i^2``
    log_evidence: Array  #: ``log (1/N) sum_i w_i``, an unbiased-in-``p`` estimate of ``log p(y)``
    means: dict  #: latent site name -> weighted posterior mean


def _prior_draw_and_log_likelihood(key: PRNGKey, model: Callable, model_args: tuple,
                                   model_kwargs: dict) -> tuple[dict, Array]:
    """One prior draw of the latent sites and the sum of the observed sites' log densities."""
    tr = trace(seed(model, key)).get_trace(*model_args, **model_kwargs)
    latent, log_lik = {}, jnp.zeros(())
    for name, site in tr.items():
        if site["type"] != "sample":
            continue
        if site["is_observed"]:
            term = jnp.sum(site["fn"].log_prob(site["value"]))
            log_lik = log_lik + (term if site["scale"] is None else site["scale"] * term)
        else:
            latent[name] = site["value"]
    return latent, log_lik


def prior_importance_sampling(key: PRNGKey, model: Callable, num_particles: int, *model_args,
                              **model_kwargs) -> ImportanceResult:
    """Importance sampling of ``model``'s posterior with its prior as the proposal (vmapped over particles).

    ``model(*model_args, **model_kwargs)`` is a NumPyro model whose observed / ``numpyro.factor`` sites
    are the likelihood; ``num_particles`` is static. Returns the weighted ensemble (``ImportanceResult``).
    """
    keys = jax.random.split(key, num_particles)
    particles, log_weights = jax.vmap(
        lambda k: _prior_draw_and_log_likelihood(k, model, model_args, model_kwargs))(keys)
    # A particle whose likelihood is NaN (numerically impossible) gets zero weight, not a NaN ensemble.
    log_weights = jnp.where(jnp.isnan(log_weights), -jnp.inf, log_weights)
    log_normalised, log_total = normalise_log_weights(log_weights)
    log_evidence = log_total - jnp.log(num_particles)
    return ImportanceResult(particles, log_weights, jnp.exp(log_normalised), ess_from_normalised(log_normalised),
                            log_evidence, weighted_mean(log_normalised, particles))
