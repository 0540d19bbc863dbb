"""Tests of experiments.segmentation_start: one starting object per blob, either polarity, sizes in range."""

import math

import numpy as np
import pytest

from experiments.default_prior import default_prior
from experiments.segmentation_start import segmentation_scene


def _image(sd=0.03, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:96, :96] + 0.5
    image = np.full((96, 96), 0.4)
    image[(xx - 25) ** 2 + (yy - 30) ** 2 <= 8 ** 2] = 0.85   # bright disc, radius 8
    image[(np.abs(xx - 65) <= 6) & (np.abs(yy - 60) <= 6)] = 0.1  # dark square, half side 6
    return image + sd * rng.standard_normal(image.shape)


def test_one_object_per_blob_at_its_centroid():
    prior = default_prior((96, 96))
    scene = segmentation_scene(_image(), prior, 0.03)
    k = int(scene.active.sum())
    assert k == 2
    found = sorted((float(scene.x[i]), float(scene.y[i]), float(scene.size[i])) for i in range(k))
    (x1, y1, r1), (x2, y2, r2) = found
    assert (x1, y1) == pytest.approx((25, 30), abs=0.5)
    # smoothing widens a blob a little; a start needs only be close
    assert r1 == pytest.approx(8, abs=2.0)
    assert (x2, y2) == pytest.approx((65, 60), abs=0.5)
    # a circle of the square's area: sqrt(144 / pi) ~ 6.8
    assert r2 == pytest.approx(math.sqrt(13 ** 2 / math.pi), abs=2.0)
    assert np.all(np.asarray(scene.depth[:k]) < 1) and int(scene.kind[0]) == 0


def test_pure_noise_gives_an_empty_start_and_sizes_are_clipped():
    prior = default_prior((96, 96))
    rng = np.random.default_rng(1)
    noise = 0.4 + 0.05 * rng.standard_normal((96, 96))
    assert int(segmentation_scene(noise, prior, 0.05).active.sum()) == 0
    big = np.full((96, 96), 0.3)
    big[10:60, 10:60] = 0.9  # larger than the prior allows (but less than half the image)
    scene = segmentation_scene(big, prior, 0.01)
    assert int(scene.active.sum()) == 1
    assert float(scene.size[0]) == pytest.approx(prior.types[0].size_range[1])
