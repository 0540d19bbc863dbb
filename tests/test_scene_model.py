"""scene_model is the density: log_density equals log_prior + log_likelihood on random states."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import Predictive
from numpyro.infer.util import log_density

from model import render
from model.prior import KnownGaussian, ScenePrior, log_prior
from model.scene import scene_to_sites, sites_to_scene
from model.scene_model import scene_model
from model.shapes import circle, ellipse, rectangle, square
from model.simulate import paint, sample_appearance
from model.window import init_cache
from quick_compile import quick_compile
from scene_cases import random_state, reference_log_likelihood

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)  # compiling, not running, is these tests' cost

TYPES = (circle(2e-3, (2.0, 6.0)), square(1e-3, (2.0, 5.0)), rectangle(1e-3, (1.5, 4.0), (2.0, 5.0)),
         ellipse(1e-3, (2.0, 5.0), (1.5, 4.0)))
SHAPE = (30, 38)
RAMP = np.outer(np.linspace(0.1, 1.0, SHAPE[0]), np.linspace(1.0, 3.0, SHAPE[1]))

PRIORS = {
    "grey": (ScenePrior(types=TYPES, capacity=10), 1),
    "rgb_known_background": (ScenePrior(types=TYPES, capacity=8, background=KnownGaussian(0.4, 0.1)), 3),
    "intensity_map": (ScenePrior(types=TYPES, capacity=8, intensity=RAMP), 1),
}


@pytest.mark.parametrize("name", sorted(PRIORS))
def test_log_density_equals_log_prior_plus_log_likelihood(name):
    prior, channels = PRIORS[name]
    k_img, k_col, k_states = jax.random.split(jax.random.PRNGKey(0), 3)
    image = paint(k_img, prior, random_state(k_img, prior, SHAPE), sample_appearance(k_col, prior.capacity, channels),
                  SHAPE, 0.05)

    @jax.jit
    @jax.vmap
    def both(key):
        scene = random_state(key, prior, SHAPE)
        model_value = log_density(scene_model, (image, prior), {}, scene_to_sites(scene))[0]
        prior_value = log_prior(prior, scene, SHAPE)
        return model_value, prior_value + render.log_likelihood(prior, scene, image), scene.active.sum()

    model_value, reference, count = map(np.asarray, both(jax.random.split(k_states, 600)))
    assert np.all(np.isfinite(reference))
    assert (count == 0).any() and (count == prior.capacity).any()
    np.testing.assert_allclose(model_value, reference, rtol=2e-6, atol=2e-3)


def test_background_tiles_log_density_is_the_float64_tiled_likelihood():
    """With background tiles (``background_tile = 8`` on a 30 x 38 image: 4 x 5 tiles, the last row and
    column partial) ``log_density - log_prior`` and the window engine's cache (``init_cache``) both equal a
    float64 reference that sums one NIG marginal per object and per tile's background pixels, and the
    tiles change the likelihood of a background with a gradient (so the test can tell them apart)."""
    prior = ScenePrior(types=TYPES, capacity=8, background_tile=8)
    plain = ScenePrior(types=TYPES, capacity=8)
    k_img, k_col, k_states = jax.random.split(jax.random.PRNGKey(3), 3)
    ramp = jnp.asarray(0.3 * np.linspace(0.0, 1.0, SHAPE[1])[None, :] * np.ones(SHAPE), jnp.float32)
    image = paint(k_img, prior, random_state(k_img, prior, SHAPE), sample_appearance(k_col, prior.capacity, 1),
                  SHAPE, 0.05) + ramp

    @jax.jit
    @jax.vmap
    def values(key):
        scene = random_state(key, prior, SHAPE)
        model_value = log_density(scene_model, (image, prior), {}, scene_to_sites(scene))[0]
        return (model_value - log_prior(prior, scene, SHAPE), init_cache(prior, scene, image).log_likelihood,
                render.log_likelihood(plain, scene, image), render.owner_map(prior, scene, SHAPE))

    model_ll, cache_ll, plain_ll, owners = map(np.asarray, values(jax.random.split(k_states, 40)))
    reference = np.array([reference_log_likelihood(prior, o, np.asarray(image)) for o in owners])
    np.testing.assert_allclose(model_ll, reference, rtol=2e-6, atol=5e-3)
    np.testing.assert_allclose(cache_ll, reference, rtol=2e-6, atol=5e-3)
    assert np.all(np.abs(plain_ll - reference) > 10.0)


def test_prior_predictive_samples_follow_the_count_prior():
    prior, _ = PRIORS["grey"]
    sites = Predictive(scene_model, num_samples=2000)(jax.random.PRNGKey(1), None, prior, shape=SHAPE)
    count = np.asarray(sites["num_objects"])
    probs = np.exp(prior.log_count_probabilities(SHAPE))
    mean = float(np.sum(np.arange(len(probs)) * probs))
    sd = float(np.sqrt(np.sum((np.arange(len(probs)) - mean) ** 2 * probs)))
    assert abs(count.mean() - mean) < 4 * sd / math.sqrt(len(count))
    scene = sites_to_scene(sites)
    # Every drawn scene has prior-valid parameters in its active slots (finite log prior).
    lp = jax.vmap(lambda s: log_prior(prior, s, SHAPE))(scene)
    assert np.all(np.isfinite(np.asarray(lp)))


def test_model_without_image_is_the_prior():
    prior, _ = PRIORS["grey"]
    scene = random_state(jax.random.PRNGKey(3), prior, SHAPE)
    value = log_density(scene_model, (None, prior), {"shape": SHAPE}, scene_to_sites(scene))[0]
    np.testing.assert_allclose(value, log_prior(prior, scene, SHAPE), rtol=1e-6, atol=1e-4)


def test_bad_inputs_raise_value_errors_naming_the_field():
    prior = ScenePrior(types=TYPES, capacity=4, intensity=np.ones((5, 6)))
    with pytest.raises(ValueError, match="intensity"):
        log_density(scene_model, (jnp.zeros(SHAPE), prior), {}, {})
    with pytest.raises(ValueError, match="shape"):
        log_density(scene_model, (None, PRIORS["grey"][0]), {}, {})
    with pytest.raises(ValueError, match="shape"):
        log_density(scene_model, (jnp.zeros(SHAPE), PRIORS["grey"][0]), {"shape": (3, 3)}, {})
    with pytest.raises(ValueError, match="image"):
        log_density(scene_model, (jnp.zeros((2, 3, 4, 5)), PRIORS["grey"][0]), {}, {})
