"""Object candidates refitted in context: every object of the greedy scene refitted, as every type, by the
exact log joint with the other objects in place, and added to the fitted object proposal.

Why. The fitted object proposal (``kernels.moves.object_proposal``) refits each region's candidate to a
pixel score that cannot see the objects around it: it scores an occluder's pixels as free and the image
border as nothing. For an object that is both hidden and cut by the border the candidates stay off: on the
accuracy study's seed 2, scene 8, the best candidate for the circle at the border behind another circle
is 56 nats (a square) or 62 nats (a circle) below the true scene, and 3 of 4 chains held it as a square
15-55 nats below the truth (the polished square is a local optimum: no local move turns it into the
circle); on seed 1, scene 5, the best candidate for a square behind a circle is 98 nats off.

What. Given the proposal fitted to ``image``:

1. the greedy scene ``G`` (``experiments.greedy_start``: forward selection of the candidates by the log
   joint) is the context;
2. for every object ``j`` of ``G`` and every type ``m`` with one size, with ``G \\ {j}`` rendered once, an
   object of type ``m`` at ``j``'s depth is fitted by maximising the exact change of the log joint
   ``log p(scene) + log p(image | scene)`` (``greedy_start``'s addition scores: one fixed window,
   ``model.window.fixed_window_change``) from the best of the table's type-``m`` candidates near ``j``
   (centre within ``r_j + NEAR`` px; ``j`` itself when it is of type ``m``), by the ascent the table's
   own refit uses on its pixel score (``object_proposal.pattern_ascent``: coordinate sweeps, a pattern
   search over all ``3^d - 1`` directions, fine sweeps; with the border directions near the border);
3. each fit becomes a candidate row (in both ``CANDIDATE_WIDTHS``) of the proposal; the context rows get
   ``CONTEXT_SHARE`` of the candidate mass, shared equally among the greedy objects and within one
   object among its types' distinct fits; the other rows keep their relative weights.

The table remains a function of the image alone (the greedy scene and the fits are deterministic given
the image), so every fitted move's acceptance ratio is unchanged: ``q`` is still an independence
proposal with the exact density ``object_proposal.log_density``, and ``q`` keeps its prior component.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from experiments.greedy_start import addition_gain, candidate_table, greedy_scene, scorer
from kernels.moves.object_proposal import CANDIDATE_WIDTHS, ObjectProposal, pattern_ascent
from model.prior import ScenePrior, circumradius
from model.scene import Scene

NEAR = 3.0
"""Table candidates centred within ``r_j + NEAR`` px of a greedy object start its fits."""
CONTEXT_SHARE = 0.5
"""Fraction of the candidate mass (``1 - p_prior`` of ``q``) on the context rows."""


def context_proposal(image: np.ndarray, prior: ScenePrior, proposal: ObjectProposal,
                     share: float = CONTEXT_SHARE) -> ObjectProposal:
    """``proposal`` with the context refits of ``image``'s greedy scene added (module docstring)."""
    fits = context_fits(image, prior, proposal)
    return with_rows(proposal, fits, share)


