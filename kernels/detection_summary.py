"""Label-invariant posterior summary: from per-draw object samples to a list of detections.

The posterior over scenes is exchangeable in the slots, so "slot 3" means nothing across draws (label
switching, and births/deaths renumber slots). A *detection* is instead a cluster of object samples, at
most one per draw, that describe the same physical object. We find the clusters by iterated assignment
(a k-means with one-to-one matching inside each draw):

1. Initial pass, draw by draw: match the draw's objects to the current cluster centres by the Hungarian
   algorithm (``scipy.optimize.linear_sum_assignment``) on the cost

       c(o, k) = [(x_o - x_k)^2 + (y_o - y_k)^2 + (s_o - s_k)^2] / s_k^2,

   a squared distance in units of the cluster's size ``s_k`` (so big objects tolerate bigger jitter),
   accepting a pair only if ``c <= gate^2``. Matched objects update their cluster's running mean;
   unmatched objects open new clusters.
2. Refinement passes: with the centres fixed at their members' means, re-assign every draw the same
   way (new clusters open for unmatched objects), drop empty clusters, and recompute the centres.
   Stop when the assignment no longer changes (at most ``max_iterations`` passes).

0. Before that, within each draw, an object that is a *copy* of another object of the same draw -- within
   ``COPY_GATE`` of it, the cost above measured in units of the larger one's size -- is merged
   into it (``merge_copies``; the one in front is kept, as it is the one seen). The model can stack two
   objects of nearly one shape: the one behind claims a few edge pixels the front one misses (a front
   copy slightly off its plateau, a neighbour of similar colour), which can outweigh an object's prior
   cost at low noise, and every chain started from or restarted to such a scene keeps the pair. Two
   objects that close are one physical object by this summary's own rule (across draws they would form
   one cluster), so within a draw they count once: the detection then says "an object is here" with
   the probability of at least one copy. The count distribution stays the model's (copies included).

0'. Also within each draw, an object that shows fewer than ``min_visible`` pixels (default 1: none) of
   the image in that draw's scene -- every pixel it covers is owned by an object in front of it -- is
   left out (the ``visible`` sample: the likelihood cache's per-object pixel count,
   ``kernels.rjmcmc.scene_sites``). Such an object is unobservable: the likelihood does not depend on its
   parameters, so its posterior there is its prior (rate times the hidden volume), and a chain that holds
   one would have it reported as "an object exists here" with the share of draws holding it, a
   probability no image can confirm or refute. ``skyscene track``'s map keeps the objects that own a
   pixel the same way. Why 1 pixel and not a visible-area floor: it is the only threshold with no
   parameter; an object that shows a few pixels is evidenced by them (it is the sampler's business,
   not the summary's, to weigh that evidence), while a floor on the visible fraction would also drop
   real objects that are mostly covered. Without a ``visible`` sample every object counts.
   Measured (``experiments.bench_detection``'s 40 scenes, seeds 0 and 1 pooled, the same draws summarised
   both ways, default prior): F1 and type accuracy unchanged at every noise level; detections 654 -> 607,
   pieces beside a found object 45 -> 23; ECE .041 -> .040; middle bins [0.1, 0.9) 75 at mean p .266, .093
   real -> 65 at .293, .108 real; largest gap .656 either way (a 2-detection bin). Under the scenes' prior
   (both seeds) ECE .043 -> .046: the 18 detections left out were all in [0, 0.1) and none real, so that
   already under-confident bin (108 at mean p .033, .046 real) becomes more so (90 at .031, .056 real);
   middle bins 71 at .350, .254 real -> 70 at .353, .257 real; largest gap .592 either way. A visible-fraction
   floor of 5% (10%) of the object's area changed ECE by under .002 and moved a detection into a
   1-detection bin (largest gap .462 -> .698 at 10%, seed 0).

Because a draw contributes at most one object to a cluster, the detection's probability is

    probability_k = #(draws with a visible object in cluster k) / S,

the posterior probability that an object with these properties exists AND shows itself (at least
``min_visible`` pixels) in the image. Hidden objects still count in ``K``: the count distribution stays
the model's. Per detection we also report

    type_probabilities_k[m] = #(members of type m) / #members     (conditional on existence),
    x, y: mean and sd (population, ddof = 0) over all members,
    size: mean and sd over the members of the most probable type (sizes of different types mean
          different things: a square's half side vs a circle's radius),
    angle: circular mean over the members of the most probable type, modulo that type's period P:
           angle = P/(2 pi) * arg(mean exp(2 pi i theta / P)) mod P; its circular sd is
           P/(2 pi) * sqrt(-2 log R) with R the mean resultant length; 0 for rotation-invariant types,

and for the whole posterior the count distribution ``P(K = k)`` and its mean.

This module only summarises; plotting lives in ``experiments``.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from model.prior import ScenePrior

DEFAULT_GATE = 0.5
"""Largest matching distance, in units of the cluster's size (half a radius)."""
COPY_GATE = 0.25
"""Largest distance, in units of the larger object's size, at which an object of a draw is a copy of
another object of that draw (step 0). Tighter than ``DEFAULT_GATE``: the stacked copies on the detection
benchmark sat 0.05-0.18 from their twins. The price: a real object seen only as a thin ring behind a
smaller one of another colour is merged into it when the ring is narrower than a quarter of its size
(a 2 px ring around a radius-8 disc, 0.2; 3 px or more is kept apart)."""


