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
   objects, by the change of the log joint ``log p(scene) + log p(image | scene)`` (the likelihood's on
   one fixed-size window around the edit, ``model.window.fixed_window_change``); the best addition is
   kept while it raises the log joint;
3. then every current object is scored removed, and the best removal is made while it raises the log
   joint (a candidate added early can be made redundant by later, better ones);
4. a candidate that is a copy of a current object -- within ``kernels.detection_summary.DEFAULT_GATE``
   of it, the summary's notion of one object -- is not added: a slightly shifted second copy behind the
   first often raises the log joint (it claims a few edge pixels the first copy misses), and every
   chain would then start with, and keep, the duplicate.

This is a greedy ascent of the posterior density over subsets of the candidates, so the start is a
local optimum of that restricted problem: a candidate-free object (one the proposal missed) is left to the
chains' births. Cost per addition: ``2 N`` window evaluations (``N`` candidates, one after another in a
``lax.map``), one per removal candidate, and one full render. It runs before the sampler, on the
start-up path of ``skyscene detect``, so it avoids a second compiled copy of the window engine (12 s of a
cold run on a loaded 2-core CPU): its four small programs compile once per prior and shape, with most XLA
optimisations off (``QUICK_COMPILE``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from experiments.compiled_program import CompiledProgram
from kernels.detection_summary import DEFAULT_GATE
from kernels.moves.object_proposal import ObjectProposal, default_num_candidates, fit_object_proposal
from kernels.scene_state import MoveContext, init_state, replace_slot
from model.pixel_moments import Observation, grid_shape
from model.prior import ScenePrior, log_prior
from model.render import coverage, owner_from_coverage
from model.scene import Scene, empty_scene
from model.window import bounding_boxes, fixed_window_change

MIN_GAIN = 1e-3
"""An addition or removal must raise the log joint by more than this (nats)."""


def candidate_table(image: np.ndarray, prior: ScenePrior, proposal: ObjectProposal | None = None) -> dict[str, np.ndarray]:
    """The distinct candidates of the fitted proposal (``proposal``, default fitted to ``image`` here):
    ``kind, x, y, size, size2, angle`` arrays."""
    prop = (fit_object_proposal(np.asarray(image), prior, num_candidates=default_num_candidates(prior))
            if proposal is None else proposal)
    keep = np.isfinite(np.asarray(prop.log_weight))
    fields = {name: np.asarray(getattr(prop, name))[keep] for name in ("kind", "x", "y", "size", "size2", "angle")}
    # the proposal lists every candidate in two widths; the centre, sizes and angle are the same
    rows = np.stack([fields[n].astype(np.float64) for n in fields], axis=1)
    _, first = np.unique(rows, axis=0, return_index=True)
    first = np.sort(first)
    return {name: value[first] for name, value in fields.items()}


def _scorers(prior: ScenePrior, shape: tuple[int, int]):
    """Compiled pieces of the search: ``render(image, scene) -> SceneState`` (full render);
    ``additions(image, state, slot, table, depth)``, the log joint change of putting each candidate of
    ``table`` into the free ``slot`` at ``depth``; ``removals(image, state)``, that of removing each object;
    ``place(scene, slot, table, c, depth)``, the scene with candidate ``c`` put in. The likelihood changes
    come from ``model.window.fixed_window_change``; invalid rows (padding, inactive slots, windows that do not fit) are
    ``-inf``."""
    cap = prior.capacity

    def render(image, scene):
        return init_state(MoveContext(prior, image, shape), scene)

    def place(scene, slot, table, c, depth):
        return place_object(scene, slot, tuple(a[c] for a in table[:6]), depth)

    def additions(image, state, slot, table, depth):
        def gain(c):
            return addition_gain(prior, shape, image, state, slot, tuple(a[c] for a in table[:6]), depth)

        # padding rows (the table has a fixed length) are skipped, not scored
        one = lambda c: jax.lax.cond(table[6][c], gain, lambda _: jnp.float32(-jnp.inf), c)  # noqa: E731
        return jax.lax.map(one, jnp.arange(table[0].shape[0], dtype=jnp.int32))

    def removals(image, state):
        boxes = bounding_boxes(prior, state.scene, shape)

        def gain(j):
            new = replace_slot(state.scene, j, active=False)

            def new_owner(px, py, old):
                return owner_from_coverage(coverage(prior, new, px, py), new.depth)

            delta = fixed_window_change(prior, image, state.cache, new_owner, boxes[j], shape)
            value = delta + log_prior(prior, new, shape) - state.log_prior
            return jnp.where(jnp.isnan(value), -jnp.inf, value)

        one = lambda j: jax.lax.cond(state.scene.active[j], gain, lambda _: jnp.float32(-jnp.inf), j)  # noqa: E731
        return jax.lax.map(one, jnp.arange(cap, dtype=jnp.int32))

    return tuple(CompiledProgram(f, QUICK_COMPILE) for f in (render, additions, removals, place))


def place_object(scene: Scene, slot, obj: tuple, depth) -> Scene:
    """``scene`` with the object ``obj = (kind, x, y, size, size2, angle)`` active in ``slot`` at ``depth``."""
    kind, x, y, size, size2, angle = obj
    return replace_slot(scene, slot, kind=kind, x=x, y=y, size=size, size2=size2, angle=angle, depth=depth,
                        active=True)


def addition_gain(prior: ScenePrior, shape: tuple[int, int], image, state, slot, obj: tuple, depth):
    """The log joint change of putting ``obj = (kind, x, y, size, size2, angle)`` into the free ``slot`` of
    ``state`` at ``depth`` (``-inf`` where NaN: off the prior's support, or a window that does not fit)."""
    depths = jnp.concatenate([state.scene.depth, jnp.array([jnp.inf], jnp.float32)])
    new = place_object(state.scene, slot, obj, depth)
    one = Scene(*(f[slot] for f in new))

    def new_owner(px, py, old):
        # the added object takes the pixels it covers where it is in front of the current owner
        # (smaller depth, ties to the smaller slot: the full render's rule)
        covers = coverage(prior, Scene(*(f[None] for f in one)), px, py)[0]
        front = (depth < depths[old]) | ((depth == depths[old]) & (slot < old))
        return jnp.where(covers & front, slot, old)

    box = bounding_boxes(prior, one, shape)
    delta = fixed_window_change(prior, image, state.cache, new_owner, box, shape)
    value = delta + log_prior(prior, new, shape) - state.log_prior
    return jnp.where(jnp.isnan(value), -jnp.inf, value)


QUICK_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
"""XLA options of the search's programs: most optimisations off (``jax_disable_most_optimizations``'s
settings). The search runs for well under a second but its programs take 4-5 s to compile at the default
level on the start-up path of ``skyscene detect``, 2.5-3 s with these (measured alternately in one process,
128 x 128 benchmark scene, load ~4); the scores are the same functions (``tests/test_detect.py`` checks
them against full renders) and the start on that scene came out bit for bit the same."""


def _copies(cand: dict[str, np.ndarray], c: int) -> np.ndarray:
    """Candidates that describe the same object as candidate ``c`` (itself included): centre and size within
    ``DEFAULT_GATE`` of it, in units of its size (``kernels.detection_summary``'s matching cost)."""
    scale = max(float(cand["size"][c]), 1e-6)
    cost = ((cand["x"] - cand["x"][c]) ** 2 + (cand["y"] - cand["y"][c]) ** 2
            + (cand["size"] - cand["size"][c]) ** 2) / scale ** 2
    return cost <= DEFAULT_GATE ** 2


_SCORERS: dict = {}


def scorer(prior: ScenePrior, shape: tuple[int, int]):
    """The greedy search's compiled programs ``(render, additions, removals, place)`` (``_scorers``) for
    ``prior`` and ``shape``, cached: ``render(image, scene)`` is the full-render state the addition scores of
    ``greedy_scene`` and ``experiments.context_refit`` start from."""
    # equal priors (a dataclass's repr lists every field) share the compiled search; a prior with an
    # intensity map (an array, shortened in its repr) goes by identity
    key = (repr(prior) if getattr(prior, "intensity", None) is None else id(prior), shape)
    if key not in _SCORERS:
        _SCORERS.clear()  # one prior and shape at a time (a benchmark's images share them)
        _SCORERS[key] = (prior, _scorers(prior, shape))
    return _SCORERS[key][1]


def _remove_while_gaining(render, removals, image, state) -> tuple:
    """Step 3: remove the object whose removal raises the log joint most while one raises it by more than
    ``MIN_GAIN`` (one object is always kept); the state and the number removed."""
    removed = 0
    while int(np.sum(np.asarray(state.scene.active))) > 1:
        losses = np.asarray(removals(image, state))
        j = int(np.argmax(losses))
        if not losses[j] > MIN_GAIN:
            break
        active = np.asarray(state.scene.active).copy()
        active[j] = False
        state = render(image, state.scene._replace(active=jnp.asarray(active)))
        removed += 1
    return state, removed


def prune_scene(image: Observation, prior: ScenePrior, scene: Scene) -> tuple[Scene, int]:
    """Step 3 alone from ``scene`` (``prior.capacity`` slots): its objects removed one at a time while a
    removal raises the log joint of ``image`` -- an image or a ``model.pixel_moments.PixelMoments`` grid --
    by more than ``MIN_GAIN`` (a greedy ascent over subsets of the scene's objects); the pruned scene (the
    removed slots inactive, the rest unchanged) and the number removed."""
    render, _, removals, _ = scorer(prior, grid_shape(image))
    state, removed = _remove_while_gaining(render, removals, image, render(image, jax.tree.map(jnp.asarray, scene)))
    return state.scene, removed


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
    render, additions, removals, place = scorer(prior, shape)
    rows = max(n, default_num_candidates(prior) // 2)  # a fixed table length: one compilation per prior
    pad = lambda a, dtype: jnp.asarray(np.concatenate([np.asarray(a, dtype), np.zeros(rows - n, dtype)]))  # noqa: E731
    table = (pad(cand["kind"], np.int32), *(pad(cand[f], np.float32) for f in ("x", "y", "size", "size2", "angle")),
             pad(np.ones(n, bool), bool))
    state = render(image, scene)
    valid = np.ones(n, bool)
    for _ in range(limit):
        table = table[:6] + (pad(valid, bool),)
        active = np.asarray(state.scene.active)
        depths = np.asarray(state.scene.depth)[active]
        slot = jnp.int32(int(np.argmin(active)))  # the first free slot
        # in front of every current object, or behind all of them
        levels = (0.5,) if depths.size == 0 else (float(depths.min()) / 2, (1.0 + float(depths.max())) / 2)
        added = np.stack([np.asarray(additions(image, state, slot, table, jnp.float32(d))) for d in levels])
        best = np.unravel_index(int(np.argmax(added)), added.shape)
        if not added[best] > MIN_GAIN:
            break
        state = render(image, place(state.scene, slot, table, jnp.int32(best[1]), jnp.float32(levels[best[0]])))
        valid &= ~_copies(cand, best[1])
        state, _ = _remove_while_gaining(render, removals, image, state)
    # active slots first (their order kept), depths rescaled into (0, 1) in their order; in NumPy, so the
    # start costs no compilations beyond the four above
    fields = {name: np.asarray(value) for name, value in state.scene._asdict().items()}
    order = np.argsort(~fields["active"], kind="stable")
    fields = {name: value[order] for name, value in fields.items()}
    k = int(fields["active"].sum())
    depth = fields["depth"].copy()
    depth[np.argsort(depth[:k], kind="stable")] = (np.arange(k) + 0.5) / max(k, 1)
    fields["depth"] = depth.astype(np.float32)
    return Scene(**{name: jnp.asarray(value) for name, value in fields.items()})
