"""Tests of experiments.default_prior: sizes and rates scaled to the image, noise estimate, mesh background."""

import math

import numpy as np
import pytest

from experiments import default_prior as dp


def test_sizes_rates_and_capacity_scale_with_the_image():
    small, large = dp.default_prior((64, 64)), dp.default_prior((303, 384))
    assert small.types[0].size_range == (2.5, 8.0)
    assert large.types[0].size_range == pytest.approx((303 / 64, 303 / 8))
    for prior, shape in ((small, (64, 64)), (large, (303, 384))):
        lo, hi = prior.types[0].size_range
        covered = prior.expected_count(shape) * math.pi * (0.5 * (lo + hi)) ** 2 / (shape[0] * shape[1])
        assert covered == pytest.approx(dp.COVERED_FRACTION)
        # the truncation sits far above the prior mean: P(K = capacity) is negligible
        assert np.exp(prior.log_count_probabilities(shape)[-1]) < 1e-6
        assert prior.rates[0] == pytest.approx(prior.rates[1])


def test_types_by_name():
    prior = dp.default_prior((100, 120), types=("circle", "rectangle"))
    assert [t.name for t in prior.types] == ["circle", "rectangle"]
    assert prior.types[1].size2_range == prior.types[1].size_range
    with pytest.raises(ValueError, match="unknown type"):
        dp.default_prior((64, 64), types=("circle", "blob"))
    with pytest.raises(ValueError, match="repeated"):
        dp.default_prior((64, 64), types=("circle", "circle"))


def test_appearance_prior_spans_the_unit_interval_at_the_typical_noise():
    nig = dp.appearance_prior()
    mean_variance = nig.beta / (nig.alpha - 1)
    assert math.sqrt(mean_variance) == pytest.approx(dp.TYPICAL_NOISE_SD)
    assert math.sqrt(mean_variance / nig.kappa) == pytest.approx(dp.COLOUR_SD)
    assert nig.mean == 0.5


@pytest.mark.parametrize("sd", [0.02, 0.1])
def test_noise_sd_recovers_gaussian_noise_despite_objects(sd):
    rng = np.random.default_rng(1)
    h = w = 128
    image = 0.4 + sd * rng.standard_normal((h, w))
    yy, xx = np.mgrid[:h, :w] + 0.5
    image[(xx - 40) ** 2 + (yy - 50) ** 2 < 12 ** 2] += 0.4
    n = 2 * h * (w - 1)
    # relative sd of a normal MAD estimate ~ 1.17 / sqrt(n); neighbouring differences share pixels, so
    # allow 4 sd of twice that (object edges add a small upward bias)
    assert abs(dp.noise_sd(image) / sd - 1) < 4 * 2 * 1.17 / math.sqrt(n)


def test_noise_sd_has_a_floor():
    assert dp.noise_sd(np.full((16, 16), 0.5)) == dp.MIN_NOISE_SD