def context_fits(image: np.ndarray, prior: ScenePrior, proposal: ObjectProposal) -> list[list[tuple]]:
    """Per greedy object, its distinct fits ``(kind, x, y, size, angle, gain)`` (``gain``: the log joint of
    the scene with the fit against the scene without the object)."""
    image = np.asarray(image, np.float32)
    shape = tuple(image.shape[:2])
    table = candidate_table(image, prior, proposal)
    scene = greedy_scene(image, prior, table)
    render = scorer(prior, shape)[0]
    gains = _gains_program(prior, shape)
    img = jnp.asarray(image)
    active = np.asarray(scene.active)
    radius = np.asarray(circumradius(prior, scene.kind, scene.size, scene.size2))
    out = []
    for j in np.flatnonzero(active):
        without = render(img, scene._replace(active=scene.active.at[j].set(False)))
        depth = jnp.float32(float(scene.depth[j]))

        def score(kind: int, params: np.ndarray) -> np.ndarray:
            """Log joint gains of type-``kind`` objects with ``params`` rows ``(x, y, size, angle)``."""
            values = []
            for start in range(0, len(params), BATCH):
                chunk = np.zeros((BATCH, 4), np.float32)
                n = len(params[start:start + BATCH])
                chunk[:n] = params[start:start + BATCH]
                rows = (jnp.full((BATCH,), kind, jnp.int32), *(jnp.asarray(chunk[:, k]) for k in (0, 1, 2, 2, 3)))
                values.append(np.asarray(gains(img, without, jnp.int32(j), rows, depth))[:n])
            return np.concatenate(values)

        fits = []
        cx, cy = float(scene.x[j]), float(scene.y[j])
        for m, obj_type in enumerate(prior.types):
            if prior.rates[m] <= 0 or obj_type.has_size2:  # the ascent fits one size (size2 = size)
                continue
            near = (table["kind"] == m) & (np.hypot(table["x"] - cx, table["y"] - cy) <= radius[j] + NEAR)
            starts = np.stack([table[f][near] for f in ("x", "y", "size", "angle")], axis=1).astype(np.float64)
            if int(scene.kind[j]) == m:
                own = np.array([[cx, cy, float(scene.size[j]), float(scene.angle[j])]])
                starts = np.concatenate([starts, own])
            if len(starts) == 0:
                continue
            values = score(m, starts)
            if not np.isfinite(values.max()):
                continue
            reach = obj_type.max_circumradius() + 2.0
            at_border = min(cx, cy, shape[1] - cx, shape[0] - cy) < reach
            params, value = _ascend(lambda p: score(m, p), obj_type, starts[int(np.argmax(values))], at_border)
            fits.append((m, *params, value))
        out.append([f for n, f in enumerate(fits) if all(
            f[0] != g[0] or max(abs(f[1] - g[1]), abs(f[2] - g[2]), abs(f[3] - g[3])) > 0.05 for g in fits[:n])])
    return out


BATCH = 96
"""Parameter rows per call of the compiled scorer (at least the pattern search's 80 directions)."""
_PROGRAMS: dict = {}


def _gains_program(prior: ScenePrior, shape: tuple[int, int]):
    """``gains(image, state, slot, rows, depth)``: ``greedy_start.addition_gain`` of each of the ``BATCH``
    objects ``rows = (kind, x, y, size, size2, angle)`` (arrays), ``vmap``-ed and compiled with XLA's default
    optimisations (the refits make ~600 calls per image; ``greedy_start``'s quick-compiled, row-by-row
    program runs several times slower)."""
    key = (repr(prior) if getattr(prior, "intensity", None) is None else id(prior), shape)
    if key not in _PROGRAMS:
        _PROGRAMS.clear()
        _PROGRAMS[key] = jax.jit(lambda image, state, slot, rows, depth: jax.vmap(
            lambda *obj: addition_gain(prior, shape, image, state, slot, obj, depth))(*rows))
    return _PROGRAMS[key]


def _ascend(score, obj_type, start: np.ndarray, at_border: bool) -> tuple[tuple[float, float, float, float], float]:
    """``object_proposal.pattern_ascent`` of ``score`` (rows ``(x, y, size, angle)`` -> log joint gains; the
    angle wrapped into the type's period first) from ``start``: the fit and its gain."""
    period = obj_type.angle_period

    def wrapped(p: np.ndarray) -> np.ndarray:
        p = np.array(p, np.float64, ndmin=2)
        p[:, 3] = np.mod(p[:, 3], period) if period > 0 else 0.0
        return p

    extra = [np.array([sx, sy, 1.0, 0.0]) for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1))] if at_border else []
    params = wrapped(pattern_ascent(lambda p: score(wrapped(p)), np.asarray(start, np.float64),
                                    4 if period > 0 else 3, extra))[0]
    return tuple(float(v) for v in params), float(score(params[None])[0])


