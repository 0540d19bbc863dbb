"""Sequential Monte Carlo in Feynman–Kac form: a pure, ``jit``/``vmap``-able particle filter core.

The model (Del Moral 2004; Chopin & Papaspiliopoulos 2020, the ``particles`` library)
-------------------------------------------------------------------------------------
A Feynman–Kac model is a Markov chain ``X_0 ~ M_0``, ``X_t ~ M_t(X_{t-1}, .)`` and potentials ``G_t``.
It defines the path measures

    Q_t(dx_{0:t}) = (1 / L_t) M_0(dx_0) G_0(x_0) prod_{s=1..t} M_s(x_{s-1}, dx_s) G_s(x_{s-1}, x_s),

with normalising constants ``L_t``. A state-space model ``X_0 ~ p_0``, ``X_t | X_{t-1} ~ p(x_t | x_{t-1})``,
``Y_t | X_t ~ f(y_t | x_t)`` gives the *bootstrap* model ``M_t = p(x_t | x_{t-1})``,
``G_t = f(y_t | x_t)``: then ``Q_t``'s last marginal is the filtering distribution ``p(x_t | y_{0:t})``
and ``L_t = p(y_{0:t})`` the evidence. Guided filters move with a proposal ``M_t`` that sees ``y_t`` and
correct by ``G_t = f p / M_t``; the algorithm below is the same.

The algorithm (one step, ``t = 0..T-1``; ``W`` normalised weights, ``W^i_{-1} = 1/N``)
--------------------------------------------------------------------------------------
1. move:      ``X^i_t ~ M_t(X^i_{t-1}, .)`` (``M_0`` at ``t = 0``);
2. reweight:  ``l^i = log W^i_{t-1} + log G_t(X^i_{t-1}, X^i_t)``;
3. evidence:  ``log(L_t / L_{t-1}) ~= logsumexp_i l^i`` (so ``sum_t`` of the increments estimates
   ``log L_{T-1}``; the estimate of ``L`` itself is unbiased, Del Moral 2004);
4. normalise: ``log W^i_t = l^i - logsumexp(l)``; record the weighted mean of a statistic ``phi``;
5. resample when ``ESS = 1 / sum W_i^2 < threshold * N``: ancestors ``a ~ scheme(W_t)``, ``X^i <- X^{a_i}``,
   ``W = 1/N``; then optionally *resample-move* (Gilks & Berzuini 2001): apply to every particle an MCMC
   kernel that leaves the current target ``Q_t`` (its last marginal) invariant. Equal-weight particles
   approximately distributed as ``Q_t`` stay so, while duplicated particles are pulled apart.

Particles are any pytree whose leaves have a leading axis ``N``: model functions take and return the
whole batch (write them with ``vmap`` over a per-particle function, or vectorised, as is fastest). Every
function is pure with its key first; resampling decisions are scalars per filter, so a ``vmap`` over
independent filters (repeated runs) works, with both ``lax.cond`` branches then evaluated.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from kernels.resampling import ResamplingScheme, systematic
from model.types import Array, PRNGKey

Particles = Any  # a pytree whose leaves have leading axis N
Data = Any  # one time step's observation (a pytree); scanned over its leading axis T


class FeynmanKac(NamedTuple):
    """A Feynman–Kac model; every function acts on the whole particle batch.

    initial : ``M_0``: ``initial(key, num_particles, data_0) -> particles``.
    initial_log_potential : ``log G_0``: ``(particles, data_0) -> (N,)``.
    transition : ``M_t``, ``t >= 1``: ``transition(key, t, particles, data_t) -> particles``.
    log_potential : ``log G_t``, ``t >= 1``: ``(t, previous, particles, data_t) -> (N,)``.
    """

    initial: Callable[[PRNGKey, int, Data], Particles]
    initial_log_potential: Callable[[Particles, Data], Array]
    transition: Callable[[PRNGKey, Array, Particles, Data], Particles]
    log_potential: Callable[[Array, Particles, Particles, Data], Array]


def bootstrap(initial: Callable[[PRNGKey, int], Particles],
              transition: Callable[[PRNGKey, Array, Particles], Particles],
              log_observation: Callable[[Array, Particles, Data], Array]) -> FeynmanKac:
    """The bootstrap Feynman–Kac model of a state-space model: ``M_0 = p_0``, ``M_t = p(x_t | x_{t-1})``,
    ``log G_t = log f(y_t | x_t)`` (``log_observation(t, particles, y_t)``)."""
    return FeynmanKac(
        initial=lambda key, n, data: initial(key, n),
        initial_log_potential=lambda particles, data: log_observation(jnp.int32(0), particles, data),
        transition=lambda key, t, particles, data: transition(key, t, particles),
        log_potential=lambda t, previous, particles, data: log_observation(t, particles, data),
    )


class SMCState(NamedTuple):
    """What the next SMC step needs.

    particles : pytree, leading axis N.
    log_weights : (N,) normalised log weights ``log W_t`` (``logsumexp = 0``).
    log_evidence : running estimate of ``log L_t``.
    """

    particles: Particles
    log_weights: Array
    log_evidence: Array


class SMCInfo(NamedTuple):
    """Diagnostics of one step.

    ess : effective sample size of the weights after reweighting, before any resampling.
    log_evidence_increment : ``log(L_t / L_{t-1})`` estimate.
    resampled : whether the step resampled (and rejuvenated).
    mean : weighted mean of the statistic ``phi`` before resampling (a pytree).
    """

    ess: Array
    log_evidence_increment: Array
    resampled: Array
    mean: Any


class SMCResult(NamedTuple):
    """A whole run: the final state and the per-step ``SMCInfo`` stacked along a leading axis T."""

    state: SMCState
    info: SMCInfo

    @property
    def log_evidence(self) -> Array:
        """``log L_{T-1}``, the estimate of ``log p(y_{0:T-1})`` for a bootstrap model."""
        return self.state.log_evidence


Rejuvenate = Callable[[PRNGKey, Array, Particles, Data], Particles]


def weighted_mean(log_weights: Array, values: Any) -> Any:
    """``sum_i W_i v_i`` for normalised ``log W`` and every leaf ``v`` of shape ``(N, ...)``."""
    return _mean_under(jnp.exp(log_weights), values)


def _mean_under(weights: Array, values: Any) -> Any:
    return jax.tree.map(lambda v: jnp.tensordot(weights, v.astype(weights.dtype), axes=1), values)


def resample_particles(rng_key: PRNGKey, particles: Particles, log_weights: Array,
                       scheme: ResamplingScheme = systematic) -> tuple[Particles, Array]:
    """Draw ancestors from normalised ``log W`` with ``scheme`` and gather every leaf; returns
    ``(particles, ancestors)``."""
    num = log_weights.shape[0]
    ancestors = scheme(rng_key, jnp.exp(log_weights), num)
    return jax.tree.map(lambda leaf: leaf[ancestors], particles), ancestors


def _identity_statistic(particles: Particles) -> Any:
    return particles


def _reweight_and_select(rng_key: PRNGKey, t: Array, particles: Particles, log_weights: Array,
                         log_evidence: Array, data: Data, *, scheme: ResamplingScheme, ess_threshold: float,
                         rejuvenate: Rejuvenate | None, statistic: Callable[[Particles], Any]
                         ) -> tuple[SMCState, SMCInfo]:
    """Steps 3-5 of the module docstring from unnormalised ``log_weights`` ``l``."""
    num = log_weights.shape[0]
    # One exp pass serves the evidence, the ESS, the mean and the resampling weights:
    # w = exp(l - max l), log(sum exp l) = max l + log(sum w), W = w / sum w.
    top = jnp.max(log_weights)
    scaled = jnp.exp(log_weights - top)
    total = jnp.sum(scaled)
    increment = top + jnp.log(total)
    weights = scaled / total
    normalised = log_weights - increment
    ess = 1.0 / jnp.sum(weights * weights)
    mean = _mean_under(weights, statistic(particles))
    resample = ess < ess_threshold * num
    key_resample, key_move = jax.random.split(rng_key)

    def resample_branch(operand):
        parts, _ = operand
        ancestors = scheme(key_resample, weights, num)
        parts = jax.tree.map(lambda leaf: leaf[ancestors], parts)
        if rejuvenate is not None:
            parts = rejuvenate(key_move, t, parts, data)
        return parts, jnp.full((num,), -math.log(num), normalised.dtype)

    particles, normalised = jax.lax.cond(resample, resample_branch, lambda operand: operand,
                                         (particles, normalised))
    state = SMCState(particles, normalised, log_evidence + increment)
    return state, SMCInfo(ess, increment, resample, mean)


def smc_init(rng_key: PRNGKey, model: FeynmanKac, num_particles: int, data_0: Data, *,
             scheme: ResamplingScheme = systematic, ess_threshold: float = 0.5,
             rejuvenate: Rejuvenate | None = None,
             statistic: Callable[[Particles], Any] = _identity_statistic) -> tuple[SMCState, SMCInfo]:
    """Step ``t = 0``: draw from ``M_0``, weight by ``G_0``, maybe resample. ``ess_threshold`` in [0, 1]
    (0 never resamples, 1 always)."""
    key_move, key_select = jax.random.split(rng_key)
    particles = model.initial(key_move, num_particles, data_0)
    log_w = model.initial_log_potential(particles, data_0) - math.log(num_particles)
    return _reweight_and_select(key_select, jnp.int32(0), particles, log_w, jnp.float32(0.0), data_0,
                                scheme=scheme, ess_threshold=ess_threshold, rejuvenate=rejuvenate,
                                statistic=statistic)


def build_smc_step(model: FeynmanKac, *, scheme: ResamplingScheme = systematic, ess_threshold: float = 0.5,
                   rejuvenate: Rejuvenate | None = None,
                   statistic: Callable[[Particles], Any] = _identity_statistic
                   ) -> Callable[[PRNGKey, SMCState, Array, Data], tuple[SMCState, SMCInfo]]:
    """``step(key, state, t, data_t) -> (state, info)`` for ``t >= 1`` (module docstring, steps 1-5).

    ``rejuvenate(key, t, particles, data_t)``, run right after resampling, must leave the time-``t``
    target (the filtering distribution ``p(x_t | y_{0:t})`` for a bootstrap model) invariant.
    """

    def step(rng_key: PRNGKey, state: SMCState, t: Array, data: Data) -> tuple[SMCState, SMCInfo]:
        key_move, key_select = jax.random.split(rng_key)
        particles = model.transition(key_move, t, state.particles, data)
        log_w = state.log_weights + model.log_potential(t, state.particles, particles, data)
        return _reweight_and_select(key_select, t, particles, log_w, state.log_evidence, data,
                                    scheme=scheme, ess_threshold=ess_threshold, rejuvenate=rejuvenate,
                                    statistic=statistic)

    return step


def run_smc(rng_key: PRNGKey, model: FeynmanKac, observations: Data, num_particles: int, *,
            scheme: ResamplingScheme = systematic, ess_threshold: float = 0.5,
            rejuvenate: Rejuvenate | None = None,
            statistic: Callable[[Particles], Any] = _identity_statistic) -> SMCResult:
    """Run the filter over ``T`` observations (a pytree with leading axis ``T``) with one ``lax.scan``.

    Step ``t`` uses ``jax.random.fold_in(rng_key, t)``, so a run is a pure function of its key: the same
    key gives the same result, and a run resumed from a saved state at ``t`` continues identically.
    Returns the final state and the per-step ``SMCInfo`` (leading axis ``T``).
    """
    options = dict(scheme=scheme, ess_threshold=ess_threshold, rejuvenate=rejuvenate, statistic=statistic)
    first = jax.tree.map(lambda leaf: leaf[0], observations)
    rest = jax.tree.map(lambda leaf: leaf[1:], observations)
    state0, info0 = smc_init(jax.random.fold_in(rng_key, 0), model, num_particles, first, **options)
    step = build_smc_step(model, **options)
    num_steps = jax.tree.leaves(observations)[0].shape[0]

    def body(state, inputs):
        t, data = inputs
        return step(jax.random.fold_in(rng_key, t), state, t, data)

    ts = jnp.arange(1, num_steps, dtype=jnp.int32)
    state, infos = jax.lax.scan(body, state0, (ts, rest))
    info = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), info0, infos)
    return SMCResult(state, info)
