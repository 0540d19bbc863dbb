"""Discrete stand-ins for the continuous pieces of the fitted proposals, so that exact reversibility tests reach
the moves that redraw an object from them (``replace``, ``split_merge_fit``, ``replace_local``, ``split_merge_pair``,
``split_merge_close``).

A proposal ratio only evaluates the proposal at points: ``log r = log q_rev(S | S') - log q_fwd(S' | S)``. If every
continuous draw of an object is replaced by a draw from finitely many ATOMS with probabilities ``p_a``, and its log
density by ``log p_a`` at the atoms (``-inf`` elsewhere), the moves' ratio formulas are unchanged (pmf for density), a
reverse proposal returns EXACTLY to the start with positive probability, and ``rjmcmc_checks.assert_reversible`` can
check that every return carries minus the forward ratio. What stays real is everything the moves build on top of the
pieces: the object and pair choices, the neighbour counts, box areas and offset densities, the near-candidate weights
``v_c``, the mixture weights of ``Q`` and which anchors each density is evaluated at.

``use_atom_proposals`` swaps, for one test (``monkeypatch``):

- a candidate's density ``g_c`` (``object_proposal._candidate_draw`` / ``_type_log_terms``): the point mass at row
  ``c`` of the table (its kind, centre, sizes and angle) with depth ``ATOM_DEPTH``;
- the jitter ``j(. | a)`` of ``kernels.moves.local_refit`` (``_draw_jitter`` / ``_log_jitter``): ``a`` with its
  centre moved by ``+JITTER_STEP`` in ``x`` (probability ``JITTER_UP``) or by ``-JITTER_STEP`` (the rest), all else
  kept. Asymmetric, so a jitter evaluated around the wrong anchor or in the wrong direction shows.

With ``log p_prior = -inf`` (``atom_table``) the fitted ``q = p f + (1 - p) sum_c w_c g_c`` is then the pmf
``sum_c w_c [nu = atom_c]``, and the local ``Q`` a pmf on the atoms and their jitters. Scenes whose objects are
atoms (``first_atoms``), centres and step dyadic, keep every coordinate exact in float32, so returns compare equal.

The pieces replaced here have their own tests against their draws (the importance identities of
test_moves_object_proposal.py and test_moves_local_refit.py); this module is for the moves' assembly of them.
"""

from __future__ import annotations

import contextlib
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import kernels.moves.local_refit as local_refit
import kernels.moves.object_proposal as object_proposal
from kernels.moves.object_proposal import ObjectProposal
from kernels.scene_state import Move, MoveContext
from model.prior import ScenePrior
from model.scene import Scene, scene_from_lists
from model.types import Array, PRNGKey
from quick_compile import quick_compile
from rjmcmc_checks import assert_reversible

ATOM_DEPTH = 0.5
"""The depth of every atom (the real ``g_c`` draws it ``U(0, 1)``, a factor 1 of its density)."""
JITTER_STEP = 0.25
"""The discrete jitter's centre step (px), dyadic so that ``(x + step) - step == x`` exactly."""
JITTER_UP = 0.7
"""Probability of the step ``+JITTER_STEP``."""

ATOMS_SHAPE = (24, 32)
"""The image shape of ``atoms_around_a_pair``."""

FIELDS = ("kind", "x", "y", "size", "size2", "angle")


def atom_table(scene: Scene, weights: np.ndarray) -> ObjectProposal:
    """A candidate table whose rows are the active objects of ``scene`` (in slot order, types' conventions kept:
    ``size2 = size`` for one-size types, angle 0 for rotation-invariant ones), row ``c`` with probability
    ``weights[c]`` (normalised here), and no prior part (``log p_prior = -inf``)."""
    active = np.asarray(scene.active)
    w = np.asarray(weights, np.float64)
    assert w.shape == (active.sum(),) and np.all(w > 0), "one positive weight per active object"
    rows = {name: np.asarray(getattr(scene, name))[active] for name in FIELDS}
    ones = np.ones_like(rows["x"])
    return ObjectProposal(**rows, sd_loc=ones, sd_size=ones, log_weight=np.log(w / w.sum()).astype(np.float32),
                          log_p_prior=np.float32(-np.inf))


def _atom_draw(k_c: PRNGKey, k_noise: PRNGKey, k_depth: PRNGKey, prior, prop: ObjectProposal,
               log_weights: Array) -> dict[str, Array]:
    """Row ``c ~ Categorical(log_weights)``, the object exactly at it (``object_proposal._candidate_draw``'s place)."""
    del k_noise, k_depth, prior
    c = jax.random.categorical(k_c, jnp.where(jnp.isfinite(log_weights), log_weights, -1e30))
    return {**{name: getattr(prop, name)[c] for name in FIELDS}, "depth": jnp.float32(ATOM_DEPTH)}


