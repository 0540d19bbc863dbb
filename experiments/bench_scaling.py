"""Benchmark: how the flight filter scales with the number of particles and of devices.

    python -m experiments.bench_scaling [--particles 32,64,...] [--devices 1,2,4] [--device-particles N]
                                        [--frames T] [--size S] [--json]

One small simulated flight (``S x S`` frames, default 48, ``T = 6`` frames, the default flight prior,
``skyscene track``'s filter configuration) is filtered

* with ``N`` = 32, 64, 128, 256, 512, 1024 particles on one device, and
* with ``--device-particles`` (256) particles over ``K`` = 1, 2, 4 devices (``kernels.sharding``; on a
  CPU host the devices are forced with ``XLA_FLAGS=--xla_force_host_platform_device_count=K``).

The device count of a JAX process is fixed when its backend starts, so every configuration runs in its
own fresh interpreter (this module re-executed with ``--worker``); that also makes each one's peak
resident memory its own. Printed per configuration:

* ``frames_per_s`` / ``ms_per_frame``: wall time of frames 2..T-1 (frame 0 is the initial exploration,
  frame 1 compiles the step), and ``frames_per_cpu_s`` (per second of the process's CPU time, all
  threads: the machine is shared, so wall time is noisy);
* ``us_per_particle_frame``: wall time per frame / N; constant or falling in ``N`` means time per frame
  grows at most linearly; the fitted exponent ``b`` of ``time ~ N^b`` over the sweep is reported with
  its standard error, for wall and for CPU time;
* ``stages_per_frame`` (the adaptive tempering's stages, each a reweighting and a resampling of cached
  increments), ``pose_steps_per_frame`` (the pose moves' renders per particle: the filter's fixed
  ``pose_budget``, so a frame renders ``N x (pose_budget + explore_steps x L)`` times however many stages
  it takes) and ``us_per_particle_stage``, wall time / (stages x N);
* ``bytes_per_particle``: the particle state pytree's bytes / N (every leaf of ``FlightParticles`` plus
  the log weight), and ``peak_rss_mb``, the worker's peak resident set size (JAX runtime and compiled
  code included; its slope over ``N`` is the marginal memory per particle);
* ``init_s`` (frame 0) and ``first_step_s`` (frame 1, compile included).

Forced host devices share the host's cores: with 2 cores, 4 devices cannot be faster than 1 -- the
device sweep then measures the sharding's overhead (collectives, partitioned compile), not a speed-up.

``--particle-chunk B`` overrides the filter's ``particle_chunk`` (0: ``vmap`` over all particles at
once, the layout before chunking, whose time per particle grew with ``N``). ``--no-pose-budget`` runs
``pose_steps`` pose moves after every stage instead (the layout before the budget: the frame's renders
then grow with its stage count, which rises with ``N``).

``--json`` prints one line ``{"particle_sweep": [...], "device_sweep": [...], "time_exponent",
"time_exponent_se", "cpu_time_exponent", "cpu_time_exponent_se", "host"}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULT_PARTICLES = (32, 64, 128, 256, 512, 1024)
DEFAULT_DEVICES = (1, 2, 4)
COLUMNS = (("particles", "N", "d"), ("devices", "K", "d"), ("frames_per_s", "frames/s", ".2f"),
           ("ms_per_frame", "ms/frame", ".0f"), ("us_per_particle_frame", "us/(N frame)", ".0f"),
           ("frames_per_cpu_s", "frames/cpu-s", ".2f"), ("stages_per_frame", "stages/frame", ".1f"),
           ("pose_steps_per_frame", "pose/frame", ".1f"),
           ("us_per_particle_stage", "us/(N stage)", ".0f"), ("bytes_per_particle", "B/particle", ".0f"),
           ("peak_rss_mb", "peak RSS MB", ".0f"), ("init_s", "frame0 s", ".1f"), ("first_step_s", "frame1 s", ".1f"))


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}")
    return values


# ------------------------------------------------------------------------------------------------
# one configuration (a fresh interpreter)
# ------------------------------------------------------------------------------------------------
def particle_state_bytes(state) -> int:
    """Bytes of the particles' pytree and their log weights (what grows with N)."""
    import jax

    leaves = jax.tree_util.tree_leaves(state.particles) + [state.log_weights]
    return int(sum(leaf.size * leaf.dtype.itemsize for leaf in leaves))


