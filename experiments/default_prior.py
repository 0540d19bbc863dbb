"""Defaults for ``skyscene detect`` that work without tuning: a prior scaled to the image, and its background model.

A user who runs ``skyscene detect photo.png`` gives no prior. The defaults here are chosen from the image's
size and from two robust statistics of its pixels, never from its objects.

**Sizes.** With ``s = min(H, W)`` every type's size range is ``[max(2.5, s / 64), s / 8]`` pixels (a circle's
radius, a square's half side): an object at least ~5 pixels across (smaller ones are indistinguishable from
noise clusters) and at most a quarter of the short side across. The upper bound also sets the window of the
likelihood engine, so it is kept no larger than needed.

**Counts.** Objects of each of the ``M`` types form a Poisson process; the rates are chosen so that objects
are expected to cover a quarter of the image:

    Lambda |B| = 0.25 H W / (pi r_mid^2),   r_mid = (r_lo + r_hi) / 2,   lambda_m = Lambda / M,

and the slot capacity is ``clip(2 Lambda |B| + 16, 16, 128)`` -- far enough above the prior mean that the
truncation never binds for a plausible scene (hits are reported by the kernel, never silent).

**Appearance.** Every object's pixel mean and variance have the conjugate prior
``s2 ~ InvGamma(2, 0.05^2)``, ``mu | s2 ~ N(0.5, s2 / kappa)`` with ``kappa = 0.05^2 / 0.3^2``: the prior mean
of the noise variance is ``0.05^2`` (8-bit photographs and the benchmark's noise levels 0.02-0.2 lie within a
factor 4 of that sd, and the inverse-gamma's ``s2^-3`` tail lets the data overrule it at any object size
that matters), and at that variance an object's colour has a prior sd of 0.3 around mid-grey, i.e. spans
[0, 1]. The prior deliberately does not depend on the image's pixels: the prior's numbers are compile-time
constants of the sampler, so every image of one shape gets the same compiled code (``noise_sd`` is still
reported in the background estimate).

**Background: a sigma-clipped mesh estimate** (subtracted before inference with ``--background flatten``;
it also decides whether the background is flat and measures ``tau``, below). Real photographs have slowly
varying backgrounds (the coins photograph is lit unevenly); the collapsed likelihood's background component
has one mean, so an uneven background would be explained by spurious objects. We estimate the smooth
background as SExtractor does (Bertin & Arnouts 1996, §3.1): the image is cut into meshes of side
``s / 4`` (at least 16 px; as wide as the largest object the prior allows); in each mesh the pixel values are
clipped iteratively at ``median +- 3 sd`` until stable, and the mesh's background is the mode estimate
``2.5 median - 1.5 mean`` when the clipped distribution is nearly symmetric (``|mean - median| < 0.3 sd``),
else the median (a crowded mesh). A 3x3 median filter over the mesh grid replaces meshes dominated by an
object, and a bicubic spline through the mesh centres gives the background ``b(p)`` at every pixel. In a
crowded photograph (the coins cover a third of the picture) clipping alone leaves the meshes biased
towards the objects, so, as in SExtractor's second pass, pixels more than 3 clipped sd from the current
background (either polarity), grown by 2 pixels, are masked and the meshes re-estimated from the rest
(three passes; a mesh left with under 20% of its pixels takes its neighbours' mean). A background
whose spread over the image is within ``FLAT_SIGNIFICANCE`` sds of one mesh's own estimation noise is
flat: it is taken as the constant level (the spline through noisy mesh values only adds structure, up to
0.3 noise sd in a corner of a flat sd-0.2 benchmark scene, where the chains then kept a spurious object).
The image passed to the sampler is

    y'(p) = y(p) - b(p) + median_p b(p),

the original with its background flattened at its typical level. On an image whose background is already
flat, ``b`` is constant up to ~0.05 noise sd (each mesh has hundreds of pixels), so ``y' ~ y``.

**Likelihood power: a correlated residual is not white noise.** The flattened coins photograph's
background still varies with sd 0.045 (three times its pixel noise 0.016, from neighbour differences), and
that residual texture is correlated over tens to hundreds of pixels. Under the iid pixel likelihood a
background-coloured disc on a smooth patch then gains hundreds of nats (it explains its pixels with a
smaller variance and a shifted mean), and the chains filled every slot with such discs. A finer mesh does
not cure it: meshes half as wide (38 px) masked 46% of the coins image as objects (texture included)
instead of 24% and found 22 coins with 10 false positives; meshes of 16-24 px remove some large-scale
residual but mask more of the texture as objects, and random discs still gained up to 50-75 nats.
What is wrong is the iid assumption, so the default prior raises the likelihood to the power
``beta = 1 / tau`` (``ScenePrior.likelihood_power``, a coarsened posterior in the sense of Miller & Dunson 2019),
``tau`` the residual's correlation area at the smallest object's scale (``correlation_area``): then ``n`` correlated
pixels count as ``n / tau`` independent ones. White noise gives ``tau ~ 1`` and the exact likelihood
(``likelihood_power``: below ``CORRELATION_LIMIT`` nothing changes), so the synthetic benchmark is unaffected;
the coins photograph gives ``tau ~ 69`` (block side 9 px). (The residual is correlated further than that --
``tau`` is ~185 at 14 px -- but coarsening by the larger area made the weakest coins' evidence, ~13 nats left
out one at a time, smaller than an object's prior cost, ~14 nats, and the chains kept 5-15 of the 24.)

**Background tiles: the varying background inside the likelihood.** Flattening leaves real background
structure behind (the coins photograph's false-positive discs sat on patches 0.03-0.12, 2-7 noise sd, off
the flattened level), and one background component with one mean and variance for all of it is the model
defect: any homogeneous dark patch gains by being split off as an "object". So where the mesh estimate
finds a varying background (not ``flat``), ``skyscene detect``'s default prior cuts the image into a fixed
grid of background tiles of side ``background_tile_size`` = ``ceil(r_hi)`` = ``s / 8`` (the largest
object's radius), each tile's background pixels a collapsed NIG component of their own with this same
prior (``ScenePrior.background_tile``, ``model.render``), and passes the image flattened: the background
is the smooth mesh surface plus one constant level per tile. The likelihood power is still ``1 / tau`` of
the mesh residual. Measured on the coins photograph (23:00 UTC, load 3-5,
default chains/warm-up/draws, seed 0 unless said; found / false positives at p >= 0.5):

    one background, flattened (before)       23 / 8
    tiles 38 px, flattened, tau of tiles 45  23 / 6
    tiles 19 px, flattened, tau of tiles 22  22 / 6   (and 2.3x slower: ~340 tiles)
    tiles 38 px, flattened, tau 69           23 / 2
    tiles 38 px, not flattened, tau 69       23 / 1;  seed 1: 22 / 2 (one background: 19 / 18);  seed 2: 22 / 4
    tiles 26 px, not flattened, tau 69       22 / 4   (1.9x slower)

(the fifth row, through ``python -m experiments.coins``: 22 / 3 in 198 s at load ~4, with another
engineer's candidate-fit changes in the tree; on session 9's final code, quiet: 24 / 2 in 88-93 s, seeds 1
and 2: 22 / 2 and 22 / 4). Tiles cost ~10-30% more time per run at 38 px (the greedy start's one-hot over
``capacity + T`` components, the windows' per-tile sums).

Why the tiles alone left false positives: a tile's background has one level, but the photograph's
background falls by up to 0.06 (3 noise sd) across one 38-px tile near the top, where the light falls off.
The false positives were large discs (radius 19-37) *behind* the coins whose visible part is the darker
side of the gaps of two to four tiles: splitting each tile's background into a brighter and a darker part
gained 4-8 nats of (coarsened) likelihood per disc, and the count posterior carried ~6 such discs besides
the 24 coins (count mean 30.5). Subtracting the mesh surface first takes the gradient out of the tiles:
re-scored on three posterior draws of the unflattened model (each object left out in turn), the coins'
own gains stay 27-137 nats (changes -2..+13) while the background discs' that gained over 4 nats fall by
5-14 nats, to -7..+3. On the final code (``python -m
experiments.coins --seed S``, load 4-7): tiles on the image as it is 24 / 2, 24 / 3, 24 / 5 for seeds 0,
1, 2 (count mean 30.5, 30.4, 30.8; 227, 147, 151 s); flattened and tiled (the default) 24 / 0, 24 / 1,
24 / 0 (count mean 26.5, 28.4, 25.7; 168, 187, 139 s: no slower, within the load's noise). Seed 1's one false
positive is a disc at the right border over the photograph's brighter edge band. (The session-9 row
"tiles 38 px, flattened, tau 69: 23 / 2" above was measured before the candidate-fit and occlusion
changes of that session.)

A flat background (every synthetic benchmark scene: ``estimate_background`` finds all 40 flat) keeps one
background component, whose flattening is the identity, so the benchmark and the cold start are unchanged.
Not chosen: tiles always (on a flat background they only add parameters); a linear mean per tile (NIG
Bayesian regression on ``(1, x, y)``: ten statistics per tile in the window engine instead of three), which
in the same re-scoring also sent the background discs to -17..+1 nats but took up to 33 nats from coins
near tile corners; the mesh surface subtracted first does the same job with no change to the likelihood
engine.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

from model.appearance import NormalInverseGamma
from model.prior import ScenePrior
from model.shapes import BUILTIN_TYPES, ObjectType

DEFAULT_TYPES = ("circle", "square")
COVERED_FRACTION = 0.25
"""Prior expected fraction of the image covered by objects."""
COLOUR_SD = 0.3
"""Prior sd of an object's mean colour at the typical noise variance."""
TYPICAL_NOISE_SD = 0.05
"""Prior mean noise sd of the appearance prior."""
MIN_NOISE_SD = 2e-3
"""Floor of the noise estimate (half an 8-bit grey level): a noise-free image would give 0."""
CLIP_SIGMA = 3.0
CLIP_ITERATIONS = 10
MASK_ITERATIONS = 3
"""Passes of masking object pixels and re-estimating the meshes."""
MASK_DILATION = 2
"""Pixels by which the object mask is grown (objects' soft edges)."""
MIN_MESH_FRACTION = 0.2
"""A mesh with fewer unmasked pixels than this fraction takes its neighbours' value."""
MODE_SD_FACTOR = 2.14
"""sd of a mesh's mode estimate ``2.5 median - 1.5 mean`` of ``n`` Gaussian pixels, in units of
``sigma / sqrt(n)`` (``sqrt(6.25 pi/2 + 2.25 - 7.5)``: median and mean correlate by ``sqrt(2/pi)``)."""
FLAT_SIGNIFICANCE = 3.0
"""The background is taken as flat (constant) unless its spread over the image exceeds this many sds of a
single mesh estimate, ``MODE_SD_FACTOR sigma / mesh``."""
MIN_BLOCKS = 100
"""Fewest object-free blocks from which ``correlation_area`` measures a block variance (relative standard
error of the robust variance ~ 0.17)."""
CORRELATION_LIMIT = 3.0
"""A residual correlation area below this is taken for white noise (``likelihood_power`` 1): the robust
block variance from ``MIN_BLOCKS`` blocks has a relative standard error of ~0.25, and faint objects the
mask misses add to it; on the detection benchmark's 40 white-noise scenes the estimate reaches 1.8."""


