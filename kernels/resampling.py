"""Resampling schemes for particle filters: systematic, stratified, multinomial and residual.

Every scheme has BlackJAX's signature ``scheme(rng_key, weights, num_samples) -> indices``: ``weights``
is an ``(N,)`` vector of non-negative normalised weights ``w_i`` (``sum_i w_i = 1``), the result an
``(M,)`` int32 vector of ancestor indices, ``M = num_samples`` static. Each is unbiased: the number of
offspring ``O_i = #{j : a_j = i}`` has ``E[O_i] = M w_i``. They differ in the variance of ``O_i``
(Douc, Cappé & Moulines 2005): multinomial is the worst, residual and stratified are better, and
systematic is usually (not always provably) the best.

How the fast schemes work (no ``searchsorted``)
-----------------------------------------------
With cumulative weights ``C_i = w_0 + ... + w_i`` and sorted uniforms ``u_0 <= ... <= u_{M-1}`` in
``[0, 1)``, inverse-CDF sampling sets ``a_j = min{i : u_j < C_i}``. Rather than binary-search each
``u_j`` (``O(M log N)``: XLA's CPU ``searchsorted`` is ~17 dependent passes of gathers), count how many
uniforms fall below each ``C_i``,

    K_i = #{j : u_j < C_i},   so that   u_j < C_i  iff  j < K_i   and   a_j = #{i : K_i <= j}.

Scattering ``+1`` at every ``K_i`` into a length-``M`` array and taking a cumulative sum gives all the
``a_j`` -- a merge of two sorted sequences in two ``O(N + M)`` passes. For systematic and stratified
uniforms ``K_i`` has a closed form, so the whole scheme is ``O(N + M)``:

* systematic, ``u_j = (j + U) / M``, one ``U ~ U[0, 1)``:  ``#{j : u_j < t} = ceil(M t - U)`` clipped to
  ``[0, M]``;
* stratified, ``u_j = (j + U_j) / M``, independent ``U_j``: with ``m = floor(M t)``, every ``j < m`` counts
  and ``j = m`` counts iff ``U_m < M t - m``.

Multinomial uses sorted uniforms from normalised exponential spacings (``O(M)``, no sort) and counts
them below each ``C_i`` with ``searchsorted`` (``O(N log M)``); residual keeps ``floor(M w_i)`` copies of each particle
(the same scatter/cumsum trick) and fills the rest multinomially from the residual weights.

``C`` is normalised by its last entry so that ``C_{N-1} = 1`` exactly and the counts always sum to
``M``. Cumulative sums are blocked matrix products (``cumulative_sum``), several times faster than
``jnp.cumsum`` on CPU. float32 cumulative sums of ``N = 10^5`` weights have absolute error about ``1e-7 * M`` in ``M C_i``,
which moves an offspring boundary with probability of that order -- negligible next to Monte Carlo error.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from model.types import Array, PRNGKey

ResamplingScheme = Callable[[PRNGKey, Array, int], Array]


_BLOCK = 32


def cumulative_sum(values: Array) -> Array:
    """Inclusive cumulative sum of a 1-D float32 array, blocked for XLA's CPU backend.

    ``jnp.cumsum`` lowers to a log-depth associative scan that costs about 7 ns per element on CPU
    (0.7 ms for 10^5); here the array is cut into rows of ``B = 32``, each row's prefix sums are one
    matrix product with an upper-triangular matrix of ones (BLAS-fast), and the row totals' prefix sums,
    computed the same way recursively, are added back: about 6x faster, with float32 rounding of the
    same order as a sequential sum.
    """
    n = values.shape[0]
    pad = (-n) % _BLOCK
    rows = jnp.pad(values, (0, pad)).reshape(-1, _BLOCK)
    within = rows @ jnp.triu(jnp.ones((_BLOCK, _BLOCK), values.dtype))
    if rows.shape[0] == 1:
        return within.reshape(-1)[:n]
    totals = within[:, -1]
    offsets = cumulative_sum(totals) - totals
    return (within + offsets[:, None]).reshape(-1)[:n]


def _cumulative_count(counts: Array) -> Array:
    """Inclusive cumulative sum of non-negative int32 counts, exact while the total is below 2^24
    (float32 integers are exact there); ``jnp.cumsum`` beyond."""
    if counts.shape[0] >= 2 ** 24:
        return jnp.cumsum(counts)
    return jnp.round(cumulative_sum(counts.astype(jnp.float32))).astype(jnp.int32)


def _cumulative_weights(weights: Array) -> Array:
    """``C_i`` normalised so that ``C_{N-1} = 1`` exactly (keeps the offspring counts summing to M)."""
    c = cumulative_sum(weights.astype(jnp.float32))
    return c / c[-1]


def _indices_from_counts(counts_below: Array, num_samples: int) -> Array:
    """Ancestor indices from ``K_i = #{j : u_j < C_i}`` (non-decreasing, ``K_{N-1} = M``).

    For sorted ``u``, ``u_j < C_i`` iff ``j < K_i``, so ``a_j = min{i : u_j < C_i} = #{i : K_i <= j}``: a
    scatter-add of ones at ``K_i`` (``K_i = M`` dropped) and a cumulative sum. Particles without
    offspring share their ``K_i`` with the particle before them and are skipped.
    """
    marks = jnp.zeros((num_samples,), jnp.int32).at[counts_below].add(1, mode="drop")
    return _cumulative_count(marks)


def systematic(rng_key: PRNGKey, weights: Array, num_samples: int) -> Array:
    """Systematic resampling: ``u_j = (j + U) / M`` with a single ``U ~ U[0, 1)``.

    Offspring counts are ``O_i = ceil(M C_i - U) - ceil(M C_{i-1} - U)``, i.e. ``floor(M w_i)`` or one more;
    ``E[O_i] = M w_i``. Cost ``O(N + M)``.
    """
    u = jax.random.uniform(rng_key, (), jnp.float32)
    c = _cumulative_weights(weights)
    below = jnp.clip(jnp.ceil(num_samples * c - u), 0, num_samples).astype(jnp.int32)
    return _indices_from_counts(below, num_samples)


def stratified(rng_key: PRNGKey, weights: Array, num_samples: int) -> Array:
    """Stratified resampling: ``u_j = (j + U_j) / M`` with independent ``U_j ~ U[0, 1)``.

    ``#{j : u_j < t} = m + [U_m < M t - m]``, ``m = floor(M t)`` (no term when ``m = M``). Cost ``O(N + M)``.
    """
    strata = jax.random.uniform(rng_key, (num_samples,), jnp.float32)
    t = num_samples * _cumulative_weights(weights)
    m = jnp.clip(jnp.floor(t), 0, num_samples).astype(jnp.int32)
    extra = (m < num_samples) & (strata[jnp.minimum(m, num_samples - 1)] < t - m)
    below = m + extra.astype(jnp.int32)
    return _indices_from_counts(below, num_samples)


def sorted_uniforms(rng_key: PRNGKey, num_samples: int, num_draws: Array | int | None = None) -> Array:
    """Sorted iid ``U[0, 1)`` draws without sorting, from normalised cumulative sums of Exp(1) spacings.

    With ``S_k = E_1 + ... + E_k``, ``(S_1, ..., S_R) / S_{R+1}`` are the order statistics of ``R``
    uniforms. ``R = num_draws`` (default ``M = num_samples``) may be traced; entries at positions
    ``>= R`` are set to 2 (above every cumulative weight, so they are never counted).
    """
    r = num_samples if num_draws is None else num_draws
    # Draw an even count: jax's threefry bits for an odd count cost several times more (XLA CPU).
    e = jax.random.exponential(rng_key, (num_samples + 2 - num_samples % 2,), jnp.float32)
    s = jnp.cumsum(e)
    u = s[:num_samples] / s[r]
    return jnp.where(jnp.arange(num_samples) < r, u, 2.0)


def _multinomial_sorted(rng_key: PRNGKey, weights: Array, num_samples: int, num_draws: Array | int) -> Array:
    """The first ``num_draws`` entries: sorted iid ancestors with ``P(i) = w_i``; the rest unspecified."""
    u = sorted_uniforms(rng_key, num_samples, num_draws)
    c = _cumulative_weights(weights)
    below = jnp.searchsorted(u, c, side="left").astype(jnp.int32)
    return _indices_from_counts(below, num_samples)


def multinomial(rng_key: PRNGKey, weights: Array, num_samples: int) -> Array:
    """Multinomial resampling: ``a_j`` iid with ``P(a_j = i) = w_i``.

    The indices come out sorted (the ancestors of sorted uniforms); the multiset of ancestors is what
    a particle filter needs, and ``(O_0, ..., O_{N-1}) ~ Multinomial(M, w)`` jointly. Counting the
    sorted uniforms below each ``C_i`` needs a ``searchsorted`` (``O(N log M)``).
    """
    return _multinomial_sorted(rng_key, weights, num_samples, num_samples)


def residual(rng_key: PRNGKey, weights: Array, num_samples: int) -> Array:
    """Residual resampling: ``floor(M w_i)`` copies of each particle, then ``R = M - sum floor(M w_i)``
    multinomial draws from the residual weights ``r_i proportional to M w_i - floor(M w_i)``.

    ``E[O_i] = floor(M w_i) + R r_i / sum r = M w_i``. ``R`` is data dependent: positions ``< D = M - R``
    hold the deterministic copies, positions ``D + k`` the ``k``-th of ``R`` sorted residual draws
    (``sorted_uniforms`` takes a traced count, so the ``R`` draws are exactly iid).
    """
    scaled = num_samples * (weights.astype(jnp.float32) / jnp.sum(weights))
    copies = jnp.floor(scaled).astype(jnp.int32)
    filled = _cumulative_count(copies)  # positions below filled[i] hold particles 0..i
    deterministic = _indices_from_counts(filled, num_samples)
    num_deterministic = jnp.minimum(filled[-1], num_samples)
    rest = scaled - copies
    # With every residual 0 (all M w_i integers) nothing is drawn; any valid weights do.
    rest = jnp.where(jnp.sum(rest) > 0, rest, jnp.ones_like(rest))
    drawn = _multinomial_sorted(rng_key, rest / jnp.sum(rest), num_samples, num_samples - num_deterministic)
    j = jnp.arange(num_samples)
    return jnp.where(j < num_deterministic, deterministic, drawn[jnp.maximum(j - num_deterministic, 0)])


SCHEMES: dict[str, ResamplingScheme] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def get_scheme(name: str) -> ResamplingScheme:
    """The scheme called ``name`` (one of ``SCHEMES``)."""
    try:
        return SCHEMES[name]
    except KeyError:
        raise ValueError(f"unknown resampling scheme {name!r} (known: {sorted(SCHEMES)})") from None
