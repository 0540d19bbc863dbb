"""Slice sampling (Neal 2003): stepping out and shrinkage, bounded so that it is safe under ``vmap``.

One update of ``x0`` under an unnormalised density ``f`` (Neal 2003, §4, Figs. 3 and 5):

1. Draw the slice level ``log y = log f(x0) - e`` with ``e ~ Exp(1)`` (i.e. ``y ~ U(0, f(x0))``).
2. Stepping out: place an interval of width ``w`` at random around ``x0`` (``L = x0 - w u``, ``R = L + w``)
   and, with the step budget ``m`` split at random (``J = floor(m v)`` steps left, ``K = m - 1 - J``
   right), extend each end by ``w`` while ``f`` at that end is above the slice. The interval is then
   intersected with the support bounds ``[lower, upper]``.
3. Shrinkage: draw ``x1 ~ U(L, R)``; accept if ``log f(x1) > log y``; otherwise replace the end on
   ``x1``'s side of ``x0`` by ``x1`` and draw again.

Why it leaves ``f`` invariant: the random split of ``m`` makes the interval found from ``x0`` as
probable as the same interval found from any ``x1`` in it that lies in the slice (Neal 2003, §4.1:
with stepping out no acceptability test is needed), intersecting with fixed bounds that contain the
support is a deterministic map of the interval so keeps that property, and each shrinkage path from
``x0`` to ``x1`` has the same probability as the mirrored path from ``x1`` to ``x0`` because a rejected
point never lies between two points of the slice that both remain reachable.

Bounded loops. Under ``vmap`` a ``while_loop`` runs until its slowest member stops, so both loops have
fixed caps: stepping out is capped by ``m = max_steps_out`` (part of Neal's algorithm) and shrinkage by
``max_shrink``. If shrinkage exhausts its cap the update returns ``x0`` unchanged. That keeps detailed
balance: every move ``x0 -> x1`` with ``x1 != x0`` still happens only through a path of fewer than
``max_shrink`` rejections, whose probability equals that of its mirror ``x1 -> x0`` (the same number of
rejections, so also under the cap), and a self-transition cannot break
detailed balance. Returning anything else (the last rejected point, a point of the shrunken interval)
would. Shrinkage always keeps ``x0`` in the interval, so the cap is reached only when the interval has
collapsed to float32 resolution around ``x0``.

Public pieces: ``slice_sample_1d`` (the univariate update), ``slice_sweep`` (coordinate-wise over a flat
vector, with per-coordinate bounds), ``slice_sample_direction`` (one update along a line), and
``SliceSampler``, a thin ``numpyro.infer.mcmc.MCMCKernel`` over them that works on the model's
unconstrained space: axis updates plus random-direction updates, widths from warm-up.

Reference: R. M. Neal (2003), "Slice sampling", Annals of Statistics 31(3), 705-767.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from numpyro.infer.initialization import init_to_uniform
from numpyro.infer.mcmc import MCMCKernel
from numpyro.infer.util import initialize_model
from numpyro.util import identity, is_prng_key

from model.types import Array, PRNGKey

LogDensity = Callable[[Array], Array]


def _bounded(log_density_fn: LogDensity, lower: Array, upper: Array) -> LogDensity:
    """``log f`` restricted to ``[lower, upper]`` (``-inf`` outside, and where ``log f`` is NaN)."""

    def fn(x: Array) -> Array:
        value = log_density_fn(x)
        inside = (x >= lower) & (x <= upper) & ~jnp.isnan(value)
        return jnp.where(inside, value, -jnp.inf)

    return fn


def slice_sample_1d(key: PRNGKey, x0: Array, log_density_fn: LogDensity, width: Array,
                    max_steps_out: int = 32, max_shrink: int = 64, lower: Array = -math.inf,
                    upper: Array = math.inf, log_density_x0: Array | None = None) -> tuple[Array, Array, Array]:
    """One univariate slice-sampling update (stepping out, then shrinkage).

    Parameters
    ----------
    key : PRNG key.
    x0 : current point (scalar); must have ``log f(x0) > -inf``.
    log_density_fn : ``x -> log f(x)`` for a scalar ``x`` (unnormalised).
    width : the stepping-out width ``w > 0`` (about the width of a typical slice).
    max_steps_out : Neal's ``m``: at most ``m - 1`` extensions of the initial interval in total.
    max_shrink : cap on shrinkage draws; if all are rejected, ``x0`` is returned (see module docstring).
    lower, upper : support bounds; ``f`` is taken as 0 outside.
    log_density_x0 : ``log f(x0)`` if already known (saves one evaluation).

    Returns
    -------
    ``(x_new, log f(x_new), num_evaluations)`` where ``num_evaluations`` counts calls of ``log_density_fn``.
    """
    dtype = jnp.result_type(x0, jnp.float32)
    x0 = jnp.asarray(x0, dtype)
    width = jnp.asarray(width, dtype)
    lower = jnp.asarray(lower, dtype)
    upper = jnp.asarray(upper, dtype)
    f = _bounded(log_density_fn, lower, upper)
    k_level, k_place, k_split, k_shrink = jax.random.split(key, 4)

    if log_density_x0 is None:
        logp0, evals0 = f(x0), 1
    else:
        logp0, evals0 = jnp.asarray(log_density_x0, dtype), 0
    log_y = logp0 - jax.random.exponential(k_level, dtype=dtype)

    left = x0 - width * jax.random.uniform(k_place, dtype=dtype)
    right = left + width
    steps_left = jnp.floor(max_steps_out * jax.random.uniform(k_split, dtype=dtype)).astype(jnp.int32)
    steps_right = max_steps_out - 1 - steps_left

    def step_out(end: Array, steps: Array, direction: float) -> tuple[Array, Array]:
        # The loop state is (end, log f(end), steps left, evaluations); an end beyond the support
        # bound stops the loop without another evaluation mattering (f is -inf there).
        def cond(state):
            _, log_f_end, steps_left_, _ = state
            return (steps_left_ > 0) & (log_f_end > log_y)

        def body(state):
            end_, _, steps_left_, n = state
            new_end = end_ + direction * width
            return new_end, f(new_end), steps_left_ - 1, n + 1

        end, _, _, n = jax.lax.while_loop(cond, body, (end, f(end), steps, jnp.int32(1)))
        return end, n

    left, n_left = step_out(left, steps_left, -1.0)
    right, n_right = step_out(right, steps_right, 1.0)
    left = jnp.maximum(left, lower)
    right = jnp.minimum(right, upper)

    def shrink_cond(state):
        i, _, _, _, _, accepted = state
        return (i < max_shrink) & ~accepted

    def shrink_body(state):
        i, lo, hi, x, logp, _ = state
        x1 = lo + (hi - lo) * jax.random.uniform(jax.random.fold_in(k_shrink, i), dtype=dtype)
        logp1 = f(x1)
        accepted = logp1 > log_y
        lo = jnp.where(~accepted & (x1 < x0), x1, lo)
        hi = jnp.where(~accepted & (x1 >= x0), x1, hi)
        return i + 1, lo, hi, x1, logp1, accepted

    init = (jnp.int32(0), left, right, x0, logp0, jnp.bool_(False))
    n_shrink, _, _, x1, logp1, accepted = jax.lax.while_loop(shrink_cond, shrink_body, init)
    x_new = jnp.where(accepted, x1, x0)
    logp_new = jnp.where(accepted, logp1, logp0)
    return x_new, logp_new, evals0 + n_left + n_right + n_shrink


def slice_sweep(key: PRNGKey, x0: Array, log_density_fn: LogDensity, widths: Array,
                max_steps_out: int = 32, max_shrink: int = 64, lower: Array = -math.inf,
                upper: Array = math.inf, log_density_x0: Array | None = None) -> tuple[Array, Array, Array]:
    """One coordinate-wise sweep of univariate slice updates over a flat vector ``x0`` of shape ``(D,)``.

    Coordinate ``d`` is updated under the full conditional ``x_d -> log f(x with x_d replaced)``; each
    update leaves ``f`` invariant, so the sweep (their composition, in the fixed order 0..D-1) does too.
    ``widths``, ``lower`` and ``upper`` broadcast to ``(D,)``. Returns ``(x_new, log f(x_new), evaluations)``.
    """
    x0 = jnp.asarray(x0, jnp.result_type(x0, jnp.float32))
    dim = x0.shape[0]
    widths = jnp.broadcast_to(jnp.asarray(widths, x0.dtype), (dim,))
    lower = jnp.broadcast_to(jnp.asarray(lower, x0.dtype), (dim,))
    upper = jnp.broadcast_to(jnp.asarray(upper, x0.dtype), (dim,))
    logp0 = log_density_fn(x0) if log_density_x0 is None else jnp.asarray(log_density_x0, x0.dtype)
    evals0 = 1 if log_density_x0 is None else 0

    def update(carry, inputs):
        x, logp, n = carry
        d, k = inputs
        conditional = lambda xd: log_density_fn(x.at[d].set(xd))  # noqa: E731
        xd, logp, n_d = slice_sample_1d(k, x[d], conditional, widths[d], max_steps_out, max_shrink,
                                        lower[d], upper[d], log_density_x0=logp)
        return (x.at[d].set(xd), logp, n + n_d), None

    keys = jax.random.split(key, dim)
    (x, logp, n), _ = jax.lax.scan(update, (x0, logp0, jnp.int32(evals0)), (jnp.arange(dim), keys))
    return x, logp, n


def slice_sample_direction(key: PRNGKey, x0: Array, log_density_fn: LogDensity, direction: Array,
                           width: Array = 1.0, max_steps_out: int = 32, max_shrink: int = 64,
                           log_density_x0: Array | None = None) -> tuple[Array, Array, Array]:
    """One slice update of ``x0 (D,)`` along the line ``x0 + t direction`` (``t`` from 0, unbounded).

    The line's conditional ``t -> f(x0 + t d)`` is sampled with ``slice_sample_1d``; for a direction
    drawn independently of ``x0`` this leaves ``f`` invariant (hit-and-run slice sampling). Returns
    ``(x_new, log f(x_new), evaluations)``.
    """
    along = lambda t: log_density_fn(x0 + t * direction)  # noqa: E731
    t, logp, n = slice_sample_1d(key, jnp.zeros((), x0.dtype), along, width, max_steps_out, max_shrink,
                                 log_density_x0=log_density_fn(x0) if log_density_x0 is None else log_density_x0)
    return x0 + t * direction, logp, n + (1 if log_density_x0 is None else 0)


class SliceState(NamedTuple):
    """State of one ``SliceSampler`` chain."""

    i: Array  #: iteration number
    z: dict  #: unconstrained position (the sample field)
    potential_energy: Array  #: ``-log density`` at ``z`` (unconstrained, with the Jacobian)
    num_evaluations: Array  #: potential evaluations spent in the last step
    scale: Array  #: (D,) per-coordinate scale: widths are ``width_factor * scale`` once adapted
    moments: tuple  #: Welford ``(count, mean (D,), sum of squares (D,))`` of late warm-up positions
    rng_key: PRNGKey  #: the chain's key (``MCMCKernel.sample`` receives none)


class SliceSampler(MCMCKernel):
    """Slice sampling of a NumPyro model's latent sites on the unconstrained space.

    Each step is a coordinate-wise sweep of univariate slice updates (each axis in turn) followed by
    ``num_random_directions`` updates along random directions (hit-and-run slice sampling), which let
    the chain move along diagonals that no single coordinate can follow -- in the interval model,
    moving one end while the other stays.

    Parameters
    ----------
    model : a NumPyro model with continuous latent sites.
    width : initial stepping-out width on the unconstrained scale (scalar).
    width_factor : after warm-up, widths are ``width_factor`` times each coordinate's posterior sd as
        estimated over the second half of warm-up (per chain). The kernel is fixed after warm-up, so
        adaptation does not disturb invariance; a poor width only costs evaluations.
    num_random_directions : random-direction updates per step (default ``D``, the number of coordinates).
    max_steps_out, max_shrink : loop caps, see ``slice_sample_1d``.
    init_strategy : NumPyro init strategy for each chain's starting point.

    Run it like NUTS: ``MCMC(SliceSampler(model), num_warmup=..., num_samples=..., num_chains=4,
    chain_method="vectorized").run(key, *model_args)``.
    """

    def __init__(self, model: Callable, width: float = 1.0, width_factor: float = 4.0,
                 num_random_directions: int | None = None, max_steps_out: int = 32, max_shrink: int = 64,
                 init_strategy: Callable = init_to_uniform) -> None:
        self._model = model
        self._width = width
        self._width_factor = width_factor
        self._num_random_directions = num_random_directions
        self._max_steps_out = max_steps_out
        self._max_shrink = max_shrink
        self._init_strategy = init_strategy
        self._num_warmup = 0
        self._potential_fn_gen = None
        self._postprocess_fn = None

    @property
    def model(self) -> Callable:
        return self._model

    @property
    def sample_field(self) -> str:
        return "z"

    @property
    def default_fields(self) -> tuple[str, ...]:
        return ("z",)

    def init(self, rng_key: PRNGKey, num_warmup: int, init_params=None, model_args=(), model_kwargs={}):
        self._num_warmup = int(num_warmup)
        vectorized = not is_prng_key(rng_key)
        if vectorized:
            rng_key, key_init = jnp.swapaxes(jax.vmap(jax.random.split)(rng_key), 0, 1)
        else:
            rng_key, key_init = jax.random.split(rng_key)
        # A batch of keys gives one starting point per chain (the init strategy's draws), in one call.
        info, potential_fn_gen, postprocess_fn, _ = initialize_model(
            key_init, self._model, init_strategy=self._init_strategy, dynamic_args=True,
            model_args=model_args, model_kwargs=model_kwargs, validate_grad=False)
        self._potential_fn_gen = potential_fn_gen
        self._postprocess_fn = postprocess_fn
        potential_fn = potential_fn_gen(*model_args, **model_kwargs)
        if init_params is None:
            init_params = info.z

        def make_state(z, key):
            flat = ravel_pytree(z)[0]
            zeros = jnp.zeros_like(flat)
            return SliceState(jnp.int32(0), z, potential_fn(z), jnp.int32(0),
                              jnp.full_like(flat, self._width / self._width_factor),
                              (jnp.zeros((), flat.dtype), zeros, zeros), key)

        return jax.vmap(make_state)(init_params, rng_key) if vectorized else make_state(init_params, rng_key)

    def postprocess_fn(self, args, kwargs):
        if self._postprocess_fn is None:
            return identity
        return self._postprocess_fn(*args, **kwargs)

    def _adapt(self, s: SliceState, x: Array) -> tuple[Array, tuple]:
        """Welford moments over the second half of warm-up; at its last step, the scale becomes their sd."""
        count, mean, m2 = s.moments
        collect = (s.i >= self._num_warmup // 2) & (s.i < self._num_warmup)
        count1 = count + 1.0
        delta = x - mean
        mean1 = mean + delta / count1
        m21 = m2 + delta * (x - mean1)
        count, mean, m2 = (jnp.where(collect, count1, count), jnp.where(collect, mean1, mean),
                           jnp.where(collect, m21, m2))
        sd = jnp.sqrt(m2 / jnp.maximum(count - 1.0, 1.0))
        usable = (s.i == self._num_warmup - 1) & (count >= 2) & jnp.all(jnp.isfinite(sd) & (sd > 0))
        return jnp.where(usable, sd, s.scale), (count, mean, m2)

    def sample(self, state: SliceState, model_args, model_kwargs) -> SliceState:
        potential_fn = self._potential_fn_gen(*model_args, **model_kwargs)

        def one_chain(s: SliceState) -> SliceState:
            flat, unravel = ravel_pytree(s.z)
            log_density = lambda x: -potential_fn(unravel(x))  # noqa: E731
            key, k_dirs, k_steps = jax.random.split(s.rng_key, 3)
            widths = self._width_factor * s.scale
            # The D coordinate axes, then D random directions, all scaled by the widths: one scan over
            # 2D line updates (one compiled body). Directions do not depend on the state, so each line
            # update leaves the target invariant.
            num_random = flat.size if self._num_random_directions is None else self._num_random_directions
            u = jax.random.normal(k_dirs, (num_random, flat.size), flat.dtype)
            u = u / jnp.linalg.norm(u, axis=1, keepdims=True)
            directions = jnp.concatenate([jnp.eye(flat.size, dtype=flat.dtype), u]) * widths

            def along(carry, inputs):
                x_, logp_, n_ = carry
                k, direction = inputs
                x_, logp_, n_d = slice_sample_direction(k, x_, log_density, direction, 1.0,
                                                        self._max_steps_out, self._max_shrink, logp_)
                return (x_, logp_, n_ + n_d), None

            init = (flat, -s.potential_energy, jnp.int32(0))
            keys = jax.random.split(k_steps, flat.size + num_random)
            (x, logp, n), _ = jax.lax.scan(along, init, (keys, directions))
            scale, moments = self._adapt(s, x)
            return SliceState(s.i + 1, unravel(x), -logp, n, scale, moments, key)

        if jnp.ndim(state.i) == 0:
            return one_chain(state)
        return jax.vmap(one_chain)(state)

    def get_diagnostics_str(self, state: SliceState) -> str:
        return f"{int(np.mean(np.asarray(state.num_evaluations)))} evals/step"
