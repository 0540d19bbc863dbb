"""Run by ``tests/test_sharding.py`` in a fresh interpreter, because the host's device count is fixed by
``XLA_FLAGS`` when JAX's CPU backend starts (a pytest worker has started it already). Writes what the
test compares to an ``.npz``:

    python tests/sharding_worker.py flight --devices K OUT.npz   # a few frames of the flight filter,
        unsharded (K = 1: flight_filter_init / flight_filter_step) or over K forced host devices
    python tests/sharding_worker.py detect --devices K OUT.npz   # the detector's vectorised chains,
        on one device and over K devices, in this one process
    python tests/sharding_worker.py distributed --devices K OUT.npz   # one process of a jax.distributed
        run (coordinator on localhost) with K local devices: the global mesh, replicated and sharded
        inputs, a reduction across processes, host copies

The backend's optimisation level is lowered to cut compile time; every arm compiles under the same flags.
"""

from __future__ import annotations

import argparse
import os

PARSER = argparse.ArgumentParser()
PARSER.add_argument("mode", choices=("flight", "detect", "distributed"))
PARSER.add_argument("--devices", type=int, required=True)
PARSER.add_argument("out")
ARGS = PARSER.parse_args()
os.environ["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={ARGS.devices}"
                           " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from kernels.flight_filter import FlightFilterConfig, flight_filter_init, flight_filter_step  # noqa: E402
from kernels.sharding import check_layout, device_mesh, sharded_flight_filter_init, sharded_flight_filter_step  # noqa: E402
from model.prior import ScenePrior  # noqa: E402
from model.shapes import circle, square  # noqa: E402

SHAPE = (48, 48)
NUM_PARTICLES = 8
NUM_FRAMES = 4
NOISE_SD = 0.02


def crop_flight(seed: int) -> np.ndarray:
    """Frames cut from a painted world moving (2, 1) px per frame, noise sd NOISE_SD (NumPy only: no compile)."""
    rng = np.random.default_rng(seed)
    world = np.full((80, 90), 0.3)
    rows, cols = np.mgrid[0:80, 0:90] + 0.5
    for _ in range(9):
        cx, cy, r = rng.uniform(5, 85), rng.uniform(5, 75), rng.uniform(4, 7)
        inside = (np.hypot(cols - cx, rows - cy) <= r) if rng.random() < 0.5 else (
            np.maximum(abs(cols - cx), abs(rows - cy)) <= 0.8 * r)
        world[inside] = rng.uniform(0.6, 0.9)
    frames = [world[10 + t:10 + t + SHAPE[0], 10 + 2 * t:10 + 2 * t + SHAPE[1]] for t in range(NUM_FRAMES)]
    return np.clip(np.stack(frames) + rng.normal(0, NOISE_SD, (NUM_FRAMES,) + SHAPE), 0, 1).astype(np.float32)


def layout_error(num: int, num_devices: int) -> str:
    """``check_layout``'s message for ``num`` particles over ``num_devices`` devices ("" if none)."""
    try:
        check_layout(num, num_devices)
    except ValueError as err:
        return str(err)
    return ""


def flight() -> None:
    prior = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))),
                       capacity=16)
    # Frames >= 1 reweight in one step and always resample (temper=False, resample_threshold=1): the
    # adaptive tempering's bisection is discontinuous in the ESS it compares (a comparison flipped by
    # float32 rounding moves the temperature by room / 2^k), so with it the two layouts' paths drift
    # apart after a few frames (the same distribution, not the same draws; kernels.sharding docstring).
    # Frame 0 runs the tempered SMC sampler (initial_smc), resampling at every stage at ESS ~ N/2, so
    # ancestors are drawn across shards. Resampling, the MCMC moves and every reduction are exercised.
    # Particles are rendered and moved 4 at a time (particle_chunk): two chunks, each spanning all four
    # devices (kernels.flight_filter.map_particles), so the chunked loop is checked under sharding too.
    config = FlightFilterConfig(prior=prior, shape=SHAPE, capacity=16, initial_explore_steps=40, explore_steps=6,
                                max_stages=8, temper=False, resample_threshold=1.0, initial_smc=True,
                                particle_chunk=4)
    frames = crop_flight(3)
    key = jax.random.PRNGKey(5)
    if ARGS.devices == 1:
        init, step = flight_filter_init, flight_filter_step
    else:
        mesh = device_mesh(ARGS.devices)
        init = lambda k, c, n, f: sharded_flight_filter_init(k, c, n, f, mesh)  # noqa: E731
        step = lambda k, c, s, f: sharded_flight_filter_step(k, c, s, f, mesh)  # noqa: E731
    out: dict[str, list] = {name: [] for name in ("pose_mean", "pose_sd", "ess", "num_stages", "resampled",
                                                  "log_evidence", "lag_poses", "log_weights", "active", "x")}
    state = None
    for t in range(NUM_FRAMES):
        k = jax.random.fold_in(key, t)
        state, info = (init(k, config, NUM_PARTICLES, jnp.asarray(frames[0])) if t == 0
                       else step(k, config, state, jnp.asarray(frames[t])))
        for name, value in (("pose_mean", info.pose_mean), ("pose_sd", info.pose_sd), ("ess", info.ess),
                            ("num_stages", info.num_stages), ("resampled", info.resampled), ("log_evidence", state.log_evidence),
                            ("lag_poses", state.particles.lag_poses), ("log_weights", state.log_weights),
                            ("active", state.particles.world.active), ("x", state.particles.world.x)):
            out[name].append(np.asarray(value))
    leaves = jax.tree_util.tree_leaves(state.particles) + [state.log_weights]
    # (leaf, device) -> rows held there
    shards = np.array([[s.data.shape[0], s.device.id] for leaf in leaves for s in leaf.addressable_shards])
    np.savez(ARGS.out, devices=len(jax.devices()), shards=shards, num_leaves=len(leaves),
             lag_frames_replicated=state.lag_frames.sharding.is_fully_replicated,
             indivisible_error=layout_error(10, 4), **{k: np.stack(v) for k, v in out.items()})


