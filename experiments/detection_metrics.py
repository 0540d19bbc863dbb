"""Scoring detections against ground truth: IoU matching, precision/recall/F1, type accuracy, calibration.

**Overlap.** The IoU of two objects is the area of their intersection over the area of their union,
computed by rasterising both shapes with ``model.render.coverage`` (the model's own inside-tests, so a
square here is exactly the square the likelihood sees) on a ``grid x grid`` lattice of points spanning
the union of their bounding boxes (cell centres, so each point stands for an equal area). Pairs whose
bounding discs do not touch have IoU 0 without rasterising.

**Matching.** A prediction and a true object may match when their IoU is >= ``iou_threshold`` (0.5).
Among such pairs we take the one-to-one matching (``scipy.optimize.linear_sum_assignment``) of maximum
weight ``4 + probability + IoU`` per pair: the constant 4 exceeds the most the other two terms can add,
so the matching first maximises the number of matches, then prefers probable predictions (a 10%
duplicate must not steal the match of its 95% twin), then better overlaps.

**Scores.** With predictions thresholded at ``probability >= probability_threshold`` (0.5), TP = matches,
FP = unmatched predictions, FN = unmatched true objects; precision = TP / (TP + FP), recall = TP / (TP +
FN), F1 their harmonic mean (a ratio 0/0 counts as 1: no predictions means no false ones). Type accuracy
is the fraction of matches whose predicted type equals the true type (type-blind detectors skip it).
Count error is ``#predictions - #truth``. Scores over many images are micro-averaged (TP, FP, FN summed).

**Calibration.** All predictions (no threshold) are matched as above; in each probability bin the
fraction of predictions that match a real object should equal the bin's mean probability.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Iterable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment

from model.prior import ScenePrior
from model.render import coverage
from model.scene import Scene
from model.shapes import BUILTIN_TYPES, ObjectType

IOU_THRESHOLD = 0.5
PROBABILITY_THRESHOLD = 0.5
GRID = 128
"""Raster points per side of a pair's union bounding box (spacing ~ 0.16 px for 10-px radii: area errors ~1%)."""

# A shape dictionary for rasterising: the inside-tests do not depend on the rates or size ranges.
_SHAPE_FACTORIES: dict[str, Callable[[], ObjectType]] = {
    "circle": lambda: BUILTIN_TYPES["circle"](0.0, (1.0, 1.0)),
    "square": lambda: BUILTIN_TYPES["square"](0.0, (1.0, 1.0)),
    "rectangle": lambda: BUILTIN_TYPES["rectangle"](0.0, (1.0, 1.0), (1.0, 1.0)),
    "ellipse": lambda: BUILTIN_TYPES["ellipse"](0.0, (1.0, 1.0), (1.0, 1.0)),
}


class ImageMatch(NamedTuple):
    """The outcome of scoring one image.

    tp, fp, fn : true positives, false positives, false negatives (thresholded predictions).
    type_correct : matches whose predicted type is the true type.
    count_error : number of thresholded predictions minus number of true objects.
    probabilities : (P,) probability of every prediction (unthresholded), for calibration.
    real : (P,) whether each prediction matches a true object (matching over all predictions).
    """

    tp: int
    fp: int
    fn: int
    type_correct: int
    count_error: int
    probabilities: np.ndarray
    real: np.ndarray


class Scores(NamedTuple):
    """Micro-averaged scores over images.

    precision, recall, f1 : detection scores at IoU >= threshold.
    type_accuracy : fraction of matched objects with the right type (NaN when nothing matched).
    mean_abs_count_error : mean over images of ``|#predicted - #true|``.
    tp, fp, fn : totals.
    num_images : number of images scored.
    """

    precision: float
    recall: float
    f1: float
    type_accuracy: float
    mean_abs_count_error: float
    tp: int
    fp: int
    fn: int
    num_images: int


