"""Geweke (2004) joint-distribution test of ALL moves together on a tiny image.

Two ways to draw ``(theta, y)`` from the joint ``p(theta) p(y | theta)``:

* marginal-conditional: ``theta ~ p(theta)`` (``model.simulate.sample_scene``), ``y ~ p(y | theta)``;
* successive-conditional: alternate ``theta ~ P_y(theta, .)`` (a few steps of the move mixture, which
  must leave ``p(theta | y)`` invariant) and a fresh ``y ~ p(y | theta)``.

If every move is right, the successive-conditional chain leaves the joint invariant, so test functions
``g(theta, y)`` have the same expectation both ways. Each successive-conditional chain starts at an
exact joint draw, so any error shows as a drift away from the joint. Expectations are compared with
``|mean_sc - mean_mc| < 4 sqrt(MCSE_sc^2 + SE_mc^2)``; the successive-conditional MCSE uses ArviZ's
ESS over the independent chains.

The likelihood is evaluated by the full-render reference engine (``rjmcmc_checks.use_full_render_engine``):
at 16x16 it is cheap and compiles fast; the window engine is tested against it in its own tests.
Compiling the all-moves program is ~97% of the test (~75 s of XLA time against under a second of running,
load ~5), so the module compiles with most XLA optimisations off (``quick_compile``: ~25% less compile
time; the level-0 code runs ~3x slower, which costs ~2 s here).
``p(y | theta)`` is the collapsed model's likelihood: every component (each object and the background)
has its own mean and variance drawn from its normal-inverse-gamma prior, pixels are Gaussian given
them. The image is redrawn every outer step, so the moves are built inside the traced step from a
``MoveContext`` holding the traced image (the data-driven birth map is computed from it, too).
"""

from __future__ import annotations

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.move_mixture import mixture_step
from kernels.move_registry import MOVES, build_move
from kernels.scene_state import MoveContext, init_state
from model.appearance import NormalInverseGamma
from model.prior import ScenePrior
from model.render import log_likelihood, owner_map
from model.scene import Scene, counts_by_type, num_objects
from model.shapes import circle, rectangle, square
from model.simulate import sample_scene
from quick_compile import quick_compile
from rjmcmc_checks import use_full_render_engine
from test_moves_object_proposal import synthetic_proposal

SHAPE = (16, 16)
# 12 mixture steps per image (was 3): running is ~3 s of the test, compiling ~50 s, so more steps cost almost
# nothing and lift the count's ESS from ~90 to ~165; with them a birth/death ratio wrong by exp(0.5) fails the
# test (count z = -4.4; at 3 steps only exp(1.0) was caught), checked by patching birth_death's log q
NUM_CHAINS, NUM_OUTER, STEPS_PER_IMAGE = 64, 50, 12
NUM_MARGINAL = 8192

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def _prior() -> ScenePrior:
    # mean count 2.4 against capacity 4; weak-ish appearance prior (noise sd ~0.2, colour sd ~0.2) so
    # the posterior is not sharp and the joint chain mixes
    area = SHAPE[0] * SHAPE[1]
    nig = NormalInverseGamma(mean=0.5, kappa=1.0, alpha=3.0, beta=0.08)
    return ScenePrior(types=(circle(rate=1.0 / area, radius=(2, 4)), square(rate=0.8 / area, half_side=(1.5, 3.5)),
                             rectangle(rate=0.6 / area, half_width=(1.5, 3), half_height=(2, 4))),
                      appearance=nig, background=nig, capacity=4)


def simulate_image(key, prior: ScenePrior, scene: Scene):
    """``y ~ p(y | scene)``: per component ``s2 ~ InvGamma(alpha, beta)``, ``mu ~ N(m0, s2/kappa)``, pixels Gaussian."""
    capacity = scene.active.shape[0]
    k_var, k_mean, k_pix, k_vb, k_mb = jax.random.split(key, 5)
    obj, bg = prior.appearance, prior.background
    var = jnp.concatenate([obj.beta / jax.random.gamma(k_var, obj.alpha, (capacity,)),
                           bg.beta / jax.random.gamma(k_vb, bg.alpha, (1,))])
    kappa = jnp.concatenate([jnp.full((capacity,), obj.kappa), jnp.full((1,), bg.kappa)])
    m0 = jnp.concatenate([jnp.full((capacity,), obj.mean), jnp.full((1,), bg.mean)])
    mean = m0 + jnp.sqrt(var / kappa) * jax.random.normal(k_mean, (capacity + 1,))
    owner = owner_map(prior, scene, SHAPE)
    return mean[owner] + jnp.sqrt(var[owner]) * jax.random.normal(k_pix, SHAPE)


