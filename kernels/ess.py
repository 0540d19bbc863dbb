"""Effective sample size and weight normalisation in log space.

For unnormalised log weights ``l_i`` the normalised weights are ``W_i = exp(l_i - logsumexp(l))`` and
Kish's effective sample size is

    ESS = 1 / sum_i W_i^2 = exp(2 logsumexp(l) - logsumexp(2 l)),

between 1 (one particle holds all the weight) and N (equal weights). Working in log space keeps both
finite when every weight underflows in float32 (a frame's log likelihood is in the thousands).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from model.types import Array


def normalise_log_weights(log_weights: Array) -> tuple[Array, Array]:
    """``(log W, logsumexp(l))``: normalised log weights and the log of the total weight."""
    # Shift by the maximum first: ``l - logsumexp(l)`` would subtract two numbers in the thousands and
    # lose digits in float32 (spacing 6e-5 at 1000 nats); ``l - max`` is exact and the rest is small.
    top = jnp.max(log_weights)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    shifted = log_weights - top
    log_sum = jnp.log(jnp.sum(jnp.exp(shifted)))
    return shifted - log_sum, top + log_sum


def ess_from_log_weights(log_weights: Array) -> Array:
    """Kish's ESS ``exp(2 logsumexp(l) - logsumexp(2 l))`` of unnormalised log weights ``l`` (shape (N,))."""
    return jnp.exp(2.0 * jax.nn.logsumexp(log_weights) - jax.nn.logsumexp(2.0 * log_weights))


def ess_from_normalised(log_weights: Array) -> Array:
    """``1 / sum_i W_i^2`` for already normalised log weights ``log W`` (one pass, no logsumexp)."""
    return 1.0 / jnp.sum(jnp.exp(2.0 * log_weights))
