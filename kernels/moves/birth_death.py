"""Birth/death moves (report §3.1.4): add an object drawn from a proposal, or delete a uniform one.

Target and measure
------------------
The prior density of the ordered tuple of the ``K`` active objects is ``p(nu_1..nu_K) = T(K) prod_j f(nu_j)``
(``T`` the Poisson count truncated at the capacity ``C``, ``f`` the object density: type
``lambda_m / Lambda``, location ``w(x, y) / |B|_w``, uniform sizes and angle, depth ``U(0, 1)``).
Which slots hold the objects carries no information: every move here treats the objects as a set
(births go into the first free slot, deaths pick a uniform active object), so the chain of *sets* of
objects is itself Markov, and it suffices that its kernel is reversible for the law of the set. With
insertion at a uniformly random position of the tuple, which gives the same set transition, the
proposal densities on tuples are

    birth  K -> K+1 :  P_b * q(nu) / (K + 1)        (nu ~ q, inserted at one of K + 1 positions)
    death  K+1 -> K :  P_d * 1 / (K + 1)            (a uniform object of the K + 1 removed)

so the Metropolis-Hastings ratio of a birth of ``nu`` is (``L`` the likelihood)

    A_birth = L'/L * [T(K+1) f(nu) / T(K)] * [P_d / (K+1)] / [P_b q(nu) / (K+1)]
            = L'/L * T(K+1)/T(K) * f(nu) / q(nu),                 P_b = P_d = 1/2,

and a death of ``nu`` has ``A_death = 1 / A_birth`` (the birth density evaluated at the deleted object,
for the state *after* the deletion). For a homogeneous prior ``T(K+1)/T(K) = Lambda |B| / (K+1)`` when
``K + 1 <= C``. The report's eq. 15 instead carries ``lambda_delta^{N+1} N! Lambda (K+1) / ...`` --
a mixture of per-type Poisson factors and a wrong ``K + 1``; with a single count prior over the
type-labelled objects the type factors are part of ``f`` and ``q`` and cancel when births draw the type
with probability ``lambda_m / Lambda``.

Capacity: ``T(C + 1) = 0``, so a birth at ``K = C`` is rejected outright (``valid = False``); so is a
death at ``K = 0``. The choice birth/death is a fair coin at every ``K``, so ``P_d / P_b = 1`` even at
the boundaries (the blocked proposal just counts as a rejection). ``capacity_hit(key, state)`` tells
whether the step with that key was such a blocked birth, so the kernel can count capacity hits.

Two variants
------------
``build_birth_death_move``: ``q = f`` (location uniform over the image, or from the prior's intensity
map), so ``A_birth = L'/L * T(K+1)/T(K)``; ``metropolis_hastings_step`` adds ``log T(K+1)/T(K) + log f``
from ``log_prior``, and the move passes ``log q(old|new) - log q(new|old) = -log f(nu)``.

``build_data_driven_birth_death_move``: types, sizes, angle and depth from the prior, the location
from a per-pixel proposal map ``m`` (``kernels.moves.prior_draws``), a mixture

    m = p_uniform / (H W) + (1 - p_uniform) * s / sum(s),

with ``s`` a "surprise" score of each pixel under a robust background fit (``surprise_map``). The
birth density is ``q(nu) = f(nu) * m(x, y) / [w(x, y) / |B|_w]``: the location factor of ``f`` replaced
by the map's. The map depends on the IMAGE ONLY, not on the current scene. That is a deliberate choice:
a state-dependent map (e.g. residuals of the current fit) is also valid, but then the reverse of a
death needs the map of the state after the deletion, i.e. a full re-render of every pixel the deleted
object owned and a renormalisation over the whole image -- not available from the window engine's
API and O(H W) per move. An image-only map is exact, costs O(1) per move after one O(H W) build, and
still puts births where the background explains the data badly. The uniform component keeps ``q > 0``
wherever ``f > 0`` (needed for the deaths of objects in unsurprising places).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from kernels.moves.prior_draws import (draw_location_from_map, draw_object_parameters, draw_uniform_location,
                                       first_free_slot, log_map_density)
from kernels.moves.slot_choice import choose_slot
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import log_location_density, log_object_density
from model.render import as_channels
from model.scene import capacity_of, num_objects
from model.types import Array, Image, PRNGKey

# (key -> (x, y)) and ((x, y) -> log q_location - log prior location density)
LocationDraw = Callable[[PRNGKey], tuple[Array, Array]]
LogLocationRatio = Callable[[Array, Array], Array]


def proposes_birth(key: PRNGKey) -> Array:
    """Whether the birth/death step run with ``key`` proposes a birth (the fair coin of the move)."""
    return jax.random.uniform(jax.random.split(key, 4)[0]) < 0.5


def capacity_hit(key: PRNGKey, state: SceneState) -> Array:
    """Whether the birth/death step run with ``key`` on ``state`` is a birth blocked by the capacity."""
    return proposes_birth(key) & (num_objects(state.scene) >= capacity_of(state.scene))


def build_birth_death_move(ctx: MoveContext) -> Move:
    """Birth from the prior (uniform location, or the prior's intensity map) / uniform death.

    ``A_birth = L'/L * T(K+1) / T(K)``, ``A_death`` its inverse (module docstring).
    """
    prior, shape = ctx.prior, ctx.shape
    if prior.intensity is None:
        draw = lambda key: draw_uniform_location(key, shape)
    else:
        with np.errstate(divide="ignore"):
            log_w = jnp.asarray(np.log(prior.intensity / prior.intensity.sum()), jnp.float32)
        draw = lambda key: draw_location_from_map(key, log_w)
    # q's location factor is the prior's own: the ratio q/f is 1
    return _build(ctx, draw, lambda x, y: jnp.zeros((), jnp.float32))


def build_data_driven_birth_death_move(ctx: MoveContext, proposal_map: Array | np.ndarray | None = None,
                                       p_uniform: float = 0.5, max_score: float = 100.0) -> Move:
    """Births located from a proposal map, deaths uniform (module docstring).

    Parameters
    ----------
    ctx : the move context.
    proposal_map : ``(H, W)`` non-negative weights ``s``; default ``surprise_map(ctx.image)`` (uniform
        when there is no image).
    p_uniform : weight of the uniform component of the mixture, in ``(0, 1]``.
    max_score : cap of the per-pixel surprise score (keeps a few outliers from taking all births).
    """
    if not (0.0 < p_uniform <= 1.0):
        raise ValueError(f"p_uniform must be in (0, 1], got {p_uniform!r}")
    h, w = ctx.shape
    if proposal_map is None:
        scores = (surprise_map(ctx.image, max_score) if ctx.has_likelihood
                  else jnp.zeros((h, w), jnp.float32))
    else:
        scores = jnp.asarray(proposal_map, jnp.float32)
        if scores.shape != (h, w):
            raise ValueError(f"proposal_map has shape {scores.shape}, but the image is {(h, w)}")
    log_m = log_proposal_map(scores, p_uniform)
    prior, shape = ctx.prior, ctx.shape

    def log_location_ratio(x: Array, y: Array) -> Array:
        return log_map_density(log_m, x, y) - log_location_density(prior, x, y, shape)

    return _build(ctx, lambda key: draw_location_from_map(key, log_m), log_location_ratio)


def log_proposal_map(scores: Array, p_uniform: float) -> Array:
    """``log m``, ``m = p_uniform / (H W) + (1 - p_uniform) s / sum(s)`` (uniform when ``sum(s) = 0``)."""
    h, w = scores.shape
    scores = jnp.maximum(scores, 0.0)
    total = jnp.sum(scores)
    shaped = jnp.where(total > 0, scores / jnp.where(total > 0, total, 1.0), 1.0 / (h * w))
    return jnp.log(p_uniform / (h * w) + (1.0 - p_uniform) * shaped)


def surprise_map(image: Image, max_score: float = 100.0) -> Array:
    """Per-pixel surprise under a robust background fit: ``min(sum_ch z^2, max_score)``.

    ``z = (y - median) / (1.4826 MAD)`` per channel, the median and MAD over the whole image (the
    background covers most of it, so they estimate its level and noise and ignore the objects).
    Pure ``jnp``: the map may be built from a traced image.
    """
    y = as_channels(image)
    flat = y.reshape(-1, y.shape[-1])
    med = jnp.median(flat, axis=0)
    mad = 1.4826 * jnp.median(jnp.abs(flat - med), axis=0)
    scale = jnp.maximum(mad, 1e-3)  # a noise-free background has MAD 0; 1e-3 is below 8-bit resolution
    z2 = jnp.sum(((y - med) / scale) ** 2, axis=-1)
    return jnp.minimum(z2, max_score)


def _build(ctx: MoveContext, draw_location: LocationDraw, log_location_ratio: LogLocationRatio) -> Move:
    """The birth/death move for a location proposal; ``log q(nu) = log f(nu) + log_location_ratio(x, y)``."""
    prior, shape = ctx.prior, ctx.shape

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_dir, k_loc, k_par, k_rest = jax.random.split(key, 4)
        k_slot, k_acc = jax.random.split(k_rest)
        is_birth = jax.random.uniform(k_dir) < 0.5  # the same coin as proposes_birth(key)
        scene = state.scene
        count = num_objects(scene)
        capacity = capacity_of(scene)

        # birth: a new object in the first free slot
        free = first_free_slot(scene.active)
        x, y = draw_location(k_loc)
        born = replace_slot(scene, free, x=x, y=y, active=True, **draw_object_parameters(k_par, prior))
        log_q_born = log_object_density(prior, born, shape)[free] + log_location_ratio(x, y)

        # death: a uniform active object; its birth density for the state after the deletion (the map
        # depends on the image only, so it is the same map)
        victim, _ = choose_slot(k_slot, scene.active)
        died = replace_slot(scene, victim, active=False)
        log_q_died = (log_object_density(prior, scene, shape)[victim]
                      + log_location_ratio(scene.x[victim], scene.y[victim]))

        new_scene = jax.tree_util.tree_map(lambda b, d: jnp.where(is_birth, b, d), born, died)
        slot = jnp.where(is_birth, free, victim)
        log_proposal_ratio = jnp.where(is_birth, -log_q_born, log_q_died)
        valid = jnp.where(is_birth, count < capacity, count > 0)
        return Proposal(k_acc, new_scene, jnp.stack([slot, slot]), log_proposal_ratio, valid)

    return ProposalMove(ctx, propose)