def detect() -> None:
    """The same seed on one device and with the chains over all devices: samples, extra fields, layout."""
    from experiments import detect as detect_command
    from scene_cases import disc_and_square_image

    image = disc_and_square_image(24, disc=(8, 9, 4.0), square=(17, 16, 3))
    prepared, prior = detect_command.prepare(image)
    options = dict(seed=3, chains=ARGS.devices, warmup=8, draws=6, moves={"location": 1.0, "resize": 1.0})
    runs = [detect_command.sample(prepared, prior, devices=k, **options) for k in (1, ARGS.devices)]
    (s1, s4), (e1, e4) = ([m.get_samples(group_by_chain=True) for m in runs],
                          [m.get_extra_fields(group_by_chain=True) for m in runs])
    chain_leaves = {"scene_x": runs[1].last_state.z.scene.x, "owner": runs[1].last_state.z.cache.owner,
                    "rng_key": runs[1].last_state.rng_key, "samples_x": s4["x"]}
    np.savez(ARGS.out, devices=len(jax.devices()),
             max_sample_diff=max(float(np.max(np.abs(np.asarray(s1[k], float) - np.asarray(s4[k], float)))) for k in s1),
             extra_equal=all(np.array_equal(np.asarray(e1[k]), np.asarray(e4[k])) for k in e1),
             **{f"rows_{name}": np.array(sorted((s.data.shape[0], s.device.id) for s in leaf.addressable_shards))
                for name, leaf in chain_leaves.items()})


def distributed() -> None:
    """One of the processes of a ``jax.distributed`` run (coordinator, count and index from the
    environment), with ``--devices`` local devices: a global mesh, a sharded and a replicated input,
    a jitted reduction across processes, host copies."""
    from kernels.sharding import host_copy, initialize_distributed, replicate, shard_leading_axis

    index, count = initialize_distributed()
    mesh = device_mesh()
    x = shard_leading_axis(np.arange(4 * mesh.size, dtype=np.float32).reshape(mesh.size, 4), mesh)
    frame = replicate(np.ones((3, 5), np.float32), mesh)
    total = jax.jit(lambda a, f: a.sum(axis=1) * f.sum())(x, frame)
    np.savez(ARGS.out, index=index, count=count, mesh_size=mesh.size, frame_replicated=frame.sharding.is_fully_replicated,
             x_rows=np.array(sorted(s.data.shape[0] for s in x.addressable_shards)), total=host_copy(total))
    jax.distributed.shutdown()


if __name__ == "__main__":
    {"flight": flight, "detect": detect, "distributed": distributed}[ARGS.mode]()
