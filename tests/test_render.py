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
