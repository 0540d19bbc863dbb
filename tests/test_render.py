"""Full rendering: owner map by brute force, statistics, and the likelihood in float32 vs float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from model.prior import ScenePrior
from model.render import component_statistics, log_likelihood, owner_map
from model.scene import scene_from_lists
from model.shapes import circle, ellipse, rectangle, square
from model.simulate import paint, sample_appearance
from scene_cases import random_state, reference_log_likelihood

PRIOR = ScenePrior(types=(circle(1e-3, (2.0, 9.0)), square(1e-3, (2.0, 7.0)), rectangle(1e-3, (2.0, 8.0), (1.0, 5.0)),
                          ellipse(1e-3, (2.0, 9.0), (1.0, 6.0))), capacity=8)
SHAPE = (36, 44)


def test_owner_map_matches_brute_force():
    scene = random_state(jax.random.PRNGKey(0), PRIOR, SHAPE)
    owner = np.asarray(owner_map(PRIOR, scene, SHAPE))
    s = jax.device_get(scene)
    expected = np.full(SHAPE, PRIOR.capacity)
    for r in range(SHAPE[0]):
        for c in range(SHAPE[1]):
            best = np.inf
            for j in range(PRIOR.capacity):
                if not s.active[j]:
                    continue
                dx, dy = c + 0.5 - s.x[j], r + 0.5 - s.y[j]
                u = np.cos(s.angle[j]) * dx + np.sin(s.angle[j]) * dy
                v = -np.sin(s.angle[j]) * dx + np.cos(s.angle[j]) * dy
                a, b = s.size[j], s.size2[j]
                hit = [u * u + v * v <= a * a, max(abs(u), abs(v)) <= a, abs(u) <= a and abs(v) <= b,
                       (u / a) ** 2 + (v / b) ** 2 <= 1][s.kind[j]]
                if hit and s.depth[j] < best:
                    best, expected[r, c] = s.depth[j], j
    assert (owner != expected).sum() <= 2  # float32 vs float64 rounding on boundary pixels


def test_front_object_hides_the_one_behind():
    prior = ScenePrior(types=(circle(1e-3, (1.0, 10.0)),), capacity=2)
    scene = scene_from_lists(2, [0, 0], [10.0, 10.0], [10.0, 10.0], [8.0, 3.0], depth=[0.1, 0.9])
    owner = np.asarray(owner_map(prior, scene, (20, 20)))
    assert not (owner == 1).any() and (owner == 0).sum() > 150


@pytest.mark.parametrize("channels", [1, 3])
def test_log_likelihood_float32_matches_float64(channels):
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    image = paint(keys[0], PRIOR, random_state(keys[1], PRIOR, SHAPE), sample_appearance(keys[2], 8, channels), SHAPE, 0.03)
    scenes = jax.vmap(lambda k: random_state(k, PRIOR, SHAPE))(jax.random.split(keys[2], 50))
    ll = np.asarray(jax.vmap(lambda s: log_likelihood(PRIOR, s, image))(scenes))
    owners = np.asarray(jax.vmap(lambda s: owner_map(PRIOR, s, SHAPE))(scenes))
    ref = np.array([reference_log_likelihood(PRIOR, o, np.asarray(image)) for o in owners])
    np.testing.assert_allclose(ll, ref, rtol=1e-5, atol=1e-2)


def test_rgb_likelihood_is_the_sum_over_channels():
    scene = random_state(jax.random.PRNGKey(4), PRIOR, SHAPE)
    image = jax.random.uniform(jax.random.PRNGKey(5), SHAPE + (3,))
    total = float(log_likelihood(PRIOR, scene, image))
    parts = sum(float(log_likelihood(PRIOR, scene, image[..., c])) for c in range(3))
    # The background's and empty components' constants appear once per channel in both.
    assert total == pytest.approx(parts, rel=1e-5)


def test_component_statistics():
    owner = jnp.array([[0, 1], [1, 2]])
    image = jnp.array([[0.2, 0.4], [0.6, 0.9]])
    st = component_statistics(owner, image, 3, 0.5)
    np.testing.assert_allclose(st.n, [1, 2, 1])
    np.testing.assert_allclose(st.s1[:, 0], [-0.3, 0.0, 0.4], atol=1e-6)
    np.testing.assert_allclose(st.s2[:, 0], [0.09, 0.02, 0.16], atol=1e-6)


def test_power_likelihood_is_the_nig_integral_of_the_powered_gaussian():
    """``log int prod_i N(y_i | mu, s2)^beta dNIG(mu, s2)`` by quadrature (a fine grid over ``mu`` and
    ``log s2``) equals the engine's marginal of ``beta (n, s1, s2)`` (model.render's power likelihood), for
    an object's pixels and for the background."""
    from scipy import stats
    from scipy.special import logsumexp

    from model.appearance import NormalInverseGamma
    from model.render import ComponentStatistics, component_log_likelihood

    beta = 0.3
    nig = NormalInverseGamma(mean=0.4, kappa=0.5, alpha=3.0, beta=0.02)
    prior = ScenePrior(types=(circle(1e-3, (2.0, 4.0)),), appearance=nig, background=nig, capacity=1,
                       likelihood_power=beta)
    y = np.array([0.61, 0.55, 0.70, 0.58, 0.66, 0.52])
    mu = np.linspace(-1.0, 2.0, 601)[:, None]
    log_s2 = np.linspace(np.log(1e-5), np.log(2.0), 601)[None, :]
    s2 = np.exp(log_s2)
    log_lik = beta * (-0.5 * y.size * np.log(2 * np.pi * s2)
                      - 0.5 * ((y[None, None, :] - mu[..., None]) ** 2).sum(-1) / s2)
    log_density = (log_lik + stats.invgamma.logpdf(s2, nig.alpha, scale=nig.beta) + log_s2  # ds2 = s2 dlog s2
                   + stats.norm.logpdf(mu, nig.mean, np.sqrt(s2 / nig.kappa)))
    cell = (mu[1, 0] - mu[0, 0]) * (log_s2[0, 1] - log_s2[0, 0])
    expected = logsumexp(log_density) + np.log(cell)
    z = y - prior.centre
    n, s1, s2_sum = float(y.size), float(z.sum()), float((z * z).sum())
    st = ComponentStatistics(jnp.array([n, n]), jnp.array([[s1], [s1]]), jnp.array([[s2_sum], [s2_sum]]))
    got = np.asarray(component_log_likelihood(prior, st), np.float64)
    np.testing.assert_allclose(got, expected, atol=1e-3)
    exact = ScenePrior(types=prior.types, appearance=nig, background=nig, capacity=1)
    assert np.all(np.abs(np.asarray(component_log_likelihood(exact, st)) - got) > 1.0)  # beta matters


def test_power_likelihood_of_a_known_gaussian_background_is_beta_times_the_likelihood():
    from model.prior import KnownGaussian
    from model.render import ComponentStatistics, component_log_likelihood

    types = (circle(1e-3, (2.0, 4.0)),)
    st = ComponentStatistics(jnp.array([0.0, 0.0, 180.0]), jnp.zeros((3, 1)), jnp.array([[0.0], [0.0], [3.1]]))
    back = [float(component_log_likelihood(ScenePrior(types=types, capacity=2, likelihood_power=p,
                                                      background=KnownGaussian(0.5, 0.2)), st)[-1])
            for p in (1.0, 0.25)]
    np.testing.assert_allclose(back[1], 0.25 * back[0], rtol=1e-5)


@pytest.mark.parametrize("power", [0.0, 1.5, float("nan"), True])
def test_likelihood_power_outside_the_unit_interval_is_rejected(power):
    with pytest.raises(ValueError, match="likelihood_power"):
        ScenePrior(types=(circle(1e-3, (2.0, 4.0)),), likelihood_power=power)
