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
probable as the same interval found from any ``x1`` in it that lies in the slice (Neal's eq. 4.x
"acceptability" holds for stepping out without a test), intersecting with fixed bounds that contain the
support is a deterministic map of the interval so keeps that property, and each shrinkage path from
``x0`` to ``x1`` has the same probability as the mirrored path from ``x1`` to ``x0`` because a rejected
point never lies between two points of the slice that both remain reachable.

Bounded loops. Under ``vmap`` a ``while_loop`` runs until its slowest member stops, so both loops have
fixed caps: stepping out is capped by ``m = max_steps_out`` (part of Neal's algorithm) and shrinkage by
``max_shrink``. If shrinkage exhausts its cap the update returns ``x0`` unchanged. That keeps detailed
balance: every move ``x0 -> x1`` with ``x1 != x0`` still happens only through a path of fewer than
``max_shrink`` rejections, whose probability equals its mirror's, and a self-transition cannot break
detailed balance. Returning anything else (the last rejected point, a point of the shrunken interval)
would. Shrinkage always keeps ``x0`` in the interval, so the cap is reached only when the interval has
collapsed to float32 resolution around ``x0``.

``SliceSampler`` is a thin ``numpyro.infer.mcmc.MCMCKernel`` over the pure core: a coordinate-wise sweep
of univariate slice updates on the model's unconstrained space.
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


class SliceState(NamedTuple):
    """State of one ``SliceSampler`` chain."""

    i: Array  #: iteration number
    z: dict  #: unconstrained position (the sample field)
    potential_energy: Array  #: ``-log density`` at ``z`` (unconstrained, with the Jacobian)
    num_evaluations: Array  #: potential evaluations spent in the last sweep
    rng_key: PRNGKey  #: the chain's key (``MCMCKernel.sample`` receives none)


class SliceSampler(MCMCKernel):
    """Coordinate-wise slice sampling of a NumPyro model's latent sites on the unconstrained space.

    Parameters
    ----------
    model : a NumPyro model with continuous latent sites.
    width : stepping-out width on the unconstrained scale (scalar or one per flattened coordinate).
    max_steps_out, max_shrink : loop caps, see ``slice_sample_1d``.
    init_strategy : NumPyro init strategy for the starting point.

    Run it like NUTS: ``MCMC(SliceSampler(model), num_warmup=..., num_samples=..., num_chains=4,
    chain_method="vectorized").run(key, *model_args)``. The width is fixed (slice sampling needs no
    tuning to be correct; a poor width only costs evaluations), so warm-up is plain burn-in.
    """

    sample_field = "z"

    def __init__(self, model: Callable, width: float | Array = 1.0, max_steps_out: int = 32,
                 max_shrink: int = 64, init_strategy: Callable = init_to_uniform) -> None:
        self._model = model
        self._width = width
        self._max_steps_out = max_steps_out
        self._max_shrink = max_shrink
        self._init_strategy = init_strategy
        self._potential_fn_gen = None
        self._postprocess_fn = None

    @property
    def model(self) -> Callable:
        return self._model

    @property
    def default_fields(self) -> tuple[str, ...]:
        return ("z",)

    def init(self, rng_key: PRNGKey, num_warmup: int, init_params=None, model_args=(), model_kwargs={}):
        vectorized = not is_prng_key(rng_key)
        if vectorized:
            rng_key, key_init = jnp.swapaxes(jax.vmap(jax.random.split)(rng_key), 0, 1)
            key_init_model = key_init[0]
        else:
            rng_key, key_init = jax.random.split(rng_key)
            key_init_model = key_init
        info, potential_fn_gen, postprocess_fn, _ = initialize_model(
            key_init_model, self._model, init_strategy=self._init_strategy, dynamic_args=True,
            model_args=model_args, model_kwargs=model_kwargs, validate_grad=False)
        self._potential_fn_gen = potential_fn_gen
        self._postprocess_fn = postprocess_fn
        potential_fn = potential_fn_gen(*model_args, **model_kwargs)

        if vectorized and init_params is None:
            # One independent starting point per chain, drawn by the init strategy.
            def init_one(k):
                z = initialize_model(k, self._model, init_strategy=self._init_strategy, dynamic_args=True,
                                     model_args=model_args, model_kwargs=model_kwargs,
                                     validate_grad=False)[0].z
                return z
            init_params = jax.vmap(init_one)(key_init)
        elif init_params is None:
            init_params = info.z

        def make_state(z, key):
            return SliceState(jnp.int32(0), z, potential_fn(z), jnp.int32(0), key)

        return jax.vmap(make_state)(init_params, rng_key) if vectorized else make_state(init_params, rng_key)

    def postprocess_fn(self, args, kwargs):
        if self._postprocess_fn is None:
            return identity
        return self._postprocess_fn(*args, **kwargs)

    def sample(self, state: SliceState, model_args, model_kwargs) -> SliceState:
        potential_fn = self._potential_fn_gen(*model_args, **model_kwargs)

        def one_chain(s: SliceState) -> SliceState:
            flat, unravel = ravel_pytree(s.z)
            key, k_sweep = jax.random.split(s.rng_key)
            log_density = lambda x: -potential_fn(unravel(x))  # noqa: E731
            x, logp, n = slice_sweep(k_sweep, flat, log_density, self._width, self._max_steps_out,
                                     self._max_shrink, log_density_x0=-s.potential_energy)
            return SliceState(s.i + 1, unravel(x), -logp, n, key)

        if jnp.ndim(state.i) == 0:
            return one_chain(state)
        return jax.vmap(one_chain)(state)

    def get_diagnostics_str(self, state: SliceState) -> str:
        return f"{int(np.mean(np.asarray(state.num_evaluations)))} evals/sweep"
