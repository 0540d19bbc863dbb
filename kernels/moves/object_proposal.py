"""A data-driven proposal density for ONE whole object, fitted to the image once (births and replace moves).

Uniform births (``birth_death``) build an object out of several rough pieces that the chain then rarely
merges: started empty on 128 x 128 scenes, chains stayed hundreds of nats below the true scene with each
object covered by 3-5 fragments. This module instead proposes objects that already fit: the image is cut
into regions of nearly constant colour and every region of an object's size becomes a *candidate* (one per
region and type), with a centre, sizes and angle estimated from the region. The proposal is the mixture

    q(nu) = p_prior f(nu) + (1 - p_prior) sum_c w_c g_c(nu),                    sum_c w_c = 1,

``f`` the prior object density (``model.prior.log_object_density``: keeps ``q > 0`` wherever ``f > 0``, so
every object the prior allows can still be born and can die) and ``g_c`` a product of independent pieces
around candidate ``c`` (type ``k_c``):

    g_c(nu) = [kind = k_c] N(x; x_c, sd_loc_c^2) N(y; y_c, sd_loc_c^2) N(size; s_c, sd_size_c^2)
              * [N(size2; s2_c, sd_size_c^2) if the type has a second size]
              * [WN_P(angle; a_c, sd_angle^2) if the type has an angle period P > 0]  * 1[0 <= depth < 1],

with ``WN_P`` the normal wrapped onto ``[0, P)`` (the density of ``(a_c + sd z) mod P``: the sum over
``k`` of ``N(angle + k P)``, taken over ``|k| <= 3``, which misses < 1e-30 of the mass at ``sd <= P/8``).
Depth is drawn ``U(0, 1)`` as in the prior. ``g_c`` and ``f`` are densities on the same space (per type:
centre, sizes, angle when the type has one, depth), so ``q`` is a proper mixture density and
``log_density`` evaluates it exactly for any object, which is what the reverse of a birth (a death) or of a
replacement needs. Draws outside the prior's support (a size past its range, a centre off the image) have
``f = 0`` and are rejected by the Metropolis-Hastings step.

The candidates depend on the image only, never on the chain's state, so the same ``q`` serves the
forward and the reverse move (no re-fit after an acceptance). They are fitted in NumPy before sampling
(``fit_object_proposal``) and travel as arrays (``ObjectProposal``), so a compiled sampler takes them as
traced arguments like the image.

Fitting (``fit_object_proposal``): flat regions are the connected components (4-neighbour) of the pixels
whose Gaussian-gradient magnitude (sd ``s`` = 1 and 2 px, each giving its own candidates) is below ``3 x``
its pure-noise sd ``noise_sd / (sqrt(8 pi) s^2)``; each flat component of at least 3 pixels seeds a
watershed (``scipy.ndimage.watershed_ift`` on the gradient) that gives the edge pixels to their nearest
region. A third segmentation finds objects whose contrast is too low for the gradient test: the connected
components of the pixels whose smoothed value is far from the background level (``_foreground_regions``).
A region whose area is within ``[0.4, 1.6]`` times a type's allowed areas gives that type's candidate: the
centroid, the size with the region's area (``area(s, s) = A``, solved on a grid), the angle from the phase
of the region's ``n``-th harmonic moment ``sum (dx + i dy)^n`` (``n = 2 pi / P``) against the same type
drawn at angle 0, then refitted to the pixels by coordinate ascent and a joint pattern search
(``_refine``: moments of a region clipped by an occluder, the image border or the watershed are off by a
pixel or more, and a one-pixel error along an edge costs tens of nats, so only sub-pixel candidates get
accepted; ``_refit`` can also refit a border-cut rotatable type from several angles, off by default). Every
region has the same total weight, shared among its types' candidates in proportion to ``IoU^4``, the overlap
of the region (with its edge pixels) and the refitted shape, so a round region proposes mostly circles and a
square one squares. Every candidate comes in the two widths of ``CANDIDATE_WIDTHS``.

The pixel score a refit maximises cannot tell whether an object is in front of or behind the regions it
overlaps, nor which side an occluder's edge pixels went to, and the wrong guess moves a candidate by a pixel
or more; ``OCCLUSION_FITS`` (off by default) refits each region and type under three scores and keeps the
distinct fits. Two touching objects whose colours differ by only a noise sd or two share one region of
every segmentation, and a region's one colour fits neither; ``COLOUR_SPLITS`` (off by default) also
proposes the colour parts of such regions (``_colour_split_regions``).
"""

from __future__ import annotations

import itertools
import math
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from model.prior import ScenePrior, log_object_density, type_table
from model.scene import Scene
from model.types import Array, PRNGKey

NUM_WRAPS = 3
"""Wrapped-normal terms each side of the central one."""
ANGLE_SD = 0.01
"""Angle sd (rad) of a candidate; below ``P/8`` for a square's ``P = pi/2``."""
GRADIENT_SCALES = (1.0, 2.0)
"""Gradient scales (px): the finer one separates small objects, the coarser one finds faint ones."""
CANDIDATE_WIDTHS = ((0.03, 0.03), (0.3, 0.3))
"""(centre sd, size sd) in px of the two copies of every candidate. The likelihood is piecewise constant
with plateaus a few hundredths of a pixel wide (an edge pixel changing owner costs ~ contrast^2 / (2 sd^2),
18 nats at contrast 0.3 and noise sd 0.05), so a refitted candidate proposes well only at that width; the
wide copy covers a refit that is off."""
GRADIENT_SIGMA = 3.0
"""Flat pixels: gradient magnitude below this many pure-noise sds."""