def with_rows(proposal: ObjectProposal, fits: list[list[tuple]], share: float = CONTEXT_SHARE) -> ObjectProposal:
    """``proposal`` with the ``fits`` (per object, its rows ``(kind, x, y, size, angle, ...)``) as candidates in
    both ``CANDIDATE_WIDTHS``: ``share`` of the candidate mass, equal per object, equal among an object's rows;
    the table's last rows make room when it is full (its smallest regions)."""
    fields = {name: np.array(getattr(proposal, name)) for name in ObjectProposal._fields}
    new = [(f, 1.0 / (len(obj) * len(fits))) for obj in fits for f in obj]
    if not new:
        return proposal
    widths = len(CANDIDATE_WIDTHS)
    total = len(fields["x"])
    used = int(np.sum(np.isfinite(fields["log_weight"])))
    k = min(len(new) * widths, total)
    keep = min(used, total - k)
    old_w = np.exp(fields["log_weight"][:keep].astype(np.float64))
    old_w = (1.0 - share) * old_w / old_w.sum() if keep and old_w.sum() > 0 else np.zeros(keep)
    new_share = share if keep and old_w.sum() > 0 else 1.0
    rows = {
        "kind": [f[0] for f, _ in new], "x": [f[1] for f, _ in new], "y": [f[2] for f, _ in new],
        "size": [f[3] for f, _ in new], "size2": [f[3] for f, _ in new], "angle": [f[4] for f, _ in new],
    }
    rep = lambda v: np.repeat(np.asarray(v), widths)[:k]  # noqa: E731
    out = {}
    for name in ("kind", "x", "y", "size", "size2", "angle"):
        dtype = fields[name].dtype
        out[name] = np.concatenate([fields[name][:keep], rep(rows[name]).astype(dtype), fields[name][keep + k:]])
    out["sd_loc"] = np.concatenate([fields["sd_loc"][:keep],
                                    np.tile([w[0] for w in CANDIDATE_WIDTHS], len(new))[:k].astype(np.float32),
                                    fields["sd_loc"][keep + k:]])
    out["sd_size"] = np.concatenate([fields["sd_size"][:keep],
                                     np.tile([w[1] for w in CANDIDATE_WIDTHS], len(new))[:k].astype(np.float32),
                                     fields["sd_size"][keep + k:]])
    new_w = rep([w for _, w in new]) * new_share / widths
    weights = np.concatenate([old_w, new_w])
    with np.errstate(divide="ignore"):
        log_w = np.log(weights / weights.sum())
    out["log_weight"] = np.concatenate([log_w, np.full(total - keep - k, -np.inf)]).astype(np.float32)
    out["log_p_prior"] = fields["log_p_prior"]
    return ObjectProposal(**out)


def log_joint_gap(image: np.ndarray, prior: ScenePrior, scene: Scene, proposal: ObjectProposal) -> list[float]:
    """Per active object of ``scene`` (e.g. the truth), the log joint of ``scene`` with that object replaced by
    its best narrow candidate of ``proposal`` within 4 px, minus the log joint of ``scene`` (0: the table
    holds the object; ``-inf``: no candidate near). A diagnostic of a table's quality."""
    from model.prior import log_prior
    from model.render import log_likelihood

    img = jnp.asarray(np.asarray(image, np.float32))
    shape = tuple(img.shape[:2])
    log_joint = jax.jit(lambda s: log_likelihood(prior, s, img) + log_prior(prior, s, shape))
    joint = lambda s: float(log_joint(s))  # noqa: E731
    base = joint(scene)
    cand = {name: np.asarray(getattr(proposal, name)) for name in ObjectProposal._fields}
    narrow = np.isfinite(cand["log_weight"]) & (cand["sd_loc"] <= min(w[0] for w in CANDIDATE_WIDTHS))
    gaps = []
    for i in np.flatnonzero(np.asarray(scene.active)):
        d = np.hypot(cand["x"] - float(scene.x[i]), cand["y"] - float(scene.y[i]))
        best = -math.inf
        for c in np.flatnonzero(narrow & (d < 4.0)):
            s = scene._replace(**{name: getattr(scene, name).at[i].set(cand[name][c])
                                  for name in ("kind", "x", "y", "size", "size2", "angle")})
            best = max(best, joint(s) - base)
        gaps.append(best)
    return gaps
