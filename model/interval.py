"""The report's 1-D interval study (§4.1): one grey interval on a noisy 1-D background.

A 1-D image has ``P`` pixels; pixel ``i`` has its centre at ``x_i = i + 0.5`` (the same convention as
the 2-D scenes) and belongs to the interval ``(centre, radius)`` when ``|x_i - centre| <= radius``.

Background pixels are iid ``N(b, s_b^2)`` with ``b`` and ``s_b`` known (``s_b`` large); interval pixels
are iid ``N(mu, sd^2)`` (report eq. 3 with ``K = 1``). The prior (report eq. 4 with one object) is

    centre ~ U(centre_range),  radius ~ U(radius_range),
    sd^2 ~ InvGamma(alpha, beta),  mu | sd^2 ~ N(m0, sd^2 / kappa)        (the appearance NIG).

Two NumPyro parametrisations of the same posterior:

* ``interval_model_full`` -- the 4-D model: sample sites ``center``, ``radius``, ``mean``, ``sd`` and the
  Gaussian likelihood of eq. 3 as the factor ``log_likelihood``;
* ``interval_model_collapsed`` -- the 2-D model: ``mean`` and ``sd`` integrated out in closed form
  (``model.appearance.log_marginal_nig``), factor ``log_likelihood`` = the collapsed likelihood.

Because the 4-D model draws the colour from the same NIG that the 2-D model integrates out, the 2-D
model's posterior of ``(center, radius)`` is exactly the 4-D posterior's marginal; the methods of §4.1
differ only in how they explore it. Pixel values are not clipped to [0, 1]: the model is Gaussian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from model.appearance import NormalInverseGamma, log_likelihood_known_gaussian, log_marginal_nig
from model.prior import KnownGaussian
from model.types import Array, PRNGKey


def _check_range(name: str, bounds: tuple[float, float], minimum: float = -math.inf) -> None:
    lo, hi = bounds
    if not (math.isfinite(lo) and math.isfinite(hi) and minimum <= lo < hi):
        raise ValueError(f"IntervalPrior.{name} must be finite (lo, hi) with {minimum} <= lo < hi, got {bounds!r}")


@dataclass(frozen=True)
class IntervalPrior:
    """Prior of the 1-D interval problem.

    Attributes
    ----------
    num_pixels : image length ``P``.
    center : uniform range of the interval centre (pixels).
    radius : uniform range of the interval radius (pixels).
    appearance : NIG prior of the interval pixels' mean and variance.
    background : the known background Gaussian (a large sd).
    """

    num_pixels: int = 100
    center: tuple[float, float] = (0.0, 100.0)
    radius: tuple[float, float] = (1.0, 10.0)
    appearance: NormalInverseGamma = NormalInverseGamma(mean=0.5, kappa=0.05, alpha=2.0, beta=0.01)
    background: KnownGaussian = KnownGaussian(mean=0.5, sd=0.25)

    def __post_init__(self) -> None:
        if not (isinstance(self.num_pixels, int) and self.num_pixels >= 1):
            raise ValueError(f"IntervalPrior.num_pixels must be an integer >= 1, got {self.num_pixels!r}")
        _check_range("center", self.center)
        _check_range("radius", self.radius, minimum=0.0)


class IntervalTruth(NamedTuple):
    """Parameters of a simulated interval (the report's Figure 2 example by default)."""

    center: float = 50.0
    radius: float = 5.0
    mean: float = 0.9
    sd: float = 0.1


def pixel_centres(num_pixels: int) -> Array:
    """``x_i = i + 0.5``, shape ``(P,)``."""
    return jnp.arange(num_pixels, dtype=jnp.float32) + 0.5


def interval_mask(center: Array, radius: Array, num_pixels: int) -> Array:
    """1.0 where ``|x_i - center| <= radius`` else 0.0; broadcasts ``center``/``radius`` over a leading batch."""
    x = pixel_centres(num_pixels)
    c = jnp.asarray(center)[..., None]
    r = jnp.asarray(radius)[..., None]
    return (jnp.abs(x - c) <= r).astype(jnp.float32)


def simulate_interval(key: PRNGKey, prior: IntervalPrior = IntervalPrior(),
                      truth: IntervalTruth = IntervalTruth()) -> Array:
    """Draw a 1-D image ``(P,)``: background ``N(b, s_b^2)``, interval pixels ``N(truth.mean, truth.sd^2)``."""
    k_bg, k_in = jax.random.split(key)
    shape = (prior.num_pixels,)
    background = prior.background.mean + prior.background.sd * jax.random.normal(k_bg, shape)
    inside = truth.mean + truth.sd * jax.random.normal(k_in, shape)
    mask = interval_mask(truth.center, truth.radius, prior.num_pixels)
    return jnp.where(mask > 0, inside, background)


class PixelStatistics(NamedTuple):
    """Centred sufficient statistics of the pixels inside an interval (report eq. 3's inner product)."""

    n: Array  #: number of pixels inside
    s1: Array  #: sum of (y - centre) inside
    s2: Array  #: sum of (y - centre)^2 inside
    total_s1: Array  #: sum of (y - centre) over the whole image
    total_s2: Array  #: sum of (y - centre)^2 over the whole image


def interval_statistics(image: Array, center: Array, radius: Array, centre: float = 0.5) -> PixelStatistics:
    """Sufficient statistics of the inside pixels (and the whole image) about ``centre``.

    ``center``/``radius`` may carry a leading batch shape; the result has that shape.
    """
    z = image - centre
    mask = interval_mask(center, radius, image.shape[-1])
    return PixelStatistics(
        n=jnp.sum(mask, axis=-1), s1=mask @ z, s2=mask @ (z * z), total_s1=jnp.sum(z), total_s2=jnp.sum(z * z)
    )


def _background_log_likelihood(stats: PixelStatistics, num_pixels: int, background: KnownGaussian,
                               centre: float) -> Array:
    """``sum over outside pixels of log N(y | b, s_b^2)`` as (whole image) minus (inside)."""
    n_out = num_pixels - stats.n
    return log_likelihood_known_gaussian(n_out, stats.total_s1 - stats.s1, stats.total_s2 - stats.s2,
                                         background.mean, background.sd, centre)


def full_log_likelihood(image: Array, center: Array, radius: Array, mean: Array, sd: Array,
                        prior: IntervalPrior = IntervalPrior()) -> Array:
    """Report eq. 3 for one interval: ``sum_in log N(y|mean, sd^2) + sum_out log N(y|b, s_b^2)``."""
    stats = interval_statistics(image, center, radius)
    inside = log_likelihood_known_gaussian(stats.n, stats.s1, stats.s2, mean, sd)
    return inside + _background_log_likelihood(stats, image.shape[-1], prior.background, 0.5)


def collapsed_log_likelihood(image: Array, center: Array, radius: Array,
                             prior: IntervalPrior = IntervalPrior()) -> Array:
    """Eq. 3 with the interval's mean and variance integrated out under the NIG prior.

    ``log p(y | centre, radius) = log_marginal_nig(inside stats) + sum_out log N(y | b, s_b^2)``.
    """
    stats = interval_statistics(image, center, radius)
    inside = log_marginal_nig(stats.n, stats.s1, stats.s2, prior.appearance)
    return inside + _background_log_likelihood(stats, image.shape[-1], prior.background, 0.5)


def _location_sites(prior: IntervalPrior) -> tuple[Array, Array]:
    center = numpyro.sample("center", dist.Uniform(*prior.center))
    radius = numpyro.sample("radius", dist.Uniform(*prior.radius))
    return center, radius


def interval_model_full(image: Array, prior: IntervalPrior = IntervalPrior()) -> None:
    """The 4-D model: ``center``, ``radius``, ``mean``, ``sd`` and the eq. 3 likelihood (factor ``log_likelihood``).

    ``sd`` is the square root of an ``InvGamma(alpha, beta)`` variance and ``mean | sd ~ N(m0, sd / sqrt(kappa))``,
    the appearance NIG written in the ``(mean, sd)`` parametrisation.
    """
    nig = prior.appearance
    center, radius = _location_sites(prior)
    sd = numpyro.sample("sd", dist.TransformedDistribution(
        dist.InverseGamma(nig.alpha, nig.beta), dist.transforms.PowerTransform(0.5)))
    mean = numpyro.sample("mean", dist.Normal(nig.mean, sd / math.sqrt(nig.kappa)))
    numpyro.factor("log_likelihood", full_log_likelihood(image, center, radius, mean, sd, prior))


def interval_model_collapsed(image: Array, prior: IntervalPrior = IntervalPrior()) -> None:
    """The 2-D model: ``center``, ``radius``; the collapsed likelihood as the factor ``log_likelihood``.

    The likelihood is also recorded as the deterministic site ``log_lik`` so that MCMC draws carry it.
    """
    center, radius = _location_sites(prior)
    log_lik = collapsed_log_likelihood(image, center, radius, prior)
    numpyro.deterministic("log_lik", log_lik)
    numpyro.factor("log_likelihood", log_lik)


@partial(jax.jit, static_argnums=3)
def _grid_log_likelihood(image: Array, centers: Array, radii: Array, prior: IntervalPrior) -> Array:
    """``(C, R)`` collapsed log likelihood on the grid ``centers x radii``."""
    return jax.vmap(lambda c: collapsed_log_likelihood(image, c, radii, prior))(centers)


class GridPosterior(NamedTuple):
    """The collapsed 2-D posterior of ``(center, radius)`` evaluated on a regular grid (float64 weights)."""

    centers: np.ndarray  #: (C,) grid centres (cell midpoints)
    radii: np.ndarray  #: (R,) grid radii (cell midpoints)
    weights: np.ndarray  #: (C, R) normalised posterior weights
    mean: dict  #: site name -> posterior mean
    sd: dict  #: site name -> posterior sd
    ess_fraction: float  #: ``(E_prior w)^2 / E_prior w^2``: prior importance sampling's ESS / N as N grows


def grid_posterior(image: Array, prior: IntervalPrior = IntervalPrior(), spacing: float = 0.02) -> GridPosterior:
    """Brute-force posterior of the collapsed 2-D target on a grid of ``spacing`` (exact up to the grid).

    The uniform prior makes the posterior weight of a cell ``w = p(y | c, r) / sum p(y | c', r')``. The same
    grid gives the large-``N`` effective sample size of importance sampling from the prior (method 2):
    Kong's ``ESS = 1 / sum W_i^2`` tends to ``N (E w)^2 / E w^2`` with expectations over the prior, the grid's
    ``(mean w)^2 / mean w^2``.
    """
    centers = np.arange(prior.center[0] + spacing / 2, prior.center[1], spacing, dtype=np.float32)
    radii = np.arange(prior.radius[0] + spacing / 2, prior.radius[1], spacing, dtype=np.float32)
    log_lik = np.asarray(_grid_log_likelihood(image, jnp.asarray(centers), jnp.asarray(radii), prior),
                         dtype=np.float64)  # (centres, radii)
    w = np.exp(log_lik - log_lik.max())
    ess_fraction = float(w.mean() ** 2 / np.mean(w * w))
    w /= w.sum()
    mean, sd = {}, {}
    for name, values, marginal in (("center", centers, w.sum(1)), ("radius", radii, w.sum(0))):
        mean[name] = float((marginal * values).sum())
        sd[name] = float(np.sqrt((marginal * (values - mean[name]) ** 2).sum()))
    return GridPosterior(centers, radii, w, mean, sd, ess_fraction)
