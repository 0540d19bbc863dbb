"""Run by ``tests/test_sharding.py`` in a fresh interpreter: a few frames of the flight filter, either
unsharded (``--devices 1``: ``flight_filter_init`` / ``flight_filter_step`` on one device) or with the
particles over ``K`` forced host devices (``kernels.sharding``), same seed; writes what the test compares
to an ``.npz``.

    python tests/sharded_flight_run.py --devices K OUT.npz

``XLA_FLAGS`` must be set before JAX is imported (the device count is fixed when the CPU backend starts),
which is why this is a separate process. The backend's optimisation level is lowered to cut compile
time; both arms compile under the same flags.
"""

from __future__ import annotations

import argparse
import os

PARSER = argparse.ArgumentParser()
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


def crop_flight(seed: int) -> np.ndarray:
    """Frames cut from a painted world moving (2, 1) px per frame, noise sd 0.02 (NumPy only: no compile)."""
    rng = np.random.default_rng(seed)
    world = np.full((80, 90), 0.3)
    rows, cols = np.mgrid[0:80, 0:90] + 0.5
    for _ in range(9):
        cx, cy, r = rng.uniform(5, 85), rng.uniform(5, 75), rng.uniform(4, 7)
        inside = (np.hypot(cols - cx, rows - cy) <= r) if rng.random() < 0.5 else (
            np.maximum(abs(cols - cx), abs(rows - cy)) <= 0.8 * r)
        world[inside] = rng.uniform(0.6, 0.9)
    frames = [world[10 + t:10 + t + SHAPE[0], 10 + 2 * t:10 + 2 * t + SHAPE[1]] for t in range(NUM_FRAMES)]
    return np.clip(np.stack(frames) + rng.normal(0, 0.02, (NUM_FRAMES,) + SHAPE), 0, 1).astype(np.float32)


def layout_error(num: int, num_devices: int) -> str:
    """``check_layout``'s message for ``num`` particles over ``num_devices`` devices ("" if none)."""
    try:
        check_layout(num, num_devices)
    except ValueError as err:
        return str(err)
    return ""


def main() -> None:
    prior = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))),
                       capacity=16)
    config = FlightFilterConfig(prior=prior, shape=SHAPE, capacity=16, initial_explore_steps=40, explore_steps=6,
                                max_stages=8)
    frames = crop_flight(3)
    key = jax.random.PRNGKey(5)
    if ARGS.devices == 1:
        init, step = flight_filter_init, flight_filter_step
    else:
        mesh = device_mesh(ARGS.devices)
        init = lambda k, c, n, f: sharded_flight_filter_init(k, c, n, f, mesh)  # noqa: E731
        step = lambda k, c, s, f: sharded_flight_filter_step(k, c, s, f, mesh)  # noqa: E731
    out: dict[str, list] = {name: [] for name in ("pose_mean", "ess", "num_stages", "resampled", "log_evidence",
                                                  "lag_poses", "log_weights", "active", "x")}
    state = None
    for t in range(NUM_FRAMES):
        k = jax.random.fold_in(key, t)
        state, info = (init(k, config, NUM_PARTICLES, jnp.asarray(frames[0])) if t == 0
                       else step(k, config, state, jnp.asarray(frames[t])))
        for name, value in (("pose_mean", info.pose_mean), ("ess", info.ess), ("num_stages", info.num_stages),
                            ("resampled", info.resampled), ("log_evidence", state.log_evidence),
                            ("lag_poses", state.particles.lag_poses), ("log_weights", state.log_weights),
                            ("active", state.particles.world.active), ("x", state.particles.world.x)):
            out[name].append(np.asarray(value))
    leaves = jax.tree_util.tree_leaves(state.particles) + [state.log_weights]
    # (leaf, device) -> rows held there
    shards = np.array([[s.data.shape[0], s.device.id] for leaf in leaves for s in leaf.addressable_shards])
    np.savez(ARGS.out, devices=len(jax.devices()), shards=shards, num_leaves=len(leaves),
             lag_frames_replicated=state.lag_frames.sharding.is_fully_replicated,
             indivisible_error=layout_error(10, 4), **{k: np.stack(v) for k, v in out.items()})


if __name__ == "__main__":
    main()