MIN_VISIBLE_PIXELS = 1
"""An object sample counts towards a detection only if it shows at least this many pixels in its draw."""


class Detection(NamedTuple):
    """One posterior detection (a cluster of object samples across draws and chains).

    type : name of the most probable type.
    x, y : posterior mean centre (pixels; x the column, y the row).
    size : posterior mean size of the most probable type's members.
    size2 : posterior mean second size (equal to ``size`` for one-size types).
    angle : circular mean angle modulo the type's period (0 for rotation-invariant types).
    probability : posterior probability that the object exists and is visible (module docstring).
    type_probabilities : ``{type name: P(type | exists)}`` over every type of the prior.
    x_sd, y_sd, size_sd : posterior standard deviations.
    angle_sd : circular standard deviation of the angle (0 for rotation-invariant types).
    num_members : number of object samples in the cluster.
    chain_probabilities : per chain, the fraction of its draws with an object in the cluster (the samples'
        leading axis is the chain when they have two or more leading axes; else one chain). Their mean is
        ``probability`` (every chain has as many draws); a detection held by one chain of ``M`` has
        ``probability = chain_probabilities[c] / M``.
    frequency : the share of draws with a member (``probability`` as this module computes it; it stays when
        ``kernels.existence_odds`` replaces ``probability`` by its bridge estimate).
    overlap : the bridge's overlap in [0, 1] when ``probability`` is ``kernels.existence_odds``'s estimate.
    """

    type: str
    x: float
    y: float
    size: float
    size2: float
    angle: float
    probability: float
    type_probabilities: dict[str, float]
    x_sd: float
    y_sd: float
    size_sd: float
    angle_sd: float
    num_members: int
    chain_probabilities: tuple[float, ...] = ()
    frequency: float | None = None
    overlap: float | None = None


class PosteriorSummary(NamedTuple):
    """The label-invariant summary of a scene posterior.

    detections : detections sorted by decreasing probability.
    count_distribution : ``{"k": P(K = k)}`` for ``k = 0..max observed count``.
    count_mean : posterior mean of the number of objects.
    num_draws : ``S``, the number of posterior draws summarised (chains x draws).
    member_slots : ``(D, S)`` int, per detection (in the order of ``detections``) and flattened draw, the
        slot of the draw's compacted arrays that is the detection's member, -1 where the draw has none
        (what ``kernels.existence_odds`` splits the draws by).
    centres : ``(D, 3)`` the clusters' centres ``(x, y, size)``: the means over all members, as the
        assignment's cost uses them.
    """

    detections: list[Detection]
    count_distribution: dict[str, float]
    count_mean: float
    num_draws: int
    member_slots: np.ndarray | None = None
    centres: np.ndarray | None = None


