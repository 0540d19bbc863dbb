"""``skyscene simulate flight``: a synthetic flight over a static world, with the ground truth.

    skyscene simulate flight --seed S --frames T --out DIR [--height H --width W] [--prior PRIOR.toml]

writes into ``DIR``:

* ``frame_000.png``, ``frame_001.png``, ... (8-bit grey) and ``frames.npy`` (``(T, H, W)`` float32 in
  [0, 1], the exact values; the PNGs are rounded to 8 bits);
* ``truth.json``: ``{"width", "height", "num_frames", "seed", "noise_sd", "world_box",
  "poses": [{"index", "x", "y", "heading", "vx", "vy", "omega"}],
  "objects": [{"type", "x", "y", "size", "angle", ["size2"], "depth", "colour", "visible_frames"}],
  "dynamics": {...}}`` -- poses per DESIGN.md ("Flight frames and poses", frame 0 at ``(W/2, H/2, 0)``),
  objects in world coordinates (``size2`` only for two-size types; ``visible_frames`` lists the frames
  whose footprint holds the object's centre);
* ``world.png``: the world with every frame's footprint and the trajectory.

The default prior holds circles of radius 3-8 and squares of half side 3-6 at about 6 objects per
96 x 96 frame; ``--prior`` takes a TOML prior (``ScenePrior.from_toml``) without an intensity map.
"""

from __future__ import annotations

import argparse
from functools import lru_cache

import numpy as np

from experiments.cli_support import (UserError, add_common_options, atomic_path, load_prior_or_fail, output_folder,
                                     positive_float, positive_int, save_figure, write_json)
from experiments.truth_io import object_order, truth_objects

MIN_SIDE = 16
MAX_FRAMES = 10_000


@lru_cache(maxsize=1)
def default_flight_prior():
    """The default world prior of simulated flights (one shared instance: jitted code keys on it)."""
    from model.prior import ScenePrior
    from model.shapes import circle, square

    return ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))),
                      capacity=64)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``skyscene simulate flight``."""
    parser.add_argument("--frames", type=positive_int, default=30, metavar="T", help="number of frames (default 30)")
    parser.add_argument("--height", type=positive_int, default=96, help="frame height in pixels (default 96)")
    parser.add_argument("--width", type=positive_int, default=96, help="frame width in pixels (default 96)")
    parser.add_argument("--noise-sd", type=positive_float, default=0.02, help="pixel noise sd (default 0.02)")
    parser.add_argument("--prior", metavar="TOML", help="scene prior file (default: circles and squares)")
    add_common_options(parser, default_out="flight")


def _validate(args: argparse.Namespace):
    if args.frames > MAX_FRAMES:
        raise UserError(f"--frames must be at most {MAX_FRAMES}, got {args.frames}")
    if args.height < MIN_SIDE or args.width < MIN_SIDE:
        raise UserError(f"frames must be at least {MIN_SIDE} x {MIN_SIDE} pixels, got {args.height} x {args.width}")
    prior = load_prior_or_fail(args.prior) if args.prior else default_flight_prior()
    if prior.intensity is not None:
        raise UserError("the prior must not have an intensity map: a flight's world is larger than a frame")
    out = output_folder(args.out)
    return prior, out


def object_records(prior, flight, shape) -> list[dict]:
    """The world's active objects as truth.json records (world coordinates)."""
    import jax
    import jax.numpy as jnp

    from model.flight import Pose, world_visibility

    world = flight.world
    poses = Pose(*(jnp.asarray(flight.poses[:, i], jnp.float32) for i in range(3)))
    seen = np.asarray(jax.jit(world_visibility, static_argnums=1)(poses, tuple(shape), world.x, world.y))  # (T, C)
    records = truth_objects(prior, world, np.asarray(flight.appearance.colours))
    for rec, i in zip(records, object_order(world)):
        rec["visible_frames"] = [int(t) for t in np.flatnonzero(seen[:, i])]
    return records


def world_figure(prior, flight, shape):
    """The world painted at one pixel per world pixel, every frame's footprint, and the trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.flight import paint_world

    x0, y0, x1, y1 = flight.world_box
    picture = np.asarray(paint_world(prior, flight.world, flight.appearance, tuple(int(v) for v in flight.world_box)))
    picture = picture[..., 0]
    h, w = shape
    fig, ax = plt.subplots(figsize=(7, 7 * (y1 - y0) / max(x1 - x0, 1)))
    ax.imshow(picture, cmap="gray", vmin=0, vmax=1, extent=(x0, x1, y1, y0), interpolation="nearest")
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h], [0, 0]], np.float64) - [w / 2, h / 2]
    for t, (x, y, a) in enumerate(flight.poses):
        c, s = np.cos(a), np.sin(a)
        fx = x + c * corners[:, 0] - s * corners[:, 1]
        fy = y + s * corners[:, 0] + c * corners[:, 1]
        last = t in (0, len(flight.poses) - 1)
        ax.plot(fx, fy, color="tab:orange" if last else "tab:blue", lw=1.2 if last else 0.4, alpha=0.9 if last else 0.4)
    ax.plot(flight.poses[:, 0], flight.poses[:, 1], "-o", color="tab:red", ms=2, lw=1, label="trajectory")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)
    ax.set_xlabel("world x (pixels)")
    ax.set_ylabel("world y (pixels)")
    ax.set_title(f"world and {len(flight.poses)} frame footprints (first/last in orange)")
    ax.legend(loc="lower right", fontsize=8)
    return fig


def run(args: argparse.Namespace) -> int:
    """Simulate the flight and write its files (module docstring)."""
    prior, out = _validate(args)

    import jax
    from PIL import Image
    from tqdm import tqdm

    from model.flight import FlightDynamics, simulate_flight
    from model.scene import capacity_of

    shape = (args.height, args.width)
    dynamics = FlightDynamics()
    flight = simulate_flight(jax.random.PRNGKey(args.seed), prior, shape, args.frames, dynamics, args.noise_sd)
    num_objects = int(np.asarray(flight.world.active).sum())
    if num_objects >= capacity_of(flight.world):
        raise UserError(f"the world filled all {num_objects} object slots; raise capacity in the prior")
    out.mkdir(parents=True, exist_ok=True)
    for t in tqdm(range(args.frames), desc="frames", unit="frame"):
        path = out / f"frame_{t:03d}.png"
        with atomic_path(path) as tmp:
            Image.fromarray(np.round(flight.frames[t] * 255).astype(np.uint8)).save(tmp, format="PNG")
    with atomic_path(out / "frames.npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, flight.frames)
    truth = {
        "width": args.width, "height": args.height, "num_frames": args.frames, "seed": args.seed,
        "noise_sd": args.noise_sd, "world_box": list(flight.world_box),
        "background_colour": [float(c) for c in np.asarray(flight.appearance.background)],
        "dynamics": {"position_sd": dynamics.position_sd, "heading_sd": dynamics.heading_sd,
                     "velocity_sd": dynamics.velocity_sd, "turn_sd": dynamics.turn_sd},
        "poses": [{"index": t, "x": float(p[0]), "y": float(p[1]), "heading": float(p[2]),
                   "vx": float(v[0]), "vy": float(v[1]), "omega": float(v[2])}
                  for t, (p, v) in enumerate(zip(flight.poses, flight.velocities))],
        "objects": object_records(prior, flight, shape),
    }
    write_json(out / "truth.json", truth)
    save_figure(world_figure(prior, flight, shape), out / "world.png", dpi=110, bbox_inches="tight")
    print(f"wrote {args.frames} frames, frames.npy, truth.json ({num_objects} objects) and world.png to {out}")
    return 0
