"""Benchmark of the SMC core: the bootstrap filter on a scalar linear-Gaussian model.

    x_0 ~ N(0, 1 / (1 - 0.9^2)),  x_t = 0.9 x_{t-1} + N(0, 1),  y_t = x_t + N(0, 0.2^2),

T = 100 observations (simulated with a fixed seed), N = 100,000 particles, systematic resampling when
ESS < N/2. Prints the rate in particle-steps per second (N T / median wall time of a run; compile time
excluded and shown separately; the best run and the rate per process CPU-second are shown too, since the
2 cores are shared and the load average is printed beside them), the log evidence next to the exact Kalman value, and, as a baseline in the same process,
the same filter with resampling by ``searchsorted`` on the cumulative weights. ``--json`` prints one line
``{"particle_steps_per_s", "N", "T", "log_evidence", "kalman_log_evidence", ...}``.

    python -m experiments.bench_smc [--json] [--particles N] [--steps T] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from kernels.kalman import kalman_filter, scalar_ar1_model, simulate_linear_gaussian
from kernels.resampling import systematic
from kernels.smc import bootstrap, run_smc

RHO, SIGMA_X, SIGMA_Y = 0.9, 1.0, 0.2


def ar1_bootstrap():
    """The benchmark's bootstrap Feynman–Kac model (particles: an (N,) float32 array)."""
    sd0 = SIGMA_X / math.sqrt(1.0 - RHO ** 2)
    log_norm = -math.log(SIGMA_Y * math.sqrt(2.0 * math.pi))

    def initial(key, n):
        return sd0 * jax.random.normal(key, (n,), jnp.float32)

    def transition(key, t, x):
        return RHO * x + SIGMA_X * jax.random.normal(key, x.shape, x.dtype)

    def log_observation(t, x, y):
        z = (y - x) * (1.0 / SIGMA_Y)
        return log_norm - 0.5 * z * z

    return bootstrap(initial, transition, log_observation)


def searchsorted_systematic(rng_key, weights, num_samples):
    """Baseline: systematic resampling by binary search of ``(j + U)/M`` in the cumulative weights."""
    u = (jnp.arange(num_samples, dtype=jnp.float32) + jax.random.uniform(rng_key, ())) / num_samples
    c = jnp.cumsum(weights)
    return jnp.minimum(jnp.searchsorted(c / c[-1], u), weights.shape[0] - 1).astype(jnp.int32)


def time_filter(scheme, ys, num_particles: int, repeats: int) -> dict:
    """Compile once, then time ``repeats`` runs on fresh keys (best and median wall time)."""
    model = ar1_bootstrap()
    fn = jax.jit(lambda key, y: run_smc(key, model, y, num_particles, scheme=scheme, ess_threshold=0.5))
    t0 = time.perf_counter()
    compiled = fn.lower(jax.random.PRNGKey(0), ys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(jax.random.PRNGKey(0), ys))  # warm-up run
    times, cpu_times, evidences, resampled = [], [], [], []
    for r in range(repeats):
        key = jax.random.PRNGKey(r + 1)
        t0, c0 = time.perf_counter(), time.process_time()
        result = compiled(key, ys)
        jax.block_until_ready(result)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        evidences.append(float(result.log_evidence))
        resampled.append(int(np.sum(result.info.resampled)))
    return {"compile_s": compile_s, "best_s": min(times), "median_s": float(np.median(times)),
            "median_cpu_s": float(np.median(cpu_times)),
            "log_evidence": evidences, "resampling_steps": float(np.mean(resampled))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_smc", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--particles", type=int, default=100_000, help="N (default 100000)")
    parser.add_argument("--steps", type=int, default=100, help="T (default 100)")
    parser.add_argument("--repeats", type=int, default=10, help="timed runs (default 10)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the searchsorted baseline")
    args = parser.parse_args(argv)

    kalman_model = scalar_ar1_model(RHO, SIGMA_X, SIGMA_Y)
    _, ys = simulate_linear_gaussian(np.random.default_rng(2026), kalman_model, args.steps)
    exact = kalman_filter(kalman_model, ys).log_evidence
    y = jnp.asarray(ys[:, 0], jnp.float32)
    load_before = os.getloadavg()[0]
    ours = time_filter(systematic, y, args.particles, args.repeats)
    base = None if args.no_baseline else time_filter(searchsorted_systematic, y, args.particles, args.repeats)
    load_after = os.getloadavg()[0]
    work = args.particles * args.steps
    rate = work / ours["median_s"]
    out = {
        "particle_steps_per_s": rate,
        "N": args.particles,
        "T": args.steps,
        "log_evidence": float(np.mean(ours["log_evidence"])),
        "kalman_log_evidence": exact,
        "log_evidence_sd": float(np.std(ours["log_evidence"], ddof=1)) if args.repeats > 1 else None,
        "best_particle_steps_per_s": work / ours["best_s"],
        "particle_steps_per_cpu_s": work / ours["median_cpu_s"],
        "compile_s": ours["compile_s"],
        "resampling_steps": ours["resampling_steps"],
        "searchsorted_particle_steps_per_s": None if base is None else work / base["median_s"],
        "load_average_1min": [load_before, load_after],
        "cpu_count": os.cpu_count(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"bootstrap filter, AR(1) model, N = {args.particles}, T = {args.steps}, systematic at ESS < N/2")
    print(f"  rate (median of {args.repeats}): {rate / 1e6:.1f} M particle-steps/s "
          f"(best {out['best_particle_steps_per_s'] / 1e6:.1f} M; per CPU-second "
          f"{out['particle_steps_per_cpu_s'] / 1e6:.1f} M); compile {ours['compile_s']:.2f} s; "
          f"resampled at {ours['resampling_steps']:.0f} of {args.steps} steps")
    if base is not None:
        print(f"  baseline, searchsorted resampling: {out['searchsorted_particle_steps_per_s'] / 1e6:.1f} M "
              f"particle-steps/s (ours is {rate * base['median_s'] / work:.2f}x)")
    print(f"  log evidence: {out['log_evidence']:.3f} (sd {out['log_evidence_sd'] or 0:.3f} over runs), "
          f"Kalman {exact:.3f}")
    print(f"  1-min load average before/after: {load_before:.2f} / {load_after:.2f} on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
