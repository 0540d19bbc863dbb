"""``skyscene interval``: the report's 1-D interval study (§4.1, Figures 2 and 3).

One simulated 1-D image (100 pixels, an interval centred at 50 with radius 5 on a noisy background) and
three ways of building an ensemble over the interval's posterior:

* method 1 (``pf_full``): 10,000 four-dimensional particles (centre, radius, colour mean and sd) drawn
  from the prior and weighted by the Gaussian likelihood (report eq. 3) -- the weight collapses;
* method 2 (``pf_collapsed``): the same with two-dimensional particles under the collapsed likelihood
  (colour mean and variance integrated out under the NIG prior);
* method 3 (``mcmc_slice``): a slice sampler on the collapsed 2-D target, 4 chains through
  ``numpyro.infer.MCMC``; R-hat and bulk ESS from ArviZ.

Outputs in ``--out``: ``interval.json``, ``figure2.png`` (image, both particle ensembles shaded by weight,
weight boxplots, weighted centre/radius scatter with the truth) and ``figure3.png`` (MCMC log likelihood,
centre and radius traces). ``seconds`` is the time of the compiled computation: a first call
compiles, then the best of three timed calls, each ended by ``block_until_ready``.
``numpyro.infer.MCMC.run`` re-traces and recompiles its loop on every call, so the slice sampler's time
is taken on the same kernel driven by a jitted ``lax.scan`` over the same number of sweeps (warm-up
plus draws) and chains.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, Callable

import jax
import numpy as np

from experiments.cli_support import (add_common_options, non_negative_int, output_folder, positive_int,
                                     save_figure, write_json)
from kernels.importance_sampling import ImportanceResult, prior_importance_sampling
from kernels.slice_sampler import SliceSampler
from model.interval import (IntervalPrior, IntervalTruth, interval_model_collapsed, interval_model_full,
                            simulate_interval)
from model.types import Array, PRNGKey

#: Initial stepping-out width on the unconstrained (logit) scale of the uniform priors.
SLICE_WIDTH = 0.5
#: Widths after warm-up, in posterior sds. The collapsed likelihood is piecewise constant (a pixel is in
#: or out), and its posterior has small plateaus a few pixels off the main one; steps of several sds let
#: stepping out bridge the low-density gaps between them (R-hat 1.00 instead of about 1.01 at 3 sds,
#: for about 10% more evaluations).
SLICE_WIDTH_FACTOR = 8.0
#: Random-direction updates per step besides the two axes: they move one end of the interval while the
#: other stays, which no axis of (centre, radius) can; with 6, R-hat over 4 x 500 draws stays below 1.01.
SLICE_RANDOM_DIRECTIONS = 6


def slice_kernel() -> SliceSampler:
    """The study's slice sampler on the collapsed 2-D model."""
    return SliceSampler(interval_model_collapsed, width=SLICE_WIDTH, width_factor=SLICE_WIDTH_FACTOR,
                        num_random_directions=SLICE_RANDOM_DIRECTIONS)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``skyscene interval``."""
    parser.add_argument("--particles", type=positive_int, default=10000,
                        help="particles for methods 1 and 2 (default 10000)")
    parser.add_argument("--draws", type=positive_int, default=500, help="slice-sampler draws per chain (default 500)")
    parser.add_argument("--warmup", type=non_negative_int, default=200,
                        help="slice-sampler burn-in sweeps per chain (default 200)")
    parser.add_argument("--chains", type=positive_int, default=4, help="slice-sampler chains (default 4)")
    add_common_options(parser, "interval-out")


def _timed(fn: Callable[[PRNGKey], Any], compile_key: PRNGKey, key: PRNGKey, repeats: int = 3) -> tuple[Any, float]:
    """Compile ``fn`` with a first call on ``compile_key``; return ``fn(key)`` and its best wall time.

    The best of ``repeats`` calls (as ``timeit`` does): on a shared CPU the minimum is the run least
    disturbed by other processes.
    """
    jax.block_until_ready(fn(compile_key))
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(key))
        best = min(best, time.perf_counter() - start)
    return out, best


def run_particle_methods(key: PRNGKey, image: Array, prior: IntervalPrior,
                         num_particles: int) -> dict[str, tuple[ImportanceResult, float]]:
    """Methods 1 and 2: prior importance sampling of the 4-D and the collapsed 2-D model (with timings)."""
    results = {}
    for name, model, k in (("pf_full", interval_model_full, jax.random.fold_in(key, 1)),
                           ("pf_collapsed", interval_model_collapsed, jax.random.fold_in(key, 2))):
        fn = jax.jit(lambda kk, m=model: prior_importance_sampling(kk, m, num_particles, image, prior))
        results[name] = _timed(fn, jax.random.fold_in(k, 99), k)
    return results


def time_slice_sampling(key: PRNGKey, image: Array, prior: IntervalPrior, num_sweeps: int,
                        num_chains: int) -> float:
    """Seconds for ``num_sweeps`` compiled slice sweeps of ``num_chains`` vectorised chains."""
    kernel = slice_kernel()

    def sample(k: PRNGKey) -> Array:
        state = kernel.init(jax.random.split(k, num_chains), 0, model_args=(image, prior))
        step = lambda s, _: (kernel.sample(s, (image, prior), {}), s.z)  # noqa: E731
        return jax.lax.scan(step, state, None, length=num_sweeps)[1]

    fn = jax.jit(sample)
    return _timed(fn, jax.random.fold_in(key, 99), key)[1]


def run_slice_mcmc(key: PRNGKey, image: Array, prior: IntervalPrior, num_warmup: int, num_draws: int,
                   num_chains: int):
    """Method 3 through ``numpyro.infer.MCMC``: returns ``(mcmc, warm-up samples by chain or None)``."""
    import numpyro

    mcmc = numpyro.infer.MCMC(slice_kernel(), num_warmup=num_warmup, num_samples=num_draws,
                              num_chains=num_chains, chain_method="vectorized", progress_bar=False)
    warm = None
    if num_warmup > 0:
        mcmc.warmup(key, image, prior, collect_warmup=True)
        warm = {k: np.asarray(v) for k, v in mcmc.get_samples(group_by_chain=True).items()}
    mcmc.run(jax.random.fold_in(key, 1), image, prior)
    return mcmc, warm


def _mcmc_summary(mcmc, num_chains: int) -> dict[str, float | None]:
    """Posterior means/sds and ArviZ's worst R-hat and bulk ESS over ``center`` and ``radius``."""
    import arviz as az

    samples = {k: np.asarray(v, dtype=np.float64) for k, v in mcmc.get_samples().items()}
    idata = az.from_numpyro(mcmc)
    names = ["center", "radius"]
    ess = az.ess(idata, var_names=names, method="bulk")
    rhat = max(float(az.rhat(idata, var_names=names)[n]) for n in names) if num_chains > 1 else None
    return {
        "center_mean": float(samples["center"].mean()), "radius_mean": float(samples["radius"].mean()),
        "center_sd": float(samples["center"].std(ddof=1)), "radius_sd": float(samples["radius"].std(ddof=1)),
        "rhat": rhat, "ess_bulk": min(float(ess[n]) for n in names),
    }


