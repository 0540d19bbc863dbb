"""Moment grids (``model.pixel_moments``) in the likelihood engines: a grid of one observation per pixel is
the image (the image path itself is ``tests/test_window.py``'s); on grids of several (and no) observations per pixel the window engine's deltas and commits
equal float64 full renders of the moments' likelihood."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from model import render, window
from model.pixel_moments import PixelMoments, grid_shape, image_moments
from model.prior import ScenePrior
from model.shapes import circle, square
from quick_compile import quick_compile
from scene_cases import EDITS, _nig64, random_edit, random_state

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

PRIOR = ScenePrior(types=(circle(3e-3, (2.0, 4.0)), square(2e-3, (2.0, 3.5))), capacity=6)
TILED = ScenePrior(types=PRIOR.types, capacity=6, background_tile=7)
SHAPE = (22, 27)


def _moments(seed: int) -> PixelMoments:
    """Counts 0-20 (a quarter unseen), per-pixel means in [0.1, 0.9] and within-pixel spread."""
    rng = np.random.default_rng(seed)
    n = np.where(rng.random(SHAPE) < 0.25, 0, rng.integers(1, 21, SHAPE)).astype(np.float64)
    mean = rng.uniform(0.1, 0.9, SHAPE) - PRIOR.centre
    spread = rng.uniform(0.0, 0.01, SHAPE)
    s1 = n * mean
    s2 = n * (mean ** 2 + spread)
    return PixelMoments(jnp.asarray(n, jnp.float32), jnp.asarray(s1[..., None], jnp.float32),
                        jnp.asarray(s2[..., None], jnp.float32))


def _reference(prior: ScenePrior, owner: np.ndarray, m: PixelMoments) -> float:
    """Float64 ``sum_c log m(N_c, S_c, Q_c)`` of a moment grid for an owner map (NIG background, tiles)."""
    n, a, b = (np.asarray(x, np.float64).reshape(SHAPE) for x in (m.count, m.s1[..., 0], m.s2[..., 0]))
    c = prior.centre
    comp = np.asarray(owner).astype(np.int64).copy()
    s = prior.background_tile
    if s > 0:
        rows, cols = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
        tile = (rows // s) * (-(-SHAPE[1] // s)) + cols // s
        comp = np.where(comp >= prior.capacity, prior.capacity + tile, comp)
    total = 0.0
    for k in np.unique(comp):
        sel = comp == k
        nk = n[sel].sum()
        if nk == 0:
            continue
        s1 = a[sel].sum() + nk * c  # raw sums from sums about the centre
        s2 = b[sel].sum() + 2 * c * a[sel].sum() + nk * c * c
        p = prior.appearance if k < prior.capacity else prior.background
        total += _nig64(nk, s1, s2, p)
    return total


@functools.lru_cache(maxsize=None)
def _program(prior: ScenePrior):
    """``trials(observation, keys)``: per key a random state and edit, the window delta, the committed cache
    and the fresh render of the edit (one compilation per prior and observation structure)."""
    @jax.jit
    def trials(observation, keys):
        def one(key):
            k_s, k_e, k_kind = jax.random.split(key, 3)
            scene = random_state(k_s, prior, SHAPE)
            new, slots = random_edit(k_e, prior, SHAPE, scene, jax.random.randint(k_kind, (), 0, len(EDITS)))
            cache = window.init_cache(prior, scene, observation)
            delta, update = window.evaluate_change(prior, observation, scene, new, cache, slots)
            return dict(delta=delta, exact=update.exact, old=cache.owner,
                        new=window.init_cache(prior, new, observation), committed=window.commit(cache, update, True))

        return jax.vmap(one)(keys)

    return trials


def _trials(prior: ScenePrior, observation, num: int):
    return jax.device_get(_program(prior)(observation, jax.random.split(jax.random.PRNGKey(3), num)))


def test_one_observation_per_pixel_is_the_image():
    """``image_moments``: the full render's likelihood is the image's, and the window engine's deltas on it
    are the float64 image likelihood's changes."""
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.uniform(0.1, 0.9, SHAPE), jnp.float32)
    moments = image_moments(image, PRIOR.centre)
    assert grid_shape(moments) == grid_shape(image) == SHAPE
    scene = random_state(jax.random.PRNGKey(1), PRIOR, SHAPE)
    np.testing.assert_allclose(float(render.log_likelihood(PRIOR, scene, moments)),
                               float(render.log_likelihood(PRIOR, scene, image)), rtol=1e-6)
    out = _trials(PRIOR, moments, 60)  # the shapes of the test below: one compilation
    for i in range(out["delta"].shape[0]):
        ref = _reference(PRIOR, out["new"].owner[i], moments) - _reference(PRIOR, out["old"][i], moments)
        assert abs(out["delta"][i] - ref) <= 2e-2 + 1e-5 * abs(ref), (i, out["delta"][i], ref)


@pytest.mark.parametrize("prior", [PRIOR, TILED], ids=["one_background", "tiles"])
def test_moment_window_deltas_and_commits_equal_full_renders(prior):
    """Counts 0-20: every window delta equals the float64 difference of full renders, and the committed
    cache the fresh render's."""
    m = _moments(1)
    out = _trials(prior, m, 60)
    assert out["exact"].all()
    for i in range(out["delta"].shape[0]):
        ref = _reference(prior, out["new"].owner[i], m) - _reference(prior, out["old"][i], m)
        assert abs(out["delta"][i] - ref) <= 2e-2 + 1e-5 * abs(ref), (i, out["delta"][i], ref)
    np.testing.assert_array_equal(out["committed"].owner, out["new"].owner)
    np.testing.assert_allclose(out["committed"].stats.n, out["new"].stats.n, atol=1e-3)
    np.testing.assert_allclose(out["committed"].stats.s2, out["new"].stats.s2, atol=2e-3)


def test_fixed_window_change_reads_moments():
    """``fixed_window_change`` (the greedy start's scorer) on a moment grid: removing an object changes the
    log likelihood by the difference of full renders."""
    m = _moments(2)
    scene = random_state(jax.random.PRNGKey(4), PRIOR, SHAPE)
    slot = int(np.flatnonzero(np.asarray(scene.active))[0])
    new = scene._replace(active=scene.active.at[slot].set(False))
    cache = window.init_cache(PRIOR, scene, m)
    box = window.bounding_boxes(PRIOR, scene, SHAPE)[slot]
    owner_fn = lambda px, py, old: render.owner_from_coverage(render.coverage(PRIOR, new, px, py), new.depth)  # noqa: E731
    delta = float(window.fixed_window_change(PRIOR, m, cache, owner_fn, box, SHAPE))
    ref = float(render.log_likelihood(PRIOR, new, m) - render.log_likelihood(PRIOR, scene, m))
    assert abs(delta - ref) <= 2e-2 + 1e-5 * abs(ref), (delta, ref)