def run_worker(frames_path: str, num_particles: int, num_devices: int, capacity: int, seed: int,
               particle_chunk: int | None = None, pose_budget: bool = True) -> dict:
    """Filter the saved frames with ``num_particles`` over ``num_devices`` and time it (``particle_chunk``
    overrides the filter's, ``FlightFilterConfig.particle_chunk``; 0 vmaps all particles at once;
    ``pose_budget=False`` runs ``pose_steps`` pose moves after every stage)."""
    import dataclasses

    import resource

    import jax
    import jax.numpy as jnp

    from experiments.simulate_flight import default_flight_prior
    from experiments.track import filter_config, particle_layout

    frames = np.load(frames_path)
    config = filter_config(default_flight_prior(), tuple(int(v) for v in frames.shape[1:3]), capacity)
    if particle_chunk is not None:
        config = dataclasses.replace(config, particle_chunk=particle_chunk)
    if not pose_budget:
        config = dataclasses.replace(config, pose_budget=None)
    init, step, _ = particle_layout(num_particles, num_devices)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    state, info = init(jax.random.fold_in(key, 0), config, num_particles, jnp.asarray(frames[0]))
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    wall, cpu, stages, pose_steps = [], [], [], []
    for t in range(1, len(frames)):
        t0, c0 = time.perf_counter(), time.process_time()
        state, info = step(jax.random.fold_in(key, t), config, state, jnp.asarray(frames[t]))
        jax.block_until_ready((state, info))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        stages.append(int(info.num_stages))
        pose_steps.append(int(info.pose_steps))
    timed_wall, timed_cpu = sum(wall[1:]), sum(cpu[1:])
    frames_timed = len(wall) - 1
    rows = sorted({s.data.shape[0] for s in state.log_weights.addressable_shards})
    state_bytes = particle_state_bytes(state)
    return {
        "particles": num_particles, "devices": num_devices, "jax_devices": len(jax.devices()),
        "particle_chunk": config.particle_chunk,
        "particles_per_device": rows, "frames_timed": frames_timed,
        "frames_per_s": frames_timed / max(timed_wall, 1e-9), "ms_per_frame": 1e3 * timed_wall / frames_timed,
        "us_per_particle_frame": 1e6 * timed_wall / frames_timed / num_particles,
        "frames_per_cpu_s": frames_timed / max(timed_cpu, 1e-9),
        "stages_per_frame": float(np.mean(stages[1:])), "pose_steps_per_frame": float(np.mean(pose_steps[1:])),
        "us_per_particle_stage": 1e6 * timed_wall / sum(stages[1:]) / num_particles,
        "state_bytes": state_bytes, "bytes_per_particle": state_bytes / num_particles,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "init_s": init_s, "first_step_s": wall[0], "min_ess_frac": float(info.ess) / num_particles,
    }


