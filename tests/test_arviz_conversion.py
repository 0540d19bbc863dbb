"""to_inference_data: groups, NaN padding, the occupancy map, and ArviZ's diagnostics on the result."""

import arviz as az
import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import numpyro
import pytest

from kernels.arviz_conversion import move_acceptance, to_inference_data
from kernels.occupancy import occupancy_map
from kernels.rjmcmc import SceneRJMCMC
from model.render import owner_map
from model.scene import sites_to_scene
from quick_compile import quick_compile
from rjmcmc_checks import use_full_render_engine
from within_model_checks import SHAPE, fixed_k_scenes, simulate_images, tiny_prior

matplotlib.use("Agg")
MOVES = ("birth_death", "location", "resize")

# two chains of 90 steps: compiling the kernel is nearly all of the module's time, so it compiles with
# most XLA optimisations off
quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


@pytest.fixture(scope="module")
def run():
    prior = tiny_prior()
    rng = np.random.default_rng(4)
    image = simulate_images(rng, prior, fixed_k_scenes(rng, prior, SHAPE, 2, 1), SHAPE)[0]
    mcmc = numpyro.infer.MCMC(SceneRJMCMC(None, moves=MOVES), num_warmup=50, num_samples=40, num_chains=2,
                              chain_method="vectorized", progress_bar=False)
    # the conversion needs draws, not the production likelihood engine: the full-render reference
    # compiles in a fraction of the window engine's time (test_rjmcmc runs the window engine)
    with pytest.MonkeyPatch.context() as mp:
        use_full_render_engine(mp)
        mcmc.run(jax.random.PRNGKey(0), image, prior)
    return mcmc, to_inference_data(mcmc), prior, image


def test_groups_and_padding(run):
    mcmc, idata, prior, image = run
    assert {"posterior", "sample_stats", "occupancy", "observed_data"} <= set(idata.groups())
    post = idata.posterior
    assert post["x"].dims == ("chain", "draw", "slot") and post["x"].shape == (2, 40, prior.capacity)
    k = post["num_objects"].values
    slots = np.arange(prior.capacity)
    for name in ("kind", "x", "y", "size", "size2", "angle", "depth"):
        values = post[name].values
        assert np.all(np.isnan(values) == (slots >= k[..., None])), name
    np.testing.assert_array_equal(post["counts"].sum("type").values, k)
    assert list(post["counts"].coords["type"].values) == ["circle", "square"]
    np.testing.assert_array_equal(idata.sample_stats["lp"].values, post["log_joint"].values)
    np.testing.assert_array_equal(idata.observed_data["image"].values, np.asarray(image))


def test_acceptance_per_move(run):
    mcmc, idata, _, _ = run
    rates = move_acceptance(idata)
    assert list(rates) == list(MOVES)
    move_id = idata.sample_stats["move_id"].values
    accepted = idata.sample_stats["accepted"].values
    for m, name in enumerate(MOVES):
        assert rates[name] == pytest.approx(accepted[move_id == m].mean())


def test_occupancy_is_the_posterior_coverage_frequency(run):
    mcmc, idata, prior, _ = run
    occ = idata.occupancy["occupancy"].values
    assert occ.shape == SHAPE and np.all((occ >= 0) & (occ <= 1))
    samples = mcmc.get_samples()
    owners = jax.vmap(lambda s: owner_map(prior, sites_to_scene(s), SHAPE))(
        {k: jnp.asarray(v) for k, v in samples.items()})
    np.testing.assert_allclose(occ, np.mean(np.asarray(owners) < prior.capacity, axis=0), atol=1e-6)
    np.testing.assert_allclose(occupancy_map(prior, {k: v[:7] for k, v in samples.items()}, SHAPE),
                               np.mean(np.asarray(owners[:7]) < prior.capacity, axis=0), atol=1e-6)


def test_arviz_diagnostics_run(run, tmp_path):
    _, idata, _, _ = run
    summary = az.summary(idata, var_names=["num_objects", "log_likelihood", "log_joint", "counts"])
    assert {"r_hat", "ess_bulk"} <= set(summary.columns)
    assert np.isfinite(summary.loc["log_likelihood", "r_hat"])
    assert float(az.rhat(idata, var_names=["log_likelihood"])["log_likelihood"]) > 0
    assert float(az.ess(idata, var_names=["num_objects"])["num_objects"]) > 0
    axes = az.plot_trace(idata, var_names=["num_objects", "log_likelihood"])
    assert axes.shape == (2, 2)
    matplotlib.pyplot.close("all")
    path = tmp_path / "posterior.nc"
    idata.to_netcdf(str(path))
    back = az.from_netcdf(str(path))
    np.testing.assert_array_equal(back.posterior["num_objects"].values, idata.posterior["num_objects"].values)
