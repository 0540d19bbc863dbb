"""A starting scene for the detector's chains: greedy forward selection of the fitted object candidates.

The chains' start does not change what they converge to (warm-up is discarded), only how fast. Started
from the blob segmentation (``experiments.segmentation_start``), the default mixture's chains on the
detection benchmark's 128 x 128 scenes stayed 400-700 nats below the true scene after 2,500 iterations,
each keeping pairs of slightly-off copies that together cover one true object, and R-hat of the count was
2-3. The fitted object proposal (``kernels.moves.object_proposal``) already holds sub-pixel candidates for
most objects, one per region and type, so the start is built from them directly:

1. the candidates are the proposal's rows with positive weight (one copy of each: the two widths share
   their centre, sizes and angle);
2. starting from the empty scene, every candidate is scored added in front of and behind all current
   objects, by the log joint ``log p(scene) + log p(image | scene)`` (``kernels.scene_state.init_state``,
   change from the window engine); the best addition is kept while it raises the log joint;
3. then every current object is scored removed, and the best removal is made while it raises the log
   joint (a candidate added early can be made redundant by later, better ones).

This is a greedy ascent of the posterior density over subsets of the candidates, so the start is a
local optimum of that restricted problem: a candidate-free object (one the proposal missed) is left to the
chains' births. Cost per addition: ``2 N`` window evaluations (``N`` candidates, one after another in a
``lax.map``), one per removal candidate, and one full render; one compilation per prior and image shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kernels.moves.object_proposal import ObjectProposal, default_num_candidates, fit_object_proposal
from kernels.scene_state import MoveContext, init_state, replace_slot
from model.prior import ScenePrior, log_prior
from model.scene import Scene, compact, empty_scene
from model.window import evaluate_change

MIN_GAIN = 1e-3
"""An addition or removal must raise the log joint by more than this (nats)."""


def candidate_table(image: np.ndarray, prior: ScenePrior) -> dict[str, np.ndarray]:
    """The distinct candidates of the fitted proposal: ``kind, x, y, size, size2, angle`` arrays."""
    prop = fit_object_proposal(np.asarray(image), prior, num_candidates=default_num_candidates(prior))
    keep = np.isfinite(np.asarray(prop.log_weight))
    fields = {name: np.asarray(getattr(prop, name))[keep] for name in ("kind", "x", "y", "size", "size2", "angle")}
    # the proposal lists every candidate in two widths; the centre, sizes and angle are the same
    rows = np.stack([fields[n].astype(np.float64) for n in fields], axis=1)
    _, first = np.unique(rows, axis=0, return_index=True)
    first = np.sort(first)
    return {name: value[first] for name, value in fields.items()}


def _scorers(prior: ScenePrior, shape: tuple[int, int]):
    """Compiled pieces of the search: ``render(image, scene) -> SceneState`` (full render), and
    ``gains(image, state, slot, table, depth) -> (add, remove)``: the log joint change of putting each
    candidate of ``table`` into ``slot`` at ``depth``, and of removing each object, from the window engine
    (``model.window.evaluate_change``) plus the prior change. Both kinds run through one
    ``evaluate_change`` (one compiled copy of the window engine); NaN (a window that does not fit) and
    invalid rows are ``-inf``."""

    def render(image, scene):
        return init_state(MoveContext(prior, image, shape), scene)

    def gains(image, state, slot, table, depth):
        rows = table[0].shape[0]
        cap = state.scene.active.shape[0]

        def one(i):
            is_add = i < rows
            r = jnp.minimum(i, rows - 1)
            j = jnp.clip(i - rows, 0, cap - 1)
            kind, x, y, size, size2, angle, valid = (a[r] for a in table)
            added = replace_slot(state.scene, slot, kind=kind, x=x, y=y, size=size, size2=size2, angle=angle,
                                 depth=depth, active=True)
            removed = replace_slot(state.scene, j, active=False)
            new = jax.tree_util.tree_map(lambda u, v: jnp.where(is_add, u, v), added, removed)
            changed = jnp.where(is_add, slot, j)
            delta, _ = evaluate_change(prior, image, state.scene, new, state.cache, jnp.stack([changed, changed]))
            gain = delta + log_prior(prior, new, shape) - state.log_prior
            ok = jnp.where(is_add, valid, state.scene.active[j]) & ~jnp.isnan(gain)
            return jnp.where(ok, gain, -jnp.inf)

        values = jax.lax.map(one, jnp.arange(rows + cap, dtype=jnp.int32))
        return values[:rows], values[rows:]

    return jax.jit(render), jax.jit(gains)


_SCORERS: dict = {}


def _scorer(prior: ScenePrior, shape: tuple[int, int]):
    # equal priors (a dataclass's repr lists every field) share the compiled search; a prior with an
    # intensity map (an array, shortened in its repr) goes by identity
    key = (repr(prior) if getattr(prior, "intensity", None) is None else id(prior), shape)
    if key not in _SCORERS:
        _SCORERS.clear()  # one prior and shape at a time (a benchmark's images share them)
        _SCORERS[key] = (prior, _scorers(prior, shape))
    return _SCORERS[key][1]


def greedy_scene(image: np.ndarray, prior: ScenePrior, candidates: dict[str, np.ndarray] | None = None,
                 max_objects: int | None = None) -> Scene:
    """The greedy start of ``image`` (module docstring); at most ``max_objects`` objects (default: half
    the slots, so births stay possible)."""
    image = jnp.asarray(np.asarray(image, np.float32))
    shape = tuple(image.shape[:2])
    cap = prior.capacity
    limit = cap // 2 if max_objects is None else int(max_objects)
    cand = candidate_table(np.asarray(image), prior) if candidates is None else candidates
    n = len(cand["x"])
    scene = empty_scene(cap)
    if n == 0 or limit == 0:
        return scene
    render, gains = _scorer(prior, shape)
    rows = max(n, default_num_candidates(prior) // 2)  # a fixed table length: one compilation per prior
    pad = lambda a, dtype: jnp.asarray(np.concatenate([np.asarray(a, dtype), np.zeros(rows - n, dtype)]))  # noqa: E731
    table = (pad(cand["kind"], np.int32), *(pad(cand[f], np.float32) for f in ("x", "y", "size", "size2", "angle")),
             pad(np.ones(n, bool), bool))
    state = render(image, scene)
    for _ in range(limit):
        active = np.asarray(state.scene.active)
        depths = np.asarray(state.scene.depth)[active]
        slot = jnp.int32(int(np.argmin(active)))  # the first free slot
        # in front of every current object, or behind all of them
        levels = (0.5,) if depths.size == 0 else (float(depths.min()) / 2, (1.0 + float(depths.max())) / 2)
        added = np.stack([np.asarray(gains(image, state, slot, table, jnp.float32(d))[0]) for d in levels])
        best = np.unravel_index(int(np.argmax(added)), added.shape)
        if not added[best] > MIN_GAIN:
            break
        c = best[1]
        scene = replace_slot(state.scene, slot, kind=int(cand["kind"][c]), x=float(cand["x"][c]),
                             y=float(cand["y"][c]), size=float(cand["size"][c]), size2=float(cand["size2"][c]),
                             angle=float(cand["angle"][c]), depth=levels[best[0]], active=True)
        state = render(image, scene)
        while int(np.sum(np.asarray(state.scene.active))) > 1:
            losses = np.asarray(gains(image, state, slot, table, jnp.float32(0.5))[1])
            j = int(np.argmax(losses))
            if not losses[j] > MIN_GAIN:
                break
            state = render(image, replace_slot(state.scene, j, active=False))
    scene = compact(state.scene)
    k = int(np.sum(np.asarray(scene.active)))
    # depths rescaled into (0, 1) in their order
    order = np.argsort(np.asarray(scene.depth)[:k])
    depth = np.asarray(scene.depth).copy()
    depth[order] = (np.arange(k) + 0.5) / max(k, 1)
    return scene._replace(depth=jnp.asarray(depth, jnp.float32))