def _spawn(frames_path: Path, num_particles: int, num_devices: int, capacity: int, seed: int,
           particle_chunk: int | None, pose_budget: bool = True) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    if num_devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={num_devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    cmd = [sys.executable, "-m", "experiments.bench_scaling", "--worker", str(frames_path), "--particles",
           str(num_particles), "--devices", str(num_devices), "--capacity", str(capacity), "--seed", str(seed)]
    if particle_chunk is not None:
        cmd += ["--particle-chunk", str(particle_chunk)]
    if not pose_budget:
        cmd.append("--no-pose-budget")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"worker N={num_particles} K={num_devices} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------
# the sweep
# ------------------------------------------------------------------------------------------------
def time_exponent(rows: list[dict], column: str = "ms_per_frame") -> tuple[float, float]:
    """Least-squares slope ``b`` of ``log(column)`` on ``log N`` (``b <= 1``: at most linear) and its
    standard error (residual scatter, ``nan`` with fewer than four rows)."""
    if len(rows) < 2:
        return math.nan, math.nan
    n = np.log([r["particles"] for r in rows])
    t = np.log([r[column] for r in rows])
    if len(rows) < 4:
        return float(np.polyfit(n, t, 1)[0]), math.nan
    coef, cov = np.polyfit(n, t, 1, cov=True)
    return float(coef[0]), float(math.sqrt(cov[0, 0]))


def format_table(rows: list[dict]) -> str:
    """The rows as a fixed-width text table (``COLUMNS``)."""
    head = "".join(f"{title:>14}" for _, title, _ in COLUMNS)
    lines = [head]
    for r in rows:
        lines.append("".join(f"{format(r[name], fmt):>14}" for name, _, fmt in COLUMNS))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=_int_list, default=DEFAULT_PARTICLES,
                        help="particle counts of the one-device sweep (default 32,...,1024)")
    parser.add_argument("--devices", type=_int_list, default=DEFAULT_DEVICES, help="device counts (default 1,2,4)")
    parser.add_argument("--device-particles", type=int, default=256, help="particles of the device sweep (default 256)")
    parser.add_argument("--frames", type=int, default=6, help="frames of the flight (default 6; >= 3)")
    parser.add_argument("--size", type=int, default=48, help="frame side in pixels (default 48)")
    parser.add_argument("--capacity", type=int, default=48, help="world slots per particle (default 48, as track)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--particle-chunk", type=int, default=None, metavar="B",
                        help="particles per vmapped chunk (default: the filter's; 0: all at once, the old layout)")
    parser.add_argument("--no-pose-budget", action="store_true",
                        help="pose moves after every stage (the layout before the per-frame pose budget)")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--worker", metavar="FRAMES.npy", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        row = run_worker(args.worker, args.particles[0], args.devices[0], args.capacity, args.seed, args.particle_chunk,
                         not args.no_pose_budget)
        print(json.dumps(row))
        return 0
    if args.frames < 3:
        parser.error("--frames must be >= 3 (frame 0 explores, frame 1 compiles, the rest are timed)")
    bad = [k for k in args.devices if args.device_particles % k]
    if bad:
        parser.error(f"--device-particles {args.device_particles} is not a multiple of device count(s) {bad}")

    import jax

    from experiments.simulate_flight import default_flight_prior
    from model.flight import simulate_flight

    flight = simulate_flight(jax.random.PRNGKey(1000 + args.seed), default_flight_prior(), (args.size, args.size),
                             args.frames)
    configs = [(n, 1) for n in args.particles] + [(args.device_particles, k) for k in args.devices
                                                  if (args.device_particles, k) not in [(n, 1) for n in args.particles]]
    results: dict[tuple[int, int], dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.npy"
        np.save(path, flight.frames)
        for n, k in configs:
            start = time.perf_counter()
            results[(n, k)] = _spawn(path, n, k, args.capacity, args.seed, args.particle_chunk, not args.no_pose_budget)
            print(f"N={n} K={k}: {results[(n, k)]['frames_per_s']:.2f} frames/s "
                  f"({time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)
    particle_rows = [results[(n, 1)] for n in args.particles]
    device_rows = [results[(args.device_particles, k)] for k in args.devices]
    exponent, exponent_se = time_exponent(particle_rows)
    cpu_exponent, cpu_exponent_se = time_exponent([dict(r, cpu_ms=1e3 / r["frames_per_cpu_s"]) for r in particle_rows],
                                                  "cpu_ms")
    host = {"cpus": os.cpu_count(), "load_average": os.getloadavg()[0], "frame_size": args.size,
            "frames": args.frames, "capacity": args.capacity}
    if len(particle_rows) > 1:
        first, last = particle_rows[0], particle_rows[-1]
        host["rss_mb_per_1000_particles"] = (1000.0 * (last["peak_rss_mb"] - first["peak_rss_mb"])
                                             / (last["particles"] - first["particles"]))
    if args.json:
        print(json.dumps({"particle_sweep": particle_rows, "device_sweep": device_rows, "time_exponent": exponent,
                          "time_exponent_se": exponent_se, "cpu_time_exponent": cpu_exponent,
                          "cpu_time_exponent_se": cpu_exponent_se, "host": host}))
        return 0
    print(f"flight filter, {args.frames} frames of {args.size}x{args.size}, capacity {args.capacity}; "
          f"{host['cpus']} CPUs, load average {host['load_average']:.1f}")
    print("\nparticles (one device):")
    print(format_table(particle_rows))
    if math.isnan(exponent):  # one particle count: no slope to fit, so no verdict
        print("time per frame ~ N^b: needs at least two particle counts (--particles)")
    else:
        linear = "at most" if exponent <= 1.0 else ("linear within" if exponent - exponent_se <= 1.0 else "worse than")
        print(f"time per frame ~ N^{exponent:.2f} +- {exponent_se:.2f} (wall; CPU time ~ N^{cpu_exponent:.2f} +- "
              f"{cpu_exponent_se:.2f}) over N = {args.particles[0]}..{args.particles[-1]} ({linear} linear)")
    if "rss_mb_per_1000_particles" in host:
        print(f"peak RSS grows {host['rss_mb_per_1000_particles']:.1f} MB per 1000 particles")
    print(f"\ndevices ({args.device_particles} particles; forced host devices share the {host['cpus']} CPUs):")
    print(format_table(device_rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
