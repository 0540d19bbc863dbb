"""``skyscene track``: the aircraft's pose and the world's objects over a frame sequence.

    skyscene track FRAMES... [--particles N] [--seed S] [--truth truth.json] [--prior PRIOR.toml]
                   [--checkpoint-every K] [--resume DIR] [--devices K] [--landing-radius R]
                   [--landing-margin M] [--no-final-rejuvenation] --out DIR

``FRAMES`` are image files taken in name order, or one ``.npy`` of shape ``(T, H, W)``; at least two
frames of one size. The Rao-Blackwellised flight filter (``kernels.flight_filter``) runs frame by
frame with keys ``fold_in(PRNGKey(seed), t)``; after the last frame the map is rejuvenated against all
frames (``kernels.map_smoothing.rejuvenate_map``: ``REJUVENATION_STEPS`` reversible-jump steps on
``REJUVENATION_PARTICLES`` particles drawn from the final population, every object movable, each
particle's own pose path; a resample-move step for the final filtering target, so the map and the
landing decision summarise those particles), unless ``--no-final-rejuvenation``. With ``--final-map
mosaic`` (``FINAL_MAP``) the pass starts instead from a map re-detected on the flight's mosaic at a
re-fitted path (``experiments.mosaic_remap``: the map then targets its posterior given that path; the
track's poses stay the filter's). Writes into ``DIR``:

* ``track.json`` (DESIGN.md): ``{"frames": [{"index", "x", "y", "heading", "x_sd", "y_sd",
  "heading_sd", "ess", "log_evidence_increment", "resampled"}], "log_evidence", "map": {"objects":
  [...]}, "landing": {...}}`` -- pose moments are the particles' weighted mean and sd; map objects are in
  world coordinates with ``detections.json``'s fields (``kernels.detection_summary`` over the particles'
  objects that own at least one pixel); ``landing`` is the crash-landing decision at the last frame
  (``kernels.landing``, ``landing_record``): the disc of radius ``--landing-radius`` minimising the
  posterior expected cost, ``{"frame", "x", "y", "frame_x", "frame_y", "radius", "margin",
  "expected_cost", "obstacle_probability", "cvar", "cvar_alpha", "aggregate", "risk_averse": {"x", "y",
  "frame_x", "frame_y", "expected_cost", "obstacle_probability", "cvar"}, "costs": {...}}`` with ``x, y``
  in world coordinates (through the weighted mean pose), ``frame_x, frame_y`` in the last frame's pixel
  coordinates, and ``risk_averse`` the disc minimising CVaR at ``cvar_alpha``; the costs come from the
  ``[landing]`` table of ``--prior`` (``model.landing_costs``) or ``default_landing_costs()``;
* ``trajectory.png`` (estimated path with +-2 sd, against the truth when ``--truth`` is given),
  ``diagnostics.png`` (ESS/N and log-evidence increments per frame), ``map.png`` (the detections in the
  world with the frame footprints and the landing discs), ``landing.png`` (the last frame, the
  posterior expected cost map and the candidates' obstacle probability, with both chosen discs);
* with ``--checkpoint-every K``: ``checkpoint.npz`` (the filter state and the frames' records so far,
  written atomically every K frames). ``--resume DIR`` continues from ``DIR/checkpoint.npz`` and gives
  the same track as an uninterrupted run with the same seed (the state is saved exactly and every
  frame's key depends on the seed and the frame index only).

``--devices K`` lays the particles over a mesh of ``K`` local devices (``kernels.sharding``: ``N / K``
particles per device, resampling across devices by XLA's collectives; ``N`` must be a multiple of ``K``).
On a CPU host, ``XLA_FLAGS=--xla_force_host_platform_device_count=K`` splits it into ``K`` devices.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from experiments.cli_support import (UserError, add_common_options, atomic_path, load_prior_or_fail, non_negative_int,
                                     output_folder, positive_float, positive_int, save_figure, write_json)

CHECKPOINT = "checkpoint.npz"
CHECKPOINT_VERSION = 1
LANDING_ALPHA = 0.9
REJUVENATION_STEPS = 800
"""Steps of the final map rejuvenation (``kernels.map_smoothing.rejuvenate_map``)."""
REJUVENATION_PARTICLES = 4
"""Particles it draws from the final population and moves."""
FINAL_MAP = "mosaic"
"""The final stage's default (``--final-map``): ``"mosaic"``, the map re-detected on the flight's mosaic and the
path re-fitted before the pass (``experiments.mosaic_remap``, measured there), or ``"pass"``, the pass alone
from the filter's particles."""
FINAL_REJUVENATION_KEY = 2**30 + 1
"""``fold_in`` index of its key (frames use ``0 .. T-1``, frame 0's preparation ``2**30``)."""
PATH_BLOCK = 32
"""The particles' pose paths are kept in multiples of this many frames (``pose_path_length``)."""


