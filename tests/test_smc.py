"""The SMC core against the exact Kalman filter: unbiased evidence, filtering means within 4 MCSE."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.ess import ess_from_log_weights, ess_from_normalised, normalise_log_weights
from kernels.kalman import kalman_filter, linear_gaussian_model, scalar_ar1_model, simulate_linear_gaussian
from kernels.resampling import SCHEMES
from kernels.smc import FeynmanKac, bootstrap, run_smc

RHO, SX, SY = 0.9, 1.0, 0.5
T, N, RUNS = 12, 300, 250


def ar1_model():
    sd0 = SX / math.sqrt(1 - RHO ** 2)
    return bootstrap(
        initial=lambda key, n: sd0 * jax.random.normal(key, (n,)),
        transition=lambda key, t, x: RHO * x + SX * jax.random.normal(key, x.shape),
        log_observation=lambda t, x, y: -0.5 * ((y - x) / SY) ** 2 - math.log(SY * math.sqrt(2 * math.pi)),
    )


@pytest.fixture(scope="module")
def ar1_data():
    model = scalar_ar1_model(RHO, SX, SY)
    _, ys = simulate_linear_gaussian(np.random.default_rng(11), model, T)
    return ys[:, 0], kalman_filter(model, ys)


def repeated_runs(model, observations, num_particles, runs, seed=0, **options):
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    fn = jax.jit(jax.vmap(lambda k: run_smc(k, model, observations, num_particles, **options)))
    return fn(keys)


def assert_matches_kalman(result, kalman, mean_of=lambda m: m):
    log_z = np.asarray(result.log_evidence, np.float64)
    runs = log_z.shape[0]
    # The evidence estimate is unbiased for Z (not log Z): E[Z_hat / Z] = 1.
    ratio = np.exp(log_z - kalman.log_evidence)
    assert abs(ratio.mean() - 1) < 4 * ratio.std(ddof=1) / np.sqrt(runs), ratio.mean()
    # log Z_hat ~ log Z - var/2 (delta method); its mean is within MC error of that.
    bias_corrected = log_z.mean() + 0.5 * log_z.var(ddof=1)
    assert abs(bias_corrected - kalman.log_evidence) < 4 * log_z.std(ddof=1) / np.sqrt(runs) + 0.02
    means = np.asarray(mean_of(result.info.mean), np.float64)  # (runs, T, d)
    means = means.reshape(runs, means.shape[1], -1)
    mcse = means.std(axis=0, ddof=1) / np.sqrt(runs)
    err = np.abs(means.mean(axis=0) - kalman.means)
    assert np.all(err < 4 * mcse), (err / mcse).max()


@pytest.mark.slow
@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_bootstrap_filter_matches_kalman(ar1_data, scheme):
    ys, kalman = ar1_data
    result = repeated_runs(ar1_model(), jnp.asarray(ys, jnp.float32), N, RUNS, seed=1, scheme=SCHEMES[scheme])
    assert_matches_kalman(result, kalman)
    assert np.asarray(result.info.resampled).any()
    assert np.all(np.asarray(result.info.ess) <= N + 1e-3) and np.all(np.asarray(result.info.ess) >= 1 - 1e-3)


def gaussian_rejuvenation(key, t, x, data):
    """An exact MCMC kernel for the Kalman filtering marginal N(m_t, P_t): an autoregressive move
    ``x' = m + a (x - m) + sqrt(1 - a^2) sqrt(P) eps`` leaves N(m, P) invariant."""
    _, m, p = data
    a = 0.5
    return m + a * (x - m) + math.sqrt(1 - a * a) * jnp.sqrt(p) * jax.random.normal(key, x.shape)


@pytest.mark.slow
def test_resample_move_keeps_the_target_and_diversifies(ar1_data):
    ys, kalman = ar1_data
    base = ar1_model()
    model = FeynmanKac(
        initial=lambda key, n, d: base.initial(key, n, d[0]),
        initial_log_potential=lambda x, d: base.initial_log_potential(x, d[0]),
        transition=lambda key, t, x, d: base.transition(key, t, x, d[0]),
        log_potential=lambda t, xp, x, d: base.log_potential(t, xp, x, d[0]),
    )
    data = (jnp.asarray(ys, jnp.float32), jnp.asarray(kalman.means[:, 0], jnp.float32),
            jnp.asarray(kalman.covariances[:, 0, 0], jnp.float32))
    result = repeated_runs(model, data, N, RUNS, seed=2, ess_threshold=1.0, rejuvenate=gaussian_rejuvenation)
    assert_matches_kalman(result, kalman)
    assert np.all(np.asarray(result.info.resampled))
    # after a resample-move step every particle is distinct (plain resampling leaves duplicates:
    # test_same_seed_same_result_and_thresholds)
    final = np.asarray(result.state.particles[0])
    assert len(np.unique(final)) == N


