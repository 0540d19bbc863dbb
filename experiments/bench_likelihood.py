"""Benchmark: window-local likelihood changes against full re-renders (report §5).

A 256x256 grey image of 30 objects (circles and squares, capacity 64) is simulated; random
single-object moves (near and far translations, resizes, rotations) are evaluated and committed with a
Metropolis-style accept, once with ``model.window`` (``evaluate_change`` + ``commit``) and once by a
full re-render of the proposed scene, in the same process. Many moves run inside one ``jit`` as a
``lax.scan`` so that Python dispatch does not dominate. XLA is pinned to one thread; to hold the whole
process to one core (the per-core target), run it under ``taskset -c 0``.

    python -m experiments.bench_likelihood [--json] [--moves N] [--chains K]

``--json`` prints one line ``{"window_evals_per_s", "full_evals_per_s", "speedup", "compile_seconds"}``.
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
import jax.numpy as jnp  # noqa: E402

from model import window  # noqa: E402
from model.prior import ScenePrior, type_table  # noqa: E402
from model.scene import Scene  # noqa: E402
from model.shapes import circle, square  # noqa: E402
from model.simulate import paint, sample_appearance, sample_scene  # noqa: E402

SHAPE = (256, 256)
NUM_OBJECTS = 30
CAPACITY = 64


def bench_prior() -> ScenePrior:
    """Circles and squares of the report's Figure 4 sizes, capacity 64."""
    return ScenePrior(types=(circle(rate=3e-4, radius=(3, 15)), square(rate=2e-4, half_side=(3, 12))),
                      capacity=CAPACITY)


def random_move(key: jax.Array, prior: ScenePrior, scene: Scene, shape: tuple[int, int]) -> tuple[Scene, jax.Array]:
    """A random single-object change of an active slot: near/far translation, resize or rotation."""
    tab = type_table(prior)
    k_slot, k_type, k_a, k_b = jax.random.split(key, 4)
    slot = jax.random.randint(k_slot, (), 0, NUM_OBJECTS)
    which = jax.random.randint(k_type, (), 0, 4)
    kind = scene.kind[slot]
    h, w = shape
    step = jax.random.normal(k_a, (2,))
    far = jax.random.uniform(k_b, (2,)) * jnp.array([w, h], jnp.float32)
    x = jnp.where(which == 0, jnp.clip(scene.x[slot] + 2.0 * step[0], 0.0, w - 1e-3),
                  jnp.where(which == 1, far[0], scene.x[slot]))
    y = jnp.where(which == 0, jnp.clip(scene.y[slot] + 2.0 * step[1], 0.0, h - 1e-3),
                  jnp.where(which == 1, far[1], scene.y[slot]))
    lo, hi = jnp.asarray(tab["size_lo"])[kind], jnp.asarray(tab["size_hi"])[kind]
    size = jnp.where(which == 2, jnp.clip(scene.size[slot] * jnp.exp(0.1 * step[0]), lo, hi), scene.size[slot])
    period = jnp.asarray(tab["angle_period"])[kind]
    angle = jnp.where((which == 3) & (period > 0), jnp.mod(scene.angle[slot] + 0.3 * step[1], jnp.maximum(period, 1e-6)),
                      scene.angle[slot])
    new = scene._replace(x=scene.x.at[slot].set(x), y=scene.y.at[slot].set(y), size=scene.size.at[slot].set(size),
                         size2=scene.size2.at[slot].set(size), angle=scene.angle.at[slot].set(angle))
    return new, jnp.stack([slot, slot])


def make_runs(prior: ScenePrior, image: jax.Array):
    """Jitted ``(key, scene, cache, num_moves) -> (scene, cache, sum of deltas)`` for both engines."""
    shape = image.shape[:2]

    def window_step(carry, key):
        scene, cache = carry
        k_move, k_acc = jax.random.split(key)
        new, slots = random_move(k_move, prior, scene, shape)
        delta, update = window.evaluate_change(prior, image, scene, new, cache, slots)
        accept = jnp.log(jax.random.uniform(k_acc)) < delta
        scene = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, scene)
        return (scene, window.commit(cache, update, accept)), delta

    def full_step(carry, key):
        scene, cache = carry
        k_move, k_acc = jax.random.split(key)
        new, _ = random_move(k_move, prior, scene, shape)
        new_cache = window.init_cache(prior, new, image)
        delta = new_cache.log_likelihood - cache.log_likelihood
        accept = jnp.log(jax.random.uniform(k_acc)) < delta
        pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        return (jax.tree_util.tree_map(pick, new, scene), jax.tree_util.tree_map(pick, new_cache, cache)), delta

    def runner(step):
        def run(key, scene, cache, num_moves):
            (scene, cache), deltas = jax.lax.scan(step, (scene, cache), jax.random.split(key, num_moves))
            return scene, cache, jnp.sum(deltas)
        return jax.jit(run, static_argnums=3)

    return runner(window_step), runner(full_step)