def _pf_summary(result: ImportanceResult, seconds: float) -> dict[str, float]:
    return {"ess": float(result.ess), "center_mean": float(result.means["center"]),
            "radius_mean": float(result.means["radius"]), "seconds": seconds}


def figure2(image: np.ndarray, truth: IntervalTruth, pf: dict[str, ImportanceResult], key: PRNGKey):
    """Report Figure 2: image, both weighted ensembles, weight boxplots, centre/radius scatters."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, axes = plt.subplots(2, 3, figsize=(16, 9), constrained_layout=True)
    x = np.arange(image.shape[0]) + 0.5
    lo, hi = truth.center - truth.radius, truth.center + truth.radius
    ax = axes[0, 0]
    ax.axvspan(lo, hi, color="tab:orange", alpha=0.2, label="true interval")
    ax.plot(x, image, "o", ms=3.5, color="black")
    ax.set(title="Test image", xlabel="pixel position", ylabel="grey level")
    ax.legend(loc="lower left", fontsize=9)

    labels = {"pf_full": "Method 1: 4-D particles, eq. 3", "pf_collapsed": "Method 2: 2-D particles, collapsed"}
    heights = np.asarray(jax.random.uniform(key, (next(iter(pf.values())).weights.shape[0],)))
    centres = {}
    for ax, (name, res) in zip(axes[0, 1:], pf.items()):
        w = np.asarray(res.weights, dtype=np.float64)
        c, r = np.asarray(res.particles["center"]), np.asarray(res.particles["radius"])
        shown = np.flatnonzero(w > 1e-12 * w.max())  # weights numerically indistinguishable from 0 are hidden
        shown = shown[np.argsort(w[shown])]  # heaviest drawn last, on top
        shade = 1.0 - w[shown] / w.max()  # black = heaviest, grading to white
        segs = np.stack([np.stack([c[shown] - r[shown], heights[shown]], -1),
                         np.stack([c[shown] + r[shown], heights[shown]], -1)], 1)
        ax.plot(x, (image - image.min()) / np.ptp(image), ".", ms=3, color="tab:blue", alpha=0.5)
        ax.add_collection(LineCollection(segs, colors=np.repeat(shade[:, None], 3, 1), linewidths=1.4))
        ax.set(xlim=(0, image.shape[0]), ylim=(0, 1), xlabel="pixel position", ylabel="random height",
               title=f"{labels[name]}\nESS {float(res.ess):.1f} of {w.size}, {shown.size} shown")
        centres[name] = (c, r, w)

    ax = axes[1, 0]
    floor = 1e-8
    data = [np.maximum(centres[n][2] * centres[n][2].size, floor) for n in pf]
    ax.boxplot(data, tick_labels=["method 1\n(4-D)", "method 2\n(2-D)"])
    ax.set_yscale("log")
    ax.set(title="Weights", ylabel=f"N x normalised weight (log, floored at {floor:g})")

    c2, r2, w2 = centres["pf_collapsed"]
    heavy = w2 > 1e-3 * w2.max()
    xlim = (min(c2[heavy].min(), truth.center) - 1.5, max(c2[heavy].max(), truth.center) + 1.5)
    ylim = (min(r2[heavy].min(), truth.radius) - 1.0, max(r2[heavy].max(), truth.radius) + 1.0)
    for ax, name in zip(axes[1, 1:], pf):
        c, r, w = centres[name]
        order = np.argsort(w)
        ax.scatter(c[order], r[order], c=w[order] / w.max(), cmap="Greys", vmin=0, vmax=1, s=14,
                   edgecolors="none")
        ax.plot(truth.center, truth.radius, "x", color="red", ms=12, mew=2.5, label="truth")
        ax.set(xlim=xlim, ylim=ylim, xlabel="centre", ylabel="radius",
               title=f"{labels[name].split(':')[0]}: weighted centre and radius")
        ax.legend(loc="upper right", fontsize=9)
    fig.suptitle("Figure 2 - importance sampling with the prior as proposal (report §4.1)")
    return fig


def figure3(samples: dict[str, np.ndarray], warm: dict[str, np.ndarray] | None, truth: IntervalTruth):
    """Report Figure 3: integrated log likelihood, centre and radius traces of every chain."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True, constrained_layout=True)
    offset = 0 if warm is None else warm["center"].shape[1]
    rows = (("log_lik", "collapsed log likelihood", None), ("center", "centre", truth.center),
            ("radius", "radius", truth.radius))
    for ax, (name, label, true_value) in zip(axes, rows):
        for chain in range(samples[name].shape[0]):
            series = samples[name][chain]
            if warm is not None:
                series = np.concatenate([warm[name][chain], series])
            ax.plot(np.arange(series.size), series, lw=0.8, label=f"chain {chain + 1}")
        if true_value is not None:
            ax.axhline(true_value, color="red", ls="--", lw=1.2, label="truth")
        if offset:
            ax.axvspan(0, offset, color="grey", alpha=0.15, lw=0)
        ax.set_ylabel(label)
    if offset:
        axes[0].text(offset / 2, 0.05, "burn-in", transform=axes[0].get_xaxis_transform(), ha="center")
    draws = samples["center"]
    # Zoom on the post-burn-in spread (early burn-in values may leave the frame) so it stays visible.
    ll = samples["log_lik"]
    axes[0].set_ylim(np.percentile(ll, 0.5) - 2, ll.max() + 1)
    for ax, name, true_value in ((axes[1], "center", truth.center), (axes[2], "radius", truth.radius)):
        lo, hi = min(samples[name].min(), true_value), max(samples[name].max(), true_value)
        ax.set_ylim(lo - 0.15 * (hi - lo) - 0.5, hi + 0.15 * (hi - lo) + 0.5)
    axes[1].legend(loc="upper right", fontsize=8, ncol=draws.shape[0] + 1)
    axes[2].set_xlabel("iteration")
    fig.suptitle(f"Figure 3 - slice sampler, {draws.shape[0]} chains x {draws.shape[1]} draws (collapsed 2-D target)")
    return fig