class ObjectProposal(NamedTuple):
    """The candidate table of ``q`` (module docstring); ``N`` rows, unused rows have weight 0.

    kind : (N,) int32 type index. x, y, size, size2, angle : (N,) float32 centres, sizes, angle.
    sd_loc, sd_size : (N,) float32 widths. log_weight : (N,) ``log w_c`` (``-inf`` for unused rows).
    log_p_prior : scalar ``log p_prior`` (0 when there is no candidate: then ``q = f``).
    """

    kind: Array
    x: Array
    y: Array
    size: Array
    size2: Array
    angle: Array
    sd_loc: Array
    sd_size: Array
    log_weight: Array
    log_p_prior: Array


def as_arrays(prop: ObjectProposal) -> ObjectProposal:
    """The table as JAX arrays (it may arrive as NumPy arrays)."""
    return ObjectProposal(*(jnp.asarray(a) for a in prop))


def prior_only_proposal(num_candidates: int) -> ObjectProposal:
    """``q = f``: no candidates (for prior sampling, or an image with no object-sized region)."""
    z = np.zeros((num_candidates,), np.float32)
    return ObjectProposal(kind=np.zeros((num_candidates,), np.int32), x=z, y=z, size=z + 1, size2=z + 1, angle=z,
                          sd_loc=z + 1, sd_size=z + 1, log_weight=np.full((num_candidates,), -np.inf, np.float32),
                          log_p_prior=np.float32(0.0))


def default_num_candidates(prior: ScenePrior) -> int:
    """Rows of the candidate table: four per slot and type (two widths of each candidate; regions beyond that
    are dropped, smallest first)."""
    return 4 * prior.capacity * prior.num_types


def _type_log_terms(prior: ScenePrior, prop: ObjectProposal, kind: Array, x: Array, y: Array, size: Array,
                    size2: Array, angle: Array) -> Array:
    """``(N,)`` ``log g_c(nu)`` for one object ``nu`` (depth's factor is 1 inside [0, 1))."""
    prop = as_arrays(prop)
    tab = type_table(prior)
    has2 = jnp.asarray(tab["has_size2"])[kind]
    period = jnp.asarray(tab["angle_period"])[kind]

    def log_normal(v, m, s):
        return -0.5 * ((v - m) / s) ** 2 - jnp.log(s) - 0.5 * math.log(2.0 * math.pi)

    lg = log_normal(x, prop.x, prop.sd_loc) + log_normal(y, prop.y, prop.sd_loc) + log_normal(size, prop.size, prop.sd_size)
    lg = lg + jnp.where(has2, log_normal(size2, prop.size2, prop.sd_size), 0.0)
    safe_p = jnp.where(period > 0, period, 1.0)
    wraps = jnp.arange(-NUM_WRAPS, NUM_WRAPS + 1, dtype=jnp.float32) * safe_p
    la = jax.nn.logsumexp(log_normal(angle + wraps[:, None], prop.angle[None, :], ANGLE_SD), axis=0)
    in_range = (angle >= 0) & (angle < safe_p)
    lg = lg + jnp.where(period > 0, jnp.where(in_range, la, -jnp.inf), 0.0)
    return jnp.where(prop.kind == kind, lg, -jnp.inf) + prop.log_weight


def log_density(prior: ScenePrior, prop: ObjectProposal, scene: Scene, slot: Array, shape: tuple[int, int]) -> Array:
    """``log q(nu)`` of the object in ``slot`` of ``scene`` (treated as active)."""
    obj = scene._replace(active=jnp.ones_like(scene.active))
    log_f = log_object_density(prior, obj, shape)[slot]
    log_g = jax.nn.logsumexp(_type_log_terms(prior, prop, scene.kind[slot], scene.x[slot], scene.y[slot],
                                             scene.size[slot], scene.size2[slot], scene.angle[slot]))
    log_p = jnp.asarray(prop.log_p_prior)
    log_1mp = jnp.log1p(-jnp.minimum(jnp.exp(log_p), 1.0))
    return jnp.logaddexp(log_p + log_f, log_1mp + log_g)


def draw(key: PRNGKey, prior: ScenePrior, prop: ObjectProposal, shape: tuple[int, int]) -> dict[str, Array]:
    """One object ``nu ~ q``: ``{kind, x, y, size, size2, angle, depth}``."""
    from kernels.moves.prior_draws import draw_object_parameters, draw_uniform_location

    prop = as_arrays(prop)
    k_mix, k_prior, k_loc, k_c, k_noise, k_depth = jax.random.split(key, 6)
    # from f (uniform location: prior intensity maps are not used by the studies that use this proposal)
    from_prior = draw_object_parameters(k_prior, prior)
    if prior.intensity is None:
        px, py = draw_uniform_location(k_loc, shape)
    else:
        from kernels.moves.prior_draws import draw_location_from_map
        with np.errstate(divide="ignore"):
            log_w = jnp.asarray(np.log(prior.intensity / prior.intensity.sum()), jnp.float32)
        px, py = draw_location_from_map(k_loc, log_w)
    # from a candidate
    cand = _candidate_draw(k_c, k_noise, k_depth, prior, prop, prop.log_weight)
    pick_prior = jax.random.uniform(k_mix) < jnp.exp(prop.log_p_prior)
    prior_obj = dict(from_prior, x=px, y=py)
    return {name: jnp.where(pick_prior, prior_obj[name], cand[name]) for name in cand}