def summarise_detections(samples: Mapping[str, np.ndarray], type_names: Sequence[str],
                         angle_periods: Sequence[float], *, gate: float = DEFAULT_GATE,
                         max_iterations: int = 20, min_probability: float = 0.0,
                         merge_copies: bool = True, copy_gate: float = COPY_GATE,
                         min_visible: float = MIN_VISIBLE_PIXELS) -> PosteriorSummary:
    """Cluster posterior object samples into detections (see the module docstring for the method).

    Parameters
    ----------
    samples : ``num_objects`` of shape ``(...,)`` and compacted slot arrays ``kind, x, y, size, angle``
        (and optionally ``size2``) of shape ``(..., C)``, slot ``i`` active iff ``i < num_objects``
        (``model.scene.scene_to_sites`` per draw). Leading axes (chains, draws) are flattened to ``S``.
    type_names, angle_periods : per type index, its name and rotational period (0: rotation-invariant).
    gate : largest matching distance in units of the cluster size.
    max_iterations : bound on the refinement passes.
    min_probability : detections less probable than this are left out of the list (not of the counts).
    merge_copies : merge an object into another of the same draw within ``copy_gate`` (step 0; the one with
        the smaller ``depth`` -- in front -- is kept; without a ``depth`` sample, the lower slot).
    min_visible : an object counts only in the draws where it shows at least this many pixels (the
        ``visible`` sample, ``kernels.rjmcmc.scene_sites``; without it, or at 0, every object counts).
    """
    if gate <= 0:
        raise ValueError(f"gate must be positive, got {gate!r}")
    lead = np.shape(samples["num_objects"])
    counts = np.asarray(samples["num_objects"]).reshape(-1).astype(np.int64)
    num_draws = counts.shape[0]
    num_chains = int(lead[0]) if len(lead) >= 2 and lead[0] > 0 else 1
    if num_draws == 0:
        raise ValueError("no posterior draws to summarise")
    capacity = np.asarray(samples["x"]).shape[-1]
    if np.any(counts < 0) or np.any(counts > capacity):
        raise ValueError(f"num_objects must lie in [0, {capacity}]")
    fields = {name: np.asarray(samples[name]).reshape(num_draws, capacity)
              for name in ("kind", "x", "y", "size", "angle")}
    fields["size2"] = (np.asarray(samples["size2"]).reshape(num_draws, capacity) if "size2" in samples
                       else fields["size"])
    active = np.arange(capacity)[None, :] < counts[:, None]
    if merge_copies:
        depth = (np.asarray(samples["depth"]).reshape(num_draws, capacity) if "depth" in samples
                 else np.broadcast_to(np.arange(capacity, dtype=np.float64), (num_draws, capacity)))
        active = active & ~_copies_behind(fields, depth, active, copy_gate)
    if "visible" in samples and min_visible > 0:
        active = active & (np.asarray(samples["visible"]).reshape(num_draws, capacity) >= min_visible)
    counts_kept = active.sum(axis=1)
    draw_of, slot_of = np.nonzero(active)
    objects = {name: values[draw_of, slot_of].astype(np.float64) for name, values in fields.items()}
    objects["kind"] = objects["kind"].astype(np.int64)
    objects["chain"] = draw_of // max(num_draws // num_chains, 1)
    # objects of draw d are rows starts[d]:starts[d+1] (np.nonzero returns them in row-major order)
    starts = np.concatenate([[0], np.cumsum(counts_kept)])

    labels = _initial_assignment(objects, starts, gate)
    for _ in range(max_iterations):
        centres = _cluster_means(objects, labels)
        new_labels = _assign(objects, starts, centres, gate)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels

    num_clusters = labels.max() + 1 if labels.size else 0
    detections = [_describe(objects, labels == k, num_draws, type_names, angle_periods, num_chains)
                  for k in range(num_clusters)]
    members = np.full((num_clusters, num_draws), -1, np.int64)
    members[labels, draw_of] = slot_of
    centres = _cluster_means(objects, labels)
    kept = [k for k in range(num_clusters) if detections[k].probability >= min_probability]
    kept.sort(key=lambda k: (-detections[k].probability, detections[k].x, detections[k].y))
    hist = np.bincount(counts, minlength=1) / num_draws
    distribution = {str(k): float(p) for k, p in enumerate(hist)}
    return PosteriorSummary([detections[k] for k in kept], distribution, float(counts.mean()), num_draws,
                            members[kept].reshape(len(kept), num_draws), centres[kept].reshape(len(kept), 3))


