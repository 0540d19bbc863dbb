"""The reversible-jump MCMC kernel for scenes, as a NumPyro ``MCMCKernel``.

Each iteration draws one move from a fixed mixture (``weights``) and applies it
(``kernels.move_mixture.mixture_step``); each move is invariant for ``p(scene | image)`` (or for the
prior when there is no image), so the mixture is. Warm-up may adapt each Metropolis-Hastings move's
proposal ``scale`` by Robbins-Monro on the log scale,

    log s_m <- log s_m + t^{-0.6} (min(1, r) - a*),      a* = 0.3 by default,

applied to the move just used; the scales are frozen after warm-up, so the collected samples come from a
fixed, invariant kernel.

Annealed warm-up (``anneal_warmup = a > 0``). For the first ``n_a = a * num_warmup`` iterations the
Metropolis-Hastings moves target

    pi_t(scene) ∝ p(scene) p(y | scene)^beta_t exp(-gamma_t K),      s_t = (t + 1) / n_a,
    beta_t = beta_0 + (1 - beta_0) s_t,       gamma_t = gamma_0 (1 - s_t),

(``beta_0 = anneal_beta``, ``gamma_0 = anneal_count_penalty`` nats per object), so their log ratio is
``beta_t (log L' - log L) + log p'/p - gamma_t (K' - K) + log q-ratio``
(``kernels.scene_state.metropolis_hastings_step``: each move's ratio is derived for an arbitrary
unnormalised target of the scene, and ``pi_t`` is one). The slice and grid moves keep the posterior: they
only polish objects, and warm-up need not leave any target invariant. From iteration ``n_a`` on, and so for
every kept draw (``n_a <= num_warmup``), ``beta = 1`` and ``gamma = 0``: the kernel is exactly the posterior
kernel, and warm-up only chooses where the kept draws start.

Why (measured on ``experiments.accuracy_rjmcmc``'s failing scenes): started empty, every birth that gains a
few nats is taken while the objects are still rough, so K overshoots by 3-5 and chains end as pairs of
slightly-off copies of one object, 14-30 nats below the true scene, that only a rare refitting merge
resolves. Under the penalty a copy that explains fewer than ``gamma_t`` nats beyond the others dies (or is
never born) while the slice moves polish the survivor; true objects explain hundreds of nats and are
unaffected.

Under ``chain_method="vectorized"`` NumPyro hands this kernel a batch of states and the kernel
``vmap``s its own step over chains. The move is picked with a key that all chains share -- derived
from a per-run seed and the iteration counter, both identical across chains -- and passed into the
``vmap`` unbatched, so the ``lax.switch`` index stays unbatched and only the chosen move runs
(DESIGN.md). ``"sequential"`` and ``"parallel"`` run one chain per call (each chain then has its own
schedule). A user-level ``jax.vmap`` over the kernel (``chain_method=jax.vmap``) batches the counter
too; that stays correct but makes the switch run every move. A scene's sample sites (``num_objects``, per-type ``counts``, ``log_likelihood``,
``log_joint = log_prior + log_likelihood``, and the compacted slot arrays of
``model.scene.scene_to_sites``) are computed from the chain state only for collected draws
(``postprocess_fn``).

One compilation for many images. Nothing about the image is baked into the compiled step: ``sample``
builds the moves at trace time from ``model_args``' image (a traced array under
``MCMC(..., jit_model_args=True)``) and from image-derived tables that ``init`` computes once per run
and keeps in the state (``ImageTables``: the fitted object proposal of ``kernels.moves.object_proposal``
and the data-driven birth map's surprise scores); the warm-up length is a state field too. So
``MCMC(SceneRJMCMC(...), jit_model_args=True)`` compiles on the first ``run`` and reuses the program for
every later image of the same shape (``ScenePrior`` is registered as a static pytree node for this: it is
hashable by identity, and the same prior object hits the cache).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer.mcmc import MCMCKernel
from numpyro.util import is_prng_key

from kernels.initial_scene import draw_objects, saturated_count
from kernels.move_mixture import mixture_step
from kernels.move_registry import MOVES, build_move
from kernels.moves.birth_death import surprise_map
from kernels.moves.object_proposal import (ObjectProposal, default_num_candidates, fit_object_proposal,
                                           prior_only_proposal)
from kernels.scene_state import MoveContext, SceneState, init_state
from model.prior import ScenePrior
from model.scene import Scene, compact_order, counts_by_type, empty_scene, scene_to_sites, sites_to_scene
from model.types import Array, PRNGKey

FITTED_MOVES = ("birth_death_fit", "replace", "split_merge_fit", "replace_local", "split_merge_pair")
"""Moves that use the fitted object proposal (``ImageTables.proposal``)."""

DEFAULT_WEIGHTS: dict[str, float] = {
    "birth_death_fit": 3.0, "replace": 2.0, "split_merge_fit": 1.0, "split_merge": 0.5, "location": 3.0,
    "resize": 2.0, "rotate": 1.0, "morph": 0.5, "depth_swap": 1.0,
}
"""The default mixture: births, replacements and refitting merges from the image-fitted object proposal
(without an image it is the prior, and these are uniform births), polished by the cheap local
Metropolis-Hastings moves. The slice moves cost 20-50 times a local move per call and are left to
callers that can afford them (``experiments.accuracy_rjmcmc``)."""


class ImageTables(NamedTuple):
    """What ``init`` derives from the image once per run (module docstring).

    proposal : the fitted object proposal (``q = f`` when no move uses it or there is no image).
    birth_scores : (H, W) surprise scores of the data-driven birth map (zeros without an image).
    num_warmup : int32, the warm-up length (scale adaptation stops there).
    """

    proposal: ObjectProposal
    birth_scores: Array
    num_warmup: Array


class RJMCMCState(NamedTuple):
    """State of the kernel for one chain.

    z : the chain's ``SceneState`` (scene, likelihood cache, log prior, log likelihood).
    move_id : the move used in the last iteration.
    accepted : whether it was accepted.
    log_accept_ratio : its log acceptance ratio.
    iteration : number of iterations done (the same in every chain).
    log_scales : ``(M,)`` log proposal scales of the moves (adapted in warm-up).
    num_proposed : ``(M,)`` how often each move was used.
    num_accepted : ``(M,)`` how often each move was accepted.
    rng_key : this chain's key (NumPyro's ``sample`` receives none).
    select_key : seed of the move schedule, shared by all chains of a vectorised run.
    tables : the run's ``ImageTables`` (the same in every chain).
    """

    z: SceneState
    move_id: Array
    accepted: Array
    log_accept_ratio: Array
    iteration: Array
    log_scales: Array
    num_proposed: Array
    num_accepted: Array
    rng_key: PRNGKey
    select_key: PRNGKey
    tables: ImageTables


class Annealing(NamedTuple):
    """The annealed warm-up (module docstring).

    fraction : ``a``, the annealed fraction of warm-up (0: the posterior from the first iteration).
    beta : ``beta_0``, the likelihood power at the start (1: no tempering).
    count_penalty : ``gamma_0``, the per-object penalty (nats) at the start.
    """

    fraction: float = 0.0
    beta: float = 1.0
    count_penalty: float = 0.0

    @property
    def active(self) -> bool:
        """Whether any iteration's target differs from the posterior (``beta_0 != 1`` or ``gamma_0 != 0``
        over a positive fraction)."""
        return self.fraction > 0 and (self.beta != 1.0 or self.count_penalty != 0.0)


def annealed_target(iteration: Array, num_warmup: int | Array, annealing: Annealing) -> tuple[Array, Array]:
    """``(beta_t, gamma_t)`` of iteration ``t`` (0-based) (module docstring): ``(1, 0)`` from ``t + 1 >= n_a``
    on, ``n_a = max(1, floor(fraction * num_warmup))``, so always after warm-up."""
    n_a = jnp.maximum(jnp.floor(annealing.fraction * jnp.asarray(num_warmup, jnp.float32)), 1.0)
    s = jnp.minimum((iteration.astype(jnp.float32) + 1.0) / n_a, 1.0)
    return annealing.beta + (1.0 - annealing.beta) * s, annealing.count_penalty * (1.0 - s)


def build_step(moves: Sequence[Callable], log_weights: Array, adapt: Array, num_warmup: int | Array,
               target_accept: float, annealing: Annealing = Annealing()
               ) -> Callable[[PRNGKey, RJMCMCState], RJMCMCState]:
    """The pure kernel ``step(select_key, state, power=1) -> state``; ``select_key`` picks the move;
    ``annealing`` the warm-up's target schedule (module docstring; the default: the posterior throughout);
    ``power`` a further likelihood power of the Metropolis-Hastings moves' target, ``p(scene) p(y | scene)^(
    beta_t power) exp(-gamma_t K)``: a tempered replica's (``kernels.replica_exchange``; 1: the kernel's own
    target)."""
    annealed = annealing.active

    def step(select_key: PRNGKey, state: RJMCMCState, power: float | Array = 1.0) -> RJMCMCState:
        rng_key, move_key = jax.random.split(state.rng_key)
        beta, gamma = annealed_target(state.iteration, num_warmup, annealing) if annealed else (1.0, 0.0)
        if not (isinstance(power, (int, float)) and power == 1.0):
            beta = beta * power  # a tempered replica (kernels.replica_exchange)
        chain, info = mixture_step(select_key, move_key, state.z, moves, log_weights, jnp.exp(state.log_scales),
                                   beta, gamma)
        m = info.move_id
        accept_prob = jnp.exp(jnp.minimum(info.log_accept_ratio, 0.0))
        gain = (state.iteration.astype(jnp.float32) + 1.0) ** -0.6
        tune = (state.iteration < num_warmup) & adapt[m]
        log_scales = state.log_scales.at[m].add(jnp.where(tune, gain * (accept_prob - target_accept), 0.0))
        return RJMCMCState(
            z=chain, move_id=m, accepted=info.accepted, log_accept_ratio=info.log_accept_ratio,
            iteration=state.iteration + 1, log_scales=jnp.clip(log_scales, -6.0, 6.0),
            num_proposed=state.num_proposed.at[m].add(1), num_accepted=state.num_accepted.at[m].add(info.accepted),
            rng_key=rng_key, select_key=state.select_key, tables=state.tables,
        )

    return step


def scene_sites(prior: ScenePrior, chain: SceneState) -> dict[str, Array]:
    """The per-draw samples of a chain state: sites, per-type counts, log likelihood, log joint, and (with an
    image) ``visible``: per compacted slot, the number of pixels (a moment grid's observations) the object
    shows in this draw's scene -- the likelihood cache's own count, front objects hiding back ones."""
    sites = scene_to_sites(chain.scene)
    if chain.cache is not None:
        sites["visible"] = chain.cache.stats.n[:prior.capacity][compact_order(chain.scene.active)]
    sites["counts"] = counts_by_type(chain.scene, prior.num_types)
    sites["log_likelihood"] = chain.log_likelihood
    sites["log_joint"] = chain.log_prior + chain.log_likelihood
    return sites


class SceneRJMCMC(MCMCKernel):
    """Reversible-jump MCMC over scenes (report §3.1) for ``numpyro.infer.MCMC``.

    Parameters
    ----------
    scene_model : the NumPyro scene model (``model.scene_model``); the kernel evaluates the same
        density incrementally, and exposes the model to ArviZ/NumPyro through ``model``.
    moves : move names (``kernels.move_registry.MOVES``); default ``DEFAULT_WEIGHTS``' names.
    weights : relative move probabilities, a sequence matching ``moves`` or a ``{name: weight}`` map
        (default: ``DEFAULT_WEIGHTS`` where listed, else 1).
    init : ``"empty"``, ``"saturated"`` or a ``Scene`` to start every chain from.
    adapt_scales : adapt Metropolis-Hastings proposal scales during warm-up.
    target_accept : the acceptance rate adaptation aims at.
    move_options : ``{name: {option: value}}`` static options for the builders.
    seed : extra seed of the move schedule (mixed with the run's key).
    proposal : the fitted object proposal of the ``FITTED_MOVES`` (default: fitted to each run's image by
        ``kernels.moves.object_proposal.fit_object_proposal``).
    anneal_warmup, anneal_beta, anneal_count_penalty : the annealed warm-up (module docstring): over the
        first ``anneal_warmup`` fraction (0-1) of warm-up the Metropolis-Hastings moves' likelihood power
        rises linearly from ``anneal_beta`` to 1 and their per-object penalty falls from
        ``anneal_count_penalty`` nats to 0. The defaults (0, 1, 0) sample the posterior from the first
        iteration; the kept draws target the posterior whatever the values.
    resync_every : every so many iterations the likelihood cache and both densities are recomputed
        from the scene by a full render, so float32 rounding in the incremental updates cannot
        accumulate (the scene, hence the chain, is unchanged by it); 0 turns it off.

    ``mcmc.run(key, image, prior)`` samples ``p(scene | image)``; ``mcmc.run(key, None, prior,
    shape=(H, W))`` samples the prior with the same kernel.
    """

    sample_field = "z"

    def __init__(self, scene_model: Callable | None = None, moves: Sequence[str] | None = None,
                 weights: Sequence[float] | Mapping[str, float] | None = None, init: str | Scene = "empty",
                 adapt_scales: bool = True, target_accept: float = 0.3,
                 move_options: Mapping[str, Mapping[str, Any]] | None = None, seed: int = 0,
                 resync_every: int = 1000, proposal: ObjectProposal | None = None, anneal_warmup: float = 0.0,
                 anneal_beta: float = 1.0, anneal_count_penalty: float = 0.0):
        self._model = scene_model
        self._moves = tuple(moves) if moves is not None else tuple(DEFAULT_WEIGHTS)
        if not self._moves:
            raise ValueError("moves: give at least one move")
        unknown = [m for m in self._moves if m not in MOVES]
        if unknown:
            raise ValueError(f"moves: unknown move(s) {unknown}; known: {sorted(MOVES)}")
        if weights is None:
            w = [DEFAULT_WEIGHTS.get(m, 1.0) for m in self._moves]
        elif isinstance(weights, Mapping):
            w = [float(weights.get(m, 0.0)) for m in self._moves]
        else:
            w = [float(x) for x in weights]
            if len(w) != len(self._moves):
                raise ValueError(f"weights: {len(w)} weights for {len(self._moves)} moves")
        w = np.asarray(w, np.float64)
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
            raise ValueError(f"weights must be non-negative, finite and not all zero, got {w.tolist()}")
        self._weights = w / w.sum()
        if isinstance(init, str) and init not in ("empty", "saturated"):
            raise ValueError(f"init must be 'empty', 'saturated' or a Scene, got {init!r}")
        self._init_strategy = init
        self._adapt_scales = bool(adapt_scales)
        self._target_accept = float(target_accept)
        self._move_options = {k: dict(v) for k, v in (move_options or {}).items()}
        self._seed = int(seed)
        if int(resync_every) < 0:
            raise ValueError(f"resync_every must be >= 0, got {resync_every!r}")
        self._resync_every = int(resync_every)
        self._proposal = proposal
        if not 0.0 <= float(anneal_warmup) <= 1.0:
            raise ValueError(f"anneal_warmup must be in [0, 1], got {anneal_warmup!r}")
        if not 0.0 <= float(anneal_beta) <= 1.0:
            raise ValueError(f"anneal_beta must be in [0, 1], got {anneal_beta!r}")
        if not (np.isfinite(anneal_count_penalty) and float(anneal_count_penalty) >= 0.0):
            raise ValueError(f"anneal_count_penalty must be finite and >= 0, got {anneal_count_penalty!r}")
        self._annealing = Annealing(float(anneal_warmup), float(anneal_beta), float(anneal_count_penalty))
        self._ctx: MoveContext | None = None
        self._vectorized = False
        self._sample_fn = None

    # -- NumPyro interface ---------------------------------------------------------------------------
    @property
    def model(self) -> Callable | None:
        """The NumPyro scene model this kernel samples."""
        return self._model

    @property
    def default_fields(self) -> tuple[str, ...]:
        """Fields collected every draw: the sample sites and the move diagnostics."""
        return ("z", "move_id", "accepted", "log_accept_ratio")

    @property
    def move_names(self) -> tuple[str, ...]:
        """The moves of the mixture, in ``move_id`` order."""
        return self._moves

    @property
    def move_weights(self) -> np.ndarray:
        """Normalised move probabilities."""
        return self._weights

    @property
    def context(self) -> MoveContext:
        """The move context built by ``init`` (prior, image, shape)."""
        if self._ctx is None:
            raise RuntimeError("SceneRJMCMC.init has not run yet")
        return self._ctx

    def init(self, rng_key: PRNGKey, num_warmup: int, init_params: Any, model_args: tuple,
             model_kwargs: Mapping[str, Any]) -> RJMCMCState:
        """Build the moves for ``(image, prior)`` in ``model_args`` and the initial state(s)."""
        ctx = self._context(model_args, model_kwargs or {})
        tables = self._tables(ctx, num_warmup)
        self._ctx = MoveContext(ctx.prior, ctx.image, ctx.shape, tables.proposal)
        self._vectorized = not is_prng_key(rng_key)
        shared = jax.random.fold_in(rng_key[0] if self._vectorized else rng_key, self._seed)
        init_one = lambda key, params: self._init_one(self._ctx, key, shared, params, tables)
        # one compiled program: run op by op, the initial render and densities cost ~180 small compiles
        state = jax.jit(jax.vmap(init_one) if self._vectorized else init_one)(rng_key, init_params)
        self._sample_fn = self.sample
        return state

    def sample(self, state: RJMCMCState, model_args: tuple, model_kwargs: Mapping[str, Any]) -> RJMCMCState:
        """One iteration (of every chain, when vectorised)."""
        # chains share the schedule and the tables: take chain 0's copies, outside the vmap (unbatched)
        first = (lambda a: a[0]) if self._vectorized else (lambda a: a)
        tables = jax.tree_util.tree_map(first, state.tables)
        # no arguments (a caller driving the kernel itself after init): the context init built
        ctx = self._context(model_args, model_kwargs or {}) if (model_args or model_kwargs) else self.context
        ctx, step = self.step_for(ctx, tables)
        iteration = first(state.iteration)
        select_key = jax.random.fold_in(first(state.select_key), iteration)
        resync = lambda s: s._replace(z=init_state(ctx, s.z.scene))
        if self._vectorized:
            state = jax.vmap(step, in_axes=(None, 0))(select_key, state)
            resync = jax.vmap(resync)
        else:
            state = step(select_key, state)
        if self._resync_every and ctx.has_likelihood:
            # an unbatched predicate (the shared counter): only every resync_every-th step renders
            state = jax.lax.cond((iteration + 1) % self._resync_every == 0, resync, lambda s: s, state)
        return state

    @property
    def annealing(self) -> Annealing:
        """The annealed warm-up's schedule (``annealed_target``)."""
        return self._annealing

    @property
    def tempers_every_move(self) -> bool:
        """Whether every move of the mixture is a Metropolis-Hastings move of the ``ProposalMove`` group, whose
        target takes the step's likelihood ``power`` (the slice moves keep the posterior: a tempered replica must
        not use them, ``kernels.replica_exchange``)."""
        return all(MOVES[m].module != "slice" for m in self._moves)

    def step_for(self, ctx: MoveContext, tables: ImageTables) -> tuple[MoveContext, Callable]:
        """The move context and the pure ``step(select_key, state)`` for ``ctx``'s (possibly traced) image
        and a run's ``tables``; every array they close over comes from the arguments."""
        ctx = MoveContext(ctx.prior, ctx.image, ctx.shape, tables.proposal)
        moves = []
        for m in self._moves:
            options = dict(self._move_options.get(m, {}))
            if m == "birth_death_data" and "proposal_map" not in options:
                options["proposal_map"] = tables.birth_scores
            moves.append(build_move(m, ctx, **options))
        adapt = jnp.asarray([self._adapt_scales and MOVES[m].adapts_scale for m in self._moves])
        with np.errstate(divide="ignore"):
            log_weights = jnp.asarray(np.log(self._weights), jnp.float32)
        return ctx, build_step(moves, log_weights, adapt, tables.num_warmup, self._target_accept,
                               self._annealing)

    def _tables(self, ctx: MoveContext, num_warmup: int) -> ImageTables:
        """The run's ``ImageTables`` from a concrete image (or none)."""
        h, w = ctx.shape
        rows = default_num_candidates(ctx.prior)
        if self._proposal is not None:
            proposal = self._proposal
        elif ctx.has_likelihood and any(m in FITTED_MOVES for m in self._moves):
            proposal = fit_object_proposal(np.asarray(ctx.image), ctx.prior, num_candidates=rows)
        else:
            proposal = prior_only_proposal(rows)
        scores = surprise_map(ctx.image) if ctx.has_likelihood else jnp.zeros((h, w), jnp.float32)
        return ImageTables(ObjectProposal(*(jnp.asarray(a) for a in proposal)), jnp.asarray(scores, jnp.float32),
                           jnp.int32(num_warmup))

    def postprocess_fn(self, model_args: tuple, model_kwargs: Mapping[str, Any]) -> Callable:
        """Map a chain's ``SceneState`` to its sample sites (``scene_sites``)."""
        prior = self._prior_from(model_args, model_kwargs or {})
        return lambda chain: scene_sites(prior, chain)

    def get_diagnostics_str(self, state: RJMCMCState) -> str:
        """Progress-bar text: object count and overall acceptance rate."""
        rate = jnp.sum(state.num_accepted) / jnp.maximum(jnp.sum(state.num_proposed), 1)
        k = jnp.sum(state.z.scene.active)
        return f"K={int(k)}, acc. {float(rate):.2f}"

    # -- helpers -------------------------------------------------------------------------------------
    @staticmethod
    def _prior_from(model_args: tuple, model_kwargs: Mapping[str, Any]) -> ScenePrior:
        prior = model_args[1] if len(model_args) > 1 else model_kwargs.get("prior")
        if not isinstance(prior, ScenePrior):
            raise ValueError("SceneRJMCMC: call mcmc.run(key, image, prior) with a ScenePrior")
        return prior

    def _context(self, model_args: tuple, model_kwargs: Mapping[str, Any]) -> MoveContext:
        image = model_args[0] if len(model_args) > 0 else model_kwargs.get("image")
        prior = self._prior_from(model_args, model_kwargs)
        shape = model_kwargs.get("shape")
        if image is None:
            if shape is None:
                raise ValueError("SceneRJMCMC: without an image pass shape=(H, W) to sample the prior")
            shape = (int(shape[0]), int(shape[1]))
        else:
            image = jnp.asarray(image, jnp.float32)
            if shape is not None and tuple(shape) != tuple(image.shape[:2]):
                raise ValueError(f"SceneRJMCMC: shape={tuple(shape)} but the image is {tuple(image.shape[:2])}")
            shape = (int(image.shape[0]), int(image.shape[1]))
        prior.check_shape(shape)
        return MoveContext(prior=prior, image=image, shape=shape)

    def _init_one(self, ctx: MoveContext, key: PRNGKey, shared: PRNGKey, init_params: Any,
                  tables: ImageTables) -> RJMCMCState:
        k_scene, k_chain = jax.random.split(key)
        if init_params is not None:
            scene = sites_to_scene(init_params)
        elif isinstance(self._init_strategy, Scene):
            scene = self._init_strategy
        elif self._init_strategy == "saturated":
            scene = draw_objects(k_scene, ctx.prior, ctx.shape, saturated_count(ctx.prior, ctx.shape))
        else:
            scene = empty_scene(ctx.prior.capacity)
        if scene.active.shape[-1] != ctx.prior.capacity:
            raise ValueError(f"init: the scene has {scene.active.shape[-1]} slots, the prior {ctx.prior.capacity}")
        chain = init_state(ctx, scene)
        m = len(self._moves)
        return RJMCMCState(
            z=chain, move_id=jnp.int32(-1), accepted=jnp.bool_(False), log_accept_ratio=jnp.float32(0.0),
            iteration=jnp.int32(0), log_scales=jnp.zeros((m,), jnp.float32),
            num_proposed=jnp.zeros((m,), jnp.int32), num_accepted=jnp.zeros((m,), jnp.int32),
            rng_key=k_chain, select_key=shared, tables=tables,
        )
