"""The detector's chains run one after another in one compiled loop, reused for every image of a shape.

Why not ``numpyro.infer.MCMC``? Its ``"vectorized"`` chains ``vmap`` the kernel, and under ``vmap`` the
window engine's ``lax.switch`` over window sizes and its bounded loops run every branch for every chain,
at the cost of the slowest (``model.window``). Its ``"sequential"`` chains do run one at a time, but
without a progress bar each chain's ``fori_collect`` loop is a new ``jit`` and compiles again (one
compilation of the detector's mixture is 20-50 s on a 2-core CPU), and with the bar every iteration is a
separate dispatch from Python. Here the same kernel (``SceneRJMCMC.step_for``) runs as one compiled
function over a chunk of ``chunk`` iterations, ``lax.map``-ped over the chains (each chain its own
branches and its own move schedule), with the image and the run's tables as traced arguments:

- one compilation per (prior, image shape, chains, chunk, thin) -- ``SequentialSampler`` holds it, so a
  benchmark's many images share it;
- a tqdm bar advanced between chunks;
- ``precompile`` starts that compilation in a background thread from the shapes alone (XLA releases the
  GIL while it compiles), so a one-image caller (``skyscene detect``) overlaps it with the work that
  precedes sampling (the greedy start, the chains' initial states) instead of waiting for it after;
- every ``thin``-th state's sample sites (``kernels.rjmcmc.scene_sites``) and its move id, acceptance and
  log acceptance ratio are kept after warm-up, as ``MCMC.get_samples``/``get_extra_fields`` would give;
- warm-up restarts (``run(restart_at=...)``, ``kernels.chain_restart``): since every chunk holds all the
  chains of the image, at a restart iteration each chain whose log joint is more than ``restart_gap``
  nats below the best chain's continues from a copy of that chain's scene and likelihood cache
  (``states.z``; its own key, scales and counters kept). The copy is the first operation of the chunk
  program, behind a traced flag, so it adds no compilation and no dispatch of its own.

Parallel tempering (``replicas = R > 1``, ``kernels.replica_exchange``): every chain carries ``R`` replicas
of its state at likelihood powers ``1 = b_0 > ... > b_{R-1}``, stepped in lockstep inside the same compiled
iteration (a ``lax.map`` over the replicas, each with its own move schedule and its own adapted proposal
scales), and every ``swap_every`` iterations adjacent replicas propose to exchange their scenes (the
``SceneState`` ``z``; scales, keys and counters stay with the temperature). The ladder starts geometric
down to ``min_beta`` and adapts its gaps towards ``TARGET_SWAP_ACCEPT`` during warm-up only; only replica 0's
(``b = 1``) draws are kept, and warm-up restarts compare and copy replica 0 only. The tempered replicas'
moves must all take the likelihood power (``SceneRJMCMC.tempers_every_move``: no slice moves).

Every chain is a mixture-kernel chain for ``p(scene | image)``: its move schedule is drawn from a key
independent of its state (``fold_in(fold_in(select_key, chain), iteration)``), each move is invariant, and
proposal scales adapt only during warm-up (``SceneRJMCMC``). A full re-render of every chain's likelihood
cache every ``RESYNC_EVERY`` iterations keeps float32 rounding from accumulating (the scene is unchanged).
"""

from __future__ import annotations

import threading
import time
from types import MappingProxyType
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from experiments.compiled_program import CompiledProgram, signature
from kernels.chain_restart import DEFAULT_GAP, restart_stuck_chains
from kernels.replica_exchange import (TARGET_SWAP_ACCEPT, Ladder, init_ladder, ladder_betas, permute_replicas,
                                      swap_round)
from kernels.rjmcmc import RJMCMCState, SceneRJMCMC, annealed_target, scene_sites
from kernels.scene_state import MoveContext, init_state
from model.prior import ScenePrior
from model.scene import Scene, scene_to_sites
from model.types import PRNGKey

RESYNC_EVERY = 1000
"""Full re-render of every chain's cache this often (``SceneRJMCMC``'s ``resync_every``)."""
EXTRA_FIELDS = ("move_id", "accepted", "log_accept_ratio")


class TemperedChains(NamedTuple):
    """The chains of a parallel-tempering run (module docstring).

    replicas : ``RJMCMCState`` with leading axes ``(chains, R)``; replica 0 is the ``b = 1`` one.
    ladder : every chain's ``kernels.replica_exchange.Ladder`` (leading axis ``chains``).
    """

    replicas: RJMCMCState
    ladder: Ladder


