"""The detector's sampler over a batch of images of one shape, compiled once.

``skyscene detect`` runs ``numpyro.infer.MCMC(SceneRJMCMC(...))`` on one image. ``SceneRJMCMC`` builds its
moves from the image it is given at ``init``, so the image is a compile-time constant of the step: every
new image costs a new XLA compilation, which on a 2-core CPU takes far longer than sampling a 128x128
scene. A benchmark over tens of scenes therefore drives the same kernel step itself -- the same moves,
weights, warm-up adaptation and initial state (``kernels.rjmcmc.build_step``, ``kernels.move_registry``,
``experiments.detect.KERNEL_MOVES``) -- with the image as a traced argument: the moves are built inside
the compiled function, ``vmap``-ed over images and over chains. The move schedule's key is shared by every
chain of every image and passed in unbatched, so the ``lax.switch`` over moves stays a real branch (each
chain's schedule is fixed in advance and independent of its state, which keeps every chain a valid
mixture-kernel chain).

Iterations run in compiled chunks of ``chunk`` steps (one compilation for warm-up and sampling alike);
between chunks a tqdm bar advances. A chunk keeps every ``thin``-th state's sample sites
(``kernels.rjmcmc.scene_sites``).
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from kernels.move_registry import MOVES, build_move
from kernels.rjmcmc import RJMCMCState, build_step, scene_sites
from kernels.scene_state import MoveContext, init_state
from model.prior import ScenePrior
from model.scene import Scene, empty_scene
from model.types import PRNGKey

TARGET_ACCEPT = 0.3


def sample_batch(key: PRNGKey, images: np.ndarray, prior: ScenePrior, moves: Mapping[str, float], *, chains: int,
                 warmup: int, draws: int, thin: int = 1, chunk: int = 250, initial: Scene | None = None,
                 progress: bool = False) -> dict[str, np.ndarray]:
    """Posterior draws for every image: sites of shape ``(B, chains, draws, ...)``.

    Parameters
    ----------
    key : PRNG key of the whole batch.
    images : ``(B, H, W)`` or ``(B, H, W, Ch)`` images.
    prior : the prior shared by all images.
    moves : ``{move name: weight}``, as ``SceneRJMCMC(moves=..., weights=...)``.
    chains, warmup, draws, thin : chains per image; warm-up iterations (scales adapted, nothing kept);
        kept draws per chain, one every ``thin`` iterations.
    chunk : iterations per compiled call (rounded to a multiple of ``thin``).
    initial : per-image starting scenes (fields of shape ``(B, capacity)``), every chain of an image
        starting there; default empty.
    """
    images = jnp.asarray(images, jnp.float32)
    num_images = images.shape[0]
    shape = (int(images.shape[1]), int(images.shape[2]))
    names = tuple(moves)
    weights = np.asarray([moves[m] for m in names], np.float64)
    log_weights = jnp.asarray(np.log(weights / weights.sum()), jnp.float32)
    adapt = jnp.asarray([MOVES[m].adapts_scale for m in names])
    chunk = max(thin, (chunk // thin) * thin)

    def step_for(image):
        ctx = MoveContext(prior=prior, image=image, shape=shape)
        built = [build_move(m, ctx) for m in names]
        return ctx, build_step(built, log_weights, adapt, int(warmup), TARGET_ACCEPT)

    if initial is None:
        empty = empty_scene(prior.capacity)
        initial = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (num_images,) + a.shape), empty)

    def init_image(image, keys, scene):
        ctx, _ = step_for(image)

        def init_chain(k):
            chain = init_state(ctx, scene)
            m = len(names)
            return RJMCMCState(
                z=chain, move_id=jnp.int32(-1), accepted=jnp.bool_(False), log_accept_ratio=jnp.float32(0.0),
                iteration=jnp.int32(0), log_scales=jnp.zeros((m,), jnp.float32),
                num_proposed=jnp.zeros((m,), jnp.int32), num_accepted=jnp.zeros((m,), jnp.int32),
                rng_key=k, select_key=jnp.zeros_like(k))

        return jax.vmap(init_chain)(keys)

    k_init, k_select = jax.random.split(key)
    chain_keys = jax.random.split(k_init, num_images * chains).reshape((num_images, chains) + k_init.shape)
    states = jax.jit(jax.vmap(init_image))(images, chain_keys, initial)

    @jax.jit
    def run_chunk(states, images, t0):
        def one_iteration(states, t):
            select_key = jax.random.fold_in(k_select, t)

            def image_step(image, chain_states):
                _, step = step_for(image)
                return jax.vmap(step, in_axes=(None, 0))(select_key, chain_states)

            return jax.vmap(image_step)(images, states), None

        def kept(states, block):
            ts = t0 + block * thin + jnp.arange(thin)
            states, _ = jax.lax.scan(one_iteration, states, ts)
            sites = jax.vmap(jax.vmap(lambda s: scene_sites(prior, s.z)))(states)
            return states, sites

        return jax.lax.scan(kept, states, jnp.arange(chunk // thin))

    total = warmup + draws * thin
    collected = []
    bar = _progress(total, progress)
    t = 0
    while t < total:
        states, sites = run_chunk(states, images, jnp.int32(t))
        # sites: (blocks, B, chains, ...) for iterations t + thin - 1, t + 2 thin - 1, ...
        ends = t + thin * (np.arange(chunk // thin) + 1)
        keep = (ends > warmup) & (ends <= total)
        if keep.any():
            collected.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], sites))
        t += chunk
        bar.update(min(chunk, total - (t - chunk)))
    bar.close()
    out = {name: np.concatenate([c[name] for c in collected], axis=0) for name in collected[0]}
    # (draws, B, chains, ...) -> (B, chains, draws, ...)
    return {name: np.moveaxis(value, 0, 2)[:, :, :draws] for name, value in out.items()}


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc="sampling", unit="it", leave=False)