def summarise_scene_posterior(samples: Mapping[str, np.ndarray], prior: ScenePrior, **options) -> PosteriorSummary:
    """``summarise_detections`` with the type names and angle periods taken from ``prior``."""
    return summarise_detections(samples, [t.name for t in prior.types], [t.angle_period for t in prior.types],
                                **options)


def detections_document(summary: PosteriorSummary, shape: tuple[int, int], diagnostics: Mapping[str, object]) -> dict:
    """The whole ``detections.json`` document (DESIGN.md): image size, count posterior, objects, diagnostics.

    ``shape`` is the image's ``(H, W)``; ``diagnostics`` holds ``rhat_count``, ``ess_count``,
    ``rhat_log_lik``, ... as computed by ArviZ.
    """
    height, width = int(shape[0]), int(shape[1])
    return {"width": width, "height": height, "count_distribution": dict(summary.count_distribution),
            "count_mean": summary.count_mean, "objects": [detection_record(d) for d in summary.detections],
            "diagnostics": dict(diagnostics)}


def detection_record(detection: Detection) -> dict:
    """A detection as a ``detections.json`` object (exactly DESIGN.md's fields)."""
    return {
        "type": detection.type, "x": detection.x, "y": detection.y, "size": detection.size,
        "angle": detection.angle, "probability": detection.probability,
        "type_probabilities": dict(detection.type_probabilities),
        "x_sd": detection.x_sd, "y_sd": detection.y_sd, "size_sd": detection.size_sd,
    }


