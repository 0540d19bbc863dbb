"""Shared machinery of the within-model (fixed-dimension) moves' statistical tests.

Fixed-dimension moves keep the number of objects ``K``, so each is checked on a target conditioned on
``K``: given ``K`` the prior makes the objects iid with density ``f`` (type ``lambda_m / Lambda``,
uniform centre, sizes and angle, ``U(0,1)`` depth). Three checks, every chain independent (``vmap``),
one compile per check:

- prior recovery (no image): chains started from one deterministic scene must forget it -- their final
  objects are iid draws from ``f``;
- Geweke (successive-conditional form): ``theta_0 ~ p(theta | K)``, then rounds of
  ``y ~ p(y | theta)`` and ``L`` kernel steps targeting ``p(theta | y, K)``; each round preserves the
  joint, so the final ``theta`` must again be distributed as ``p(theta | K)``;
- SBC for one-object posteriors: ``theta_0 ~ prior``, ``y ~ p(y | theta_0)``; a reversible kernel run
  forward ``L - I`` and backward ``I`` steps from ``theta_0`` (``I ~ U{0..L}``, two independent
  chains) gives a stationary sequence with ``theta_0`` at a uniform position, so the rank of
  ``theta_0`` among the ``L + 1`` values (ties broken at random) is uniform on ``0..L``. This needs
  every chain to draw its own moves: with a schedule shared by the forward and backward chains the
  sequence's law would depend on ``I``. So the image-conditioned runs give each chain its own move
  choice (Geweke is exact under any schedule, so it shares the same compiled runs).

Images are simulated from the collapsed model: per component ``s2 ~ InvGamma(alpha, beta)``,
``mu ~ N(mean, s2 / kappa)``, pixels ``N(mu, s2)``.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from kernels.move_mixture import mixture_step
from kernels.scene_state import MoveContext, SceneState, init_state
from model.appearance import NormalInverseGamma
from model.prior import KnownGaussian, ScenePrior, log_prior, type_table
from model.render import log_likelihood, owner_map
from model.scene import Scene
from model.shapes import circle, square
from rjmcmc_checks import use_full_render_engine

P_MIN = 1e-3
SHAPE = (16, 16)


@functools.lru_cache(maxsize=None)
def tiny_prior(capacity: int = 4) -> ScenePrior:
    """Circles and squares on a 16x16 image, capacity 4 (one instance, so compiled helpers are shared)."""
    return ScenePrior(types=(circle(rate=4e-3, radius=(2.0, 5.0)), square(rate=4e-3, half_side=(2.0, 4.0))),
                      capacity=capacity)


@functools.lru_cache(maxsize=None)
def weak_prior() -> ScenePrior:
    """``tiny_prior``'s types with low-contrast, noisy appearances (the image-conditioned checks' prior).

    With the default appearance a 16x16 image pins the objects down, most proposals are rejected and a
    short Geweke run barely moves, so it has no power against a wrong acceptance ratio (a factor 2 in
    resize's ratio passed 4000 chains x 12 rounds). Here ``mu ~ N(0.5, s2)``, noise sd ``s ~ 0.2``: the
    posterior is broad, the moves accept often and a factor-2 error fails within 2000 chains x 6 rounds.
    """
    nig = NormalInverseGamma(mean=0.5, kappa=1.0, alpha=2.0, beta=0.05)
    return ScenePrior(types=tiny_prior().types, capacity=tiny_prior().capacity, appearance=nig, background=nig)


def fixed_k_scenes(rng: np.random.Generator, prior: ScenePrior, shape, k: int, n: int) -> Scene:
    """``n`` scenes of ``k`` objects drawn iid from ``f`` (a batch, leading axis ``n``; NumPy draws, so
    no random-number kernels to compile)."""
    h, w = shape
    c = prior.capacity
    tab = type_table(prior)
    kind = rng.choice(prior.num_types, size=(n, c), p=prior.type_probabilities)
    unit = lambda: rng.uniform(size=(n, c))  # noqa: E731
    size = tab["size_lo"][kind] + unit() * (tab["size_hi"] - tab["size_lo"])[kind]
    size2 = np.where(tab["has_size2"][kind], tab["size2_lo"][kind] + unit() * (tab["size2_hi"] - tab["size2_lo"])[kind],
                     size)
    active = np.broadcast_to(np.arange(c) < k, (n, c))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Scene(kind=jnp.asarray(kind, jnp.int32), x=f32(unit() * w), y=f32(unit() * h), size=f32(size),
                 size2=f32(size2), angle=f32(unit() * tab["angle_period"][kind]), depth=f32(unit()),
                 active=jnp.asarray(active))


def repeated_scene(scene: Scene, n: int) -> Scene:
    """``n`` copies of one scene."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), scene)


def simulate_images(rng: np.random.Generator, prior: ScenePrior, scenes: Scene, shape) -> jax.Array:
    """``y ~ p(y | scene)`` for a batch of scenes under the collapsed appearance model (grey images)."""
    owner = np.asarray(batched_owner_map(prior, shape)(scenes))
    n, c = owner.shape[0], prior.capacity

    def nig_draw(nig: NormalInverseGamma, m):
        s2 = nig.beta / rng.gamma(nig.alpha, size=(n, m))
        return nig.mean + np.sqrt(s2 / nig.kappa) * rng.normal(size=(n, m)), np.sqrt(s2)

    mu, sd = nig_draw(prior.appearance, c)
    bg = prior.background
    if isinstance(bg, KnownGaussian):
        bmu, bsd = np.full((n, 1), bg.mean), np.full((n, 1), bg.sd)
    else:
        bmu, bsd = nig_draw(bg, 1)
    mu, sd = np.concatenate([mu, bmu], 1), np.concatenate([sd, bsd], 1)
    rows = np.arange(n)[:, None, None]
    return jnp.asarray(mu[rows, owner] + sd[rows, owner] * rng.normal(size=owner.shape), jnp.float32)


def make_chain_step(prior: ScenePrior, shape, builders: Sequence[tuple[Callable, float]], scales=None):
    """``step(select_key, key, state, image)`` of the mixture, the context built around ``image``."""
    log_w = jnp.log(jnp.asarray([w for _, w in builders], jnp.float32))
    scales = jnp.ones((len(builders),), jnp.float32) if scales is None else jnp.asarray(scales, jnp.float32)

    def step(select_key, key, state, image):
        ctx = MoveContext(prior, image, shape)
        return mixture_step(select_key, key, state, [b(ctx) for b, _ in builders], log_w, scales)

    return step


def initial_states(prior, shape, scenes: Scene, images) -> SceneState:
    """Chain states of a batch of scenes (with their images, or ``None``)."""
    return jax.vmap(lambda s, im: init_state(MoveContext(prior, im, shape), s))(scenes, images)


def run_steps(chain_step, states: SceneState, images, key, num_steps: int, record=None, shared: bool = True):
    """``num_steps`` mixture steps of every chain: the final states and, per step, the infos (or
    ``(info, record(state))`` when ``record`` is given). ``shared`` draws the move with one key for all
    chains (only the chosen move runs); ``shared=False`` gives every chain its own move choice (every
    branch runs under ``vmap``, but the chains are independent, as the SBC argument needs)."""
    n = states.log_prior.shape[0]

    def body(st, k):
        k_sel, k_mv = jax.random.split(k)
        sel = k_sel if shared else jax.random.split(k_sel, n)
        new, info = jax.vmap(chain_step, in_axes=(None if shared else 0, 0, 0, 0))(
            sel, jax.random.split(k_mv, n), st, images)
        return new, (info if record is None else (info, record(new)))

    return jax.lax.scan(body, states, jax.random.split(key, num_steps))


def object_pvalues(prior: ScenePrior, shape, scenes: Scene, fields=("x", "y", "size", "angle", "depth")) -> dict:
    """KS p-values of the pooled active objects' fields against ``f`` (uniform marginals), and the type
    chi-square."""
    h, w = shape
    active = np.asarray(scenes.active).reshape(-1)
    obj = {name: np.asarray(getattr(scenes, name)).reshape(-1)[active] for name in Scene._fields if name != "active"}
    tab = type_table(prior)
    p = {}
    if prior.num_types > 1:
        observed = np.bincount(obj["kind"], minlength=prior.num_types)
        p["type"] = float(stats.chisquare(observed, len(obj["kind"]) * prior.type_probabilities).pvalue)
    if "x" in fields:
        p["x"] = float(stats.kstest(obj["x"] / w, "uniform").pvalue)
    if "y" in fields:
        p["y"] = float(stats.kstest(obj["y"] / h, "uniform").pvalue)
    if "depth" in fields:
        p["depth"] = float(stats.kstest(obj["depth"], "uniform").pvalue)
    for m, t in enumerate(prior.types):
        sel = obj["kind"] == m
        if "size" in fields:
            lo, hi = tab["size_lo"][m], tab["size_hi"][m]
            p[f"size[{t.name}]"] = float(stats.kstest((obj["size"][sel] - lo) / (hi - lo), "uniform").pvalue)
            assert tab["has_size2"][m] or np.allclose(obj["size2"][sel], obj["size"][sel]), "size2 != size"
        period = tab["angle_period"][m]
        if "angle" in fields and period > 0:
            p[f"angle[{t.name}]"] = float(stats.kstest(obj["angle"][sel] / period, "uniform").pvalue)
        if period == 0:
            assert np.all(obj["angle"][sel] == 0), f"{t.name}: a rotation-invariant type got an angle"
    return p


def assert_pvalues(pvalues: dict) -> None:
    """Every p-value above ``P_MIN``."""
    bad = {k: v for k, v in pvalues.items() if not (v > P_MIN)}
    assert not bad, f"failed: {bad} (all: {pvalues})"


def prior_recovery(builders, start: Scene, fields, num_chains=1000, num_steps=200, seed=0, scales=None,
                   prior: ScenePrior | None = None, shape=SHAPE) -> tuple[dict, Scene, np.ndarray]:
    """Prior recovery from ``start`` (no image): object p-values of the final scenes, the scenes, and
    the acceptance rate per step."""
    prior = prior or tiny_prior()
    step = make_chain_step(prior, shape, builders, scales)

    @jax.jit
    def run(start, key):
        states = initial_states(prior, shape, repeated_scene(start, num_chains), None)
        final, info = run_steps(step, states, None, key, num_steps)
        return final, jnp.mean(info.accepted)

    final, acc = run(start, jax.random.PRNGKey(seed))
    return object_pvalues(prior, shape, final.scene, fields), final.scene, float(acc)


def covered_pixels(prior, shape, scenes: Scene) -> np.ndarray:
    """Per scene, the number of pixels some object covers (a joint statistic of all parameters)."""
    return np.asarray(batched_owner_map(prior, shape)(scenes) < prior.capacity).sum(axis=(1, 2))


def visible_pixels(prior, shape, scenes: Scene) -> np.ndarray:
    """Per scene, the number of pixels slot 0 owns (depends on the occlusion order too)."""
    return np.asarray(batched_owner_map(prior, shape)(scenes) == 0).sum(axis=(1, 2))


_OWNER_MAPS: dict = {}


def batched_owner_map(prior: ScenePrior, shape):
    """A compiled ``vmap`` of ``owner_map`` (cached per prior and shape)."""
    key = (id(prior), tuple(shape))
    if key not in _OWNER_MAPS:
        _OWNER_MAPS[key] = (prior, jax.jit(jax.vmap(lambda s: owner_map(prior, s, shape))))
    return _OWNER_MAPS[key][1]


NUM_CHAINS = 2000  # chains of every image-conditioned run (Geweke and SBC share one compiled function)
ROUNDS = 6  # Geweke rounds (fresh image, RUN_LENGTH steps); the full-render runs are cheap, compiling is not
RUN_LENGTH = 10  # kernel steps per run


@functools.lru_cache(maxsize=None)
def image_runner(builders: tuple, scales: tuple | None = None, num_chains: int = NUM_CHAINS):
    """Compiled ``run(scenes, images, key) -> (final scenes, acceptance rate, path, state error)``:
    ``RUN_LENGTH`` steps of ``num_chains`` independent chains (each its own move choice) on their own
    images; ``path`` records slot 0's fields per step."""
    prior, shape = weak_prior(), SHAPE
    step = make_chain_step(prior, shape, builders, scales)
    record = lambda st: {f: getattr(st.scene, f)[:, 0] for f in ("x", "y", "size", "angle", "depth")}  # noqa: E731

    @jax.jit
    def run(scenes, images, key):
        states = initial_states(prior, shape, scenes, images)
        final, (info, path) = run_steps(step, states, images, key, RUN_LENGTH, record, shared=False)
        # the carried densities must match a fresh evaluation (moves keep the state consistent)
        fresh_lp = jax.vmap(lambda s: log_prior(prior, s, shape))(final.scene)
        fresh_ll = jax.vmap(lambda s, im: log_likelihood(prior, s, im))(final.scene, images)
        error = jnp.maximum(jnp.max(jnp.abs(fresh_lp - final.log_prior)),
                            jnp.max(jnp.abs(fresh_ll - final.log_likelihood) / (1.0 + jnp.abs(fresh_ll))))
        return final.scene, jnp.mean(info.accepted), path, error

    def run_full_render(scenes, images, key):
        # The moves' ratios need only the exact density: trace them over the full-render reference
        # engine (the window engine compiles a large program per move; its own tests compare it with
        # full renders). The patch lives only while this runner traces and runs.
        with pytest.MonkeyPatch.context() as mp:
            use_full_render_engine(mp)
            return run(scenes, images, key)

    return run_full_render


def geweke(builders, k: int = 2, rounds: int = ROUNDS, seed=0, scales=None,
           fields=("x", "y", "size", "angle", "depth"), num_chains: int = NUM_CHAINS) -> tuple[dict, float]:
    """Successive-conditional Geweke test on a tiny image: p-values of the final objects against ``f``
    and of the covered-pixel count against fresh prior draws (two-sample KS); the acceptance rate."""
    prior, shape = weak_prior(), SHAPE
    rng = np.random.default_rng(seed)
    run = image_runner(tuple(builders), scales, num_chains)
    scenes = fixed_k_scenes(rng, prior, shape, k, num_chains)
    reference = fixed_k_scenes(rng, prior, shape, k, num_chains)
    acc = []
    for r in range(rounds):
        images = simulate_images(rng, prior, scenes, shape)
        scenes, a, _, error = run(scenes, images, jax.random.PRNGKey(seed * 1000 + r))
        assert float(error) < 1e-3, f"state inconsistent with a fresh evaluation: {float(error)}"
        acc.append(float(a))
    p = object_pvalues(prior, shape, scenes, fields)
    for name, stat in (("covered", covered_pixels), ("visible[0]", visible_pixels)):
        p[name] = float(stats.ks_2samp(stat(prior, shape, scenes), stat(prior, shape, reference)).pvalue)
    return p, float(np.mean(acc))


def sbc_ranks(builders, fields=("x", "size"), seed=0, scales=None, k: int = 1,
              num_chains: int = NUM_CHAINS) -> dict[str, np.ndarray]:
    """SBC ranks (0..RUN_LENGTH) of slot 0's true parameters in ``k``-object posteriors (one-object by
    default), by the forward/backward construction: ``num_chains`` replicates, each with one forward
    and one independent backward chain (two runs of the compiled function)."""
    prior, shape = weak_prior(), SHAPE
    rng = np.random.default_rng(seed)
    run = image_runner(tuple(builders), scales, num_chains)
    n, length = num_chains, RUN_LENGTH
    scenes = fixed_k_scenes(rng, prior, shape, k, n)
    images = simulate_images(rng, prior, scenes, shape)
    fwd = {f: np.asarray(v) for f, v in run(scenes, images, jax.random.PRNGKey(2 * seed))[2].items()}
    bwd = {f: np.asarray(v) for f, v in run(scenes, images, jax.random.PRNGKey(2 * seed + 1))[2].items()}
    position = rng.integers(0, length + 1, n)  # theta_0's index I in the stationary sequence
    t = np.arange(length)[:, None]
    use_fwd, use_bwd = t < (length - position)[None], t < position[None]
    ranks = {}
    for f in fields:
        truth = np.asarray(getattr(scenes, f))[:, 0]
        below = np.sum(use_fwd & (fwd[f] < truth), 0) + np.sum(use_bwd & (bwd[f] < truth), 0)
        ties = np.sum(use_fwd & (fwd[f] == truth), 0) + np.sum(use_bwd & (bwd[f] == truth), 0)
        ranks[f] = below + rng.integers(0, ties + 1)
    return ranks


def rank_pvalue(ranks: np.ndarray, length: int = RUN_LENGTH) -> float:
    """Chi-square p-value of ranks against the uniform distribution on ``0..length``."""
    observed = np.bincount(ranks, minlength=length + 1)
    return float(stats.chisquare(observed).pvalue)