def draw_candidate(key: PRNGKey, prior: ScenePrior, prop: ObjectProposal, log_weights: Array) -> dict[str, Array]:
    """One object from the candidate part only, rows weighted by ``exp(log_weights)`` (``-inf``: never):
    ``c ~ Categorical(log_weights)``, then ``nu ~ g_c``."""
    k_c, k_noise, k_depth = jax.random.split(key, 3)
    return _candidate_draw(k_c, k_noise, k_depth, prior, as_arrays(prop), log_weights)


def _candidate_draw(k_c: PRNGKey, k_noise: PRNGKey, k_depth: PRNGKey, prior: ScenePrior, prop: ObjectProposal,
                    log_weights: Array) -> dict[str, Array]:
    tab = type_table(prior)
    c = jax.random.categorical(k_c, jnp.where(jnp.isfinite(log_weights), log_weights, -1e30))
    z = jax.random.normal(k_noise, (5,))
    kind = prop.kind[c]
    period = jnp.asarray(tab["angle_period"])[kind]
    size = prop.size[c] + prop.sd_size[c] * z[2]
    size2 = jnp.where(jnp.asarray(tab["has_size2"])[kind], prop.size2[c] + prop.sd_size[c] * z[3], size)
    safe_p = jnp.where(period > 0, period, 1.0)
    angle = jnp.mod(prop.angle[c] + ANGLE_SD * z[4], safe_p)
    angle = jnp.where((period > 0) & (angle < safe_p), angle, 0.0)
    return {"kind": kind, "x": prop.x[c] + prop.sd_loc[c] * z[0], "y": prop.y[c] + prop.sd_loc[c] * z[1],
            "size": size, "size2": size2, "angle": angle, "depth": jax.random.uniform(k_depth)}


# -- fitting (NumPy, before sampling) -------------------------------------------------------------------
def estimate_noise_sd(grey: np.ndarray) -> float:
    """Pixel-noise sd from horizontal neighbour differences: ``1.4826 MAD(diff) / sqrt(2)`` (edges are rare)."""
    d = np.diff(grey, axis=1).reshape(-1)
    mad = float(np.median(np.abs(d - np.median(d))))
    return max(1.4826 * mad / math.sqrt(2.0), 1e-3)


def _regions(grey: np.ndarray, noise_sd: float, scale: float) -> np.ndarray:
    """Watershed labels (1..n) of the flat regions of ``grey`` at gradient scale ``scale`` px (module docstring)."""
    from scipy import ndimage

    grad = ndimage.gaussian_gradient_magnitude(grey, scale)
    flat = grad < GRADIENT_SIGMA * noise_sd / (math.sqrt(8.0 * math.pi) * scale * scale)
    labels, n = ndimage.label(flat)
    if n == 0:
        return np.zeros(grey.shape, np.int32)
    sizes = ndimage.sum_labels(np.ones_like(grey), labels, np.arange(1, n + 1))
    keep = np.concatenate([[0], np.cumsum(sizes >= 3)]) * np.concatenate([[0], sizes >= 3])
    markers = keep[labels].astype(np.int32)
    level = np.clip(grad / max(float(grad.max()), 1e-12) * 65535.0, 0, 65535).astype(np.uint16)
    return ndimage.watershed_ift(level, markers).astype(np.int32)


FOREGROUND_SMOOTHING, FOREGROUND_SIGMA = 1.5, 4.0
"""Foreground regions: the image smoothed by a Gaussian of this sd (px), pixels this many smoothed-noise sds
from the background level."""


def _foreground_regions(grey: np.ndarray, noise_sd: float) -> np.ndarray:
    """Connected components (labels 1..n) of the pixels that differ from the background level (the median).

    An object whose colour is close to the background's (contrast of one or two noise sds) has no edge the
    gradient test sees, so its pixels join the background region; smoothed, its contrast is many noise
    sds, and it becomes a component of its own. (Touching objects of different colours merge here; the
    gradient regions separate those.)
    """
    from scipy import ndimage

    smooth = ndimage.gaussian_filter(grey, FOREGROUND_SMOOTHING)
    sd = noise_sd / (2.0 * math.sqrt(math.pi) * FOREGROUND_SMOOTHING)
    labels, _ = ndimage.label(np.abs(smooth - np.median(grey)) > FOREGROUND_SIGMA * sd)
    return labels.astype(np.int32)


COLOUR_SPLIT_SDS = 1.2
"""With ``COLOUR_SPLITS``, a region's two colour parts must differ by this many noise sds (median against
median). A split of one flat colour by its smoothed values differs by ~0.6 sd (the smoothed value's
regression on the pixel's), and its parts are speckled, not one component each."""
COLOUR_SPLIT_COMPONENT = 0.5
"""... and the largest connected component of each part must hold at least this fraction of its pixels."""