class BackgroundEstimate(NamedTuple):
    """A smooth background estimate of a grey image.

    background : (H, W) the background ``b(p)``.
    level : ``median_p b(p)``, the level the flattened image keeps.
    noise_sd : robust pixel-noise sd ``sigma``.
    mesh : the mesh side in pixels.
    masked : (H, W) bool, the pixels the last pass left out as objects' (None if not estimated).
    flat : whether the meshes differ no more than their own estimation noise (``background`` is then the
        constant level).
    """

    background: np.ndarray
    level: float
    noise_sd: float
    mesh: int
    masked: np.ndarray | None = None
    flat: bool = False


def size_range(shape: tuple[int, int]) -> tuple[float, float]:
    """``(max(2.5, s / 64), s / 8)`` with ``s = min(H, W)``: the default range of every size parameter."""
    side = float(min(shape[:2]))
    return max(2.5, side / 64.0), max(side / 8.0, 3.0)


def expected_count(shape: tuple[int, int]) -> float:
    """``Lambda |B| = 0.25 H W / (pi r_mid^2)``: objects cover a quarter of the image on average."""
    lo, hi = size_range(shape)
    r_mid = 0.5 * (lo + hi)
    return COVERED_FRACTION * shape[0] * shape[1] / (math.pi * r_mid * r_mid)