def test_mesh_background_recovers_a_gradient_under_objects():
    rng = np.random.default_rng(2)
    h, w, sd = 150, 200, 0.02
    yy, xx = np.mgrid[:h, :w] + 0.5
    background = 0.15 + 0.25 * xx / w + 0.1 * yy / h
    image = background + sd * rng.standard_normal((h, w))
    objects = np.zeros((h, w), bool)
    for cx, cy, r in ((40, 40, 12), (120, 60, 15), (160, 120, 10), (70, 110, 14)):
        objects |= (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
    image[objects] += 0.45
    estimate = dp.estimate_background(image)
    error = estimate.background - background
    # mesh estimates of ~1000 background pixels are good to a fraction of the noise sd; meshes partly
    # covered by objects and the spline's border segments are off by up to about one noise sd
    assert np.abs(error).mean() < 0.25 * sd
    assert np.abs(error).max() < 1.0 * sd
    flat, _ = dp.flatten_background(image, estimate)
    assert flat[~objects].std() < 1.1 * sd
    assert abs(np.median(flat[~objects]) - estimate.level) < 0.2 * sd


def test_flat_background_is_left_almost_unchanged():
    rng = np.random.default_rng(3)
    sd = 0.05
    image = np.clip(0.3 + sd * rng.standard_normal((128, 128)), 0, 1)
    yy, xx = np.mgrid[:128, :128] + 0.5
    image[(xx - 64) ** 2 + (yy - 64) ** 2 < 10 ** 2] = 0.8
    flat, estimate = dp.flatten_background(image)
    assert np.abs(flat - image).max() < 0.3 * sd
    assert abs(estimate.level - 0.3) < 0.1 * sd


def test_colour_images_are_flattened_per_channel():
    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[:64, :64] + 0.5
    grey = 0.2 + 0.2 * xx / 64
    image = np.stack([grey, grey + 0.1, grey + 0.2], axis=-1) + 0.01 * rng.standard_normal((64, 64, 3))
    flat, estimate = dp.flatten_background(image)
    assert flat.shape == image.shape and flat.dtype == np.float32
    # the gradient is gone from every channel, the channel offsets stay
    for c in range(3):
        assert abs(np.polyfit(xx[0], flat[..., c].mean(axis=0), 1)[0]) < 2e-4
    assert flat[..., 2].mean() - flat[..., 0].mean() == pytest.approx(0.2, abs=0.01)


def _with_discs(image: np.ndarray, value: float) -> np.ndarray:
    """``image`` with four bright discs (objects the background mask must leave out)."""
    h, w = image.shape
    yy, xx = np.mgrid[:h, :w] + 0.5
    out = image.copy()
    for cx, cy, r in ((0.25, 0.3, 0.06), (0.7, 0.25, 0.08), (0.4, 0.75, 0.07), (0.8, 0.8, 0.05)):
        out[(xx - cx * w) ** 2 + (yy - cy * h) ** 2 < (r * h) ** 2] = value
    return out


def test_white_noise_has_correlation_area_one_and_the_exact_likelihood():
    rng = np.random.default_rng(5)
    for sd in (0.02, 0.2):
        image = _with_discs(0.4 + sd * rng.standard_normal((160, 192)), 0.4 + 8 * sd)
        tau = dp.correlation_area(image)
        # the robust block variance from >= MIN_BLOCKS blocks: relative standard error ~0.25
        assert 0.5 < tau < 1.75, (sd, tau)
        assert dp.likelihood_power(tau) == 1.0


def test_smooth_texture_is_measured_and_coarsens_the_likelihood():
    """Gaussian-smoothed white noise (kernel sd ``s``) is correlated over ``4 pi s^2`` pixels (50 here): the
    block estimate measures a good part of that area (blocks of ``k = 8`` px weigh lags by
    ``(1 - |d| / k)``: ~26; blocks with the texture's largest excursions are masked), far from white noise's
    1, and the power is its inverse."""
    from scipy import ndimage

    rng = np.random.default_rng(6)
    s = 2.0
    field = ndimage.gaussian_filter(rng.standard_normal((256, 320)), s, mode="wrap")
    texture = 0.03 * field / field.std()
    image = _with_discs(0.4 + texture + 0.005 * rng.standard_normal(texture.shape), 0.8)
    tau = dp.correlation_area(image)
    area = 4 * math.pi * s * s
    assert 0.3 * area < tau < 0.7 * area
    assert dp.likelihood_power(tau) == pytest.approx(1.0 / tau)
    # skyscene detect's default prior carries it; white noise keeps the exact likelihood
    from experiments.detect import prepare

    assert dp.likelihood_power(dp.correlation_area(image, dp.estimate_background(image))) == pytest.approx(1.0 / tau)
    assert prepare(image.astype(np.float32))[1].likelihood_power == pytest.approx(1.0 / tau, rel=1e-3)
    assert prepare((0.4 + 0.05 * rng.standard_normal((96, 96))).astype(np.float32))[1].likelihood_power == 1.0


def test_a_flat_background_under_strong_noise_is_estimated_constant():
    """At noise sd 0.2 the mesh values scatter by their estimation noise; a spline through them would put
    structure into the flattened image (largest at the corners). Within ``FLAT_SIGNIFICANCE`` mesh sds of
    flat, the background is the constant level."""
    rng = np.random.default_rng(7)
    image = _with_discs(0.5 + 0.2 * rng.standard_normal((128, 128)), 0.9)
    flat, estimate = dp.flatten_background(image)
    assert np.ptp(estimate.background) == 0.0
    np.testing.assert_allclose(flat, image, atol=1e-6)
    # a gradient of one noise sd across the image is kept
    xx = np.mgrid[:128, :128][1] + 0.5
    tilted = _with_discs(0.4 + 0.2 * xx / 128 + 0.2 * rng.standard_normal((128, 128)), 0.9)
    assert np.ptp(dp.estimate_background(tilted).background) > 0.1
    assert estimate.flat and not dp.estimate_background(tilted).flat


def test_detect_models_a_varying_background_with_tiles_and_leaves_a_flat_one_alone():
    """``skyscene detect``'s default (``--background auto``): a gradient background is flattened and gets the
    default prior's background tiles (side = the largest radius); a flat one keeps one background
    component and its (identity) flattening; ``flatten`` and a user's prior subtract the mesh estimate,
    ``tiles`` leaves the image as it is."""
    from experiments.detect import prepare
    from model.prior import ScenePrior
    from model.shapes import circle

    rng = np.random.default_rng(8)
    yy, xx = np.mgrid[:150, :200] + 0.5
    image = _with_discs(0.15 + 0.25 * xx / 200 + 0.1 * yy / 150 + 0.02 * rng.standard_normal((150, 200)), 0.7)
    image = image.astype(np.float32)
    tile = dp.background_tile_size(image.shape)
    assert tile == math.ceil(dp.size_range(image.shape)[1]) and tile >= 3
    prepared, prior = prepare(image)
    assert prior.background_tile == tile
    flattened, _ = dp.flatten_background(image)
    np.testing.assert_array_equal(prepared, flattened)
    assert np.abs(prepared - image).max() > 0.1
    prepared, prior = prepare(image, background="flatten")
    assert prior.background_tile == 0 and np.abs(prepared - image).max() > 0.1
    own = ScenePrior(types=(circle(1e-3, (3.0, 9.0)),), background_tile=20)
    prepared, prior = prepare(image, prior=own)
    assert prior is own and np.abs(prepared - image).max() > 0.1
    # --background tiles with a user's prior: its own tiles, else the default tile side; never flattened
    prepared, prior = prepare(image, prior=own, background="tiles")
    assert prior is own
    np.testing.assert_array_equal(prepared, image)
    prepared, prior = prepare(image, background="tiles")
    assert prior.background_tile == tile
    np.testing.assert_array_equal(prepared, image)
    untiled = ScenePrior(types=(circle(1e-3, (3.0, 9.0)),))
    prepared, prior = prepare(image, prior=untiled, background="tiles")
    assert prior.background_tile == tile and prior.types == untiled.types
    np.testing.assert_array_equal(prepared, image)
    flat_image = _with_discs(0.4 + 0.05 * rng.standard_normal((128, 128)), 0.9).astype(np.float32)
    prepared, prior = prepare(flat_image)
    assert prior.background_tile == 0
    np.testing.assert_allclose(prepared, flat_image, atol=1e-6)