def _copies_behind(fields: Mapping[str, np.ndarray], depth: np.ndarray, active: np.ndarray,
                   gate: float) -> np.ndarray:
    """``(S, C)`` bool: active objects with an active object of the same draw in front of them (smaller
    depth, ties to the lower slot) within the gate, ``[(dx^2 + dy^2 + ds^2) / max(s_i, s_j)^2] <= gate^2``.
    Every object with a copy in front of it is dropped, so a stack of copies keeps its front-most member."""
    k = int(active.sum(axis=1).max()) if active.size else 0  # slots are compacted: the rest are inactive
    out = np.zeros(active.shape, bool)
    if k < 2:
        return out
    x, y, size = fields["x"][:, :k], fields["y"][:, :k], fields["size"][:, :k]
    depth, active = depth[:, :k], active[:, :k]
    d2 = ((x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2
          + (size[:, :, None] - size[:, None, :]) ** 2)
    scale = np.maximum(np.maximum(size[:, :, None], size[:, None, :]), 1e-6) ** 2
    slot = np.arange(depth.shape[1])
    # in_front[d, i, j]: object j is in front of object i in draw d
    in_front = (depth[:, None, :] < depth[:, :, None]) | ((depth[:, None, :] == depth[:, :, None])
                                                          & (slot[None, None, :] < slot[None, :, None]))
    pair = active[:, :, None] & active[:, None, :] & in_front & (d2 <= gate * gate * scale)
    out[:, :k] = pair.any(axis=2)
    return out


def _match_cost(objects: Mapping[str, np.ndarray], rows: slice, centres: np.ndarray) -> np.ndarray:
    """``(n_objects, n_clusters)`` scaled squared distance; centres are ``(K, 3)`` of ``(x, y, size)``."""
    pts = np.stack([objects["x"][rows], objects["y"][rows], objects["size"][rows]], axis=1)
    diff = pts[:, None, :] - centres[None, :, :]
    return np.sum(diff * diff, axis=-1) / np.maximum(centres[None, :, 2], 1e-6) ** 2


def _gated_matches(cost: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one minimum-cost matching restricted to pairs within the gate."""
    if cost.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    limit = gate * gate
    # pairs beyond the gate get a cost that no in-gate matching can exceed, then are dropped: this
    # maximises the number of in-gate matches first, their total cost second
    big = limit * (min(cost.shape) + 1) + 1.0
    rows, cols = linear_sum_assignment(np.where(cost <= limit, cost, big))
    keep = cost[rows, cols] <= limit
    return rows[keep], cols[keep]


def _initial_assignment(objects: Mapping[str, np.ndarray], starts: np.ndarray, gate: float) -> np.ndarray:
    labels = np.full(starts[-1], -1, np.int64)
    sums = np.zeros((0, 3))
    members = np.zeros(0)
    for d in range(len(starts) - 1):
        rows = slice(starts[d], starts[d + 1])
        n = starts[d + 1] - starts[d]
        if n == 0:
            continue
        pts = np.stack([objects["x"][rows], objects["y"][rows], objects["size"][rows]], axis=1)
        matched_obj, matched_cl = _gated_matches(_match_cost(objects, rows, sums / members[:, None]), gate)
        local = np.full(n, -1, np.int64)
        local[matched_obj] = matched_cl
        fresh = np.nonzero(local < 0)[0]
        local[fresh] = len(members) + np.arange(len(fresh))
        sums = np.concatenate([sums, np.zeros((len(fresh), 3))])
        members = np.concatenate([members, np.zeros(len(fresh))])
        np.add.at(sums, local, pts)
        np.add.at(members, local, 1.0)
        labels[rows] = local
    return labels


def _cluster_means(objects: Mapping[str, np.ndarray], labels: np.ndarray) -> np.ndarray:
    k = labels.max() + 1 if labels.size else 0
    n = np.bincount(labels, minlength=k).astype(np.float64)
    cols = [np.bincount(labels, weights=objects[name], minlength=k) / n for name in ("x", "y", "size")]
    return np.stack(cols, axis=1) if k else np.zeros((0, 3))


def _assign(objects: Mapping[str, np.ndarray], starts: np.ndarray, centres: np.ndarray, gate: float) -> np.ndarray:
    labels = np.full(starts[-1], -1, np.int64)
    extra: list[np.ndarray] = []
    for d in range(len(starts) - 1):
        rows = slice(starts[d], starts[d + 1])
        n = starts[d + 1] - starts[d]
        if n == 0:
            continue
        # clusters opened earlier in this pass can take objects of later draws
        current = np.concatenate([centres, np.array(extra).reshape(-1, 3)])
        matched_obj, matched_cl = _gated_matches(_match_cost(objects, rows, current), gate)
        local = np.full(n, -1, np.int64)
        local[matched_obj] = matched_cl
        for i in np.nonzero(local < 0)[0]:
            local[i] = len(centres) + len(extra)
            o = starts[d] + i
            extra.append(np.array([objects["x"][o], objects["y"][o], objects["size"][o]]))
        labels[rows] = local
    # renumber densely in order of first appearance so that converged passes compare equal
    _, first, dense = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[dense].astype(np.int64)


def _describe(objects: Mapping[str, np.ndarray], mask: np.ndarray, num_draws: int,
              type_names: Sequence[str], angle_periods: Sequence[float], num_chains: int = 1) -> Detection:
    kinds = objects["kind"][mask]
    type_counts = np.bincount(kinds, minlength=len(type_names)).astype(np.float64)
    type_probs = type_counts / type_counts.sum()
    best = int(np.argmax(type_counts))
    of_best = mask & (objects["kind"] == best)
    size, size2 = objects["size"][of_best], objects["size2"][of_best]
    period = float(angle_periods[best])
    if period > 0:
        phase = np.exp(2j * math.pi * objects["angle"][of_best] / period).mean()
        angle = (period / (2 * math.pi) * np.angle(phase)) % period
        resultant = min(abs(phase), 1.0)
        angle_sd = period / (2 * math.pi) * math.sqrt(-2.0 * math.log(resultant)) if resultant > 0 else math.inf
    else:
        angle, angle_sd = 0.0, 0.0
    return Detection(
        type=str(type_names[best]), x=float(objects["x"][mask].mean()), y=float(objects["y"][mask].mean()),
        size=float(size.mean()), size2=float(size2.mean()), angle=float(angle),
        probability=float(mask.sum() / num_draws), frequency=float(mask.sum() / num_draws),
        type_probabilities={str(name): float(p) for name, p in zip(type_names, type_probs)},
        x_sd=float(objects["x"][mask].std()), y_sd=float(objects["y"][mask].std()),
        size_sd=float(size.std()), angle_sd=float(angle_sd), num_members=int(mask.sum()),
        chain_probabilities=tuple(float(c) for c in np.bincount(objects["chain"][mask], minlength=num_chains)
                                  * num_chains / num_draws),
    )