def iou_matrix(predicted: Sequence[Mapping], truth: Sequence[Mapping], *, grid: int = GRID,
               types: Sequence[ObjectType] | None = None) -> np.ndarray:
    """``(P, T)`` intersection-over-union of every predicted object with every true object.

    Objects are mappings with ``type, x, y, size`` and optionally ``angle`` (default 0) and ``size2``
    (default ``size``). ``types`` supplies inside-tests for type names beyond the built-in ones.
    """
    out = np.zeros((len(predicted), len(truth)))
    if not predicted or not truth:
        return out
    prior = _shape_prior([o["type"] for o in (*predicted, *truth)], types)
    index = {t.name: i for i, t in enumerate(prior.types)}
    pred, true = _object_table(predicted, index, prior), _object_table(truth, index, prior)
    dx = pred["x"][:, None] - true["x"][None, :]
    dy = pred["y"][:, None] - true["y"][None, :]
    touching = np.hypot(dx, dy) < pred["radius"][:, None] + true["radius"][None, :]
    pi, ti = np.nonzero(touching)
    if len(pi) == 0:
        return out
    # pad the pair count to a power of two so repeated calls reuse a handful of compiled shapes
    n = len(pi)
    padded = max(16, 1 << (n - 1).bit_length())
    pairs = {name: np.stack([np.resize(pred[name][pi], padded), np.resize(true[name][ti], padded)], axis=1)
             for name in ("kind", "x", "y", "size", "size2", "angle", "radius")}
    values = np.asarray(_pair_iou_fn(prior, grid)(*(jnp.asarray(pairs[name]) for name in
                                                     ("kind", "x", "y", "size", "size2", "angle", "radius"))))
    out[pi, ti] = values[:n]
    return out


def match_objects(predicted: Sequence[Mapping], truth: Sequence[Mapping], *,
                  iou_threshold: float = IOU_THRESHOLD, iou: np.ndarray | None = None) -> list[tuple[int, int]]:
    """One-to-one matches ``(prediction index, truth index)`` with IoU >= ``iou_threshold``.

    Maximises the number of matches, then the matched predictions' probabilities, then the IoUs
    (module docstring). ``iou`` may pass a precomputed ``iou_matrix``.
    """
    if not predicted or not truth:
        return []
    iou = iou_matrix(predicted, truth) if iou is None else iou
    prob = np.array([float(p.get("probability", 1.0)) for p in predicted])
    valid = iou >= iou_threshold
    weight = np.where(valid, 4.0 + prob[:, None] + iou, 0.0)
    rows, cols = linear_sum_assignment(weight, maximize=True)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if valid[r, c]]


def evaluate_image(predicted: Sequence[Mapping], truth: Sequence[Mapping], *,
                   probability_threshold: float = PROBABILITY_THRESHOLD, iou_threshold: float = IOU_THRESHOLD,
                   grid: int = GRID) -> ImageMatch:
    """Score one image's predictions (each with ``probability``, default 1) against its true objects.

    A true object marked ``"difficult": True`` (one the image cannot show: too faint or mostly hidden) is
    ignored, as PASCAL VOC does: it is matched like any other, but a prediction matched to it is neither a
    true nor a false positive, and missing it is no false negative.
    """
    predicted, truth = list(predicted), list(truth)
    difficult = np.array([bool(t.get("difficult", False)) for t in truth], bool)
    iou = iou_matrix(predicted, truth, grid=grid)
    prob = np.array([float(p.get("probability", 1.0)) for p in predicted])
    kept = np.nonzero(prob >= probability_threshold)[0]
    kept_pred = [predicted[i] for i in kept]
    matches = match_objects(kept_pred, truth, iou_threshold=iou_threshold, iou=iou[kept])
    scored = [(p, t) for p, t in matches if not difficult[t]]
    ignored = len(matches) - len(scored)
    type_correct = sum(kept_pred[p]["type"] == truth[t]["type"] for p, t in scored)
    real = np.zeros(len(predicted), bool)
    for p, _ in match_objects(predicted, truth, iou_threshold=iou_threshold, iou=iou):
        real[p] = True
    tp = len(scored)
    easy = int(np.sum(~difficult))
    return ImageMatch(tp=tp, fp=len(kept_pred) - tp - ignored, fn=easy - tp, type_correct=int(type_correct),
                      count_error=len(kept_pred) - ignored - easy, probabilities=prob, real=real)