@pytest.mark.slow
def test_pytree_particles_on_a_two_dimensional_model():
    lg = linear_gaussian_model(m0=[0.0, 1.0], P0=np.diag([1.0, 0.25]), F=[[1.0, 1.0], [0.0, 1.0]],
                               Q=np.diag([0.1, 0.05]), H=[[1.0, 0.0]], R=[[0.5]])
    _, ys = simulate_linear_gaussian(np.random.default_rng(5), lg, 10)
    kalman = kalman_filter(lg, ys)

    def initial(key, n):
        k1, k2 = jax.random.split(key)
        return {"pos": jax.random.normal(k1, (n,)), "vel": 1.0 + 0.5 * jax.random.normal(k2, (n,))}

    def transition(key, t, p):
        k1, k2 = jax.random.split(key)
        n = p["pos"].shape
        return {"pos": p["pos"] + p["vel"] + math.sqrt(0.1) * jax.random.normal(k1, n),
                "vel": p["vel"] + math.sqrt(0.05) * jax.random.normal(k2, n)}

    def log_observation(t, p, y):
        return -0.5 * (y - p["pos"]) ** 2 / 0.5

    model = bootstrap(initial, transition, log_observation)
    result = repeated_runs(model, jnp.asarray(ys[:, 0], jnp.float32), N, RUNS, seed=3, scheme=SCHEMES["stratified"],
                           statistic=lambda p: jnp.stack([p["pos"], p["vel"]], axis=-1))
    kalman = kalman._replace(log_evidence=kalman.log_evidence + 10 * 0.5 * math.log(2 * math.pi * 0.5))
    assert_matches_kalman(result, kalman)


def test_same_seed_same_result_and_thresholds(ar1_data):
    ys, _ = ar1_data
    model = ar1_model()
    fn = jax.jit(lambda key, thr: run_smc(key, model, jnp.asarray(ys, jnp.float32), 256, ess_threshold=thr))
    a = fn(jax.random.PRNGKey(7), 0.5)
    b = fn(jax.random.PRNGKey(7), 0.5)
    c = fn(jax.random.PRNGKey(8), 0.5)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert float(a.log_evidence) != float(c.log_evidence)
    assert a.info.ess.shape == (T,) and a.info.mean.shape == (T,)
    assert not np.asarray(fn(jax.random.PRNGKey(7), 0.0).info.resampled).any()
    always = fn(jax.random.PRNGKey(7), 1.0)
    assert np.asarray(always.info.resampled).all()
    assert len(np.unique(np.asarray(always.state.particles))) < 256  # resampling duplicates particles
    assert np.isclose(float(jnp.sum(a.info.log_evidence_increment)), float(a.log_evidence), atol=1e-3)


def test_ess_from_log_weights():
    rng = np.random.default_rng(0)
    logw = rng.normal(size=50) * 3 - 500.0  # far below float32's exp range: log space must cope
    w = np.exp(logw - logw.max())
    w /= w.sum()
    expected = 1 / np.sum(w ** 2)
    assert np.isclose(float(ess_from_log_weights(jnp.asarray(logw, jnp.float32))), expected, rtol=1e-4)
    normalised, total = normalise_log_weights(jnp.asarray(logw, jnp.float32))
    assert np.isclose(float(ess_from_normalised(normalised)), expected, rtol=1e-4)
    assert np.isclose(float(jax.nn.logsumexp(normalised)), 0.0, atol=1e-4)
    assert np.isclose(float(ess_from_log_weights(jnp.zeros(10))), 10.0)
    assert np.isclose(float(ess_from_log_weights(jnp.array([0.0, -jnp.inf, -jnp.inf]))), 1.0)


def test_resample_particles_and_weighted_mean_on_a_pytree():
    from kernels.smc import resample_particles, weighted_mean

    particles = {"a": jnp.arange(5.0), "b": jnp.arange(10.0).reshape(5, 2)}
    log_w = jnp.log(jnp.array([0.0, 0.0, 1.0, 0.0, 0.0]))
    out, ancestors = resample_particles(jax.random.PRNGKey(0), particles, log_w)
    assert np.all(np.asarray(ancestors) == 2)
    assert np.all(np.asarray(out["a"]) == 2.0) and np.all(np.asarray(out["b"]) == [4.0, 5.0])
    mean = weighted_mean(jnp.log(jnp.full(5, 0.2)), particles)
    assert np.isclose(float(mean["a"]), 2.0) and np.allclose(np.asarray(mean["b"]), [4.0, 5.0])
