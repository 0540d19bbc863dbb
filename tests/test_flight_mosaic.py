"""The world mosaic (``kernels.flight_mosaic``): exact values and counts for a known world and path, the
footprint of a turned frame, the equalised noise's variance; the moment mosaic's sums for a known world and
path, its likelihood against the frames' under the nearest-world-pixel assignment, and the homogeneity
test's level."""

from __future__ import annotations

import math

import jax
import numpy as np

from kernels.flight_mosaic import (Mosaic, equalise_noise, flight_moments, flight_mosaic, frame_noise_sd,
                                   homogeneous_moments, mosaic_scene_to_world)
from model.flight import Pose, frame_pixel_world_points, in_frame
from model.pixel_moments import PixelMoments
from model.prior import ScenePrior
from model.render import log_likelihood, owner_map
from model.scene import scene_from_lists
from model.shapes import circle, square
from scene_cases import _nig64


def test_mosaic_of_integer_shifts_reproduces_the_world_image_and_counts():
    """Frames cut from one world image at integer offsets (heading 0): the mosaic is that image on the union
    of the cuts, exactly, and the count is how many cuts hold each world pixel."""
    rng = np.random.default_rng(0)
    world = rng.random((30, 40)).astype(np.float32)
    h, w = 12, 16
    offsets = [(0, 0), (3, 2), (7, 5), (20, 11)]  # (column, row) of each frame's top-left world pixel
    frames = np.stack([world[r:r + h, c:c + w] for c, r in offsets])
    # frame 0's centre sits at world (W/2, H/2) when its top-left corner is the world origin
    poses = np.array([[c + w / 2, r + h / 2, 0.0] for c, r in offsets], np.float32)
    mosaic = flight_mosaic(frames, poses)
    assert mosaic.origin == (0, 0)
    expected_count = np.zeros((30, 40), int)
    for c, r in offsets:
        expected_count[r:r + h, c:c + w] += 1
    hm, wm = mosaic.count.shape
    np.testing.assert_array_equal(mosaic.count, expected_count[:hm, :wm])
    seen = mosaic.count > 0
    np.testing.assert_allclose(mosaic.image[seen], world[:hm, :wm][seen], rtol=0, atol=1e-6)


def test_mosaic_of_a_turned_frame_covers_exactly_its_footprint():
    """A constant frame at a turned, sub-pixel pose: count 1 exactly at the world pixels whose centre lies
    in the frame (``model.flight.in_frame``), value the constant there."""
    h, w = 20, 24
    pose = np.array([[31.3, -4.6, 0.4]], np.float32)
    mosaic = flight_mosaic(np.full((1, h, w), 0.25, np.float32), pose)
    x0, y0 = mosaic.origin
    gx, gy = np.meshgrid(np.arange(mosaic.count.shape[1]) + x0 + 0.5, np.arange(mosaic.count.shape[0]) + y0 + 0.5)
    inside = np.asarray(in_frame(Pose(*pose[0]), (h, w), gx.astype(np.float32), gy.astype(np.float32)))
    np.testing.assert_array_equal(mosaic.count, inside.astype(int))
    np.testing.assert_allclose(mosaic.image[inside], 0.25)
    assert abs(inside.sum() - h * w) < 2 * (h + w)  # a rotated rectangle of area H W on the unit grid


def test_equalised_noise_has_one_frames_variance_everywhere():
    """Pixels that are means of 1, 4 and 30 frames (noise sd ``sd / sqrt(n)``) and unseen ones: after
    ``equalise_noise`` every group's sample variance is ``sd^2`` within 4 standard errors
    (``sd^2 sqrt(2 / (n - 1))`` for ``n`` Gaussian pixels) and its mean the image's (unseen: the median)."""
    sd = 0.02
    count = np.repeat(np.array([0, 1, 4, 30]), 5000).reshape(80, 250)
    noise = np.random.default_rng(2).standard_normal(count.shape) * sd / np.sqrt(np.maximum(count, 1))
    image = np.where(count > 0, 0.3 + noise, 0.0).astype(np.float32)
    out = equalise_noise(jax.random.PRNGKey(1), Mosaic(image, count, (0, 0)), sd)
    for n in (0, 1, 4, 30):
        values = out[count == n].astype(np.float64)
        target = sd ** 2
        assert abs(values.var(ddof=1) - target) < 4 * target * math.sqrt(2.0 / (values.size - 1)), (n, values.var())
        assert abs(values.mean() - 0.3) < 4 * sd / math.sqrt(values.size), (n, values.mean())


def test_frame_noise_sd_and_world_translation():
    """The MAD estimate of white noise's sd within 3%; a mosaic scene moved by the origin."""
    rng = np.random.default_rng(3)
    frames = 0.5 + 0.03 * rng.standard_normal((4, 64, 64))
    assert abs(frame_noise_sd(frames) / 0.03 - 1) < 0.03
    scene = scene_from_lists(4, [0, 1], [1.5, 10.0], [2.5, 3.0], [3.0, 4.0])
    moved = mosaic_scene_to_world(scene, (-7, 12))
    np.testing.assert_allclose(np.asarray(moved.x)[:2], [-5.5, 3.0])
    np.testing.assert_allclose(np.asarray(moved.y)[:2], [14.5, 15.0])
    np.testing.assert_array_equal(np.asarray(moved.size), np.asarray(scene.size))


