"""Classical circle detectors from scikit-image, the benchmark's baselines.

Both are type-blind (they find discs only) and return detections in skyscene's coordinates:
``x`` the column and ``y`` the row, with pixel ``(r, c)`` centred at ``(c + 0.5, r + 0.5)``. scikit-image
reports centres as ``(row, col)`` *indices*, i.e. pixel-centre positions, so a centre at index
``(r, c)`` is the point ``(c + 0.5, r + 0.5)`` here.

* **Hough circle transform** (``hough_circles``): Canny edges, with hysteresis thresholds the larger of
  scikit-image's defaults (0.1, 0.2) and ``(2, 4) x`` the median gradient magnitude of the smoothed
  image -- most pixels are background, so that median is the noise's gradient level, and without this
  the edge map fills with noise at sd 0.2. Then every edge pixel votes for the
  centres at distance ``r`` for each integer radius in the prior's range (``hough_circle`` normalises a
  radius's votes by its circle's pixel count, so a peak value is the fraction of the circumference
  seen as edge); peaks above ``threshold`` are circles, and of circles with centres closer than the
  smallest radius only the strongest is kept (one object cannot hold two centres).
* **Laplacian-of-Gaussian blobs** (``log_blobs``): scale-space extrema of the scale-normalised LoG of
  the image's absolute deviation from its median, so bright and dark discs alike become bright blobs;
  a disc of radius ``r`` peaks at ``sigma = r / sqrt(2)``, the radius returned. A blob must exceed
  both ``threshold_rel`` of the strongest response and ``noise_factor`` times the pixel noise sd
  (estimated robustly from neighbouring-pixel differences, ``1.4826 MAD / sqrt 2``), so an image with
  nothing in it yields nothing rather than its strongest noise blobs.

Both are polarity-agnostic, like skyscene, which does not know whether objects are brighter or darker
than the background. Each detection is ``{"type": "circle", "x", "y", "size", "angle": 0,
"probability": 1, "score"}``: the classical detectors give no probability, so all are reported as
certain; ``score`` is the detector's own strength (Hough vote fraction, LoG response).
"""

from __future__ import annotations

import math

import numpy as np

HOUGH_THRESHOLD = 0.4
"""Smallest fraction of a circle's perimeter that must be edge pixels."""
CANNY_SIGMA = 2.0
LOG_THRESHOLD_REL = 0.25
"""Smallest LoG response, relative to the image's strongest."""
LOG_NOISE_FACTOR = 0.5
"""Smallest LoG response in units of the pixel noise sd (noise blobs reach ~0.3 of it at sigma >= 2)."""


def to_grey(image: np.ndarray) -> np.ndarray:
    """An ``(H, W)`` float image: grey as is, colour by the channels' mean."""
    image = np.asarray(image, np.float64)
    if image.ndim == 3:
        image = image.mean(axis=-1)
    if image.ndim != 2:
        raise ValueError(f"expected an (H, W) or (H, W, Ch) image, got shape {image.shape}")
    return image


def hough_circles(image: np.ndarray, radius_range: tuple[float, float], *, threshold: float = HOUGH_THRESHOLD,
                  canny_sigma: float = CANNY_SIGMA, max_circles: int | None = None) -> list[dict]:
    """Circles found by Canny edges and the circular Hough transform (module docstring).

    Parameters
    ----------
    image : ``(H, W)`` or ``(H, W, Ch)`` values in [0, 1].
    radius_range : ``(r_min, r_max)`` in pixels; every integer radius between them is tried.
    threshold : smallest vote fraction of a peak.
    canny_sigma : Gaussian smoothing of the edge detector (noise robustness vs. detail).
    max_circles : keep at most this many, strongest first.
    """
    from skimage.feature import canny
    from skimage.transform import hough_circle, hough_circle_peaks

    from scipy import ndimage

    radii = _radii(radius_range)
    grey = to_grey(image)
    smooth = ndimage.gaussian_filter(grey, canny_sigma)
    noise_gradient = float(np.median(np.hypot(ndimage.sobel(smooth, 0), ndimage.sobel(smooth, 1))))
    edges = canny(grey, sigma=canny_sigma, low_threshold=max(0.1, 2 * noise_gradient),
                  high_threshold=max(0.2, 4 * noise_gradient))
    if not edges.any():
        return []
    spaces = hough_circle(edges, radii)
    separation = max(2, int(math.floor(radii[0])))
    votes, cols, rows, found = hough_circle_peaks(
        spaces, radii, min_xdistance=separation, min_ydistance=separation, threshold=threshold,
        total_num_peaks=np.inf if max_circles is None else max_circles)
    return [_circle(c, r, rad, v) for v, c, r, rad in zip(votes, cols, rows, found)]


def log_blobs(image: np.ndarray, radius_range: tuple[float, float], *, threshold_rel: float = LOG_THRESHOLD_REL,
              noise_factor: float = LOG_NOISE_FACTOR, num_sigma: int = 10, overlap: float = 0.5) -> list[dict]:
    """Circles found as Laplacian-of-Gaussian blobs (``skimage.feature.blob_log``; module docstring).

    The LoG scales run over ``sigma in [r_min, r_max] / sqrt(2)``; ``overlap`` is blob_log's pruning
    of blobs overlapping by more than that fraction.
    """
    from scipy.ndimage import gaussian_laplace
    from skimage.feature import blob_log

    lo, hi = radius_range
    if not (0 < lo <= hi):
        raise ValueError(f"radius_range must satisfy 0 < min <= max, got {radius_range!r}")
    grey = to_grey(image)
    deviation = np.abs(grey - np.median(grey))
    blobs = blob_log(deviation, min_sigma=lo / math.sqrt(2), max_sigma=hi / math.sqrt(2), num_sigma=num_sigma,
                     threshold=noise_factor * noise_sd(grey), threshold_rel=threshold_rel, overlap=overlap)
    laplacians: dict[float, np.ndarray] = {}
    out = []
    for row, col, sigma in blobs:
        if sigma not in laplacians:
            laplacians[sigma] = gaussian_laplace(deviation, sigma)
        # the scale-normalised response at the blob, reported as its score
        response = -sigma * sigma * laplacians[sigma][int(row), int(col)]
        out.append(_circle(col, row, sigma * math.sqrt(2), response))
    return out


def noise_sd(grey: np.ndarray) -> float:
    """Robust pixel-noise sd: ``1.4826 * MAD(d) / sqrt(2)`` of horizontal neighbour differences ``d``
    (object edges are few, so the MAD ignores them)."""
    d = np.diff(grey, axis=1).reshape(-1)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))


def _radii(radius_range: tuple[float, float]) -> np.ndarray:
    lo, hi = radius_range
    if not (0 < lo <= hi):
        raise ValueError(f"radius_range must satisfy 0 < min <= max, got {radius_range!r}")
    return np.arange(max(1, math.floor(lo)), math.ceil(hi) + 1)


def _circle(col: float, row: float, radius: float, score: float) -> dict:
    return {"type": "circle", "x": float(col) + 0.5, "y": float(row) + 0.5, "size": float(radius),
            "angle": 0.0, "probability": 1.0, "score": float(score)}
