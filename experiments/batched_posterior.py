"""The detector's sampler over a batch of images of one shape, compiled once.

``SceneRJMCMC`` keeps nothing about the image in its compiled step: ``SceneRJMCMC.init`` derives the
image tables (the fitted object proposal, the birth map) once per image, eagerly, into the state, and
``SceneRJMCMC.step_for(ctx, tables)`` builds the moves from a traced image and those tables. This module
drives that same kernel over many images at once: one ``init`` per image, then one compiled function,
``vmap``-ed over images and over chains, with the images as traced arguments. The move schedule's key is
shared by every chain of every image and passed in unbatched, so the ``lax.switch`` over moves stays a real
branch (each chain's schedule is fixed in advance and independent of its state, which keeps every chain a
valid mixture-kernel chain). (``numpyro.infer.MCMC`` re-jits its sampling loop on every ``run``, so it
cannot share one compilation across images even with ``jit_model_args``.)

Iterations run in compiled chunks of ``chunk`` steps (one compilation for warm-up and sampling alike);
between chunks a tqdm bar advances. A chunk keeps every ``thin``-th state's sample sites
(``kernels.rjmcmc.scene_sites``).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from kernels.chain_restart import DEFAULT_GAP, restart_stuck_chains
from kernels.moves.object_proposal import ObjectProposal
from kernels.rjmcmc import SceneRJMCMC, scene_sites
from kernels.scene_state import MoveContext, init_state
from model.prior import ScenePrior
from model.scene import Scene, scene_to_sites
from model.types import PRNGKey

TARGET_ACCEPT = 0.3
RESYNC_EVERY = 1000
"""Full re-render of every chain's cache this often (``SceneRJMCMC``'s ``resync_every``)."""


def sample_batch(key: PRNGKey, images: np.ndarray, prior: ScenePrior, moves: Mapping[str, float], *, chains: int,
                 warmup: int, draws: int, thin: int = 1, chunk: int = 250, initial: Scene | None = None,
                 progress: bool = False, kernel_options: Mapping[str, Any] | None = None,
                 sequential: bool = False, restart_at: Sequence[int] = (), restart_gap: float = DEFAULT_GAP,
                 proposals: Sequence[ObjectProposal] | None = None) -> dict[str, np.ndarray]:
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
    kernel_options : further ``SceneRJMCMC`` keyword arguments (``move_options``, ...).
    sequential : run the images and chains one after another (``lax.map``) inside each iteration instead
        of ``vmap``-ing them (see the module docstring: under ``vmap`` the window engine's branches and
        bounded loops run for every chain at the cost of the slowest).
    restart_at, restart_gap : warm-up iterations (multiples of ``chunk``, below ``warmup``) after which every
        chain more than ``restart_gap`` nats of log joint below the best chain of its image continues from a
        copy of the best one's scene (``kernels.chain_restart``; warm-up only, so the kept draws are exact).
    proposals : per-image fitted object proposals (``kernels.moves.object_proposal.ObjectProposal``) for the
        fitted moves; default: each image's ``fit_object_proposal`` with its defaults (``SceneRJMCMC``).
    """
    images = np.asarray(images, np.float32)
    num_images = images.shape[0]
    shape = (int(images.shape[1]), int(images.shape[2]))
    if proposals is not None and len(proposals) != num_images:
        raise ValueError(f"proposals: {len(proposals)} proposals for {num_images} images")

    def make_kernel(proposal: ObjectProposal | None = None) -> SceneRJMCMC:
        return SceneRJMCMC(None, moves=tuple(moves), weights=dict(moves), target_accept=TARGET_ACCEPT,
                           proposal=proposal, **dict(kernel_options or {}))

    kernel = make_kernel()
    chunk = max(thin, (chunk // thin) * thin)
    restart_at = sorted({int(t) for t in restart_at})
    if any(t <= 0 or t >= warmup or t % chunk for t in restart_at):
        raise ValueError(f"restart_at: iterations must be multiples of chunk={chunk} in (0, warmup={warmup}), "
                         f"got {restart_at}")

    k_init, k_select = jax.random.split(key)
    chain_keys = jax.random.split(k_init, num_images * chains).reshape((num_images, chains) + k_init.shape)
    per_image = []
    for b in range(num_images):  # eager: each image's tables (the proposal fit is NumPy) and initial states
        params = None
        if initial is not None:
            sites = scene_to_sites(jax.tree_util.tree_map(lambda a: jnp.asarray(a)[b], initial))
            params = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (chains,) + a.shape), sites)
        # the step is the same for every image: only init reads the kernel's proposal (into the state's tables)
        init_kernel = kernel if proposals is None else make_kernel(proposals[b])
        per_image.append(init_kernel.init(chain_keys[b], warmup, params, (images[b], prior), {}))
    states = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *per_image)

    @jax.jit
    def run_chunk(states, images, t0):
        def one_iteration(states, t):
            select_key = jax.random.fold_in(k_select, t)

            def image_step(image, chain_states):
                tables = jax.tree_util.tree_map(lambda a: a[0], chain_states.tables)
                ctx, step = kernel.step_for(MoveContext(prior, image, shape), tables)
                resync_one = lambda s: s._replace(z=init_state(ctx, s.z.scene))  # noqa: E731
                if sequential:
                    new = jax.lax.map(lambda s: step(select_key, s), chain_states)
                    resync = lambda ss: jax.lax.map(resync_one, ss)  # noqa: E731
                else:
                    new = jax.vmap(step, in_axes=(None, 0))(select_key, chain_states)
                    resync = jax.vmap(resync_one)
                return jax.lax.cond((t + 1) % RESYNC_EVERY == 0, resync, lambda s: s, new)

            if sequential:
                return jax.lax.map(lambda a: image_step(*a), (images, states)), None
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
    images = jnp.asarray(images)
    while t < total:
        states, sites = run_chunk(states, images, jnp.int32(t))
        # sites: (blocks, B, chains, ...) for iterations t + thin - 1, t + 2 thin - 1, ...
        ends = t + thin * (np.arange(chunk // thin) + 1)
        keep = (ends > warmup) & (ends <= total)
        if keep.any():
            collected.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], sites))
        t += chunk
        if t in restart_at:
            z, _ = restart_stuck_chains(states.z, states.z.log_prior + states.z.log_likelihood, restart_gap)
            states = states._replace(z=z)
        bar.update(min(chunk, total - (t - chunk)))
    bar.close()
    out = {name: np.concatenate([c[name] for c in collected], axis=0) for name in collected[0]}
    # (draws, B, chains, ...) -> (B, chains, draws, ...)
    return {name: np.moveaxis(value, 0, 2)[:, :, :draws] for name, value in out.items()}


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc="sampling", unit="it", leave=False)