def _atom_log_terms(prior, prop: ObjectProposal, kind: Array, x: Array, y: Array, size: Array, size2: Array,
                    angle: Array) -> Array:
    """``(N,)`` ``log w_c + log g_c(nu)`` with ``g_c`` the point mass at row ``c`` (``_type_log_terms``' place; depth,
    which it does not see, is ``ATOM_DEPTH`` wherever it matters)."""
    del prior
    match = ((prop.kind == kind) & (prop.x == x) & (prop.y == y) & (prop.size == size) & (prop.size2 == size2)
             & (prop.angle == angle))
    return jnp.where(match, 0.0, -jnp.inf) + prop.log_weight


def _atom_jitter_draw(key: PRNGKey, prior, anchor: dict[str, Array]) -> dict[str, Array]:
    """``anchor`` moved by ``+-JITTER_STEP`` in ``x`` (``local_refit._draw_jitter``'s place)."""
    del prior
    up = jax.random.uniform(key) < JITTER_UP
    return dict(anchor, x=anchor["x"] + jnp.where(up, JITTER_STEP, -JITTER_STEP))


def _atom_jitter_log(prior, obj: dict[str, Array], anchor: dict[str, Array]) -> Array:
    """``log j(obj | anchor)`` of ``_atom_jitter_draw`` (``local_refit._log_jitter``'s place)."""
    del prior
    same = jnp.all(jnp.stack([obj[name] == anchor[name] for name in FIELDS + ("depth",) if name != "x"]))
    up, down = obj["x"] == anchor["x"] + JITTER_STEP, obj["x"] == anchor["x"] - JITTER_STEP
    return jnp.where(same & up, math.log(JITTER_UP), jnp.where(same & down, math.log(1.0 - JITTER_UP), -jnp.inf))


def use_atom_proposals(monkeypatch) -> None:
    """Swap the candidate densities and the local jitter for their discrete stand-ins (module docstring) until the
    test ends. Moves must be built and traced after the call."""
    monkeypatch.setattr(object_proposal, "_candidate_draw", _atom_draw)
    monkeypatch.setattr(object_proposal, "_type_log_terms", _atom_log_terms)
    monkeypatch.setattr(local_refit, "_draw_jitter", _atom_jitter_draw)
    monkeypatch.setattr(local_refit, "_log_jitter", _atom_jitter_log)


def atoms_around_a_pair(capacity: int) -> Scene:
    """Five atoms on an ``ATOMS_SHAPE`` image, valid under the move tests' priors: a circle and a square centred in each
    other's boxes (a pair to merge), a rectangle and a circle apart, and a square near the pair; every coordinate
    dyadic. A test starts from the first three (``first_atoms``) and proposes from all five."""
    return scene_from_lists(capacity, [0, 1, 2, 0, 1], [12.0, 14.5, 25.0, 6.0, 13.0], [10.0, 11.0, 17.0, 19.0, 9.5],
                            [4.0, 2.5, 2.0, 2.5, 3.0], size2=[4.0, 2.5, 3.0, 2.5, 3.0],
                            angle=[0.0, 0.5, 1.0, 0.0, 0.25])


ATOM_WEIGHTS = np.array([0.4, 0.25, 0.15, 0.12, 0.08])
"""The atoms' probabilities: all different, so a dropped or misplaced ``log q`` term shows."""


def first_atoms(atoms: Scene, count: int) -> Scene:
    """The start scene: the first ``count`` atoms active, at depth ``ATOM_DEPTH``."""
    active = jnp.arange(atoms.active.shape[0]) < count
    return atoms._replace(depth=jnp.full_like(atoms.depth, ATOM_DEPTH), active=active)


def assert_reversible_on_atoms(monkeypatch, prior: ScenePrior, build: Callable[[MoveContext], Move], change: int,
                               seed: int) -> int:
    """``rjmcmc_checks.assert_reversible`` of the move ``build(ctx)`` with the discrete stand-ins
    (``use_atom_proposals``), the fitted table the five atoms of ``atoms_around_a_pair`` (``ATOM_WEIGHTS``) and
    the start their first three; compiled with most XLA optimisations off (the check's cost is compiling).
    Returns the number of reverse proposals checked."""
    use_atom_proposals(monkeypatch)
    atoms = atoms_around_a_pair(prior.capacity)
    ctx = MoveContext(prior, None, ATOMS_SHAPE, atom_table(atoms, ATOM_WEIGHTS))
    with contextlib.contextmanager(quick_compile)():
        return assert_reversible(ctx, build(ctx), first_atoms(atoms, 3), seed=seed, change=change)