def test_moment_mosaic_of_integer_shifts_sums_the_frames():
    """Frames cut from one world image at integer offsets: each world pixel's count is the number of cuts
    holding it and its sums are ``count (y - c)`` and ``count (y - c)^2``."""
    rng = np.random.default_rng(0)
    world = rng.random((30, 40)).astype(np.float32)
    h, w = 12, 16
    offsets = [(0, 0), (3, 2), (7, 5), (20, 11)]
    frames = np.stack([world[r:r + h, c:c + w] for c, r in offsets])
    poses = np.array([[c + w / 2, r + h / 2, 0.0] for c, r in offsets], np.float32)
    moments, origin = flight_moments(frames, poses, 0.5)
    assert origin == (0, 0)
    expected = np.zeros((30, 40))
    for c, r in offsets:
        expected[r:r + h, c:c + w] += 1
    hm, wm = moments.count.shape
    expected = expected[:hm, :wm]
    z = world[:hm, :wm] - 0.5
    np.testing.assert_array_equal(moments.count, expected)
    np.testing.assert_allclose(moments.s1[..., 0], expected * z, atol=1e-5)
    np.testing.assert_allclose(moments.s2[..., 0], expected * z * z, atol=1e-5)


def test_moment_likelihood_is_the_frames_likelihood_under_the_nearest_world_pixel():
    """Three frames at turned, sub-pixel poses: every frame pixel lands once, and the scene's likelihood of the
    moments equals the float64 NIG likelihood of the frame pixels, each owned by the owner of the world pixel
    holding its centre."""
    prior = ScenePrior(types=(circle(1e-3, (3.0, 6.0)), square(1e-3, (3.0, 5.0))), capacity=4)
    h, w = 14, 18
    rng = np.random.default_rng(5)
    frames = rng.uniform(0.1, 0.9, (3, h, w)).astype(np.float32)
    poses = np.array([[9.0, 7.0, 0.0], [11.3, 8.6, 0.15], [13.7, 6.2, -0.3]], np.float32)
    moments, (x0, y0) = flight_moments(frames, poses, prior.centre)
    assert float(np.sum(moments.count)) == frames.size
    world = scene_from_lists(4, [0, 1], [10.2, 15.1], [7.7, 9.4], [4.2, 3.5], angle=[0.0, 0.4])
    local = mosaic_scene_to_world(world, (-x0, -y0))
    owner = np.asarray(owner_map(prior, local, moments.count.shape))
    sums = {}
    for t in range(3):
        wx, wy = (np.asarray(v) for v in frame_pixel_world_points(Pose(*poses[t]), (h, w)))
        cell_owner = owner[np.floor(wy).astype(int) - y0, np.floor(wx).astype(int) - x0]
        for k, y in zip(cell_owner.reshape(-1), frames[t].astype(np.float64).reshape(-1)):
            n, s1, s2 = sums.get(int(k), (0, 0.0, 0.0))
            sums[int(k)] = (n + 1, s1 + y, s2 + y * y)
    reference = sum(_nig64(n, s1, s2, prior.appearance if k < prior.capacity else prior.background)
                    for k, (n, s1, s2) in sums.items())
    observed = PixelMoments(*(jax.numpy.asarray(a) for a in moments))
    assert abs(float(log_likelihood(prior, local, observed)) - reference) < 1e-5 * abs(reference) + 1e-2


def test_homogeneity_test_drops_its_level_of_pure_noise_and_mixed_pixels():
    """Pure-noise world pixels of 2, 5 and 30 observations are dropped at the test's level (within 4
    binomial standard errors); a pixel mixing two values is dropped; one observation is always kept."""
    sd, level, size = 0.02, 0.05, 20000
    rng = np.random.default_rng(6)
    for n in (2, 5, 30):
        y = 0.4 + sd * rng.standard_normal((size, n)) - 0.5
        moments = PixelMoments(np.full((1, size), n, np.float32), y.sum(1)[None, :, None].astype(np.float32),
                               (y * y).sum(1)[None, :, None].astype(np.float32))
        dropped = float(np.mean(homogeneous_moments(moments, sd, level).count == 0))
        assert abs(dropped - level) < 4 * math.sqrt(level * (1 - level) / size), (n, dropped)
    mixed = np.array([0.2] * 10 + [0.8] * 10) - 0.5
    one = PixelMoments(np.array([[20.0, 1.0]], np.float32), np.array([[[mixed.sum()], [0.3]]], np.float32),
                       np.array([[[np.sum(mixed ** 2)], [0.09]]], np.float32))
    np.testing.assert_array_equal(homogeneous_moments(one, sd).count, [[0.0, 1.0]])
