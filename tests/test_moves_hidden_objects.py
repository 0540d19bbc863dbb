"""Hidden-object birth/death (``kernels.moves.hidden_objects``): the counts after a birth against a full render,
prior recovery, a Geweke joint test of the move with the local moves, and SBC of two-object posteriors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.moves.hidden_objects import build_hidden_birth_death_move, counts_after_birth, log_choice_probabilities
from kernels.moves.location import build_location_move
from kernels.moves.prior_draws import first_free_slot
from kernels.scene_state import MoveContext
from model.appearance import NormalInverseGamma
from model.prior import ScenePrior
from model.render import owner_map
from model.scene import num_objects
from model.shapes import circle, square
from model.simulate import sample_scene
from quick_compile import quick_compile
from rjmcmc_checks import (assert_consistent_state, assert_recovered, assert_sbc_ranks_uniform, prior_recovery_pvalues,
                           run_chains, use_full_render_engine)
from test_moves_birth_death import SHAPE, _prior

# the Geweke and SBC programs are mostly compile time: most XLA optimisations off for them only (prior
# recovery is mostly running time, which level-0 code triples)
quick = pytest.fixture(quick_compile)


def test_counts_after_a_birth_match_a_full_render():
    prior = _prior(capacity=8)
    capacity = prior.capacity

    def case(key):
        k_scene, k_new = jax.random.split(key)
        scene = sample_scene(k_scene, prior, SHAPE)
        scene = scene._replace(active=scene.active & (jnp.arange(capacity) < capacity - 1))
        before = owner_map(prior, scene, SHAPE)
        counts = jnp.zeros((capacity + 1,)).at[before].add(1.0)[:capacity]
        free = first_free_slot(scene.active)
        other = sample_scene(k_new, prior, SHAPE)  # one new object, somewhere, at any depth
        born = jax.tree_util.tree_map(lambda s, o: s.at[free].set(o[0]), scene, other)._replace(
            active=scene.active.at[free].set(True))
        after = owner_map(prior, born, SHAPE)
        exact = jnp.zeros((capacity + 1,)).at[after].add(1.0)[:capacity]
        return counts_after_birth(prior, before, counts, born, free, SHAPE), exact, num_objects(scene)

    got, exact, k = jax.jit(jax.vmap(case))(jax.random.split(jax.random.PRNGKey(0), 200))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(exact))
    assert np.asarray(k).max() >= 3  # crowded enough that births take pixels from objects behind them


def test_choice_probabilities_favour_hidden_objects_and_sum_to_one():
    counts = jnp.asarray([0.0, 300.0, 4.0, 0.0])
    active = jnp.asarray([True, True, True, False])
    log_p = np.asarray(log_choice_probabilities(counts, active, tau=8.0, eps=0.01))
    np.testing.assert_allclose(np.exp(log_p[:3]).sum(), 1.0, rtol=1e-6)
    assert log_p[3] == -np.inf and log_p[0] > log_p[2] > log_p[1] + 3.0


@pytest.mark.slow
def test_hidden_birth_death_recovers_the_prior():
    # p_prior 0.3: most births are behind an anchor, so errors in q(nu | X) or the choice terms shift the
    # count, the depth (behind births are deeper) and the location marginals
    ctx = MoveContext(_prior(), None, SHAPE)
    build = lambda c: build_hidden_birth_death_move(c, p_prior=0.3, tau=8.0, eps=0.01)
    final = run_chains(ctx, [(build, 0.8), (build_location_move, 0.2)], num_chains=1000, num_steps=200, seed=5)
    assert_consistent_state(ctx, final)
    assert_recovered(prior_recovery_pvalues(ctx.prior, SHAPE, final.scene))


@pytest.mark.slow
def test_geweke_hidden_birth_death(monkeypatch, quick):
    import arviz as az

    import test_geweke

    use_full_render_engine(monkeypatch)
    prior = test_geweke._prior()
    sc = test_geweke._successive_conditional(prior, ["birth_death_hidden", "location", "resize", "depth_swap"], seed=7)
    mc = test_geweke._marginal_conditional(prior, seed=8)
    report = {}
    for name, draws in sc.items():
        mcse = float(np.std(draws)) / np.sqrt(float(az.ess(draws)))
        se_mc = float(np.std(mc[name])) / np.sqrt(len(mc[name]))
        report[name] = round((float(np.mean(draws)) - float(np.mean(mc[name]))) / np.hypot(mcse, se_mc), 2)
    assert all(abs(z) < 4 for z in report.values()), f"Geweke z-scores: {report}"


def _two_object_prior() -> ScenePrior:
    # colours close to the background's (kappa 4: colour sd ~0.1 against noise sd ~0.2), so two-object
    # posteriors are broad and 100 steps between draws decorrelate them. With kappa 1 (test_sbc_transdimensional's
    # appearance) the trusted moves alone (birth_death, birth_death_fit, replace, morph, location, resize,
    # depth_swap) gave U-shaped x_sum ranks (p 4e-11) at 60 steps per draw: stuck chains, not a wrong ratio
    area = SHAPE_SBC[0] * SHAPE_SBC[1]
    nig = NormalInverseGamma(mean=0.5, kappa=4.0, alpha=3.0, beta=0.08)
    return ScenePrior(types=(circle(rate=0.9 / area, radius=(2, 5)), square(rate=0.6 / area, half_side=(1.5, 4))),
                      appearance=nig, background=nig, capacity=2)


SHAPE_SBC = (16, 16)


def _sbc_statistics(scene) -> jnp.ndarray:
    # label-invariant: the count, the summed centres' x and the summed sizes (-1 for an empty scene)
    k = num_objects(scene)
    return jnp.stack([k.astype(jnp.float32), jnp.where(k > 0, jnp.sum(jnp.where(scene.active, scene.x, 0.0)), -1.0),
                      jnp.where(k > 0, jnp.sum(jnp.where(scene.active, scene.size, 0.0)), -1.0)])


@pytest.mark.slow
def test_two_object_posteriors_are_calibrated(monkeypatch, quick):
    import test_geweke

    use_full_render_engine(monkeypatch)
    prior = _two_object_prior()
    assert_sbc_ranks_uniform(jax.random.PRNGKey(4), prior, SHAPE_SBC, None,
                             ("birth_death_hidden", "location", "resize", "depth_swap"), (2.0, 2.0, 2.0, 1.0),
                             {"birth_death_hidden": {"p_prior": 0.3}, "location": {"local_width": 0.3},
                              "resize": {"step": 0.15}},
                             test_geweke.simulate_image, _sbc_statistics, ("count", "x_sum", "size_sum"),
                             reps=300, num_draws=9, thin=80, burn=300)
