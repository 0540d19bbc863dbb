"""Collapsed appearance: the normal-inverse-gamma marginal likelihood of a set of pixels.

Each object's pixel values (one channel) are ``y_i | mu, s2 ~ N(mu, s2)`` with the conjugate prior

    s2 ~ InvGamma(alpha, beta),      mu | s2 ~ N(m0, s2 / kappa).

Integrating ``mu`` and ``s2`` out (report eq. 3 with §2's conjugacy) gives, for ``n`` pixels with
sufficient statistics about ``m0`` -- ``t1 = sum(y - m0)``, ``t2 = sum((y - m0)^2)`` --

    kappa_n = kappa + n,   alpha_n = alpha + n/2,   beta_n = beta + (t2 - t1^2 / kappa_n) / 2,
    log p(y) = lgamma(alpha_n) - lgamma(alpha) + alpha log beta - alpha_n log beta_n
               + (log kappa - log kappa_n) / 2 - (n/2) log(2 pi).

``t2 - t1^2/kappa_n = SS + kappa n (ybar - m0)^2 / kappa_n`` is the usual "within plus shrinkage" term
written so that it needs no division by ``n``: it is exactly 0 for ``n = 0``, where ``log p = 0``.

Float32 safety: statistics are accumulated about a reference value ``centre`` (the image-wide
reference, 0.5 by default) so that the sums stay small for pixels in [0, 1]; they are re-centred on
``m0`` here in closed form (``t1 = s1 + n d``, ``t2 = s2 + 2 d s1 + n d^2`` with ``d = centre - m0``).
Colour images use one independent NIG per channel: the log marginals add over the last axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
from jax.scipy.special import gammaln

from model.types import Array

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class NormalInverseGamma:
    """Conjugate prior for a Gaussian's mean and variance.

    ``s2 ~ InvGamma(alpha, beta)``, ``mu | s2 ~ N(mean, s2 / kappa)``. The defaults suit pixel values in
    [0, 1]: a colour anywhere in the range (prior sd of ``mu`` is about 0.3 at the typical variance) and
    a noise sd of a few hundredths.
    """

    mean: float = 0.5
    kappa: float = 0.05
    alpha: float = 2.0
    beta: float = 0.005

    def __post_init__(self) -> None:
        for name in ("kappa", "alpha", "beta"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"NormalInverseGamma.{name} must be a positive finite number, got {value!r}")
        if not math.isfinite(self.mean):
            raise ValueError(f"NormalInverseGamma.mean must be finite, got {self.mean!r}")


def log_marginal_nig(n: Array, s1: Array, s2: Array, prior: NormalInverseGamma, centre: float = 0.5) -> Array:
    """Log marginal likelihood of pixel sets from their sufficient statistics (batched, elementwise).

    Parameters
    ----------
    n : count of pixels (any shape, broadcast against ``s1``/``s2``).
    s1, s2 : ``sum(y - centre)`` and ``sum((y - centre)^2)`` over the pixels.
    prior : the NIG prior.
    centre : the reference value the statistics were accumulated about.

    Returns the log marginal of each set; exactly 0 where ``n == 0``.
    """
    n = jnp.asarray(n, dtype=jnp.result_type(s1, jnp.float32))
    d = centre - prior.mean
    t1 = s1 + n * d
    t2 = s2 + 2.0 * d * s1 + n * d * d
    kappa_n = prior.kappa + n
    alpha_n = prior.alpha + 0.5 * n
    quad = jnp.maximum(t2 - t1 * t1 / kappa_n, 0.0)
    beta_n = prior.beta + 0.5 * quad
    return (
        gammaln(alpha_n)
        - gammaln(prior.alpha)
        + prior.alpha * jnp.log(prior.beta)
        - alpha_n * jnp.log(beta_n)
        + 0.5 * (jnp.log(prior.kappa) - jnp.log(kappa_n))
        - 0.5 * n * LOG_2PI
    )


def log_likelihood_known_gaussian(n: Array, s1: Array, s2: Array, mean: float, sd: float, centre: float = 0.5) -> Array:
    """Log likelihood of pixel sets under a known ``N(mean, sd^2)`` from centred statistics.

    ``sum (y - mean)^2 = s2 + 2 d s1 + n d^2`` with ``d = centre - mean``; 0 for ``n == 0``.
    """
    d = centre - mean
    sq = s2 + 2.0 * d * s1 + n * d * d
    return -0.5 * n * (LOG_2PI + 2.0 * jnp.log(sd)) - 0.5 * sq / (sd * sd)


def centred_statistics(values: Array, weights: Array, centre: float = 0.5) -> tuple[Array, Array, Array]:
    """``(n, s1, s2)`` of the pixels selected by ``weights`` (0/1 or fractional) along axis 0.

    ``values`` is ``(P,)`` or ``(P, Ch)``; ``weights`` is ``(P,)``. Returns ``n`` as a scalar and ``s1``,
    ``s2`` with the channel shape.
    """
    z = values - centre
    w = weights.reshape(weights.shape + (1,) * (z.ndim - 1))
    return jnp.sum(weights), jnp.sum(w * z, axis=0), jnp.sum(w * z * z, axis=0)