def aggregate(matches: Iterable[ImageMatch]) -> Scores:
    """Micro-averaged precision, recall, F1, type accuracy and mean absolute count error."""
    matches = list(matches)
    tp = sum(m.tp for m in matches)
    fp = sum(m.fp for m in matches)
    fn = sum(m.fn for m in matches)
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    type_acc = sum(m.type_correct for m in matches) / tp if tp else math.nan
    count = float(np.mean([abs(m.count_error) for m in matches])) if matches else math.nan
    return Scores(precision, recall, f1, type_acc, count, tp, fp, fn, len(matches))


def calibration_table(probabilities: np.ndarray, real: np.ndarray, num_bins: int = 10) -> list[dict]:
    """Per probability bin ``[lo, hi)`` (the last bin closed): count, mean probability, fraction real, and the
    gap's binomial standard error.

    If the ``n`` detections of a bin with probabilities ``p_i`` were calibrated, each would be real with
    probability ``p_i`` independently, so the fraction real ``f`` would have mean ``pbar`` and standard error

        se = sqrt(sum_i p_i (1 - p_i)) / n          (``se_calibrated``),

    and a gap ``|f - pbar|`` beyond ``2 se`` is evidence of miscalibration rather than of a small bin
    (``beyond_2se``). ``se_observed = sqrt(f (1 - f) / n)`` is the usual binomial error of the measured
    fraction. (A bin whose probabilities are all 1 has ``se_calibrated = 0``: any false positive there is
    beyond it.) ``wilson_lo``, ``wilson_hi``: the Wilson 95% interval of the fraction real (``wilson_interval``).
    Bins with no predictions are listed with ``count = 0`` and ``None`` for the other fields.
    """
    probabilities = np.asarray(probabilities, float).reshape(-1)
    real = np.asarray(real, bool).reshape(-1)
    if probabilities.shape != real.shape:
        raise ValueError("probabilities and real must have the same length")
    edges = np.linspace(0.0, 1.0, num_bins + 1)
    which = np.clip(np.searchsorted(edges, probabilities, side="right") - 1, 0, num_bins - 1)
    rows = []
    for b in range(num_bins):
        mask = which == b
        n = int(mask.sum())
        row = {"bin_lo": float(edges[b]), "bin_hi": float(edges[b + 1]), "count": n, "mean_probability": None,
               "fraction_real": None, "se_calibrated": None, "se_observed": None, "beyond_2se": None,
               "wilson_lo": None, "wilson_hi": None}
        if n:
            p, f = probabilities[mask], float(real[mask].mean())
            se = float(math.sqrt(np.sum(p * (1.0 - p)))) / n
            gap = abs(f - float(p.mean()))
            row.update(mean_probability=float(p.mean()), fraction_real=f, se_calibrated=se,
                       se_observed=float(math.sqrt(f * (1.0 - f) / n)),
                       beyond_2se=bool(gap > 2.0 * se + 1e-12))
            row["wilson_lo"], row["wilson_hi"] = wilson_interval(int(real[mask].sum()), n)
        rows.append(row)
    return rows