def _colour_split_regions(grey: np.ndarray, labels: np.ndarray, noise_sd: float, prior: ScenePrior) -> tuple[np.ndarray, list[int]]:
    """``labels`` with every two-colour object region cut into its colour parts, and the new parts' labels.

    Two touching objects whose colours differ by one or two noise sds share one region of the gradient
    and foreground segmentations (their edge is below the gradient test), and the region's single colour
    fits neither. Each object-sized region (area up to twice the largest type's, colour not the image
    median's) is split at the two-means threshold of its smoothed values (``FOREGROUND_SMOOTHING``); it
    is cut when both parts' largest connected components hold ``COLOUR_SPLIT_COMPONENT`` of their pixels
    and are of object size, their median colours differ by ``COLOUR_SPLIT_SDS`` noise sds, and neither is
    within ``BACKGROUND_SDS`` of the image median (such a part is the region's rim of background pixels).
    The cut region's pixels outside the two components keep its label.
    """
    from scipy import ndimage

    out = labels.copy()
    new: list[int] = []
    num = int(labels.max())
    if num == 0:
        return out, new
    a_lo = min(float(t.area(t.size_range[0], t.size_range[0])) for t in prior.types)
    a_max = max(float(t.area(t.size_range[1], t.size_range[1])) for t in prior.types)
    smooth = ndimage.gaussian_filter(grey, FOREGROUND_SMOOTHING)
    level = float(np.median(grey))
    next_label = num + 1
    for lab, sl in zip(range(1, num + 1), ndimage.find_objects(labels)):
        if sl is None:
            continue
        region = labels[sl] == lab
        area = int(region.sum())
        if not (2 * 0.4 * a_lo <= area <= 2 * a_max) or abs(float(np.median(grey[sl][region])) - level) <= BACKGROUND_SDS * noise_sd:
            continue
        values = smooth[sl][region]
        t = 0.5 * (np.quantile(values, 0.25) + np.quantile(values, 0.75))
        for _ in range(10):
            hi, lo = values > t, values <= t
            if not (hi.any() and lo.any()):
                break
            t = 0.5 * (values[hi].mean() + values[lo].mean())
        parts = []
        for part in (region & (smooth[sl] > t), region & (smooth[sl] <= t)):
            comp, n = ndimage.label(part)
            if n == 0:
                break
            sizes = np.bincount(comp.reshape(-1))[1:]
            biggest = comp == (int(np.argmax(sizes)) + 1)
            if sizes.max() < COLOUR_SPLIT_COMPONENT * part.sum() or sizes.max() < 0.4 * a_lo:
                break
            parts.append(biggest)
        if len(parts) < 2:
            continue
        colours = [float(np.median(grey[sl][part])) for part in parts]
        # a part of the background's colour is the region's rim of background pixels, not an object
        if (abs(colours[0] - colours[1]) < COLOUR_SPLIT_SDS * noise_sd
                or min(abs(c - level) for c in colours) <= BACKGROUND_SDS * noise_sd):
            continue
        window = out[sl]
        for part in parts:
            window[part] = next_label
            new.append(next_label)
            next_label += 1
    return out, new