class ChainRun(NamedTuple):
    """One image's chains, shaped like a finished ``numpyro.infer.MCMC`` for ``kernels.arviz_conversion``.

    sampler : the ``SceneRJMCMC`` (its ``context`` and ``move_names``).
    samples : sample sites, arrays of shape ``(chains, draws, ...)``.
    extra : ``move_id``, ``accepted``, ``log_accept_ratio`` per kept draw, ``(chains, draws)``.
    seconds : wall time of the run (initial states, compilation if it happened now, sampling).
    restarts : ``{iteration: (chains,) source chain of every chain}`` of the warm-up restarts made (a chain
        whose source is itself was left alone).
    betas : with parallel tempering, ``(chains, R)`` every chain's final ladder (else ``None``).
    swap_acceptance : with parallel tempering, ``(chains, R-1)`` the fraction of the kept phase's swaps of
        each adjacent pair that were accepted (else ``None``).
    """

    sampler: SceneRJMCMC
    samples: dict
    extra: dict
    seconds: float
    restarts: Mapping[int, np.ndarray] = MappingProxyType({})
    betas: np.ndarray | None = None
    swap_acceptance: np.ndarray | None = None

    @property
    def num_restarted(self) -> int:
        """How many chain restarts the run made (over all restart iterations)."""
        return int(sum(int(np.sum(src != np.arange(src.size))) for src in self.restarts.values()))

    def get_samples(self, group_by_chain: bool = True) -> dict:
        """The sample sites (``group_by_chain=False`` merges chains and draws)."""
        return self.samples if group_by_chain else _merged(self.samples)

    def get_extra_fields(self, group_by_chain: bool = True) -> dict:
        """The kept draws' move diagnostics."""
        return self.extra if group_by_chain else _merged(self.extra)


def _merged(values: Mapping[str, np.ndarray]) -> dict:
    return {k: v.reshape((-1,) + v.shape[2:]) for k, v in values.items()}


