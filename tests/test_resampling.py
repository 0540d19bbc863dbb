"""Resampling schemes: unbiased offspring counts, variance ordering, exact structural properties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.resampling import SCHEMES, get_scheme, multinomial, residual, sorted_uniforms, stratified, systematic

WEIGHTS = np.array([0.31, 0.0, 0.05, 0.17, 0.002, 0.2, 0.118, 0.15])
NUM_RUNS = 10_000


def offspring_counts(scheme, weights, num_samples, num_runs, seed=0):
    """(num_runs, N) offspring counts from independent keys (float64 NumPy)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), num_runs)
    w = jnp.asarray(weights, jnp.float32)
    idx = jax.jit(jax.vmap(lambda k: scheme(k, w, num_samples)))(keys)
    idx = np.asarray(idx)
    assert idx.shape == (num_runs, num_samples)
    assert idx.min() >= 0 and idx.max() < len(weights)
    return (idx[:, :, None] == np.arange(len(weights))).sum(axis=1).astype(np.float64)


@pytest.fixture(scope="module")
def counts():
    return {name: offspring_counts(fn, WEIGHTS, 8, NUM_RUNS, seed=i) for i, (name, fn) in enumerate(SCHEMES.items())}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_offspring_counts_are_unbiased(counts, name):
    c = counts[name]
    expected = 8 * WEIGHTS
    mean = c.mean(axis=0)
    mcse = c.std(axis=0, ddof=1) / np.sqrt(NUM_RUNS)
    # 1e-4 absorbs float32 rounding of the cumulative weights where a count is deterministic (mcse = 0).
    assert np.all(np.abs(mean - expected) <= 4 * mcse + 1e-4), (mean, expected, mcse)
    assert np.all(c.sum(axis=1) == 8)


@pytest.mark.slow
def test_multinomial_counts_have_multinomial_variance(counts):
    var = counts["multinomial"].var(axis=0, ddof=1)
    expected = 8 * WEIGHTS * (1 - WEIGHTS)
    # sd of a sample variance ~ sqrt(mu4 - sigma^4) / sqrt(R); bound mu4 by the sample fourth moment
    c = counts["multinomial"] - counts["multinomial"].mean(axis=0)
    se = np.sqrt(np.maximum((c ** 4).mean(axis=0) - var ** 2, 0) / NUM_RUNS)
    assert np.all(np.abs(var - expected) <= 4 * se + 1e-9)


@pytest.mark.slow
def test_variance_ordering(counts):
    total = {name: counts[name].var(axis=0, ddof=1).sum() for name in SCHEMES}
    # Residual and stratified never do worse than multinomial (Douc et al. 2005); systematic here too.
    assert total["residual"] < total["multinomial"]
    assert total["stratified"] < total["multinomial"]
    assert total["systematic"] <= total["stratified"]


def test_systematic_counts_are_floor_or_ceil(counts):
    c = counts["systematic"]
    scaled = 8 * WEIGHTS
    assert np.all((c >= np.floor(scaled - 1e-5)) & (c <= np.ceil(scaled + 1e-5)))


def test_residual_keeps_the_deterministic_copies(counts):
    assert np.all(counts["residual"] >= np.floor(8 * WEIGHTS + 1e-6))


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_zero_weights_are_never_drawn(counts, name):
    assert counts[name][:, 1].max() == 0


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_one_hot_weights(name):
    scheme = jax.jit(jax.vmap(get_scheme(name), in_axes=(0, 0, None)), static_argnums=2)
    hot = np.array([17, 0, 49])
    w = jnp.zeros((3, 50)).at[np.arange(3), hot].set(1.0)
    idx = np.asarray(scheme(jax.random.split(jax.random.PRNGKey(3), 3), w, 50))
    assert np.all(idx == hot[:, None])


@pytest.mark.parametrize("scheme", [systematic, stratified, residual])
def test_uniform_weights_keep_every_particle_once(scheme):
    idx = np.asarray(jax.jit(scheme, static_argnums=2)(jax.random.PRNGKey(1), jnp.full((64,), 1 / 64), 64))
    assert np.array_equal(np.sort(idx), np.arange(64))


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_different_number_of_samples(name):
    w = jnp.asarray([0.5, 0.25, 0.25])
    idx = np.asarray(jax.jit(get_scheme(name), static_argnums=2)(jax.random.PRNGKey(2), w, 1000))
    counts = np.bincount(idx, minlength=3)
    assert idx.shape == (1000,) and counts.sum() == 1000
    assert np.all(np.abs(counts - 1000 * np.asarray(w)) < 4 * np.sqrt(1000 * 0.25) + 1)


def test_large_population_counts_sum_and_stay_in_range():
    n = 100_000
    w = jax.random.exponential(jax.random.PRNGKey(9), (n,)) ** 3
    w = w / w.sum()
    # Systematic counts are floor or ceil of N w_i; a stratified count is within 2 of N w_i.
    for scheme, bound in ((systematic, 1.0), (stratified, 2.0)):
        idx = np.asarray(jax.jit(scheme, static_argnums=2)(jax.random.PRNGKey(0), w, n))
        assert idx.shape == (n,) and idx.min() >= 0 and idx.max() < n
        assert np.all(np.diff(idx) >= 0)
        counts = np.bincount(idx, minlength=n)
        scaled = n * np.asarray(w, np.float64)
        # float32 cumulative sums move M C_i by about 1e-7 M, far below a whole count
        assert np.all(np.abs(counts - scaled) < bound + 0.02)


def test_sorted_uniforms_are_sorted_and_uniform():
    u = np.asarray(jax.jit(sorted_uniforms, static_argnums=1)(jax.random.PRNGKey(0), 10_000))
    assert np.all(np.diff(u) >= 0) and u.min() >= 0 and u.max() < 1
    from scipy import stats

    assert stats.kstest(u, "uniform").pvalue > 1e-3


def test_sorted_uniforms_with_a_traced_count():
    u = np.asarray(jax.jit(lambda k, r: sorted_uniforms(k, 100, r))(jax.random.PRNGKey(0), 7))
    assert np.all(u[7:] == 2.0) and np.all(u[:7] < 1) and np.all(np.diff(u[:7]) >= 0)


def test_unknown_scheme_is_an_error():
    with pytest.raises(ValueError, match="unknown resampling scheme"):
        get_scheme("bogus")


def test_multinomial_is_jit_and_vmap_friendly():
    w = jnp.asarray([[0.2, 0.8], [1.0, 0.0]])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    idx = jax.jit(jax.vmap(lambda k, ww: multinomial(k, ww, 5)))(keys, w)
    assert idx.shape == (2, 5) and np.all(np.asarray(idx[1]) == 0)
