"""SceneRJMCMC: the NumPyro kernel -- prior recovery with births/deaths, chains, samples, adaptation."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest

from kernels.initial_scene import saturated_count
from kernels.move_registry import MOVES, MoveSpec, move_builder
from kernels.rjmcmc import Annealing, SceneRJMCMC, annealed_target
from model.prior import log_prior
from model.render import log_likelihood
from model.scene import sites_to_scene
from quick_compile import quick_compile
from rjmcmc_checks import assert_recovered, prior_recovery_pvalues
from within_model_checks import SHAPE, fixed_k_scenes, simulate_images, tiny_prior

MOVE_SET = ("birth_death", "location", "resize", "rotate")


def image_and_prior(seed=0):
    prior = tiny_prior()
    rng = np.random.default_rng(seed)
    scenes = fixed_k_scenes(rng, prior, SHAPE, 2, 1)
    return simulate_images(rng, prior, scenes, SHAPE)[0], prior


@pytest.fixture(scope="module")
def posterior_run():
    """Three vectorised chains on a tiny image (one compile, shared by the tests below)."""
    image, prior = image_and_prior()
    kernel = SceneRJMCMC(None, moves=MOVE_SET, init="saturated", resync_every=50)
    mcmc = numpyro.infer.MCMC(kernel, num_warmup=100, num_samples=100, num_chains=3, chain_method="vectorized",
                              progress_bar=False)
    # 3 chains x 200 steps: compiling the window-engine kernel is nearly all of it, so most XLA optimisations
    # are off while it compiles (the module's prior-recovery runs, where running counts, keep the default)
    with contextlib.contextmanager(quick_compile)():
        mcmc.run(jax.random.PRNGKey(1), image, prior)
    return mcmc, image, prior


def test_vectorised_chains_share_the_move_schedule(posterior_run):
    mcmc, _, _ = posterior_run
    move_id = np.asarray(mcmc.get_extra_fields(group_by_chain=True)["move_id"])
    assert move_id.shape == (3, 100)
    assert np.all(move_id == move_id[:1])  # one switch index for all chains
    assert len(np.unique(move_id)) == len(MOVE_SET)
    x = np.asarray(mcmc.get_samples(group_by_chain=True)["x"])
    assert not np.allclose(x[0], x[1])  # but the chains themselves differ


def test_samples_are_consistent_with_the_model_density(posterior_run):
    from model.scene_model import scene_model

    mcmc, image, prior = posterior_run
    s = {k: np.asarray(v) for k, v in mcmc.get_samples().items()}
    assert set(s) >= {"num_objects", "counts", "log_likelihood", "log_joint", "kind", "x", "y", "size", "size2",
                      "angle", "depth"}
    assert s["counts"].shape == (300, prior.num_types)
    np.testing.assert_array_equal(s["counts"].sum(-1), s["num_objects"])
    idx = np.arange(0, 300, 30)
    sites = {k: jnp.asarray(v[idx]) for k, v in s.items()}
    scenes = sites_to_scene(sites)
    assert np.all(np.asarray(scenes.active).sum(-1) == s["num_objects"][idx])
    fresh_lp = jax.vmap(lambda sc: log_prior(prior, sc, SHAPE))(scenes)
    fresh_ll = jax.vmap(lambda sc: log_likelihood(prior, sc, image))(scenes)
    np.testing.assert_allclose(s["log_likelihood"][idx], fresh_ll, rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(s["log_joint"][idx], fresh_lp + fresh_ll, rtol=1e-4, atol=1e-2)
    model_sites = ("num_objects", "kind", "x", "y", "size", "size2", "angle", "depth")
    numpyro_lj = jax.jit(jax.vmap(lambda site: numpyro.infer.util.log_density(scene_model, (image, prior), {},
                                                                                 site)[0]))(
        {k: sites[k] for k in model_sites})
    np.testing.assert_allclose(s["log_joint"][idx], numpyro_lj, rtol=1e-4, atol=1e-2)


def test_resync_renders_the_cache_afresh(posterior_run):
    from kernels.scene_state import init_state

    mcmc, image, prior = posterior_run  # 200 iterations, resync every 50: the last step re-rendered
    last = mcmc.last_state.z
    fresh = jax.vmap(lambda sc: init_state(mcmc.sampler.context, sc))(last.scene)
    np.testing.assert_allclose(np.asarray(last.log_likelihood), np.asarray(fresh.log_likelihood), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(last.cache.owner), np.asarray(fresh.cache.owner))


def test_warmup_adapts_then_freezes_the_scales(posterior_run):
    mcmc, _, _ = posterior_run
    log_scales = np.asarray(mcmc.last_state.log_scales)
    assert log_scales.shape == (3, len(MOVE_SET))
    assert np.all(log_scales[:, 0] == 0)  # birth/death has no scale to adapt
    assert np.all(log_scales[:, 1] != 0)  # location's was tuned
    counts = np.asarray(mcmc.last_state.num_proposed)
    assert np.all(counts.sum(-1) == 200)


def test_saturated_start_and_capacity():
    prior = tiny_prior()
    kernel = SceneRJMCMC(None, moves=("location",), init="saturated")
    state = kernel.init(jax.random.PRNGKey(0), 0, None, (None, prior), {"shape": SHAPE})
    assert int(state.z.scene.active.sum()) == saturated_count(prior, SHAPE) == 2


def test_sequential_chains_sample_the_prior_given_a_shape():
    prior = tiny_prior()
    kernel = SceneRJMCMC(None, moves=("birth_death", "location"), weights={"birth_death": 2.0, "location": 1.0})
    np.testing.assert_allclose(kernel.move_weights, [2 / 3, 1 / 3])
    with pytest.raises(ValueError, match="shape"):
        kernel.init(jax.random.PRNGKey(0), 0, None, (None, prior), {})
    mcmc = numpyro.infer.MCMC(kernel, num_warmup=5, num_samples=20, num_chains=2, chain_method="sequential",
                              progress_bar=False)
    mcmc.run(jax.random.PRNGKey(0), None, prior, shape=SHAPE)
    s = mcmc.get_samples(group_by_chain=True)
    assert s["num_objects"].shape == (2, 20)
    assert np.all(np.asarray(s["log_likelihood"]) == 0)  # no image: the likelihood is off


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="unknown move"):
        SceneRJMCMC(None, moves=("teleport",))
    with pytest.raises(ValueError, match="weights"):
        SceneRJMCMC(None, moves=("location", "resize"), weights=(1.0,))
    with pytest.raises(ValueError, match="init"):
        SceneRJMCMC(None, moves=("location",), init="full")


def test_registry_imports_lazily_and_names_a_broken_move(monkeypatch):
    assert move_builder("location").__name__ == "build_location_move"
    monkeypatch.setitem(MOVES, "ghost", MoveSpec("no_such_module", "build_ghost_move", False))
    with pytest.raises(ImportError, match="ghost"):
        move_builder("ghost")
    with pytest.raises(KeyError):
        move_builder("teleport")


@pytest.mark.slow
def test_kernel_recovers_the_prior_with_births_and_deaths():
    """``mcmc.run(key, None, prior, shape=...)``: the last draws of 400 independent chains, started
    empty, are iid prior draws (count chi-square vs the truncated Poisson, types, centres, sizes,
    angles, depths) -- every within-model move paired with births and deaths."""
    prior = tiny_prior()
    moves = MOVE_SET + ("grid", "slice_location", "slice_size", "slice_angle", "depth_swap")
    kernel = SceneRJMCMC(None, moves=moves, weights={m: 4.0 if m == "birth_death" else 1.0 for m in moves})
    mcmc = numpyro.infer.MCMC(kernel, num_warmup=200, num_samples=1, num_chains=400, chain_method="vectorized",
                              progress_bar=False)
    mcmc.run(jax.random.PRNGKey(3), None, prior, shape=SHAPE)
    scenes = sites_to_scene({k: jnp.asarray(v[:, 0]) for k, v in mcmc.get_samples(group_by_chain=True).items()})
    assert_recovered(prior_recovery_pvalues(prior, SHAPE, scenes))


def test_annealing_schedule_ends_at_the_posterior():
    """``(beta_t, gamma_t)`` moves linearly from ``(beta_0, gamma_0)`` and is exactly ``(1, 0)`` from
    iteration ``n_a - 1`` on, so for every kept draw."""
    annealing = Annealing(fraction=0.5, beta=0.2, count_penalty=30.0)
    t = jnp.arange(0, 400)
    beta, gamma = (np.asarray(v) for v in annealed_target(t, 200, annealing))
    np.testing.assert_allclose(beta[:100], 0.2 + 0.8 * (np.arange(100) + 1) / 100, rtol=1e-6)
    np.testing.assert_allclose(gamma[:100], 30.0 * (1 - (np.arange(100) + 1) / 100), atol=1e-5)
    assert np.all(beta[99:] == 1.0) and np.all(gamma[99:] == 0.0)
    beta, gamma = annealed_target(jnp.int32(199), 200, Annealing(fraction=1.0, beta=0.0, count_penalty=5.0))
    assert float(beta) == 1.0 and float(gamma) == 0.0  # the whole warm-up annealed: still (1, 0) at its end
    with pytest.raises(ValueError, match="anneal_warmup"):
        SceneRJMCMC(None, moves=("location",), anneal_warmup=1.5)
    with pytest.raises(ValueError, match="anneal_count_penalty"):
        SceneRJMCMC(None, moves=("location",), anneal_warmup=0.5, anneal_count_penalty=-1.0)


def test_tempered_target_ratio():
    """``metropolis_hastings_step``'s log ratio for ``p(scene) p(y | scene)^beta exp(-gamma K)``:
    ``beta dlog L + dlog p + log q-ratio - gamma dK`` (a birth: ``dK = 1``)."""
    from kernels.scene_state import MoveContext, init_state, metropolis_hastings_step, replace_slot
    from model.scene import empty_scene

    image, prior = image_and_prior()
    ctx = MoveContext(prior, jnp.asarray(image, jnp.float32), SHAPE)
    render = jax.jit(lambda scene: init_state(ctx, scene))
    state = render(empty_scene(prior.capacity))
    born = replace_slot(state.scene, 0, kind=0, x=8.0, y=8.0, size=3.0, size2=3.0, angle=0.0, depth=0.5,
                        active=True)
    new = render(born)
    d_ll = float(new.log_likelihood - state.log_likelihood)
    d_lp = float(new.log_prior - state.log_prior)
    slots = jnp.asarray([0, 0], jnp.int32)
    # one compilation for the three (beta, gamma): eager, the window engine takes ~8 s a call
    log_ratio = jax.jit(lambda beta, gamma: metropolis_hastings_step(
        jax.random.PRNGKey(0), ctx, state, born, slots, jnp.float32(0.5), True, beta, gamma)[1].log_accept_ratio)
    for beta, gamma in ((1.0, 0.0), (0.25, 0.0), (0.6, 7.0)):
        np.testing.assert_allclose(float(log_ratio(jnp.float32(beta), jnp.float32(gamma))),
                                   beta * d_ll + d_lp + 0.5 - gamma, rtol=1e-5, atol=1e-3)


@pytest.mark.slow
def test_annealed_warmup_keeps_the_prior():
    """With a strong per-object penalty over the first third of warm-up (``gamma_0 = 2`` nats, which
    would shift the count far from the prior's), the kept draws of 400 chains are still iid prior
    draws: the schedule reaches the exact kernel before the draws are kept."""
    prior = tiny_prior()
    kernel = SceneRJMCMC(None, moves=MOVE_SET, weights={m: 4.0 if m == "birth_death" else 1.0 for m in MOVE_SET},
                         anneal_warmup=1 / 3, anneal_beta=0.0, anneal_count_penalty=2.0)
    mcmc = numpyro.infer.MCMC(kernel, num_warmup=300, num_samples=1, num_chains=400, chain_method="vectorized",
                              progress_bar=False)
    mcmc.run(jax.random.PRNGKey(5), None, prior, shape=SHAPE)
    scenes = sites_to_scene({k: jnp.asarray(v[:, 0]) for k, v in mcmc.get_samples(group_by_chain=True).items()})
    assert_recovered(prior_recovery_pvalues(prior, SHAPE, scenes))
