"""Morph move (report §3.1.3): change an object's type, keeping its area, location and depth.

Parametrisation. Every type's area is ``c_m * size * size2`` (``size2 = size`` for one-size types:
circle ``c = pi``, square ``c = 4``, rectangle ``c = 4``, ellipse ``c = pi``; checked at build time). Map
an object's shape parameters ``phi`` to ``(a, u)``: the area ``a`` and the rest ``u``,

    one-size  (size, [angle])        -> (a = c s^2,   u = [angle]),            |d(a, u)/d phi| = 2 c s
    two-size  (size, size2, angle)   -> (a = c s s2,  u = (t, angle)),  t = log(s / s2),  |...| = 2 c

(for the two-size map ``det [[c s2, c s], [1/s, -1/s2]] = -2c``). In ``(a, u)`` coordinates the prior of
type ``m`` is ``p_m(a) p_m(u | a)``: ``p_m(u | a)`` is uniform -- the angle on ``[0, P_m)`` and ``t`` on
the interval ``[t_lo, t_hi]`` that keeps both sizes in range (``t = 2 log s - log(a/c)``, so
``t_hi - t_lo = 2 (log s_hi - log s_lo)``, ``s_lo = max(lo1, a/(c hi2))``, ``s_hi = min(hi1, a/(c lo2))``),
and the area densities are

    one-size:  p_m(a) = 1 / ((hi - lo) 2 c s)         at s = sqrt(a / c) in [lo, hi], else 0,
    two-size:  p_m(a) = (log s_hi - log s_lo) / ((hi1 - lo1)(hi2 - lo2) c)   when s_hi > s_lo, else 0.

The move (a proper reversible jump: ``u`` and ``u'`` are the dimension-matching variables):
pick an object ``j`` uniformly (``1/K`` both ways: ``K`` is unchanged); keep ``a``; choose the new type

    rho(m | delta, a) = lambda_m p_m(a) / Z_{-delta}(a),   m != delta,   Z_{-delta} = sum_{k != delta} lambda_k p_k(a),

which favours the types for which an object of this area is likely (report §5: "morphs between objects
of similar size"; types that cannot have area ``a`` get probability 0); draw ``u' ~ h_{m}(u' | a) =
p_m(u' | a)`` and set ``phi' = T_m^{-1}(a, u')``. The reverse draws ``u ~ h_delta(u | a)``. The map
``(phi, u') -> (phi', u)`` goes through ``(a, u, u')`` and has Jacobian ``J_delta(phi) / J_m(phi')``
with ``J`` the determinants above. The Metropolis-Hastings ratio is

    A = L'/L * [p(theta') / p(theta)] * [rho(delta | m, a) h_delta(u | a)] / [rho(m | delta, a) h_m(u' | a)]
          * J_delta(phi) / J_m(phi').

Under the prior ``p(theta')/p(theta) = [lambda_m p_m(a) p_m(u'|a) / J_m] / [lambda_delta p_delta(a)
p_delta(u|a) / J_delta]`` (type, shape and angle factors in ``(a, u)`` coordinates), so the whole ratio
collapses to ``A = L'/L * Z_{-delta}(a) / Z_{-m}(a)`` -- a useful check, and with two types ``A = L'/L``.
The report's eq. 13 (``(Lambda - lambda_delta)/(Lambda - lambda_delta') * N_delta/(N_delta' + 1)``) uses
per-type Poisson counts whose factors cancel against the type probabilities of the single count prior,
and omits the Jacobian of the area-preserving map. The move passes to ``metropolis_hastings_step``
everything but the prior ratio: ``log rho(delta|m) - log rho(m|delta) + log h_delta(u) - log h_m(u') +
log J_delta(phi) - log J_m(phi')``; an object with no other feasible type is a rejection.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kernels.moves.slot_choice import choose_slot, slot_pair
from kernels.scene_state import Move, MoveContext, Proposal, ProposalMove, SceneState, replace_slot
from model.prior import ScenePrior, type_table
from model.types import Array, PRNGKey


def area_constants(prior: ScenePrior) -> np.ndarray:
    """``c_m`` with ``area_m(s, s2) = c_m s s2`` for every type; ``ValueError`` for a type without that form."""
    consts = []
    for t in prior.types:
        c = float(t.area(np.float32(1.0), np.float32(1.0)))
        s, s2 = (2.0, 3.0) if t.has_size2 else (2.0, 2.0)
        if not (c > 0 and np.isclose(float(t.area(np.float32(s), np.float32(s2))), c * s * s2, rtol=1e-5)):
            raise ValueError(f"morph: type {t.name!r} must have area c * size * size2 (size2 = size for one size)")
        consts.append(c)
    return np.array(consts, np.float32)


def build_morph_move(ctx: MoveContext) -> Move:
    """The area-preserving morph move (module docstring)."""
    prior = ctx.prior
    tab = type_table(prior)
    c = jnp.asarray(area_constants(prior))
    lo1, hi1 = jnp.asarray(tab["size_lo"]), jnp.asarray(tab["size_hi"])
    lo2, hi2 = jnp.asarray(tab["size2_lo"]), jnp.asarray(tab["size2_hi"])
    has2 = jnp.asarray(tab["has_size2"])
    period = jnp.asarray(tab["angle_period"])
    log_type = jnp.asarray(tab["log_type_prob"])
    types = jnp.arange(prior.num_types)

    def feasible_log_size_range(a: Array) -> tuple[Array, Array]:
        """``(log s_lo, log s_hi)`` per type for two-size types at area ``a`` (empty when lo >= hi)."""
        s_lo = jnp.maximum(lo1, a / (c * hi2))
        s_hi = jnp.minimum(hi1, a / (c * lo2))
        return jnp.log(s_lo), jnp.log(s_hi)

    def log_area_density(a: Array) -> Array:
        """``log p_m(a)`` for every type ``m``."""
        s_one = jnp.sqrt(a / c)
        one = jnp.where((s_one >= lo1) & (s_one <= hi1), -jnp.log(hi1 - lo1) - jnp.log(2.0 * c * s_one), -jnp.inf)
        l_lo, l_hi = feasible_log_size_range(a)
        two = jnp.where(l_hi > l_lo, jnp.log(jnp.maximum(l_hi - l_lo, 1e-30)) - jnp.log((hi1 - lo1) * (hi2 - lo2) * c),
                        -jnp.inf)
        return jnp.where(has2, two, one)

    def log_h(m: Array, a: Array) -> Array:
        """``log p_m(u | a)``: the uniform angle and (two-size types) the uniform aspect ``t``."""
        l_lo, l_hi = feasible_log_size_range(a)
        angle = jnp.where(period[m] > 0, -jnp.log(jnp.where(period[m] > 0, period[m], 1.0)), 0.0)
        aspect = jnp.where(has2[m], -jnp.log(2.0 * jnp.maximum(l_hi[m] - l_lo[m], 1e-30)), 0.0)
        return angle + aspect

    def log_jacobian(m: Array, size: Array) -> Array:
        """``log |d(a, u) / d phi|`` of type ``m`` at first size ``size``."""
        return jnp.log(2.0 * c[m]) + jnp.where(has2[m], 0.0, jnp.log(size))

    def propose(key: PRNGKey, state: SceneState, scale: Array) -> Proposal:
        del scale  # no tunable width
        k_slot, k_type, k_aspect, k_angle, k_acc = jax.random.split(key, 5)
        scene = state.scene
        j, count = choose_slot(k_slot, scene.active)
        old = scene.kind[j]
        size, size2 = scene.size[j], scene.size2[j]
        a = c[old] * size * size2

        logits = log_type + log_area_density(a)
        forward = jnp.where(types == old, -jnp.inf, logits)
        feasible = jnp.any(jnp.isfinite(forward))
        new = jax.random.categorical(k_type, jnp.where(feasible, forward, 0.0)).astype(jnp.int32)
        reverse = jnp.where(types == new, -jnp.inf, logits)
        log_rho_ratio = ((logits[old] - jax.nn.logsumexp(reverse)) - (logits[new] - jax.nn.logsumexp(forward)))

        # u' ~ p_new(u' | a): log s uniform on the feasible range (t = 2 log s - log(a/c) uniform), angle uniform
        l_lo, l_hi = feasible_log_size_range(a)
        log_s = l_lo[new] + jax.random.uniform(k_aspect) * (l_hi[new] - l_lo[new])
        new_size = jnp.where(has2[new], jnp.exp(log_s), jnp.sqrt(a / c[new]))
        new_size2 = jnp.where(has2[new], a / (c[new] * new_size), new_size)
        new_angle = jax.random.uniform(k_angle) * period[new]
        new_scene = replace_slot(scene, j, kind=new, size=new_size, size2=new_size2, angle=new_angle)

        log_proposal_ratio = (log_rho_ratio + log_h(old, a) - log_h(new, a)
                              + log_jacobian(old, size) - log_jacobian(new, new_size))
        return Proposal(k_acc, new_scene, slot_pair(j), log_proposal_ratio, (count > 0) & feasible)

    return ProposalMove(ctx, propose)