def _shape_mask(obj_type, size: float, angle: float, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    ca, sa = math.cos(angle), math.sin(angle)
    u, v = ca * dx + sa * dy, -sa * dx + ca * dy
    return np.asarray(obj_type.inside(u, v, size, size), bool)


def _reference_phase(obj_type, harmonic: int) -> float:
    """Phase of the ``harmonic``-th moment of the type drawn at angle 0 (mid-range size)."""
    size = float(np.mean(obj_type.size_range))
    r = int(math.ceil(obj_type.max_circumradius())) + 2
    g = np.arange(-r, r + 1, dtype=np.float64) + 0.25  # off-centre so the pixel grid does not alias
    dx, dy = np.meshgrid(g, g)
    m = _shape_mask(obj_type, size, 0.0, dx, dy)
    return float(np.angle(np.sum((dx[m] + 1j * dy[m]) ** harmonic)))


def _size_for_area(obj_type, area: float) -> float:
    lo, hi = obj_type.size_range
    grid = np.linspace(0.5 * lo, 1.5 * hi, 512)
    areas = np.array([float(obj_type.area(s, s)) for s in grid])
    return float(np.clip(grid[np.argmin(np.abs(areas - area))], lo, hi))


OCCLUSION_FITS = False
"""Refit every region and type under two more pixel scores, with the wider pattern search
(``WIDE_PATTERN_STEPS``), and score background pixels of neither colour, and large regions of another
colour than the image median's, as other objects' (``_candidates``; module docstring). Off by default: the
candidates improve (true objects of the accuracy study's seeds 0-2 with no candidate within 0.25 px: 15 ->
8), and the study uses them (seeds 0/1/2: 10/9/7 of 10 off, 10/8/8 on; with ``split_merge_close`` at weight
3: 9/8/8 off, 10/9/8 on), but a fit costs 2.4 times the CPU (1.14 -> 2.72 CPU-s per 128 x 128 image).
``skyscene detect`` asks for them (``fit_object_proposal(occlusion_fits=True)``) when its prior has one
background colour: ``bench_detection`` F1 0.917/0.965/0.941/0.960 -> 0.936/1.000/1.000/0.960 at noise sd
0.02/0.05/0.1/0.2. The flight filter keeps the default: on ``bench_flight --flights 3 --seed 0`` they took
map F1 0.649/0.880/0.643 -> 0.541/0.667/0.786 and flight 0's pose RMSE 0.17 -> 1.34 px.

* The FRONT fit scores the other regions' pixels by the log likelihood ratio of the candidate's colour
  against the region's own (median) colour, as if the object were in front of them (the default score
  leaves them free: the object may be hidden behind them), so a visible object does not grow into a
  neighbour of a similar colour (scene 7 of seed 2: the square's only candidate was 0.04 rad off).
* The OWN-COLOUR fit scores the region's pixels more than ``NEITHER_SDS`` noise sds from its colour as
  another object's: the watershed gives an occluder's edge pixels to either side, and scored against the
  background they push the shape off the occluder (scene 8 of seed 2: a circle behind another at the image
  border came out 2.3 px off).

The distinct fits (more than 0.1 px or 0.033 rad apart) share the region's weight."""
COLOUR_SPLITS = False
"""Also propose the colour parts of two-colour regions (``_colour_split_regions``). Off by default (the
flight filter and the kernel's own fit keep the table as it was); ``skyscene detect`` asks for them with one
background colour, as for ``OCCLUSION_FITS``, whose front fit is what keeps a part's candidate from
growing back into its neighbour of a similar colour."""
NEITHER_SDS = 3.0
"""A pixel more than this many noise sds from a colour is not of that colour (``OCCLUSION_FITS``)."""
BACKGROUND_SDS = 2.0
"""With ``OCCLUSION_FITS``, a region too large for any type is background only if its median colour is within
this many noise sds of the image median (objects merged into one large region occlude)."""


REFIT_SWEEPS = 3
"""Coordinate-ascent sweeps of a candidate's refit (``_refine``)."""


PATTERN_STEPS = (0.3, 0.15, 0.08, 0.04, 0.02, 0.01)
"""Step lengths (px; rad / 10 for the angle) of the joint pattern search after the coordinate sweeps."""
WIDE_PATTERN_STEPS = (1.0, 0.6) + PATTERN_STEPS
"""The steps with ``OCCLUSION_FITS``: the coarse sweeps can stop a whole pixel off (one pixel row outside the
object, one inside missed: only a shift of a pixel gains), which steps of 0.3 px never cross."""
PATTERN_MOVES = 8
"""Most improving pattern-search moves per step length."""


def _shape_scores(obj_type, score: np.ndarray, px: np.ndarray, py: np.ndarray, p: np.ndarray,
                  lo: float, hi: float) -> np.ndarray:
    """``sum_{pixel in shape} score`` for every parameter row ``p = (cx, cy, size, angle)`` (``-inf`` off
    the size range)."""
    col = lambda k: p[:, k, None, None]  # noqa: E731
    ca, sa = np.cos(col(3)), np.sin(col(3))
    dx, dy = px[None] - col(0), py[None] - col(1)
    inside = np.asarray(obj_type.inside(ca * dx + sa * dy, -sa * dx + ca * dy, col(2), col(2)), bool)
    return np.where((p[:, 2] >= lo) & (p[:, 2] <= hi), np.sum(np.where(inside, score[None], 0.0), axis=(1, 2)),
                    -np.inf)


def _refine(obj_type, score: np.ndarray, px: np.ndarray, py: np.ndarray, cx: float, cy: float, size: float,
            angle: float, at_border: bool = False, pattern: bool = True,
            wide: bool = False) -> tuple[float, float, float, float]:
    """A candidate refitted to its region: ascent of ``S(theta) = sum_{p in shape(theta)} score_p`` over
    ``theta = (centre, size, angle)``: ``REFIT_SWEEPS`` coarse coordinate sweeps, a joint pattern search,
    then a fine coordinate sweep (each coordinate step moves to the middle of the best plateau).
    ``at_border``: the object may be cut by the image border, and the sweeps also move the centre and the
    size together (one coordinate alone cannot move a clipped object outwards: its inner edge would move
    too).

    Why the pattern search: ``S`` is piecewise constant, and where a better plateau is reached only by moving
    centre and size together (an edge pixel enters on one side only if another leaves elsewhere) the
    coordinate sweeps stop short: on the accuracy study's scenes they left candidates 0.1-0.15 px off with
    ``S`` 8-60 below the true object's, and the sampler then kept two off copies of the object. The search
    tries every move ``h e`` with ``e`` in ``{-1, 0, 1}^d \\ {0}`` (``d`` = 3, or 4 with an angle; the
    angle's step ``h / 10``), takes the best strict improvement (at most ``PATTERN_MOVES`` per ``h``) and
    shrinks ``h`` through ``PATTERN_STEPS``; it never lowers ``S``.

    ``score`` is each pixel's log likelihood ratio of the region's colour against the background's (on the
    region, its edge pixels and the background: regions too large for any type), slightly negative on other regions (occluders or neighbours: the shape may extend under them, which a
    partly hidden object needs). The moments of a region clipped by an occluder or by the image border
    are biased; this fit is what makes the candidate's centre and size accurate to a fraction of a pixel
    (a one-pixel error on an object's edge costs tens of nats, so rougher candidates are never accepted).
    Image-only, like the rest of the table. ``pattern=False``: the coarse sweeps only (a cheap first fit).
    """
    lo, hi = obj_type.size_range
    period = obj_type.angle_period
    dims = 4 if period > 0 else 3
    # a clipped object: move the centre out while growing, the inner edge fixed
    extra = [np.array([sx, sy, 1.0, 0.0]) for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1))] if at_border else []
    params = pattern_ascent(lambda p: _shape_scores(obj_type, score, px, py, p, lo, hi),
                            np.array([cx, cy, size, angle], np.float64), dims, extra, pattern,
                            WIDE_PATTERN_STEPS if wide else PATTERN_STEPS)
    params = [float(v) for v in params]
    if pattern and period > 0:
        params[3] = float(np.mod(params[3], period))
        params[3] = 0.0 if params[3] >= period else params[3]
    return params[0], params[1], params[2], params[3]


