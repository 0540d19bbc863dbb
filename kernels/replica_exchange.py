"""Replica exchange (parallel tempering) between tempered copies of one chain.

A chain carries ``R`` replicas ``x_0, ..., x_{R-1}`` at likelihood powers ``1 = b_0 > b_1 > ... > b_{R-1} > 0``;
replica ``i`` targets the tempered posterior

    pi_i(x) ∝ p(x) exp(b_i l(x)),        l(x) = log p(y | x),

where ``l`` is the likelihood the scene state carries (``SceneState.log_likelihood``): a prior with
``likelihood_power = beta_0 < 1`` (a coarsened likelihood, ``model.render``) has already raised the pixel
term, so replica ``i`` samples ``p(x) p_{beta_0}(y | x)^{b_i}`` and ``b_0 = 1`` is exactly the sampled
posterior. The product ``Pi(x_0, ..., x_{R-1}) = prod_i pi_i(x_i)`` is the joint target. Each replica's own
moves (``SceneRJMCMC``'s Metropolis-Hastings mixture, run with the likelihood power ``b_i``) leave its
``pi_i``, hence ``Pi``, invariant; only ``x_0``'s draws are kept, and its marginal under ``Pi`` is the posterior.

**The swap move** proposes to exchange the states of adjacent replicas ``i, j = i + 1``. The proposal is a
deterministic involution of the product space (its Jacobian is 1, its reverse is itself), so the
Metropolis-Hastings ratio is the target ratio

    r = pi_i(x_j) pi_j(x_i) / (pi_i(x_i) pi_j(x_j))
      = exp(b_i l_j + b_j l_i - b_i l_i - b_j l_j) = exp((b_i - b_j)(l_j - l_i)),

the prior factors ``p(x_i) p(x_j)`` and the normalising constants of ``pi_i, pi_j`` appearing once above and
once below the line. Under the detector's annealed warm-up (``kernels.rjmcmc``) replica ``i`` targets
``p(x) exp(beta_t b_i l(x) - gamma_t K(x))``: the count penalty cancels the same way and
``log r = beta_t (b_i - b_j)(l_j - l_i)`` (``swap_round``'s ``power``); after warm-up ``beta_t = 1``.

Rounds alternate between the even pairs ``(0, 1), (2, 3), ...`` and the odd pairs ``(1, 2), (3, 4), ...``
(the deterministic even-odd scheme of Okabe et al. 2001 / Syed et al. 2021): the pairs of a round are
disjoint, so their swaps are independent Metropolis-Hastings moves whose product is invariant for ``Pi``;
a fixed alternation of invariant kernels is invariant. With two replicas every round tries the one pair.

**The ladder** is stored as ``rho_i = log(log b_{i-1} - log b_i)`` (``i = 1 .. R-1``), so every ``b`` stays in
``(0, 1]`` and decreasing; it starts geometric (``b_i = b_min^{i/(R-1)}``). During warm-up each tried pair
adapts its gap by Robbins-Monro, ``rho_i <- rho_i + n^{-0.6} (min(1, r_i) - a*)`` (``n`` the round number,
``a* = 0.3`` by default): a pair that swaps too rarely moves its temperatures closer. After warm-up the ladder
is frozen, so the kept draws come from a fixed kernel invariant for ``Pi``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from model.types import Array, PRNGKey

TARGET_SWAP_ACCEPT = 0.3
"""The swap acceptance rate the ladder adapts to in warm-up (20-40% is the usual advice)."""


class Ladder(NamedTuple):
    """One chain's temperature ladder and its swap statistics.

    log_gaps : ``(R-1,)`` ``rho_i = log(log b_{i-1} - log b_i)`` (module docstring).
    rounds : int32, swap rounds done (the adaptation's step count and the even/odd parity).
    attempted : ``(R-1,)`` int32, swaps tried per adjacent pair (after warm-up only).
    accepted : ``(R-1,)`` int32, swaps accepted per adjacent pair (after warm-up only).
    """

    log_gaps: Array
    rounds: Array
    attempted: Array
    accepted: Array


def init_ladder(num_replicas: int, min_beta: float) -> Ladder:
    """The geometric ladder ``b_i = min_beta^{i/(R-1)}`` of ``num_replicas`` replicas (``R >= 2``,
    ``0 < min_beta < 1``)."""
    if int(num_replicas) < 2:
        raise ValueError(f"replica exchange needs at least 2 replicas, got {num_replicas!r}")
    if not 0.0 < float(min_beta) < 1.0:
        raise ValueError(f"min_beta must be in (0, 1), got {min_beta!r}")
    gaps = int(num_replicas) - 1
    rho = jnp.full((gaps,), jnp.log(-jnp.log(float(min_beta)) / gaps), jnp.float32)
    zeros = jnp.zeros((gaps,), jnp.int32)
    return Ladder(rho, jnp.int32(0), zeros, zeros)


def ladder_betas(ladder: Ladder) -> Array:
    """``(R,)`` likelihood powers ``b_0 = 1 > b_1 > ...`` of the ladder."""
    log_b = -jnp.cumsum(jnp.exp(ladder.log_gaps))
    return jnp.exp(jnp.concatenate([jnp.zeros((1,), log_b.dtype), log_b]))


def swap_log_ratios(betas: Array, log_likelihoods: Array) -> Array:
    """``(R-1,)`` log acceptance ratios ``(b_i - b_{i+1}) (l_{i+1} - l_i)`` of swapping adjacent replicas
    (module docstring); a non-finite ratio is a rejection."""
    r = (betas[:-1] - betas[1:]) * (log_likelihoods[1:] - log_likelihoods[:-1])
    return jnp.where(jnp.isfinite(r), r, -jnp.inf)


def swap_round(key: PRNGKey, ladder: Ladder, log_likelihoods: Array, *, power: float | Array = 1.0,
               adapt: bool | Array = False, target_accept: float = TARGET_SWAP_ACCEPT) -> tuple[Array, Ladder]:
    """One round of adjacent swaps (the even pairs on even rounds, the odd pairs on odd rounds).

    ``log_likelihoods``: ``(R,)`` the replicas' ``l``; ``power``: the annealed warm-up's ``beta_t`` (module
    docstring; 1 after warm-up); ``adapt``: warm-up (adapt the ladder, count nothing) or not (count the swaps,
    ladder fixed). Returns ``perm``, the ``(R,)`` replica each slot takes its state from (``x'_i = x_{perm_i}``),
    and the updated ladder."""
    num = log_likelihoods.shape[0]
    pair = jnp.arange(num - 1)
    tried = ((pair % 2) == (ladder.rounds % 2)) | (num == 2)  # two replicas: the one pair every round
    log_r = power * swap_log_ratios(ladder_betas(ladder), log_likelihoods)
    log_u = jnp.log(jax.random.uniform(key, (num - 1,), minval=1e-38))
    accept = tried & (log_u < log_r)
    slots = jnp.arange(num)
    up = jnp.concatenate([accept, jnp.zeros((1,), bool)])     # slot i swaps with i + 1
    down = jnp.concatenate([jnp.zeros((1,), bool), accept])   # slot i swaps with i - 1
    perm = jnp.where(up, slots + 1, jnp.where(down, slots - 1, slots))
    gain = (ladder.rounds.astype(jnp.float32) + 1.0) ** -0.6
    prob = jnp.exp(jnp.minimum(log_r, 0.0))
    step = jnp.where(tried & adapt, gain * (prob - target_accept), 0.0)
    counting = tried & ~jnp.asarray(adapt)
    new = Ladder(jnp.clip(ladder.log_gaps + step, -8.0, 4.0), ladder.rounds + 1,
                 ladder.attempted + counting.astype(jnp.int32), ladder.accepted + (counting & accept).astype(jnp.int32))
    return perm, new


def permute_replicas(replicas, perm: Array):
    """Reorder a pytree whose leaves have a leading replica axis: slot ``i`` gets replica ``perm[i]``."""
    return jax.tree_util.tree_map(lambda a: a[perm], replicas)
