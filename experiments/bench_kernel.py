"""Benchmark: SceneRJMCMC iterations per second on a Figure-4-like 128x128 scene.

A 128x128 grey image of seven objects (four circles, three squares, sizes as in the report's Figure 4,
noise sd 0.05) is simulated. The kernel with its default move mixture starts empty, runs a burn-in so
the timed state holds objects, and then ``--iterations`` iterations run inside one ``jit``
(``lax.scan`` over ``SceneRJMCMC.sample``), one chain, XLA pinned to one thread (the target is stated
per core). Reported: iterations/s, compile seconds (lowering + XLA compile of the timed function),
acceptance rate per move over the timed run, and -- unless ``--json`` -- the cost of one call of each
within-model move alone (slice sampling against its Metropolis-Hastings counterpart, grid search).

    python -m experiments.bench_kernel [--json] [--iterations N] [--seed S]

``--json`` prints one line ``{"iterations_per_s", "compile_seconds", "acceptance": {move: rate}}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if "jax" not in sys.modules:  # one core, as the targets are stated per core
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from kernels.rjmcmc import RJMCMCState, SceneRJMCMC  # noqa: E402
from model.prior import ScenePrior  # noqa: E402
from model.scene import scene_from_lists  # noqa: E402
from model.shapes import circle, square  # noqa: E402
from model.simulate import paint, sample_appearance  # noqa: E402

SHAPE = (128, 128)
MOVE_COSTS = ("location", "slice_location", "resize", "slice_size", "rotate", "slice_angle", "grid", "depth_swap",
              "birth_death", "birth_death_fit", "replace", "split_merge_fit")


def figure4_scene(key: jax.Array):
    """The prior and a noisy image of four circles and three squares (report Figure 4's kind of scene)."""
    prior = ScenePrior(types=(circle(rate=2e-4, radius=(3, 15)), square(rate=1e-4, half_side=(3, 12))), capacity=32)
    scene = scene_from_lists(prior.capacity, kind=[0, 0, 0, 0, 1, 1, 1],
                             x=[25.0, 90.0, 60.0, 105.0, 35.0, 70.0, 100.0],
                             y=[30.0, 20.0, 64.0, 100.0, 95.0, 110.0, 60.0],
                             size=[10.0, 6.0, 12.0, 8.0, 9.0, 5.0, 7.0],
                             angle=[0.0, 0.0, 0.0, 0.0, 0.3, 0.0, 1.0])
    k_colour, k_noise = jax.random.split(key)
    image = paint(k_noise, prior, scene, sample_appearance(k_colour, prior.capacity, 1), SHAPE, 0.05)
    return prior, image


def scan_sampler(kernel: SceneRJMCMC, num: int):
    """``run(state) -> state`` after ``num`` kernel iterations, one ``jit``."""
    def run(state: RJMCMCState) -> RJMCMCState:
        return jax.lax.fori_loop(0, num, lambda i, s: kernel.sample(s, (), {}), state)

    return jax.jit(run)


def timed(fn, *args) -> tuple[object, float]:
    """``(fn(*args), seconds)``, waiting for the result."""
    out, seconds, _ = timed_cpu(fn, *args)
    return out, seconds


def timed_cpu(fn, *args) -> tuple[object, float, float]:
    """``(fn(*args), wall seconds, process CPU seconds)``; with XLA on one thread the CPU time is what
    one core spends, whatever else shares the machine."""
    start, cpu = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start, time.process_time() - cpu


def kernel_figures(prior, image, iterations: int, burn_in: int, seed: int) -> dict:
    """Iterations/s, compile seconds and per-move acceptance of the default mixture."""
    kernel = SceneRJMCMC(None)
    state = kernel.init(jax.random.PRNGKey(seed), 0, None, (image, prior), {})
    state, _ = timed(scan_sampler(kernel, burn_in), state)
    run = scan_sampler(kernel, iterations)
    start = time.perf_counter()
    compiled = run.lower(state).compile()
    compile_seconds = time.perf_counter() - start
    final, seconds, cpu_seconds = timed_cpu(compiled, state)
    proposed = np.asarray(final.num_proposed - state.num_proposed)
    accepted = np.asarray(final.num_accepted - state.num_accepted)
    acceptance = {m: (float(a / p) if p else float("nan")) for m, a, p in zip(kernel.move_names, accepted, proposed)}
    return {"iterations_per_s": iterations / seconds, "compile_seconds": compile_seconds, "acceptance": acceptance,
            "iterations_per_cpu_s": iterations / max(cpu_seconds, 1e-9),
            "num_objects": int(final.z.scene.active.sum()), "state": final}


def move_costs(prior, image, start_scene, iterations: int, seed: int) -> dict[str, float]:
    """Microseconds per call of each move alone, from the same scene."""
    costs = {}
    for name in MOVE_COSTS:
        kernel = SceneRJMCMC(None, moves=(name,), init=start_scene, adapt_scales=False)
        state = kernel.init(jax.random.PRNGKey(seed), 0, None, (image, prior), {})
        n = max(iterations // (20 if name == "grid" else 1), 10)
        run = scan_sampler(kernel, n).lower(state).compile()
        _, seconds = timed(run, state)
        costs[name] = 1e6 * seconds / n
    return costs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_kernel", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--iterations", type=int, default=5000, help="timed kernel iterations (default 5000)")
    parser.add_argument("--burn-in", type=int, default=3000, help="iterations before timing (default 3000)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.burn_in < 0:
        parser.error("--iterations must be >= 1 and --burn-in >= 0")
    prior, image = figure4_scene(jax.random.PRNGKey(args.seed))
    figures = kernel_figures(prior, image, args.iterations, args.burn_in, args.seed)
    if args.json:
        print(json.dumps({k: figures[k] for k in ("iterations_per_s", "compile_seconds", "acceptance")}))
        return 0
    print(f"SceneRJMCMC on a {SHAPE[0]}x{SHAPE[1]} Figure-4-like scene (7 objects, noise sd 0.05), one chain, one core")
    print(f"  iterations/s      {figures['iterations_per_s']:10.0f}")
    print(f"  iterations/CPU-s  {figures['iterations_per_cpu_s']:10.0f}   (per second of this process's CPU time)")
    print(f"  compile seconds   {figures['compile_seconds']:10.2f}")
    print(f"  objects at end    {figures['num_objects']:10d}")
    for move, rate in figures["acceptance"].items():
        print(f"  acceptance {move:<14s} {rate:6.3f}")
    costs = move_costs(prior, image, figures["state"].z.scene, min(args.iterations, 2000), args.seed)
    print("cost of one call, each move alone (microseconds):")
    for move, us in costs.items():
        print(f"  {move:<16s} {us:10.1f}")
    for mh, sl in (("location", "slice_location"), ("resize", "slice_size"), ("rotate", "slice_angle")):
        print(f"  {sl} / {mh}: {costs[sl] / costs[mh]:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