COARSE_STEPS, FINE_STEPS = np.linspace(-1.5, 1.5, 25), np.linspace(-0.12, 0.12, 25)
"""Offsets (px) of the coarse and fine coordinate sweeps of ``pattern_ascent``."""
COARSE_ANGLE_STEPS, FINE_ANGLE_STEPS = np.linspace(-0.15, 0.15, 13), np.linspace(-0.012, 0.012, 7)
"""The angle's offsets (rad)."""


def pattern_ascent(values: Callable[[np.ndarray], np.ndarray], start: np.ndarray, dims: int,
                   extra_axes: Sequence[np.ndarray] = (), pattern: bool = True,
                   steps: Sequence[float] = PATTERN_STEPS) -> np.ndarray:
    """Ascent of a piecewise-constant score of ``theta = (cx, cy, size, angle)`` (``values``: rows of
    parameters -> scores, ``-inf`` where not allowed) from ``start``, over the first ``dims`` coordinates
    (and the ``extra_axes`` directions): ``REFIT_SWEEPS`` coarse coordinate sweeps (each step to the middle of
    the best plateau), then (``pattern``) the joint pattern search over ``{-1, 0, 1}^dims \\ {0}`` with the
    step lengths ``steps`` (the angle's a tenth; at most ``PATTERN_MOVES`` strict improvements per length)
    and a fine coordinate sweep (``_refine``'s docstring says why)."""
    axes = [np.eye(4)[k] for k in range(dims)] + list(extra_axes)
    params = np.asarray(start, np.float64)

    def sweep(params, grid_steps, angle_steps):
        for axis in axes:
            grid = angle_steps if axis[3] else grid_steps
            scores = values(params[None, :] + grid[:, None] * axis[None, :])
            best = np.flatnonzero(scores >= scores.max() - 1e-9)
            t = float(np.mean(grid[best])) if best.max() - best.min() + 1 == len(best) else float(grid[best[0]])
            params = params + t * axis
        return params

    for _ in range(REFIT_SWEEPS):
        params = sweep(params, COARSE_STEPS, COARSE_ANGLE_STEPS)
    if not pattern:
        return params
    directions = np.array([e for e in itertools.product((-1.0, 0.0, 1.0), repeat=dims) if any(e)])
    directions = np.pad(directions, ((0, 0), (0, 4 - dims)))
    current = float(values(params[None])[0])
    for h in steps:
        step = directions * np.array([h, h, h, h / 10.0])
        for _ in range(PATTERN_MOVES):
            scores = values(params[None] + step)
            k = int(np.argmax(scores))
            if not scores[k] > current + 1e-9:
                break
            params, current = params + step[k], float(scores[k])
    return sweep(params, FINE_STEPS, FINE_ANGLE_STEPS)


BORDER_ANGLE_STARTS = 1
"""Angle starts of a candidate cut by the image border (``_refit``; 1: the moments' angle only). The moments'
angle is biased by the cut (0.75 rad for a square at 1.25 rad on scene 9 of the accuracy study's seed 2,
where the refit from 0.75 stops at a worse plateau); with 3 starts that candidate came out at 1.26 rad, but
measured downstream it did not pay: the accuracy study's seed 2 stayed at 7/10 (scene 9 right, scene 8
wrong), and on the flight benchmark (``bench_flight --flights 3 --seed 0``, 96 x 96 frames with many
border objects) map F1 fell 0.588/0.815/0.643 -> 0.514/0.667/0.640 and pose RMSE rose on all three
flights. The pixel score the refit maximises counts clipped and occluded pixels wrongly, so a better
score at the border is not a better candidate; off until the score handles them."""


def _refit(obj_type, score: np.ndarray, px: np.ndarray, py: np.ndarray, cx: float, cy: float, size: float,
           angle: float, at_border: bool, angle_starts: int = BORDER_ANGLE_STARTS,
           wide: bool = False) -> tuple[float, float, float, float]:
    """``_refine`` from the moments' angle; for a rotatable type cut by the border, also from the best
    (highest score ``S``) of the coarse sweeps' fits from the other ``angle_starts - 1`` angles, and
    the better of the two full refits (the pattern search, most of a refit's cost, runs at most twice)."""
    fit = _refine(obj_type, score, px, py, cx, cy, size, angle, at_border, wide=wide)
    period = obj_type.angle_period
    if not (at_border and period > 0 and angle_starts > 1):
        return fit
    lo, hi = obj_type.size_range
    starts = [float(np.mod(angle + k * period / angle_starts, period)) for k in range(1, angle_starts)]
    coarse = [_refine(obj_type, score, px, py, cx, cy, size, a, at_border, pattern=False) for a in starts]
    values = _shape_scores(obj_type, score, px, py, np.asarray(coarse, np.float64), lo, hi)
    other = _refine(obj_type, score, px, py, *coarse[int(np.argmax(values))], at_border, wide=wide)
    both = _shape_scores(obj_type, score, px, py, np.asarray([fit, other], np.float64), lo, hi)
    return other if both[1] > both[0] else fit