def calibration_error(table: Sequence[Mapping]) -> float:
    """Largest ``|fraction_real - mean_probability|`` over the non-empty bins (0 if all are empty)."""
    gaps = [abs(r["fraction_real"] - r["mean_probability"]) for r in table if r["count"]]
    return max(gaps, default=0.0)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for the default ``z``):
    ``(f + z^2/2n -+ z sqrt(f (1 - f)/n + z^2/4n^2)) / (1 + z^2/n)``, ``f = successes / n``; it stays inside
    [0, 1] and keeps its coverage for small ``n`` and ``f`` near 0 or 1, where ``f -+ 2 se`` does not."""
    if n <= 0:
        raise ValueError("wilson_interval needs n >= 1")
    f, z2 = successes / n, z * z
    centre = (f + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(f * (1 - f) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def expected_calibration_error(table: Sequence[Mapping]) -> float:
    """ECE: the count-weighted mean over the bins of ``|fraction_real - mean_probability|`` (0 if empty)."""
    n = sum(r["count"] for r in table)
    if not n:
        return 0.0
    return sum(r["count"] * abs(r["fraction_real"] - r["mean_probability"]) for r in table if r["count"]) / n


def pooled_bins(table: Sequence[Mapping], lo: float = 0.1, hi: float = 0.9) -> dict:
    """The bins inside ``[lo, hi)`` pooled: ``count``, ``mean_probability``, ``fraction_real`` (``None``
    when they are empty) and the Wilson 95% interval of the pooled fraction."""
    rows = [r for r in table if r["count"] and r["bin_lo"] >= lo - 1e-9 and r["bin_hi"] <= hi + 1e-9]
    n = sum(r["count"] for r in rows)
    if not n:
        return {"count": 0, "mean_probability": None, "fraction_real": None, "wilson_lo": None, "wilson_hi": None}
    real = round(sum(r["count"] * r["fraction_real"] for r in rows))
    lo_w, hi_w = wilson_interval(real, n)
    return {"count": n, "mean_probability": sum(r["count"] * r["mean_probability"] for r in rows) / n,
            "fraction_real": real / n, "wilson_lo": lo_w, "wilson_hi": hi_w}


# -- rasterising -------------------------------------------------------------------------------------
def _shape_prior(names: Iterable[str], extra: Sequence[ObjectType] | None) -> ScenePrior:
    given = {t.name: t for t in (extra or ())}
    types = []
    for name in sorted(set(names)):
        if name in given:
            types.append(given[name])
        elif name in _SHAPE_FACTORIES:
            types.append(_builtin_shape(name))
        else:
            raise ValueError(f"unknown object type {name!r}: pass its ObjectType in `types`")
    return _cached_prior(tuple(types))


@functools.lru_cache(maxsize=None)
def _builtin_shape(name: str) -> ObjectType:
    # built once: ObjectType hashes by its fields, lambdas included, so fresh copies would never hit
    return _SHAPE_FACTORIES[name]()


@functools.lru_cache(maxsize=32)
def _cached_prior(types: tuple[ObjectType, ...]) -> ScenePrior:
    # one ScenePrior per type tuple, so _pair_iou_fn's cache (keyed by the prior) hits across calls
    return ScenePrior(types=types, capacity=2)


def _object_table(objects: Sequence[Mapping], index: Mapping[str, int], prior: ScenePrior) -> dict[str, np.ndarray]:
    kind = np.array([index[o["type"]] for o in objects], np.int32)
    size = np.array([float(o["size"]) for o in objects], np.float32)
    size2 = np.array([float(o.get("size2", o["size"])) for o in objects], np.float32)
    radius = np.zeros_like(size)
    for k, t in enumerate(prior.types):
        here = kind == k
        if here.any():
            radius[here] = np.broadcast_to(np.asarray(t.circumradius(size[here], size2[here])), here.sum())
    return {"kind": kind, "x": np.array([float(o["x"]) for o in objects], np.float32),
            "y": np.array([float(o["y"]) for o in objects], np.float32), "size": size, "size2": size2,
            "angle": np.array([float(o.get("angle", 0.0)) for o in objects], np.float32), "radius": radius}


@functools.lru_cache(maxsize=32)
def _pair_iou_fn(prior: ScenePrior, grid: int):
    cells = (jnp.arange(grid, dtype=jnp.float32) + 0.5) / grid

    def one_pair(kind, x, y, size, size2, angle, radius):
        lo_x, hi_x = jnp.min(x - radius), jnp.max(x + radius)
        lo_y, hi_y = jnp.min(y - radius), jnp.max(y + radius)
        px = (lo_x + (hi_x - lo_x) * cells)[None, :]
        py = (lo_y + (hi_y - lo_y) * cells)[:, None]
        scene = Scene(kind=kind, x=x, y=y, size=size, size2=size2, angle=angle,
                      depth=jnp.zeros(2, jnp.float32), active=jnp.ones(2, bool))
        cover = coverage(prior, scene, px, py)
        inter = jnp.sum(cover[0] & cover[1])
        union = jnp.sum(cover[0] | cover[1])
        return jnp.where(union > 0, inter / jnp.maximum(union, 1), 0.0)

    return jax.jit(jax.vmap(one_pair))
