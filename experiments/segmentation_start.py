"""A data-driven starting scene for the detector's chains: one object per blob of the thresholded image.

Started empty, the reversible-jump chains build each object out of several births and then rarely merge
the pieces: on a 128 x 128 test scene, chains after 2500 iterations sat 600 nats below the true scene,
with the bright objects made of four or five overlapping fragments. The starting state does not change
what the chains converge to (warm-up is discarded), only how fast, so the chains start instead from a
rough segmentation:

1. smooth the (background-flattened) grey image with a Gaussian of sd 1 px, which divides the pixel
   noise sd ``sigma`` by ``2 sqrt(pi) ~ 3.5``;
2. mark pixels whose smoothed value differs from the background level (the median) by more than
   ``4 sigma / 3.5`` (either polarity: objects may be darker or brighter than the background);
3. every connected blob of at least the smallest allowed object's area becomes one object of the first
   type of the prior (the morph move changes types): at the blob's centroid, with the size whose area
   equals the blob's (``sqrt(area / pi)`` for a circle, ``sqrt(area) / 2`` for a square's half side),
   clipped to the prior's size range; blobs are put in front of one another in order of size (smaller in
   front) and at most half the slots are filled, so births stay possible.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from model.prior import ScenePrior
from model.scene import Scene, scene_from_lists

SMOOTHING_SD = 1.0
THRESHOLD_SIGMA = 4.0


def segmentation_scene(image: np.ndarray, prior: ScenePrior, noise_sd: float) -> Scene:
    """The starting scene for ``image`` (module docstring); ``noise_sd`` is the image's pixel-noise sd."""
    grey = np.asarray(image, np.float64)
    if grey.ndim == 3:
        grey = grey.mean(axis=-1)
    smooth = ndimage.gaussian_filter(grey, SMOOTHING_SD)
    level = float(np.median(smooth))
    threshold = THRESHOLD_SIGMA * noise_sd / (2.0 * math.sqrt(math.pi) * SMOOTHING_SD)
    first = prior.types[0]
    lo, hi = first.size_range
    min_area = math.pi * lo * lo if first.name == "circle" else 4.0 * lo * lo
    objects = []
    for sign in (1.0, -1.0):
        labels, count = ndimage.label(sign * (smooth - level) > threshold)
        if count == 0:
            continue
        index = np.arange(1, count + 1)
        areas = ndimage.sum_labels(np.ones_like(grey), labels, index)
        centres = ndimage.center_of_mass(np.ones_like(grey), labels, index)
        for area, (row, col) in zip(areas, centres):
            if area >= min_area:
                size = math.sqrt(area / math.pi) if first.name == "circle" else math.sqrt(area) / 2.0
                objects.append((float(area), col + 0.5, row + 0.5, float(np.clip(size, lo, hi))))
    objects.sort()  # smaller blobs first, i.e. in front
    objects = objects[: max(0, prior.capacity // 2)]
    k = len(objects)
    h, w = grey.shape
    return scene_from_lists(
        prior.capacity, kind=[0] * k,
        x=[min(max(o[1], 0.0), w - 1e-3) for o in objects], y=[min(max(o[2], 0.0), h - 1e-3) for o in objects],
        size=[o[3] for o in objects], depth=[(i + 0.5) / max(k, 1) for i in range(k)])