def geweke_functions(prior: ScenePrior, scene: Scene, image) -> dict[str, jnp.ndarray]:
    """``g(theta, y)``: count, circle count, total size, log likelihood, mean pixel, covered fraction."""
    owner = owner_map(prior, scene, SHAPE)
    return {
        "count": num_objects(scene).astype(jnp.float32),
        "circles": counts_by_type(scene, prior.num_types)[0].astype(jnp.float32),
        "total_size": jnp.sum(jnp.where(scene.active, scene.size, 0.0)),
        "log_likelihood": log_likelihood(prior, scene, image),
        "mean_pixel": jnp.mean(image),
        "covered": jnp.mean(owner < prior.capacity),
    }


def _joint_draw(key, prior):
    k_scene, k_image = jax.random.split(key)
    scene = sample_scene(k_scene, prior, SHAPE)
    return scene, simulate_image(k_image, prior, scene)


def _successive_conditional(prior: ScenePrior, names: list[str], seed: int):
    log_w = jnp.zeros((len(names),), jnp.float32)
    scales = jnp.ones((len(names),), jnp.float32)

    # the fitted-proposal moves get a fixed peaked candidate table (an image-independent q is a valid
    # special case of an image-fitted one, and NumPy fitting cannot run on the traced image)
    proposal = synthetic_proposal(prior, SHAPE, seed=11, rows=8, used=6)

    def chain_block(scene, image, sel_keys, keys):
        ctx = MoveContext(prior, image, SHAPE, proposal)
        # builders precompute static tables from the prior (Python floats): evaluate those eagerly even
        # though this runs under jit; what depends on the traced image stays traced
        with jax.ensure_compile_time_eval():
            moves = [build_move(name, ctx) for name in names]
        state = init_state(ctx, scene)  # the cache of the current image

        def step(st, ks):
            return mixture_step(ks[0], ks[1], st, moves, log_w, scales)[0], None

        state, _ = jax.lax.scan(step, state, (sel_keys, keys))
        return state.scene

    def outer(carry, key):
        scenes, images = carry
        k_sel, k_mv, k_img = jax.random.split(key, 3)
        sel_keys = jax.random.split(k_sel, STEPS_PER_IMAGE)  # shared by all chains: unbatched switch
        keys = jax.random.split(k_mv, (NUM_CHAINS, STEPS_PER_IMAGE))
        scenes = jax.vmap(chain_block, in_axes=(0, 0, None, 0))(scenes, images, sel_keys, keys)
        images = jax.vmap(lambda k, s: simulate_image(k, prior, s))(jax.random.split(k_img, NUM_CHAINS), scenes)
        return (scenes, images), jax.vmap(lambda s, y: geweke_functions(prior, s, y))(scenes, images)

    @jax.jit
    def run(key):
        k0, k_run = jax.random.split(key)
        scenes, images = jax.vmap(lambda k: _joint_draw(k, prior))(jax.random.split(k0, NUM_CHAINS))
        _, g = jax.lax.scan(outer, (scenes, images), jax.random.split(k_run, NUM_OUTER))
        return g  # each (NUM_OUTER, NUM_CHAINS)

    return {k: np.asarray(v).T for k, v in run(jax.random.PRNGKey(seed)).items()}  # (chains, draws)


def _marginal_conditional(prior: ScenePrior, seed: int):
    @jax.jit
    def run(key):
        def one(k):
            scene, image = _joint_draw(k, prior)
            return geweke_functions(prior, scene, image)

        return jax.vmap(one)(jax.random.split(key, NUM_MARGINAL))

    return {k: np.asarray(v) for k, v in run(jax.random.PRNGKey(seed)).items()}


@pytest.mark.slow
def test_geweke_all_moves_together(monkeypatch):
    use_full_render_engine(monkeypatch)  # the moves' ratios are under test; 16x16 renders are cheap
    prior = _prior()
    names = list(MOVES)
    sc = _successive_conditional(prior, names, seed=5)
    mc = _marginal_conditional(prior, seed=6)
    report = {}
    for name, draws in sc.items():
        ess = float(az.ess(draws))  # draws: (chain, draw)
        mcse = float(np.std(draws)) / np.sqrt(ess)
        se_mc = float(np.std(mc[name])) / np.sqrt(len(mc[name]))
        z = (float(np.mean(draws)) - float(np.mean(mc[name]))) / np.hypot(mcse, se_mc)
        report[name] = (round(float(np.mean(draws)), 4), round(float(np.mean(mc[name])), 4), round(z, 2), round(ess))
    bad = {k: v for k, v in report.items() if not abs(v[2]) < 4}
    assert not bad, f"Geweke test failed (sc mean, mc mean, z, ess): {bad}; all: {report}"
