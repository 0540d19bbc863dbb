"""Occupancy map: windowed rasterisation equals the full render, averaged over draws."""

import numpy as np
import jax.numpy as jnp

from kernels.occupancy import occupancy_map
from model import ScenePrior, circle, square
from model.render import coverage, pixel_centres
from model.scene import sites_to_scene

PRIOR = ScenePrior(types=(circle(rate=1e-3, radius=(2, 9)), square(rate=1e-3, half_side=(2, 7))), capacity=6)
SHAPE = (30, 44)


def random_sites(rng, num_draws):
    c = PRIOR.capacity
    return {
        "num_objects": rng.integers(0, c + 1, size=num_draws),
        "kind": rng.integers(0, 2, size=(num_draws, c)),
        # centres anywhere in the image, edges included, so windows cross the border
        "x": rng.uniform(0, SHAPE[1], size=(num_draws, c)), "y": rng.uniform(0, SHAPE[0], size=(num_draws, c)),
        "size": rng.uniform(2, 7, size=(num_draws, c)), "size2": rng.uniform(2, 7, size=(num_draws, c)),
        "angle": rng.uniform(0, np.pi, size=(num_draws, c)), "depth": rng.uniform(size=(num_draws, c)),
    }


def full_render_occupancy(sites):
    px, py = pixel_centres(SHAPE)
    maps = []
    for s in range(len(sites["num_objects"])):
        one = {k: jnp.asarray(v[s]) for k, v in sites.items()}
        one["kind"] = one["kind"].astype(jnp.int32)
        one = {k: (v.astype(jnp.float32) if k not in ("kind", "num_objects") else v) for k, v in one.items()}
        scene = sites_to_scene(one)
        maps.append(np.asarray(jnp.any(coverage(PRIOR, scene, px, py), axis=0)))
    return np.mean(maps, axis=0)


def test_windowed_occupancy_equals_full_render():
    rng = np.random.default_rng(0)
    sites = random_sites(rng, 12)
    got = occupancy_map(PRIOR, sites, SHAPE)
    assert got.shape == SHAPE and got.dtype == np.float32
    np.testing.assert_allclose(got, full_render_occupancy(sites), atol=1e-6)


def test_half_present_object_and_thinning():
    sites = random_sites(np.random.default_rng(1), 10)
    sites["num_objects"][:] = np.tile([0, 1], 5)
    sites["kind"][:, 0], sites["x"][:, 0], sites["y"][:, 0], sites["size"][:, 0] = 0, 20.0, 15.0, 4.0
    got = occupancy_map(PRIOR, sites, SHAPE)
    assert got[15, 20] == 0.5 and got[0, 0] == 0.0
    assert np.sum(got > 0) == np.sum(got == 0.5)
    # thinning to 2 draws keeps draws 0 and 9: one without the object, one with it
    assert occupancy_map(PRIOR, sites, SHAPE, max_draws=2)[15, 20] == 0.5