def timed(fn, *args) -> tuple[float, object]:
    """Seconds of one call (result blocked on) and its result."""
    return timed_cpu(fn, *args)[::2]


def timed_cpu(fn, *args) -> tuple[float, float, object]:
    """Wall-clock and process CPU seconds of one call (result blocked on), and its result.

    On a shared machine the CPU seconds of this (single-threaded) process are the steadier figure.
    """
    start, cpu = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - start, time.process_time() - cpu, out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--moves", type=int, default=20000, help="window moves per timed run (default 20000)")
    parser.add_argument("--full-moves", type=int, default=200, help="full-render moves per timed run")
    parser.add_argument("--chains", type=int, default=8, help="chains in the vmap check (text mode)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    prior = bench_prior()
    key = jax.random.PRNGKey(args.seed)
    k_scene, k_colour, k_noise, k_win, k_full, k_vmap = jax.random.split(key, 6)
    scene = sample_scene(k_scene, prior, SHAPE)
    scene = scene._replace(active=jnp.arange(CAPACITY) < NUM_OBJECTS)
    image = paint(k_noise, prior, scene, sample_appearance(k_colour, CAPACITY), SHAPE, noise_sd=0.05)
    cache = window.init_cache(prior, scene, image)
    run_window, run_full = make_runs(prior, image)

    compile_start = time.perf_counter()
    run_window.lower(k_win, scene, cache, args.moves).compile()
    compile_seconds = time.perf_counter() - compile_start
    timed(run_window, k_win, scene, cache, args.moves)  # warm (allocations, caches)
    t_window, cpu_window, (w_scene, w_cache, _) = timed_cpu(run_window, k_win, scene, cache, args.moves)
    timed(run_full, k_full, scene, cache, args.full_moves)  # compile and warm
    t_full, _ = timed(run_full, k_full, scene, cache, args.full_moves)
    window_rate = args.moves / t_window
    full_rate = args.full_moves / t_full
    drift = float(jnp.abs(w_cache.log_likelihood - window.init_cache(prior, w_scene, image).log_likelihood))

    result = {"window_evals_per_s": round(window_rate, 1), "full_evals_per_s": round(full_rate, 1),
              "speedup": round(window_rate / full_rate, 1), "compile_seconds": round(compile_seconds, 2)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"image {SHAPE[0]}x{SHAPE[1]}, {NUM_OBJECTS} objects, capacity {CAPACITY}, "
          f"window {window.window_shape(prior, SHAPE)}")
    print(f"window engine : {window_rate:10.1f} evaluations/s  ({args.moves} moves in {t_window:.3f} s; "
          f"{args.moves / cpu_window:.1f}/s per CPU second)")
    print(f"full re-render: {full_rate:10.1f} evaluations/s  ({args.full_moves} moves in {t_full:.3f} s)")
    print(f"speedup       : {window_rate / full_rate:10.1f}x   compile {compile_seconds:.2f} s")
    print(f"cached log likelihood after {args.moves} commits vs fresh render: |diff| = {drift:.4f}")

    chains = args.chains
    keys = jax.random.split(k_vmap, chains)
    batch = lambda x: jnp.broadcast_to(x, (chains,) + x.shape)  # noqa: E731
    run_vmap = jax.jit(jax.vmap(lambda k, s, c: run_window.__wrapped__(k, s, c, args.moves // chains)))
    b_scene, b_cache = jax.tree_util.tree_map(batch, scene), jax.tree_util.tree_map(batch, cache)
    timed(run_vmap, keys, b_scene, b_cache)
    t_vmap, _ = timed(run_vmap, keys, b_scene, b_cache)
    print(f"vmap {chains} chains: {chains * (args.moves // chains) / t_vmap:10.1f} evaluations/s in total")
    return 0


if __name__ == "__main__":
    sys.exit(main())