def default_capacity(shape: tuple[int, int]) -> int:
    """``clip(2 Lambda |B| + 16, 16, 128)`` slots."""
    return int(np.clip(round(2.0 * expected_count(shape) + 16), 16, 128))


def noise_sd(image: np.ndarray) -> float:
    """Robust noise sd ``1.4826 MAD(d) / sqrt(2)`` of horizontal and vertical neighbour differences ``d``
    (channels pooled); floored at ``MIN_NOISE_SD``."""
    grey = _as_channels(image)
    diffs = np.concatenate([np.diff(grey, axis=1).reshape(-1), np.diff(grey, axis=0).reshape(-1)])
    mad = np.median(np.abs(diffs - np.median(diffs)))
    return float(max(1.4826 * mad / math.sqrt(2.0), MIN_NOISE_SD))


def object_types(names: Sequence[str], shape: tuple[int, int]) -> tuple[ObjectType, ...]:
    """The named built-in types with the default sizes and rates (module docstring).

    Raises ``ValueError`` for an unknown or repeated name.
    """
    names = [n.strip() for n in names]
    if not names or any(not n for n in names):
        raise ValueError("types: give at least one type name, e.g. circle,square")
    unknown = [n for n in names if n not in BUILTIN_TYPES]
    if unknown:
        raise ValueError(f"types: unknown type(s) {unknown}; known: {sorted(BUILTIN_TYPES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"types: repeated type name in {names}")
    rate = expected_count(shape) / (shape[0] * shape[1]) / len(names)
    sizes = size_range(shape)
    made = []
    for name in names:
        factory = BUILTIN_TYPES[name]
        made.append(factory(rate, sizes, sizes) if name in ("rectangle", "ellipse") else factory(rate, sizes))
    return tuple(made)


def appearance_prior(noise: float = TYPICAL_NOISE_SD, mean: float = 0.5) -> NormalInverseGamma:
    """``s2 ~ InvGamma(2, sigma^2)``, ``mu | s2 ~ N(mean, s2 / kappa)``, ``kappa = sigma^2 / 0.3^2``."""
    variance = noise * noise
    return NormalInverseGamma(mean=float(mean), kappa=float(variance / COLOUR_SD ** 2), alpha=2.0,
                              beta=float(variance))


def default_prior(shape: tuple[int, int], types: Sequence[str] = DEFAULT_TYPES) -> ScenePrior:
    """The default prior for an image of ``shape = (H, W)`` (module docstring): sizes, rates and capacity
    scaled to the image, the same appearance prior for the objects and the (flattened) background."""
    shape = tuple(int(s) for s in shape[:2])
    appearance = appearance_prior()
    return ScenePrior(types=object_types(types, shape), appearance=appearance, background=appearance,
                      capacity=default_capacity(shape))


def background_tile_size(shape: tuple[int, int]) -> int:
    """Side of the default background tiles (``ScenePrior.background_tile``): ``ceil(r_hi)`` = ``s / 8``, the
    largest object's radius (module docstring, "Background tiles")."""
    return int(math.ceil(size_range(shape)[1]))


def mesh_size(shape: tuple[int, int]) -> int:
    """Mesh side ``max(16, ceil(2 r_hi))`` = ``s / 4``: about four meshes along the short side, each as wide
    as the largest object the prior allows (typical objects are much smaller, so most meshes are mostly
    background; the 3x3 median filter takes care of the others)."""
    lo, hi = size_range(shape)
    return int(max(16, math.ceil(2 * hi)))


def estimate_background(image: np.ndarray, mesh: int | None = None) -> BackgroundEstimate:
    """The sigma-clipped mesh background of ``image`` with object masking (module docstring); colour
    images use their grey mean."""
    grey = _as_channels(image).mean(axis=-1).astype(np.float64)
    h, w = grey.shape
    mesh = mesh_size((h, w)) if mesh is None else int(mesh)
    rows, cols = max(1, round(h / mesh)), max(1, round(w / mesh))
    row_edges = np.linspace(0, h, rows + 1).round().astype(int)
    col_edges = np.linspace(0, w, cols + 1).round().astype(int)
    masked = np.zeros((h, w), bool)
    for _ in range(MASK_ITERATIONS + 1):
        grid = _mesh_grid(grey, masked, row_edges, col_edges)
        background = _interpolate(grid, row_edges, col_edges, (h, w))
        residual = grey - background
        # pixels far from the current background (either polarity) belong to objects: leave them out of
        # the next pass; the spread is the clipped sd of the residual, so background texture is not masked
        spread = _clipped_sd(residual[~masked])
        masked = ndimage.binary_dilation(np.abs(residual) > CLIP_SIGMA * spread, iterations=MASK_DILATION)
    noise = noise_sd(image)
    flat = bool(np.std(background) < FLAT_SIGNIFICANCE * MODE_SD_FACTOR * noise / mesh)
    if flat:
        # the meshes differ no more than their own estimation noise: the background is flat, and the
        # spline through noisy mesh values would only add structure (worst at the corners, where its end
        # segments continue the noise's gradients: 0.3 noise sd over 15 x 15 px on a flat sd-0.2 scene)
        background = np.full_like(background, np.median(background))
    return BackgroundEstimate(background=background.astype(np.float32), level=float(np.median(background)),
                              noise_sd=noise, mesh=mesh, masked=masked, flat=flat)


def _mesh_grid(grey: np.ndarray, masked: np.ndarray, row_edges: np.ndarray, col_edges: np.ndarray) -> np.ndarray:
    """Per mesh, the clipped mode of its unmasked pixels (NaN when fewer than ``MIN_MESH_FRACTION`` are
    left), holes filled from their neighbours, then the 3x3 median filter."""
    rows, cols = len(row_edges) - 1, len(col_edges) - 1
    grid = np.full((rows, cols), np.nan)
    for i in range(rows):
        for j in range(cols):
            block = (slice(row_edges[i], row_edges[i + 1]), slice(col_edges[j], col_edges[j + 1]))
            values = grey[block][~masked[block]]
            if values.size >= MIN_MESH_FRACTION * grey[block].size:
                grid[i, j] = _clipped_mode(values)
    if np.all(np.isnan(grid)):
        grid[:] = _clipped_mode(grey)
    while np.any(np.isnan(grid)):
        # a mesh covered by objects takes the mean of its estimated neighbours
        padded = np.pad(grid, 1, constant_values=np.nan)
        stack = np.stack([padded[1 + di:1 + di + rows, 1 + dj:1 + dj + cols]
                          for di in (-1, 0, 1) for dj in (-1, 0, 1)])
        counts = np.sum(~np.isnan(stack), axis=0)
        fill = np.where(counts > 0, np.nansum(stack, axis=0) / np.maximum(counts, 1), np.nan)
        grid = np.where(np.isnan(grid), fill, grid)
    if rows >= 3 or cols >= 3:
        # odd reflection continues a gradient past the border, so the filter leaves a plane unchanged
        padded = np.pad(grid, 1, mode="reflect", reflect_type="odd") if min(rows, cols) >= 2 else grid
        filtered = ndimage.median_filter(padded, size=(min(3, rows), min(3, cols)), mode="nearest")
        grid = filtered[1:-1, 1:-1] if padded is not grid else filtered
    return grid


def _sigma_clipped(values: np.ndarray) -> np.ndarray:
    """``values`` (flattened) after iterative ``CLIP_SIGMA``-sd clipping around the median."""
    v = values.reshape(-1)
    for _ in range(CLIP_ITERATIONS):
        med, sd = np.median(v), v.std()
        kept = v[np.abs(v - med) <= CLIP_SIGMA * sd]
        if kept.size == v.size or kept.size < 3:
            break
        v = kept
    return v


def _clipped_sd(values: np.ndarray) -> float:
    """sd of ``values`` after iterative 3-sd clipping around the median."""
    return float(max(_sigma_clipped(values).std(), MIN_NOISE_SD))


def flatten_background(image: np.ndarray, estimate: BackgroundEstimate | None = None
                       ) -> tuple[np.ndarray, BackgroundEstimate]:
    """``y' = y - b + median(b)`` (every channel), float32, and the estimate used."""
    estimate = estimate_background(image) if estimate is None else estimate
    shift = estimate.background - estimate.level
    if image.ndim == 3:
        shift = shift[..., None]
    return (np.asarray(image, np.float32) - shift).astype(np.float32), estimate


def correlation_area(image: np.ndarray, estimate: BackgroundEstimate | None = None) -> float:
    """``tau``: how many pixels of the background residual count as one independent pixel, at the scale of
    the smallest object.

    With the residual ``r = y - b`` (grey mean of the channels) cut into ``k x k`` blocks,
    ``k = round(2 r_lo)`` (the smallest object's diameter, ``size_range``), and the blocks holding a masked
    (object) pixel left out,

        tau = k^2 Var(block means of r) / Var(r),

    both variances robust (``(1.4826 MAD)^2``, so residual objects the mask missed do not count). For iid
    noise ``Var(mean of k^2 pixels) = Var(r) / k^2`` and ``tau = 1``; for a residual correlated over
    ``A`` pixels ``tau`` grows with ``k`` up to ``~A``, and an object of ``k^2`` pixels carries the
    evidence of ``k^2 / tau`` independent ones. Measured at the smallest object's scale, ``tau`` is what
    every object's evidence is at least overcounted by (larger objects' more, if the correlation reaches
    further), and it can be measured between the objects of a crowded image. 1 when fewer than
    ``MIN_BLOCKS`` object-free blocks remain (nothing to measure).
    """
    grey = _as_channels(image).mean(axis=-1).astype(np.float64)
    estimate = estimate_background(image) if estimate is None else estimate
    h, w = grey.shape
    k = max(2, int(round(2.0 * size_range((h, w))[0])))
    rows, cols = h // k, w // k
    if rows * cols < MIN_BLOCKS:
        return 1.0
    blocks = _blocks(grey - estimate.background, k, rows, cols)
    if estimate.masked is not None:
        blocks = blocks[~_blocks(estimate.masked, k, rows, cols).any(axis=1)]
    pixel_var = _robust_variance(blocks.reshape(-1)) if blocks.shape[0] >= MIN_BLOCKS else 0.0
    if pixel_var <= 0:
        return 1.0
    return float(max(k * k * _robust_variance(blocks.mean(axis=1)) / pixel_var, 1e-6))


def _blocks(values: np.ndarray, k: int, rows: int, cols: int) -> np.ndarray:
    """``(rows * cols, k * k)``: the top-left ``rows x cols`` grid of ``k x k`` blocks of ``values``."""
    cut = values[:rows * k, :cols * k]
    return cut.reshape(rows, k, cols, k).transpose(0, 2, 1, 3).reshape(rows * cols, k * k)


def likelihood_power(tau: float) -> float:
    """The likelihood power ``beta`` of the default prior (``ScenePrior.likelihood_power``) for a residual
    correlation area ``tau`` (``correlation_area``): ``1 / tau`` -- the iid pixel likelihood raised to
    ``1 / tau`` counts each object's evidence once per independent pixel (a coarsened posterior, Miller &
    Dunson 2019) -- when ``tau >= CORRELATION_LIMIT``, else 1 (white noise: the exact likelihood)."""
    return 1.0 if not tau >= CORRELATION_LIMIT else float(1.0 / tau)


def _robust_variance(values: np.ndarray) -> float:
    """``(1.4826 MAD)^2``: a Gaussian's variance, robust to a minority of outliers."""
    return float((1.4826 * np.median(np.abs(values - np.median(values)))) ** 2)


def _clipped_mode(values: np.ndarray) -> float:
    """SExtractor's mesh background: iterative 3-sd clipping around the median, then the mode estimate."""
    v = _sigma_clipped(values)
    med, mean, sd = float(np.median(v)), float(v.mean()), float(v.std())
    if sd == 0 or abs(mean - med) < 0.3 * sd:
        return 2.5 * med - 1.5 * mean
    return med


def _interpolate(grid: np.ndarray, row_edges: np.ndarray, col_edges: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bicubic (or lower-order, for few meshes) interpolating spline through the mesh centres, evaluated
    at every pixel centre; its end polynomials continue to the image border (a gradient stays a gradient)."""
    h, w = shape
    rc = 0.5 * (row_edges[:-1] + row_edges[1:])
    cc = 0.5 * (col_edges[:-1] + col_edges[1:])
    pr = np.arange(h) + 0.5
    pc = np.arange(w) + 0.5
    if len(rc) == 1 and len(cc) == 1:
        return np.full(shape, grid[0, 0])
    if len(rc) == 1:
        return np.broadcast_to(np.interp(pc, cc, grid[0]), shape).copy()
    if len(cc) == 1:
        return np.broadcast_to(np.interp(pr, rc, grid[:, 0])[:, None], shape).copy()
    # one ring of virtual meshes beyond the border (odd reflection: the gradient continues), so every
    # pixel lies between mesh centres and nothing is extrapolated
    grid = np.pad(grid, 1, mode="reflect", reflect_type="odd")
    rc = np.concatenate([[2 * rc[0] - rc[1]], rc, [2 * rc[-1] - rc[-2]]])
    cc = np.concatenate([[2 * cc[0] - cc[1]], cc, [2 * cc[-1] - cc[-2]]])
    spline = RectBivariateSpline(rc, cc, grid, kx=min(3, len(rc) - 1), ky=min(3, len(cc) - 1))
    return spline(pr, pc)


def _as_channels(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image, np.float64)
    return image[..., None] if image.ndim == 2 else image