def fit_object_proposal(image: np.ndarray, prior: ScenePrior, noise_sd: float | None = None,
                        p_prior: float = 0.2, num_candidates: int | None = None,
                        occlusion_fits: bool | None = None, colour_splits: bool | None = None) -> ObjectProposal:
    """The candidate table of ``image`` (module docstring): NumPy arrays, ``num_candidates`` rows.
    ``occlusion_fits``: refit every region also under the front and own-colour scores (``OCCLUSION_FITS``,
    the default when None); ``colour_splits``: also the candidates of two-colour regions' colour parts
    (``COLOUR_SPLITS``, the default when None)."""
    occlusion = OCCLUSION_FITS if occlusion_fits is None else bool(occlusion_fits)
    splits = COLOUR_SPLITS if colour_splits is None else bool(colour_splits)
    grey = np.asarray(image, np.float64)
    if grey.ndim == 3:
        grey = grey.mean(axis=-1)
    n_rows = default_num_candidates(prior) if num_candidates is None else int(num_candidates)
    noise = estimate_noise_sd(grey) if noise_sd is None else float(noise_sd)
    rows = []
    segmentations = [_regions(grey, noise, scale) for scale in GRADIENT_SCALES] + [_foreground_regions(grey, noise)]
    for labels in segmentations:
        rows.extend(_candidates(grey, prior, labels, noise, occlusion))
        if splits:
            split, parts = _colour_split_regions(grey, labels, noise, prior)
            if parts:
                rows.extend(_candidates(grey, prior, split, noise, occlusion, only=parts))
    if not rows:
        return prior_only_proposal(n_rows)
    rows.sort(key=lambda r: -r[1])  # largest regions first; the smallest are dropped past n_rows
    # every candidate twice: a narrow copy that lands on the likelihood's plateau when the refit is right,
    # and a wide one for when it is not (an occluded or clipped region)
    rows = rows[:n_rows // len(CANDIDATE_WIDTHS)]
    k = len(rows) * len(CANDIDATE_WIDTHS)
    rep = lambda vals, dtype=np.float32: np.repeat(np.asarray(vals, dtype), len(CANDIDATE_WIDTHS))  # noqa: E731
    weight = rep([r[0] for r in rows], np.float64) / len(CANDIDATE_WIDTHS)
    out = prior_only_proposal(n_rows)._asdict()
    size = rep([r[5] for r in rows])
    sd_loc = np.tile(np.array([w[0] for w in CANDIDATE_WIDTHS], np.float32), len(rows))
    sd_size = np.tile(np.array([w[1] for w in CANDIDATE_WIDTHS], np.float32), len(rows))
    fill = lambda base, vals, dtype=np.float32: np.concatenate([np.asarray(vals, dtype), np.asarray(base[k:], dtype)])
    out.update(kind=fill(out["kind"], rep([r[2] for r in rows], np.int32), np.int32),
               x=fill(out["x"], rep([r[3] for r in rows])), y=fill(out["y"], rep([r[4] for r in rows])),
               size=fill(out["size"], size), size2=fill(out["size2"], size),
               angle=fill(out["angle"], rep([r[6] for r in rows])), sd_loc=fill(out["sd_loc"], sd_loc),
               sd_size=fill(out["sd_size"], sd_size), log_weight=fill(out["log_weight"], np.log(weight / weight.sum())),
               log_p_prior=np.float32(math.log(p_prior)))
    return ObjectProposal(**out)


def _candidates(grey: np.ndarray, prior: ScenePrior, labels: np.ndarray, noise_sd: float,
                occlusion: bool = False, only: list[int] | None = None) -> list[tuple]:
    """``(weight, area, kind, x, y, size, angle)`` of every object-sized region of ``labels`` (of the labels
    in ``only``, if given: the other regions still shape the scores); ``occlusion``: also the
    ``OCCLUSION_FITS`` refits."""
    num = int(labels.max())
    rows = []
    if num > 0:
        from scipy import ndimage

        index = np.arange(1, num + 1)
        areas = ndimage.sum_labels(np.ones_like(grey), labels, index)
        objects = ndimage.find_objects(labels)
        # regions larger than every type are background: the refit keeps candidates off them
        a_max = max(float(t.area(t.size_range[1], t.size_range[1])) for t in prior.types)
        large = np.concatenate([[True], areas > 1.6 * a_max])
        # ... unless their colour is not the background's (the image median): objects merged into one large
        # region are occluders to the objects they overlap, not background
        if occlusion and np.any(large[1:]):
            big = index[large[1:]]
            med = ndimage.median(grey, labels=labels, index=big)
            large[big] = np.abs(np.asarray(med) - np.median(grey)) <= BACKGROUND_SDS * noise_sd
        half = [int(math.ceil(t.max_circumradius())) + 4 for t in prior.types]
        pad = max(half) + 2
        padded_grey, padded_labels = np.pad(grey, pad), np.pad(labels, pad)
        on_image = np.pad(np.ones(grey.shape, bool), pad)
        for m, t in enumerate(prior.types):
            if prior.rates[m] <= 0:
                continue
            lo, hi = t.size_range
            a_lo, a_hi = float(t.area(lo, lo)), float(t.area(hi, hi))
            harmonic = int(round(2.0 * math.pi / t.angle_period)) if t.angle_period > 0 else 0
            ref = _reference_phase(t, harmonic) if harmonic else 0.0
            for lab, area, sl in zip(index, areas, objects):
                if sl is None or not (0.4 * a_lo <= area <= 1.6 * a_hi) or (only is not None and lab not in only):
                    continue
                rr, cc = np.nonzero(labels[sl] == lab)
                ys, xs = rr + sl[0].start + 0.5, cc + sl[1].start + 0.5
                cx, cy = float(xs.mean()), float(ys.mean())
                size = _size_for_area(t, float(area))
                angle = 0.0
                if harmonic:
                    phase = float(np.angle(np.sum((xs - cx + 1j * (ys - cy)) ** harmonic)))
                    angle = float(np.mod((phase - ref) / harmonic, t.angle_period))
                    angle = 0.0 if angle >= t.angle_period else angle
                # a window of one size per type around the centroid (the shape helpers are JAX functions:
                # one array shape per type compiles once), off-image pixels padded and scored 0
                r0, c0 = int(cy) - half[m] + pad, int(cx) - half[m] + pad
                win = (slice(r0, r0 + 2 * half[m] + 1), slice(c0, c0 + 2 * half[m] + 1))
                gy, gx = np.mgrid[win[0], win[1]] - pad
                on = on_image[win]
                region = (padded_labels[win] == lab) & on
                patch, bg = padded_grey[win], large[padded_labels[win]] & on
                outside = bg if bg.any() else on & ~region
                # a region off its own window (a ring or a long strip: its centroid is outside it) or one
                # filling the window's on-image part has no colour contrast to fit here
                if not (region.any() and outside.any()):
                    continue
                c_in = float(np.median(patch[region]))
                c_bg = float(np.median(patch[outside]))
                # an edge pixel goes to either side in the watershed: its value decides
                like_in = (np.abs(patch - c_in) < 2.5 * noise_sd) & (np.abs(patch - c_in) < np.abs(patch - c_bg))
                # the log likelihood ratio "object colour vs background colour" of each pixel (clipped: a
                # pixel of neither colour is an occluder or a neighbour, which the shape may extend under)
                llr = np.clip(((patch - c_bg) ** 2 - (patch - c_in) ** 2) / (2.0 * noise_sd ** 2), -8.0, 8.0)
                # a background pixel of neither colour is an object the background region swallowed (a region
                # merged into a large one): an occluder, free like the other regions' pixels
                neither = occlusion & (bg & (np.abs(patch - c_bg) > NEITHER_SDS * noise_sd)
                           & (np.abs(patch - c_in) > NEITHER_SDS * noise_sd))
                score = np.where(on, np.where((region | like_in | bg) & ~neither, llr, -0.05), 0.0)
                reach = t.max_circumradius() + 2.0
                at_border = min(cx, cy, grey.shape[1] - cx, grey.shape[0] - cy) < reach
                fits = [_refit(t, score, gx + 0.5, gy + 0.5, cx, cy, size, angle, at_border, wide=occlusion)]
                # the same fit as if the object were in FRONT of the other regions it overlaps: their pixels
                # scored by the log likelihood ratio of its colour against THEIR colour (the default score
                # treats them as hidden: free)
                lab_win = padded_labels[win]
                others = on & ~region & ~bg & (lab_win > 0)
                if occlusion and np.any(others):
                    ids = np.unique(lab_win[others])
                    med = np.zeros(int(ids.max()) + 1)
                    med[ids] = ndimage.median(patch, labels=lab_win, index=ids)
                    c_other = med[np.where(others, lab_win, 0)]
                    llr_other = np.clip(((patch - c_other) ** 2 - (patch - c_in) ** 2) / (2.0 * noise_sd ** 2),
                                        -8.0, 8.0)
                    other = _refit(t, np.where(others, llr_other, score), gx + 0.5, gy + 0.5, cx, cy, size, angle,
                                   at_border, wide=True)
                    fits.append(other)
                # ... and with the region's pixels of another colour scored as another object's (the watershed
                # gives an occluder's edge pixels to either side)
                foreign = region & (np.abs(patch - c_in) > NEITHER_SDS * noise_sd)
                if occlusion and np.any(foreign):
                    fits.append(_refit(t, np.where(foreign, -0.05, score), gx + 0.5, gy + 0.5, cx, cy, size, angle,
                                       at_border, wide=True))
                fits = [f for n, f in enumerate(fits) if all(max(abs(f[0] - g[0]), abs(f[1] - g[1]), abs(f[2] - g[2]),
                                                                3.0 * abs(f[3] - g[3])) > 0.1 for g in fits[:n])]
                own = region | (like_in & bg)  # the region with its edge pixels
                for fx, fy, fs, fa in fits:
                    shape_mask = _shape_mask(t, fs, fa, gx + 0.5 - fx, gy + 0.5 - fy) & on
                    iou = float(np.sum(shape_mask & own) / max(np.sum(shape_mask | own), 1))
                    rows.append((max(iou, 0.05) ** 4 / len(fits), float(area), m, fx, fy, fs, fa, int(lab)))
    # every region gets the same total weight, shared among its types by IoU^4 (the type of the shape
    # the region looks like); a partly hidden or clipped region has a low IoU with every type but its
    # candidate is as good as any other after the refit
    total: dict[int, float] = {}
    for r in rows:
        total[r[7]] = total.get(r[7], 0.0) + r[0]
    return [(r[0] / total[r[7]],) + r[1:7] for r in rows]
