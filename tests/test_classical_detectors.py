"""scikit-image baselines: on a synthetic image with known discs they find them, in skyscene's coordinates."""

import numpy as np
import pytest

pytest.importorskip("skimage")  # scikit-image is the benchmark extra

from experiments.classical_detectors import hough_circles, log_blobs, noise_sd
from experiments.detection_metrics import evaluate_image

# a non-square image, discs off the diagonal and at half-pixel offsets: a swapped (row, col) or a missing
# pixel-centre shift would move every centre by >= 0.5 px or onto a different object
HEIGHT, WIDTH = 96, 144
DISCS = [(30.0, 25.0, 8.0, 0.85), (110.5, 30.5, 6.0, 0.05), (45.0, 70.0, 11.0, 0.8), (115.0, 72.0, 9.0, 0.1)]


def disc_image(noise_sd, seed=0, background=0.4):
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5
    image = np.full((HEIGHT, WIDTH), background)
    for x, y, r, value in DISCS:
        image[(xx - x) ** 2 + (yy - y) ** 2 <= r * r] = value
    rng = np.random.default_rng(seed)
    return np.clip(image + rng.normal(0, noise_sd, image.shape), 0, 1)


TRUTH = [{"type": "circle", "x": x, "y": y, "size": r} for x, y, r, _ in DISCS]


@pytest.mark.parametrize("detector", [hough_circles, log_blobs])
@pytest.mark.parametrize("noise", [0.02, 0.1])
def test_detectors_find_every_disc(detector, noise):
    found = detector(disc_image(noise), (4, 13))
    result = evaluate_image(found, TRUTH)
    assert (result.tp, result.fp, result.fn) == (len(DISCS), 0, 0)
    for x, y, r, _ in DISCS:
        best = min(found, key=lambda d: (d["x"] - x) ** 2 + (d["y"] - y) ** 2)
        assert abs(best["x"] - x) <= 1.0 and abs(best["y"] - y) <= 1.0
        assert abs(best["size"] - r) <= 1.5
        assert best["type"] == "circle" and best["probability"] == 1.0 and best["angle"] == 0.0


def test_colour_input_and_empty_images():
    grey = disc_image(0.02)
    rgb = np.stack([grey, grey, grey], axis=-1)
    assert len(hough_circles(rgb, (4, 13))) == len(DISCS)
    flat = np.full((HEIGHT, WIDTH), 0.5)
    assert hough_circles(flat, (4, 13)) == []
    noise_only = np.clip(0.5 + np.random.default_rng(1).normal(0, 0.1, (HEIGHT, WIDTH)), 0, 1)
    assert log_blobs(noise_only, (4, 13)) == []
    assert hough_circles(noise_only, (4, 13)) == []


def test_noise_estimate_and_bad_radius_range():
    image = disc_image(0.05, seed=2)
    assert noise_sd(image) == pytest.approx(0.05, rel=0.1)
    with pytest.raises(ValueError, match="radius_range"):
        hough_circles(image, (5, 3))
    with pytest.raises(ValueError, match="radius_range"):
        log_blobs(image, (0, 3))


def test_coins_reference_and_hough_on_the_photograph():
    from skimage import data

    from experiments.coins_truth import COINS_SHAPE, coin_objects

    image = data.coins() / 255.0  # bundled with scikit-image 0.26, no download
    assert image.shape == COINS_SHAPE
    coins = coin_objects()
    assert len(coins) == 24
    # every reference disc sits on a coin: brighter inside than in the ring just outside it
    yy, xx = np.mgrid[0:COINS_SHAPE[0], 0:COINS_SHAPE[1]] + 0.5
    for c in coins:
        dist = np.hypot(xx - c["x"], yy - c["y"])
        inside = image[dist <= 0.8 * c["size"]].mean()
        ring = image[(dist > 1.15 * c["size"]) & (dist <= 1.4 * c["size"])].mean()
        assert inside > ring + 0.1, c
    result = evaluate_image(hough_circles(image, (15, 35)), coins)
    assert result.tp >= 23 and result.fp <= 1