def run(args: argparse.Namespace) -> int:
    """Run the study and write ``interval.json``, ``figure2.png`` and ``figure3.png`` into ``args.out``."""
    from tqdm import tqdm

    out = output_folder(args.out)
    prior, truth = IntervalPrior(), IntervalTruth()
    key = jax.random.PRNGKey(args.seed)
    k_data, k_pf, k_mcmc, k_time, k_fig = jax.random.split(key, 5)

    stages = tqdm(total=5, desc="interval", file=sys.stderr, bar_format="{desc}: {n}/{total} {bar} [{elapsed}]")
    stages.set_description("simulating the image")
    image = simulate_interval(k_data, prior, truth)
    stages.update()

    stages.set_description(f"methods 1-2: {args.particles} particles")
    pf = run_particle_methods(k_pf, image, prior, args.particles)
    stages.update()

    stages.set_description(f"method 3: slice sampler, {args.chains} chains")
    start = time.perf_counter()
    mcmc, warm = run_slice_mcmc(k_mcmc, image, prior, args.warmup, args.draws, args.chains)
    mcmc_wall = time.perf_counter() - start
    summary = _mcmc_summary(mcmc, args.chains)
    stages.update()

    stages.set_description("timing the compiled slice sampler")
    seconds = time_slice_sampling(k_time, image, prior, args.warmup + args.draws, args.chains)
    stages.update()

    stages.set_description("figures")
    samples = {k: np.asarray(v) for k, v in mcmc.get_samples(group_by_chain=True).items()}
    results = {
        "truth": {"center": truth.center, "radius": truth.radius},
        "methods": {
            "pf_full": _pf_summary(*pf["pf_full"]),
            "pf_collapsed": _pf_summary(*pf["pf_collapsed"]),
            "mcmc_slice": {**summary, "seconds": seconds},
        },
    }
    save_figure(figure2(np.asarray(image), truth, {n: r for n, (r, _) in pf.items()}, k_fig), out / "figure2.png",
                dpi=110)
    save_figure(figure3(samples, warm, truth), out / "figure3.png", dpi=110)
    write_json(out / "interval.json", results)
    stages.update()
    stages.close()

    for name, res in results["methods"].items():
        fields = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in res.items())
        print(f"{name}: {fields}")
    print(f"(numpyro MCMC.run incl. tracing and compilation: {mcmc_wall:.2f} s)")
    print(f"wrote {out / 'interval.json'}, {out / 'figure2.png'}, {out / 'figure3.png'}")
    return 0