def pose_path_length(num_frames: int) -> int:
    """Rows of the particles' pose paths for a run of ``num_frames``: rounded up to ``PATH_BLOCK``, so
    runs of nearby lengths (a run and its resumption with more frames) share the compiled filter step."""
    return PATH_BLOCK * max(1, -(-num_frames // PATH_BLOCK))


def default_landing_costs():
    """Crash-landing costs for the simulated flights' prior: squares are houses (10), circles trees (3),
    open ground 0, never-seen ground 4 (``model.landing_costs``)."""
    from model.landing_costs import LandingCosts

    return LandingCosts(types={"square": 10.0, "circle": 3.0}, obstacle=10.0, background=0.0, unknown=4.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``skyscene track``."""
    parser.add_argument("frames", nargs="+", metavar="FRAMES", help="frame images (name order) or one (T, H, W) .npy")
    parser.add_argument("--particles", type=positive_int, default=128, help="number of particles (default 128)")
    parser.add_argument("--truth", metavar="JSON", help="truth.json of a simulated flight (for the plots)")
    parser.add_argument("--prior", metavar="TOML", help="scene prior file (default: the simulated flights' prior)")
    parser.add_argument("--capacity", type=positive_int, default=48, help="world object slots per particle (default 48)")
    parser.add_argument("--checkpoint-every", type=positive_int, metavar="K", help="save the filter state every K frames")
    parser.add_argument("--resume", metavar="DIR", help="continue from DIR/checkpoint.npz")
    parser.add_argument("--devices", type=positive_int, default=1, metavar="K",
                        help="lay the particles over K local devices (default 1; N must be a multiple of K)")
    parser.add_argument("--frame0-chains", type=non_negative_int, default=8, metavar="K",
                        help="map frame 0 with K chains of the scene kernel before filtering (default 8; 0: start "
                             "from the image-fitted candidates, which skips the kernel's compilation)")
    parser.add_argument("--landing-radius", type=positive_float, default=6.0, metavar="R",
                        help="radius in pixels of the crash-landing disc (default 6)")
    parser.add_argument("--landing-margin", type=non_negative_int, default=0, metavar="M",
                        help="also consider landing up to M pixels beyond the last frame's edges (default 0)")
    parser.add_argument("--no-final-rejuvenation", action="store_true",
                        help="map from the filter's last particles as they stand, without the final map "
                             "rejuvenation against all frames (kernels.map_smoothing)")
    parser.add_argument("--final-map", choices=("mosaic", "pass"), default=FINAL_MAP,
                        help="the final map stage: 'mosaic' (re-detect the map on the flight's mosaic, re-fit the path "
                             "to it, then the pass; experiments.mosaic_remap) or 'pass' (the pass alone from the "
                             f"filter's particles); default {FINAL_MAP}")
    add_common_options(parser, default_out="track")


# ------------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------------
def read_frames(paths: list[str]) -> np.ndarray:
    """``(T, H, W[, 3])`` float32 frames in [0, 1] from image files (sorted by name) or one ``.npy``."""
    from experiments.image_io import read_image, read_npy, validate_image

    if len(paths) == 1 and paths[0].lower().endswith(".npy"):
        path = Path(paths[0])
        if not path.exists():
            raise UserError(f"frames file {paths[0]!r} does not exist")
        array = read_npy(path)
        if array.ndim not in (3, 4):
            raise UserError(f"frames file {paths[0]!r} must hold an array of shape (T, H, W), got {array.shape}")
        frames = [validate_image(array[t], source=f"{paths[0]}[{t}]") for t in range(array.shape[0])]
    else:
        frames = [read_image(p) for p in sorted(paths, key=lambda p: Path(p).name)]
    if len(frames) < 2:
        raise UserError(f"need at least two frames to track, got {len(frames)}")
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise UserError(f"frames have different sizes: {sorted(shapes)}")
    if frames[0].shape[0] < 16 or frames[0].shape[1] < 16:
        raise UserError(f"frames must be at least 16 x 16 pixels, got {frames[0].shape[0]} x {frames[0].shape[1]}")
    return np.stack(frames).astype(np.float32)


def read_truth(path: str, num_frames: int) -> dict:
    """A simulated flight's truth.json (poses, objects), checked against the number of frames."""
    try:
        truth = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"truth file {path!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"truth file {path!r} cannot be read: {getattr(err, 'strerror', None) or err}") from None
    except json.JSONDecodeError as err:
        raise UserError(f"truth file {path!r} is not valid JSON: {err.msg} (line {err.lineno})") from None
    poses = truth.get("poses") if isinstance(truth, dict) else None
    if not isinstance(poses, list) or not all(isinstance(p, dict) and {"x", "y", "heading"} <= set(p) for p in poses):
        raise UserError(f"truth file {path!r} needs a 'poses' list of {{x, y, heading}}")
    if len(poses) < num_frames:
        raise UserError(f"truth file {path!r} has {len(poses)} poses for {num_frames} frames")
    return truth


@lru_cache(maxsize=8)
def filter_config(prior, shape: tuple[int, int], capacity: int, frame0_chains: int | None = None):
    """The flight filter's configuration used by ``track`` (and the benchmark); one shared instance per
    choice, so jitted code compiled for it is reused within a process. ``frame0_chains`` sets
    ``initial_kernel_chains`` (default: the filter's)."""
    from kernels.flight_filter import FlightFilterConfig

    config = FlightFilterConfig(prior=prior, shape=tuple(shape), capacity=capacity)
    if frame0_chains is None:
        return config
    return dataclasses.replace(config, initial_kernel_chains=frame0_chains)


def particle_layout(num_particles: int, num_devices: int):
    """``(init, step, place)`` for ``num_devices``: the flight filter's ``flight_filter_init`` /
    ``flight_filter_step`` on one device, else their ``kernels.sharding`` versions over a mesh of that
    many devices (``place`` lays a loaded state over it). ``UserError`` if there are fewer devices or
    they do not divide the particles."""
    from kernels.flight_filter import flight_filter_init, flight_filter_step

    if num_devices == 1:
        return flight_filter_init, flight_filter_step, lambda state: state
    from functools import partial

    from kernels.sharding import (check_layout, device_mesh, shard_flight_state, sharded_flight_filter_init,
                                  sharded_flight_filter_step)

    try:
        check_layout(num_particles, num_devices)
    except ValueError as err:
        raise UserError(f"--devices: {err}") from None
    mesh = device_mesh(num_devices)
    return (partial(sharded_flight_filter_init, mesh=mesh), partial(sharded_flight_filter_step, mesh=mesh),
            partial(shard_flight_state, mesh=mesh))


# ------------------------------------------------------------------------------------------------
# checkpoints
# ------------------------------------------------------------------------------------------------
def save_checkpoint(path: Path, state, records: list[dict], meta: dict) -> None:
    """The filter state's leaves, the frame records and ``meta``, atomically (write, then rename)."""
    import jax

    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"leaf_{i:03d}": np.asarray(leaf) for i, leaf in enumerate(leaves)}
    arrays["records"] = np.frombuffer(json.dumps(records).encode(), np.uint8)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def checkpoint_meta(path: Path) -> dict:
    """The ``meta`` record of a checkpoint (``save_checkpoint``), read alone."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(bytes(data["meta"]).decode())
    except (OSError, ValueError, KeyError) as err:
        raise UserError(f"checkpoint {str(path)!r} cannot be read: {err}") from None


def load_checkpoint(path: Path, template) -> tuple[object, list[dict], dict]:
    """Inverse of ``save_checkpoint``; ``template`` is a state of the right structure."""
    import jax
    import jax.numpy as jnp

    if not path.exists():
        raise UserError(f"no checkpoint to resume: {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            records = json.loads(bytes(data["records"]).decode())
            leaves, treedef = jax.tree_util.tree_flatten(template)
            loaded = [data[f"leaf_{i:03d}"] for i in range(len(leaves))]
    except (OSError, ValueError, KeyError) as err:
        raise UserError(f"checkpoint {str(path)!r} cannot be read: {err}") from None
    for a, b in zip(loaded, leaves):
        if a.shape != b.shape:
            raise UserError(f"checkpoint {str(path)!r} does not match these frames/options (array shape {a.shape} "
                            f"vs {b.shape})")
    state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a, b.dtype) for a, b in zip(loaded, leaves)])
    return state, records, meta


# ------------------------------------------------------------------------------------------------
# outputs
# ------------------------------------------------------------------------------------------------
def frame_record(t: int, info) -> dict:
    """One ``track.json`` frame entry from a ``FrameInfo``."""
    mean, sd = np.asarray(info.pose_mean, np.float64), np.asarray(info.pose_sd, np.float64)
    return {"index": int(t), "x": float(mean[0]), "y": float(mean[1]), "heading": float(mean[2]),
            "x_sd": float(sd[0]), "y_sd": float(sd[1]), "heading_sd": float(sd[2]), "ess": float(info.ess),
            "log_evidence_increment": float(info.log_evidence_increment), "resampled": bool(info.resampled)}


def particle_map_samples(state, seed: int) -> dict[str, np.ndarray]:
    """Per particle (resampled by weight), the world objects that own at least one pixel, compacted
    (``kernels.detection_summary`` samples)."""
    import jax
    import jax.numpy as jnp

    from kernels.flight_filter import accumulated_statistics
    from kernels.resampling import systematic

    num = state.log_weights.shape[0]
    idx = np.asarray(systematic(jax.random.PRNGKey(seed), jnp.exp(state.log_weights), num))
    world = jax.tree.map(lambda a: np.asarray(a)[idx], state.particles.world)
    seen = np.asarray(accumulated_statistics(state.particles).n)[idx, :-1] > 0
    active = np.asarray(world.active) & seen
    order = np.argsort(~active, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(np.asarray(a), order, axis=1)  # noqa: E731
    return {"num_objects": active.sum(axis=1), "kind": take(world.kind), "x": take(world.x), "y": take(world.y),
            "size": take(world.size), "size2": take(world.size2), "angle": take(world.angle)}


def map_objects(prior, state, seed: int) -> list[dict]:
    """The map's detections (probability >= 0.05) in world coordinates, ``detections.json`` fields."""
    from kernels.detection_summary import detection_record, summarise_scene_posterior

    summary = summarise_scene_posterior(particle_map_samples(state, seed), prior, min_probability=0.05)
    return [detection_record(d) for d in summary.detections]


def _closed(points: np.ndarray) -> np.ndarray:
    return np.vstack([points, points[:1]])


def write_figures(out: Path, records: list[dict], objects: list[dict], shape, truth: dict | None, num: int,
                  landing: dict | None = None) -> None:
    """``trajectory.png``, ``diagnostics.png`` and ``map.png`` (with the landing discs when given)."""
    import matplotlib

    from model.flight import frame_outline

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.overlay_plot import outline

    est = np.array([[r["x"], r["y"], r["heading"]] for r in records])
    sd = np.array([[r["x_sd"], r["y_sd"], r["heading_sd"]] for r in records])
    t = np.arange(len(records))
    true = None
    if truth is not None:
        true = np.array([[p["x"], p["y"], p["heading"]] for p in truth["poses"][:len(records)]])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    ax = axes[0]
    ax.plot(est[:, 0], est[:, 1], "-o", ms=2, color="tab:blue", label="estimated")
    if true is not None:
        ax.plot(true[:, 0], true[:, 1], "-", color="tab:red", lw=1, label="true")
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("world x (pixels)")
    ax.set_ylabel("world y (pixels)")
    ax.legend(fontsize=8)
    ax.set_title("trajectory")
    ax = axes[1]
    if true is not None:
        err = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
        ax.plot(t, err, color="tab:blue", label="position error (px)")
        ax.plot(t, np.degrees(np.abs(est[:, 2] - true[:, 2])), color="tab:green", label="heading error (deg)")
    ax.plot(t, 2 * np.hypot(sd[:, 0], sd[:, 1]), "--", color="tab:gray", label="2 sd (px)")
    ax.set_xlabel("frame")
    ax.legend(fontsize=8)
    ax.set_title("errors and posterior spread" if true is not None else "posterior spread")
    save_figure(fig, out / "trajectory.png", dpi=110, bbox_inches="tight")

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    axes[0].plot(t, [r["ess"] / num for r in records], "-o", ms=3)
    axes[0].axhline(0.2, color="tab:red", lw=0.8, ls=":")
    axes[0].set_ylim(0, 1.05)
    axes[0].set_xlabel("frame")
    axes[0].set_title("ESS / N (smallest over the frame's stages)")
    axes[1].plot(t, np.cumsum([r["log_evidence_increment"] for r in records]), "-o", ms=3)
    axes[1].set_xlabel("frame")
    axes[1].set_title("log evidence log p(y_0:t)")
    save_figure(fig, out / "diagnostics.png", dpi=110, bbox_inches="tight")

    fig, ax = plt.subplots(figsize=(7, 7))
    for r in records:
        fx, fy = frame_outline((r["x"], r["y"], r["heading"]), shape)
        ax.plot(fx, fy, color="tab:blue", lw=0.4, alpha=0.3)
    if truth is not None:
        for o in truth.get("objects", []):
            pts = _closed(outline(o))
            ax.plot(pts[:, 0], pts[:, 1], color="tab:red", lw=0.8, ls="--")
    for o in objects:
        pts = _closed(outline(o))
        ax.plot(pts[:, 0], pts[:, 1], color="black", lw=1.2, alpha=max(0.15, o["probability"]))
    if landing:
        draw_landing_choice(ax, landing, frame_coordinates=False)
    ax.plot(est[:, 0], est[:, 1], "-", color="tab:blue", lw=1)
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("world map: detections (black, opacity = probability)" + (", truth dashed" if truth else "")
                 + (", landing disc green" if landing else ""), fontsize=10)
    save_figure(fig, out / "map.png", dpi=110, bbox_inches="tight")


# ------------------------------------------------------------------------------------------------
# the crash-landing decision
# ------------------------------------------------------------------------------------------------
def landing_costs_for(prior_path: str | None, prior):
    """``(LandingCosts, (M + 2,) levels)``: the ``[landing]`` table of the prior file, else the defaults;
    a bad table is a ``UserError``."""
    from model.landing_costs import LandingCosts

    try:
        costs = LandingCosts.from_toml(prior_path) if prior_path else default_landing_costs()
        return costs, costs.level_table(prior)
    except ValueError as err:
        raise UserError(str(err)) from None


def check_landing_region(shape, radius: float, margin: int) -> None:
    """``UserError`` unless a disc of ``radius`` fits in the frame widened by ``margin``."""
    side = min(shape) + 2 * margin
    if 2 * math.floor(radius) + 1 > side:
        raise UserError(f"--landing-radius {radius:g} does not fit in a {shape[0]} x {shape[1]} frame "
                        f"widened by {margin} (largest radius {(side - 1) / 2:g})")


def landing_decision_now(prior, levels, state, history: np.ndarray, valid: np.ndarray, shape, radius: float,
                         margin: int):
    """``kernels.landing.decide_landing`` over the current view from the filter state; ``history`` is
    the ``(T, 3)`` estimated poses buffer, ``valid`` its filled rows (fixed shapes: one compile)."""
    import jax.numpy as jnp

    from kernels.landing import decide_landing

    p = state.particles
    return decide_landing(prior, jnp.asarray(levels), p.world, p.flight.pose, state.log_weights,
                          tuple(int(v) for v in shape), float(radius), int(margin), jnp.asarray(history, jnp.float32),
                          jnp.asarray(valid), alpha=LANDING_ALPHA)


def _choice_record(choice, pose, shape, margin: int) -> dict:
    from model.flight import Pose, frame_to_world

    fx, fy = float(choice.x) - margin, float(choice.y) - margin
    wx, wy = frame_to_world(Pose(*(float(v) for v in pose)), shape, fx, fy)
    return {"x": float(wx), "y": float(wy), "frame_x": fx, "frame_y": fy, "expected_cost": float(choice.expected_cost),
            "obstacle_probability": float(choice.obstacle_probability), "cvar": float(choice.cvar)}


def landing_record(decision, record: dict, shape, radius: float, margin: int, costs) -> dict:
    """``track.json``'s ``landing`` entry (module docstring) from a ``LandingDecision`` at the frame of
    ``record`` (its weighted mean pose takes the choice to world coordinates)."""
    pose = (record["x"], record["y"], record["heading"])
    best = _choice_record(decision.best, pose, shape, margin)
    return {"frame": int(record["index"]), **best, "radius": float(radius), "margin": int(margin),
            "cvar_alpha": LANDING_ALPHA, "aggregate": "max",
            "risk_averse": _choice_record(decision.risk_averse, pose, shape, margin),
            "costs": {"types": dict(costs.types), "obstacle": costs.obstacle, "background": costs.background,
                      "unknown": costs.unknown}}


def draw_landing_choice(ax, landing: dict, frame_coordinates: bool = True, **kwargs) -> None:
    """The Bayes disc (solid green) and the risk-averse one (dashed orange) on a matplotlib axis, in the
    frame's or (``frame_coordinates=False``) the world's coordinates."""
    from matplotlib import patheffects
    from matplotlib.patches import Circle

    keys = ("frame_x", "frame_y") if frame_coordinates else ("x", "y")
    r = landing["radius"]
    # A dark outline keeps the discs visible on light and dark backgrounds alike.
    outline = [patheffects.withStroke(linewidth=4, foreground="black")]
    for choice, colour, style in ((landing["risk_averse"], "tab:orange", "--"), (landing, "lime", "-")):
        ax.add_patch(Circle((choice[keys[0]], choice[keys[1]]), r, fill=False, ec=colour, ls=style, lw=2,
                            path_effects=outline, **kwargs))
        ax.plot(choice[keys[0]], choice[keys[1]], "+", color=colour, ms=8, mew=2, path_effects=outline)


def write_landing_figure(out: Path, frame: np.ndarray, decision, landing: dict) -> None:
    """``landing.png``: the frame, the posterior expected cost map, the candidates' obstacle probability,
    with the chosen discs (frame coordinates)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m, (h, w) = landing["margin"], frame.shape[:2]
    region = (-m, w + m, h + m, -m)
    prob = np.asarray(decision.obstacle_probability)
    off = int(math.floor(landing["radius"])) - m
    candidates = (off, off + prob.shape[1], off + prob.shape[0], off)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5), layout="constrained")
    axes[0].imshow(frame, cmap="gray", vmin=0, vmax=1, extent=(0, w, h, 0), interpolation="nearest")
    axes[0].set_title(f"frame {landing['frame']}")
    im = axes[1].imshow(np.asarray(decision.cost_map), cmap="YlOrRd", extent=region, interpolation="nearest",
                        vmin=0, vmax=max(landing["costs"]["obstacle"], *landing["costs"]["types"].values(),
                                         landing["costs"]["unknown"], 1e-6))
    fig.colorbar(im, ax=axes[1], shrink=0.8, label="E[cost] per pixel")
    axes[1].set_title("posterior expected cost")
    im = axes[2].imshow(prob, cmap="Blues", vmin=0, vmax=1, extent=candidates, interpolation="nearest")
    fig.colorbar(im, ax=axes[2], shrink=0.8, label="P(disc touches an object)")
    axes[2].set_title("obstacle probability of a disc centred here")
    for ax in axes:
        draw_landing_choice(ax, landing)
        ax.set_xlim(region[0], region[1])
        ax.set_ylim(region[2], region[3])
        ax.set_xlabel("frame x (pixels)")
    fig.suptitle(f"landing disc r = {landing['radius']:g}: E[cost] {landing['expected_cost']:.2f}, "
                 f"P(obstacle) {landing['obstacle_probability']:.2f} (green);  risk-averse CVaR"
                 f"{int(100 * landing['cvar_alpha'])} {landing['risk_averse']['cvar']:.2f} (orange, dashed)",
                 fontsize=10)
    save_figure(fig, out / "landing.png", dpi=100)


# ------------------------------------------------------------------------------------------------
# the command
# ------------------------------------------------------------------------------------------------
def run(args: argparse.Namespace, on_frame=None, layout=None) -> int:
    """Track the frames (module docstring). ``on_frame(t, state, info, records)``, if given, is called
    after every frame this run assimilates (the demo's animation listens there); ``layout`` replaces
    ``particle_layout``'s ``(init, step, place)`` (the demo passes executables compiled ahead of time)."""
    frames = read_frames(args.frames)
    num_frames, shape = frames.shape[0], frames.shape[1:3]
    truth = read_truth(args.truth, num_frames) if args.truth else None
    if args.prior:
        prior = load_prior_or_fail(args.prior)
        if prior.intensity is not None:
            raise UserError("the prior must not have an intensity map: a flight's world is larger than a frame")
    else:
        from experiments.simulate_flight import default_flight_prior

        prior = default_flight_prior()
    costs, levels = landing_costs_for(args.prior, prior)
    check_landing_region(shape, args.landing_radius, args.landing_margin)
    out = output_folder(args.out)
    resume = Path(args.resume) / CHECKPOINT if args.resume else None
    if resume is not None and not resume.exists():
        raise UserError(f"no checkpoint to resume: {str(resume)!r} does not exist")
    from experiments.compilation_cache import enable_compilation_cache

    enable_compilation_cache()  # a second flight of the same shapes skips compiling the filter and the final map

    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from kernels.flight_filter import FRAME_ZERO_KEY, flight_filter_init, prepare_frame_zero

    init_fn, step_fn, place = layout or particle_layout(args.particles, args.devices)
    config = filter_config(prior, tuple(int(v) for v in shape), args.capacity, args.frame0_chains)
    key = jax.random.PRNGKey(args.seed)
    # the final map rejuvenation needs every particle's pose path (``FlightParticles.pose_path``), kept
    # either way so that checkpoints resume with or without it; the demo's executables (``layout``)
    # decide for themselves whether their states carry one
    rejuvenate = not getattr(args, "no_final_rejuvenation", False)
    max_frames = pose_path_length(num_frames)
    meta = {"version": CHECKPOINT_VERSION, "seed": args.seed, "particles": args.particles,
            "shape": list(shape), "capacity": args.capacity, "max_frames": max_frames}
    bar = tqdm(total=num_frames, desc="frames", unit="frame")
    if resume is not None:
        # the checkpoint's pose paths were sized for its own run's frames: load them so, then lengthen
        # them to this run's (the rows of frames still to come are written as they are assimilated)
        saved_frames = int(checkpoint_meta(resume).get("max_frames", 0))
        if saved_frames == 0:
            raise UserError(f"checkpoint {str(resume)!r} holds no pose paths (made by an older skyscene)")
        template = jax.eval_shape(lambda f: flight_filter_init(key, config, args.particles, f, max_frames=saved_frames)[0],
                                  jnp.asarray(frames[0]))
        state, records, saved = load_checkpoint(resume, template)
        for name in ("seed", "particles", "shape", "capacity"):
            if saved.get(name) != meta[name]:
                raise UserError(f"checkpoint {str(resume)!r} was made with {name} = {saved.get(name)}, not {meta[name]}")
        start = len(records)
        if start > num_frames:
            raise UserError(f"checkpoint {str(resume)!r} covers {start} frames but only {num_frames} were given")
        path = state.particles.pose_path
        extra = max(max_frames - path.shape[1], 0)
        meta["max_frames"] = path.shape[1] + extra
        path = jnp.concatenate([path, jnp.zeros((path.shape[0], extra, 3), path.dtype)], axis=1)
        state = place(state._replace(particles=state.particles._replace(pose_path=path)))
        bar.update(start)
    else:
        first = jnp.asarray(frames[0])
        if layout is None:  # frame 0's maps from the scene kernel (``prepare_frame_zero``, host side)
            start_maps = prepare_frame_zero(jax.random.fold_in(key, FRAME_ZERO_KEY), config, first)
            state, info = init_fn(jax.random.fold_in(key, 0), config, args.particles, first, start=start_maps,
                                  max_frames=max_frames)
        else:  # the demo's executables, compiled ahead of time for its own fast configuration
            state, info = init_fn(jax.random.fold_in(key, 0), config, args.particles, first)
        records = [frame_record(0, jax.device_get(info))]
        start = 1
        bar.update(1)
        if on_frame is not None:
            on_frame(0, state, info, records)
    overflow = False
    for t in range(start, num_frames):
        state, info = step_fn(jax.random.fold_in(key, t), config, state, jnp.asarray(frames[t]))
        info = jax.device_get(info)
        overflow |= bool(info.overflow)
        records.append(frame_record(t, info))
        bar.update(1)
        bar.set_postfix(ess=f"{float(info.ess) / args.particles:.2f}")
        if on_frame is not None:
            on_frame(t, state, info, records)
        if args.checkpoint_every and (t + 1) % args.checkpoint_every == 0 and t + 1 < num_frames:
            save_checkpoint(out / CHECKPOINT, state, records, meta)
    bar.close()
    if args.checkpoint_every:
        save_checkpoint(out / CHECKPOINT, state, records, meta)
    if rejuvenate and state.particles.pose_path is not None:
        final_key = jax.random.fold_in(key, FINAL_REJUVENATION_KEY)
        remapped = None
        if getattr(args, "final_map", FINAL_MAP) == "mosaic":
            from experiments.mosaic_remap import PASS_SPLIT, MosaicTooLarge, mosaic_remap

            steps, particles = REJUVENATION_STEPS // PASS_SPLIT, REJUVENATION_PARTICLES * PASS_SPLIT
            print(f"final map: re-detected on the flight's mosaic, path re-fitted, then {steps} steps on {particles} "
                  f"particles against all {num_frames} frames", flush=True)
            try:
                remapped, _ = mosaic_remap(final_key, config, state, np.asarray(frames), args.seed, REJUVENATION_STEPS,
                                           REJUVENATION_PARTICLES)
            except MosaicTooLarge as err:  # a long flight: the pass alone
                print(f"note: {err}; the final pass runs from the filter's particles", flush=True)
        if remapped is not None:
            state = remapped
        else:
            from kernels.map_smoothing import rejuvenate_map

            print(f"final map rejuvenation: {REJUVENATION_STEPS} steps on {REJUVENATION_PARTICLES} particles against "
                  f"all {num_frames} frames", flush=True)
            state, _ = rejuvenate_map(final_key, config, state, jnp.asarray(frames), REJUVENATION_STEPS,
                                      REJUVENATION_PARTICLES)
    objects = map_objects(prior, state, args.seed)
    num_world = int(np.asarray(state.particles.world.active).sum(axis=1).max())
    if num_world >= args.capacity:
        print(f"warning: some particle filled all {args.capacity} world slots; raise --capacity", flush=True)
    if overflow:
        print(f"warning: some frame showed more than {config.max_visible} objects to a particle", flush=True)
    history = np.array([[r["x"], r["y"], r["heading"]] for r in records], np.float32)
    decision = landing_decision_now(prior, levels, state, history, np.ones(len(records), bool), shape,
                                    args.landing_radius, args.landing_margin)
    landing = landing_record(decision, records[-1], shape, args.landing_radius, args.landing_margin, costs)
    document = {"frames": records, "log_evidence": float(sum(r["log_evidence_increment"] for r in records)),
                "map": {"objects": objects}, "landing": landing}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "track.json", document)
    write_figures(out, records, objects, shape, truth, args.particles, landing)
    write_landing_figure(out, frames[-1], decision, landing)
    print(f"tracked {num_frames} frames with {args.particles} particles; {len(objects)} map objects; landing at "
          f"({landing['x']:.1f}, {landing['y']:.1f}), E[cost] {landing['expected_cost']:.2f}, P(obstacle) "
          f"{landing['obstacle_probability']:.2f}; wrote track.json, trajectory.png, diagnostics.png, map.png, "
          f"landing.png to {out}")
    return 0
