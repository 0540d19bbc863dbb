"""Frame 0's map from the scene kernel: a few reversible-jump chains on the first frame, before filtering.

Frame 0's pose is ``(W/2, H/2, 0)`` by definition, so its pixel coordinates are world coordinates and
its map is the single-image scene posterior ``p(scene | y_0)`` of ``kernels.rjmcmc.SceneRJMCMC`` (the same
collapsed likelihood, ``model.window``). That kernel's default mixture (fitted births, replacements and
refitting merges from the image-fitted object proposal, plus local moves) ends 560-720 nats below the
true scene's log likelihood after 2,000 iterations on the benchmark's first flight, where the flight
filter's own 300-step exploration (windowed renders of whole frames per step) stayed about 1,300 below. ``frame_zero_maps`` runs
``chains`` such chains one after another (``lax.map``: under ``vmap`` the window engine's bounded loops
would run at the slowest chain's cost) and returns their last scenes; the flight filter starts its
particles from them (``flight_filter_init(..., start=...)``) and keeps exploring the frame's dilated
region, where the kernel's prior (centres inside the image) does not reach.

Restarts of stuck chains (``kernels.chain_restart``). After ``RESTART_FRACTIONS`` of the run, every chain
more than ``gap`` (10) nats of log joint below the best chain continues from a copy of the best one's
scene (its own key and scales kept, so the copies diverge). Measured on the benchmark's three first
frames (8 chains, seed 7; true objects with centres in the frame 6 / 9 / 5): without restarts the chains
ended 0-312 / 0-1,028 / 0-315 nats below their best with 3-7 / 1-10 / 5-9 false positives; with
restarts at 25/50/75% of 2,000 iterations 0-52 / 0-141 / 0-60 nats and 4-5 / 1-3 / 6-7, and of 6,000
iterations 0-23 / 0-44 / 0-61 nats and 3-4 / 1 / 5-6 (flight 2's are mostly border objects whose centre
lies outside the frame, which the kernel's prior cannot place: the filter's exploration can).

What this is: an MCMC *initialisation* of the filter (report §3.2), as frame 0's independent chains
always were -- the chains' end states are not weighted draws from ``pi_0``, restarted or not; the
filter's particles start from them equally weighted, and from frame 1 on every weight is the exact
incremental importance weight of the filter's own proposal (``kernels.flight_filter``), so what frame 0
changes is only how close the initial population is to ``pi_0``, never how later frames reweight it.
The restarts cost the maps' independence (restarted chains share a start); later frames' weights choose
between them as before.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from kernels.chain_restart import DEFAULT_GAP, restart_stuck_chains
from model.prior import ScenePrior
from model.scene import Scene
from model.types import Array, Image, PRNGKey

RESTART_FRACTIONS = (0.25, 0.5, 0.75)


def frame_zero_weights() -> dict[str, float]:
    """The kernel's default mixture (``kernels.rjmcmc.DEFAULT_WEIGHTS``). Measured on the benchmark's first
    flight, its local refit moves (``replace_local``, ``split_merge_pair``) raised frame 0's chains' log
    likelihood (4 chains of 2,000 iterations: 560-630 nats below the true scene with 13-17 objects for 12
    true ones, against 580-720 with 15-19) but the filter then tracked that flight worse (pose RMSE
    1.5-1.9 px in two runs, against 0.34 px), so they are left out until that is understood."""
    from kernels.rjmcmc import DEFAULT_WEIGHTS

    return dict(DEFAULT_WEIGHTS)


def frame_zero_maps(key: PRNGKey, prior: ScenePrior, frame: Image, chains: int, iterations: int,
                    capacity: int, weights: Mapping[str, float] | None = None,
                    restart_fractions: Sequence[float] = RESTART_FRACTIONS, restart_gap: float = DEFAULT_GAP) -> Scene:
    """``chains`` scenes (fields ``(chains, capacity)``): the last states of ``SceneRJMCMC`` chains
    (``weights``, default ``frame_zero_weights()``; scales adapted over the first half) on ``frame``, started
    empty, with restarts of stuck chains after ``restart_fractions`` of the run (module docstring), their
    objects packed into the first ``capacity`` slots (the kernel's own capacity is the prior's)."""
    scenes, _, _ = frame_zero_chains(key, prior, frame, chains, iterations, weights, restart_fractions, restart_gap)
    return _pack(scenes, capacity)


def frame_zero_chains(key: PRNGKey, prior: ScenePrior, frame: Image, chains: int, iterations: int,
                      weights: Mapping[str, float] | None = None,
                      restart_fractions: Sequence[float] = RESTART_FRACTIONS, restart_gap: float = DEFAULT_GAP,
                      warmup: int | None = None) -> tuple[Scene, Array, Array]:
    """The chains' last scenes (``(chains, prior.capacity)``, unpacked), their log joints
    ``log p(scene) + log p(y_0 | scene)``, and ``(R, chains)`` whether each chain was restarted at each of
    the ``R`` restarts (``frame_zero_maps``). ``warmup``: iterations of scale adaptation (default half)."""
    from kernels.rjmcmc import SceneRJMCMC

    image = np.asarray(frame, np.float32)
    shape = (int(image.shape[0]), int(image.shape[1]))
    weights = dict(frame_zero_weights() if weights is None else weights)
    kernel = SceneRJMCMC(None, moves=tuple(weights), weights=weights)
    k_init, k_select = jax.random.split(key)
    warmup = iterations // 2 if warmup is None else warmup
    states = kernel.init(jax.random.split(k_init, chains), warmup, None, (image, prior), {})
    run = _runner(kernel, prior, shape)
    pixels = jnp.asarray(image)
    states, restarted = run_with_restarts(lambda st, a, b: run(st, pixels, k_select, jnp.int32(a), jnp.int32(b)),
                                          states, iterations, restart_fractions, restart_gap)
    return states.z.scene, states.z.log_prior + states.z.log_likelihood, restarted


def run_with_restarts(run: Callable, states, iterations: int, restart_fractions: Sequence[float], gap: float):
    """``run(states, start, stop)`` over ``0 .. iterations`` in segments; after each segment that ends at one
    of ``restart_fractions`` of the run, every chain whose log joint (``states.z.log_prior +
    states.z.log_likelihood``, one per chain) lies more than ``gap`` below the best continues from a copy of
    the best chain's ``z`` (``kernels.chain_restart.restart_stuck_chains``). Returns the states and the
    ``(R, chains)`` restarted flags."""
    chains = states.z.log_likelihood.shape[0]
    bounds = sorted({int(round(f * iterations)) for f in restart_fractions if 0 < f < 1} | {iterations})
    start, restarted = 0, []
    for stop in bounds:
        states = run(states, start, stop)
        if stop < iterations:
            z, source = _restart(states.z, jnp.float32(gap))
            states = states._replace(z=z)
            restarted.append(source != jnp.arange(chains))
        start = stop
    return states, (jnp.stack(restarted) if restarted else jnp.zeros((0, chains), bool))


@jax.jit
def _restart(z, gap):
    return restart_stuck_chains(z, z.log_prior + z.log_likelihood, gap)


_RUNNERS: dict = {}


def _runner(kernel, prior: ScenePrior, shape: tuple[int, int]):
    """One compiled ``(states, image, select_key, start, stop) -> states`` per prior and shape: iterations
    ``start .. stop - 1`` of every chain (traced bounds, so every segment between restarts reuses it)."""
    from kernels.scene_state import MoveContext

    cache_key = (id(prior), shape, kernel.move_names, tuple(kernel.move_weights))
    if cache_key in _RUNNERS:
        return _RUNNERS[cache_key]

    @jax.jit
    def run(states, image, select_key, start, stop):
        tables = jax.tree_util.tree_map(lambda a: a[0], states.tables)
        _, step = kernel.step_for(MoveContext(prior, image, shape), tables)

        def one(state):
            return jax.lax.fori_loop(start, stop, lambda t, s: step(jax.random.fold_in(select_key, t), s), state)

        return jax.lax.map(one, states)

    _RUNNERS[cache_key] = run
    return run


def _pack(scenes: Scene, capacity: int) -> Scene:
    """Active objects first (stable), cut to ``capacity`` slots."""
    order = jnp.argsort(~scenes.active, axis=-1, stable=True)[:, :capacity]
    return jax.tree_util.tree_map(lambda a: jnp.take_along_axis(a, order, axis=-1), scenes)