class SequentialSampler:
    """Chains of one ``SceneRJMCMC`` over images of one shape, compiled once (module docstring).

    Parameters
    ----------
    kernel : the kernel (its moves, weights, starting scene, seed).
    prior : the prior of every image.
    chains : chains per image.
    chunk : iterations per compiled call (rounded to a multiple of ``thin``).
    thin : keep every ``thin``-th draw.
    restart_gap : nats of log joint below the best chain beyond which a chain is restarted at the
        ``restart_at`` iterations of ``run`` (``kernels.chain_restart.DEFAULT_GAP``).
    optimization_level : XLA's backend optimisation level for the chunk program (``None``: XLA's default,
        2). The level changes how long compiling takes and how fast the program runs, not the kernel it
        computes (only float32 rounding of fused arithmetic may differ): level 0 compiles a 128 x 128
        detector program ~2-3x faster and samples up to ~2x slower (``experiments.detect.LEVEL0_MAX_WORK``),
        a gain where one image pays the compilation.
    replicas : tempered replicas per chain (1: no parallel tempering; module docstring).
    swap_every : iterations between swap rounds of the replicas.
    min_beta : the initial ladder's lowest likelihood power (geometric ladder).
    """

    def __init__(self, kernel: SceneRJMCMC, prior: ScenePrior, *, chains: int, chunk: int = 250, thin: int = 1,
                 restart_gap: float = DEFAULT_GAP, optimization_level: int | None = None, replicas: int = 1,
                 swap_every: int = 10, min_beta: float = 0.3):
        self.kernel = kernel
        self.prior = prior
        self.chains = int(chains)
        self.replicas = int(replicas)
        self.swap_every = int(swap_every)
        self.min_beta = float(min_beta)
        if self.replicas < 1 or self.swap_every < 1:
            raise ValueError(f"replicas and swap_every must be >= 1, got {replicas!r}, {swap_every!r}")
        if self.replicas > 1:
            init_ladder(self.replicas, self.min_beta)  # checks min_beta
            if not kernel.tempers_every_move:
                raise ValueError("parallel tempering needs moves that all take the likelihood power (no slice moves)")
        self.restart_gap = float(restart_gap)
        self.thin = max(1, int(thin))
        self.chunk = max(self.thin, (int(chunk) // self.thin) * self.thin)
        self.optimization_level = None if optimization_level is None else int(optimization_level)
        self._program = CompiledProgram(self._chunk, None if self.optimization_level is None else {
            "xla_backend_optimization_level": self.optimization_level})
        self._run_chunk = self._program.jitted
        self._pending: tuple[Any, threading.Thread, dict] | None = None

    def _chunk(self, states, image, select_key, t0, restart):
        """First, where ``restart``, the warm-up restart of stuck chains; then ``chunk`` iterations of every
        chain, one chain after another. Returns the states, the kept blocks' sites and the ``(chains,)``
        restart sources (each chain itself where nothing was restarted)."""
        if self.replicas > 1:
            return self._tempered_chunk(states, image, select_key, t0, restart)
        prior, kernel = self.prior, self.kernel
        own = jnp.arange(self.chains)

        def restarted(s):
            z, src = restart_stuck_chains(s.z, s.z.log_prior + s.z.log_likelihood, self.restart_gap)
            return s._replace(z=z), src

        states, sources = jax.lax.cond(restart, restarted, lambda s: (s, own), states)
        shape = tuple(image.shape[:2])
        tables = jax.tree_util.tree_map(lambda a: a[0], states.tables)  # the same in every chain
        ctx, step = kernel.step_for(MoveContext(prior, image, shape), tables)

        def one_chain(args):
            chain, state = args
            chain_key = jax.random.fold_in(select_key, chain)

            def iteration(s, t):
                s = step(jax.random.fold_in(chain_key, t), s)
                s = jax.lax.cond((t + 1) % RESYNC_EVERY == 0, lambda u: u._replace(z=init_state(ctx, u.z.scene)),
                                 lambda u: u, s)
                return s, None

            def block(s, b):
                ts = t0 + b * self.thin + jnp.arange(self.thin)
                s, _ = jax.lax.scan(iteration, s, ts)
                kept = scene_sites(prior, s.z)
                kept.update(move_id=s.move_id, accepted=s.accepted, log_accept_ratio=s.log_accept_ratio)
                return s, kept

            return jax.lax.scan(block, state, jnp.arange(self.chunk // self.thin))

        states, sites = jax.lax.map(one_chain, (own, states))
        return states, sites, sources

    def _tempered_chunk(self, states: TemperedChains, image, select_key, t0, restart):
        """``_chunk`` with parallel tempering (module docstring): per iteration every replica of a chain takes
        one step at its likelihood power; every ``swap_every``-th a swap round; replica 0's sites are kept."""
        prior, kernel, num = self.prior, self.kernel, self.replicas
        own = jnp.arange(self.chains)
        cold = lambda tree: jax.tree_util.tree_map(lambda a: a[:, 0], tree)  # noqa: E731

        def restarted(s: TemperedChains):
            z0, src = restart_stuck_chains(cold(s.replicas.z), s.replicas.z.log_prior[:, 0]
                                           + s.replicas.z.log_likelihood[:, 0], self.restart_gap)
            z = jax.tree_util.tree_map(lambda a, b: a.at[:, 0].set(b), s.replicas.z, z0)
            return s._replace(replicas=s.replicas._replace(z=z)), src

        states, sources = jax.lax.cond(restart, restarted, lambda s: (s, own), states)
        shape = tuple(image.shape[:2])
        tables = jax.tree_util.tree_map(lambda a: a[0, 0], states.replicas.tables)
        ctx, step = kernel.step_for(MoveContext(prior, image, shape), tables)
        annealing = kernel.annealing
        annealed = annealing.active
        resync = jax.vmap(lambda u: u._replace(z=init_state(ctx, u.z.scene)))

        def one_chain(args):
            chain, reps, ladder = args
            chain_key = jax.random.fold_in(select_key, chain)
            swap_key = jax.random.split(chain_key)[1]

            def iteration(carry, t):
                reps, ladder = carry
                betas = ladder_betas(ladder)

                def one_replica(a):
                    j, s, b = a
                    return step(jax.random.fold_in(chain_key, t * num + j), s, b)

                reps = jax.lax.map(one_replica, (jnp.arange(num), reps, betas))
                reps = jax.lax.cond((t + 1) % RESYNC_EVERY == 0, resync, lambda u: u, reps)

                def swapped(c):
                    reps, ladder = c
                    power = annealed_target(t, tables.num_warmup, annealing)[0] if annealed else 1.0
                    perm, ladder = swap_round(jax.random.fold_in(swap_key, t), ladder, reps.z.log_likelihood,
                                              power=power, adapt=t < tables.num_warmup,
                                              target_accept=TARGET_SWAP_ACCEPT)
                    return reps._replace(z=permute_replicas(reps.z, perm)), ladder

                carry = jax.lax.cond((t + 1) % self.swap_every == 0, swapped, lambda c: c, (reps, ladder))
                return carry, None

            def block(c, b):
                ts = t0 + b * self.thin + jnp.arange(self.thin)
                c, _ = jax.lax.scan(iteration, c, ts)
                s = jax.tree_util.tree_map(lambda a: a[0], c[0])
                kept = scene_sites(prior, s.z)
                kept.update(move_id=s.move_id, accepted=s.accepted, log_accept_ratio=s.log_accept_ratio)
                return c, kept

            return jax.lax.scan(block, (reps, ladder), jnp.arange(self.chunk // self.thin))

        (reps, ladder), sites = jax.lax.map(one_chain, (own, states.replicas, states.ladder))
        return TemperedChains(reps, ladder), sites, sources

    def _initial_states(self, kernel: SceneRJMCMC, key, warmup: int, params, image):
        """The chains' initial states (``kernel.init``); with replicas, every replica of a chain starts from the
        chain's start, on its own key, and every chain's ladder is the initial geometric one."""
        if self.replicas == 1:
            return kernel.init(jax.random.split(key, self.chains), warmup, params, (image, self.prior), {})
        n = self.chains * self.replicas
        if params is not None:
            params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, self.replicas, axis=0), params)
        flat = kernel.init(jax.random.split(key, n), warmup, params, (image, self.prior), {})
        reps = jax.tree_util.tree_map(lambda a: a.reshape((self.chains, self.replicas) + a.shape[1:]), flat)
        ladder = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (self.chains,) + a.shape),
                                        init_ladder(self.replicas, self.min_beta))
        return TemperedChains(reps, ladder)

    def _initial_params(self, initial: Scene | None):
        if initial is None:
            return None
        sites = scene_to_sites(initial)
        return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (self.chains,) + a.shape), sites)

    def precompile(self, image: np.ndarray, *, warmup: int, initial: Scene | None = None) -> bool:
        """Start compiling the chunk program for ``image``'s shape in a background thread; ``run`` with the
        same shapes then waits for it and uses it. The chains' state shapes come from ``kernel.init``
        evaluated abstractly (``jax.eval_shape``), which needs a kernel that does not fit its proposal to
        the image itself (``SceneRJMCMC(proposal=...)``); otherwise nothing starts and ``False`` is
        returned (``run`` compiles as usual). ``initial`` only matters by its shapes (any ``Scene``)."""
        params = self._initial_params(initial)
        key = jax.eval_shape(lambda: jax.random.PRNGKey(0))
        select_key = jax.eval_shape(lambda: jax.random.PRNGKey(0))
        image_spec = jax.ShapeDtypeStruct(np.shape(image), jnp.float32)
        init = lambda k, p, im: self._initial_states(self.kernel, k, warmup, p, im)  # noqa: E731
        try:
            states = jax.eval_shape(init, key, params, image_spec)
        except jax.errors.TracerArrayConversionError:
            return False  # the kernel fits its proposal to the concrete image in init
        args = (states, image_spec, select_key, jax.ShapeDtypeStruct((), jnp.int32),
                jax.ShapeDtypeStruct((), jnp.bool_))
        result: dict = {}

        def compile_chunk():
            try:
                self._program.compile(*args)
            except Exception as err:  # noqa: BLE001 -- reported when run needs the program
                result["error"] = err

        thread = threading.Thread(target=compile_chunk, name="skyscene-compile", daemon=True)
        thread.start()
        self._pending = (signature(args), thread, result)
        return True

    def _chunk_program(self, states, image, select_key, t0, restart) -> Callable:
        """The precompiled chunk program if one was started for these shapes, else the jitted one (at the
        default level) or the one compiled for these shapes at ``optimization_level``."""
        args = (states, image, select_key, t0, restart)
        if self._pending is not None and signature(args) == self._pending[0]:
            _, thread, result = self._pending
            thread.join()
            self._pending = None
            if "error" in result:
                raise result["error"]
        compiled = self._program.compiled_for(*args)
        if compiled is not None:
            return compiled
        if self.optimization_level is None:
            return self._run_chunk
        return self._program.compile(*args)

    def run(self, key: PRNGKey, image: np.ndarray, *, warmup: int, draws: int, initial: Scene | None = None,
            progress: bool = False, description: str = "sampling", restart_at: Sequence[int] = (),
            init_kernel: SceneRJMCMC | None = None) -> ChainRun:
        """Sample ``p(scene | image)``: ``warmup`` iterations (scales adapted, nothing kept), then ``draws``
        kept draws per chain, one every ``thin`` iterations; chains start at ``initial`` (default: the
        kernel's ``init``). After each warm-up iteration in ``restart_at`` (multiples of ``chunk`` inside
        the warm-up: the copy happens between chunks) the chains more than ``restart_gap`` nats below the
        best continue from it (module docstring); the kept draws are the exact kernel's either way.

        ``init_kernel`` (default ``self.kernel``) builds the chains' states and image tables: a kernel with
        ``self.kernel``'s moves, weights and options -- the compiled program is ``self.kernel``'s, which
        reads the tables (the object proposal) from the states -- e.g. one given the image's fitted
        proposal when ``self.kernel`` holds a stand-in of the same shapes to ``precompile`` with."""
        restart_at = check_restart_iterations(restart_at, warmup=warmup, chunk=self.chunk)
        start = time.perf_counter()
        image = jnp.asarray(image, jnp.float32)
        k_init, k_select = jax.random.split(key)
        params = self._initial_params(initial)
        kernel = self.kernel if init_kernel is None else init_kernel
        # eager: the image tables (the fitted proposal is NumPy) once, the chains' initial states
        states = self._initial_states(kernel, k_init, warmup, params, image)
        total = warmup + draws * self.thin
        kept = []
        bar = _progress(total * self.chains, progress, description)
        run_chunk = self._chunk_program(states, image, k_select, jnp.int32(0), jnp.bool_(False))
        restarts = {}
        t = 0
        while t < total:
            states, sites, sources = run_chunk(states, image, k_select, jnp.int32(t), jnp.bool_(t in restart_at))
            if t in restart_at:
                restarts[t] = np.asarray(sources)
            # sites: (chains, blocks, ...) for iterations t + thin - 1, t + 2 thin - 1, ...
            ends = t + self.thin * (np.arange(self.chunk // self.thin) + 1)
            keep = (ends > warmup) & (ends <= total)
            if keep.any():
                kept.append({k: np.asarray(v)[:, keep] for k, v in sites.items()})
            bar.update(self.chains * (min(t + self.chunk, total) - t))
            t += self.chunk
        bar.close()
        merged = {k: np.concatenate([c[k] for c in kept], axis=1)[:, :draws] for k in kept[0]}
        extra = {k: merged.pop(k) for k in EXTRA_FIELDS}
        betas = swaps = None
        if self.replicas > 1:
            ladder = jax.tree_util.tree_map(np.asarray, states.ladder)
            betas = np.asarray(jax.vmap(ladder_betas)(states.ladder))
            swaps = ladder.accepted / np.maximum(ladder.attempted, 1)
        return ChainRun(kernel, merged, extra, time.perf_counter() - start, restarts, betas, swaps)


def check_restart_iterations(restart_at: Sequence[int], *, warmup: int, chunk: int) -> tuple[int, ...]:
    """The sorted distinct restart iterations; ``ValueError`` unless each is a multiple of ``chunk`` in
    ``(0, warmup)`` (a restart is a warm-up operation between chunks)."""
    its = tuple(sorted({int(t) for t in restart_at}))
    if any(t <= 0 or t >= warmup or t % chunk for t in its):
        raise ValueError(f"restart_at: iterations must be multiples of chunk={chunk} in (0, warmup={warmup}), "
                         f"got {list(its)}")
    return its


def restart_iterations(warmup: int, chunk: int, fractions: Sequence[float]) -> tuple[int, ...]:
    """``fractions`` of ``warmup`` rounded to the nearest multiples of ``chunk``, those inside the warm-up
    (none when the warm-up is shorter than a chunk or two)."""
    its = {int(round(f * warmup / chunk)) * chunk for f in fractions}
    return tuple(sorted(t for t in its if 0 < t < warmup))


def _progress(total: int, enabled: bool, description: str):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=description, unit="it", leave=False)


def sampler_for(moves: Mapping[str, float], prior: ScenePrior, *, chains: int, seed: int = 0, thin: int = 1,
                chunk: int = 250, kernel_options: Mapping[str, Any] | None = None) -> SequentialSampler:
    """A ``SequentialSampler`` of ``SceneRJMCMC(moves=..., weights=moves)`` without a model function (the
    kernel evaluates the scene density itself)."""
    kernel = SceneRJMCMC(None, moves=tuple(moves), weights=dict(moves), seed=seed, **dict(kernel_options or {}))
    return SequentialSampler(kernel, prior, chains=chains, chunk=chunk, thin=thin)
