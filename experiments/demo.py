"""``skyscene demo``: the main job on embedded defaults -- fly, map, and pick a crash-landing site.

    skyscene demo [--seed S] [--out DIR]        (default DIR: ./skyscene-demo/)

1. Simulates a short flight (``experiments.simulate_flight``, the default world prior: circles are
   trees, squares are houses): ``DIR/flight/`` gets the frames, ``frames.npy``, ``truth.json`` and
   ``world.png``.
2. Tracks it with the Rao-Blackwellised flight filter (``experiments.track``, the same code as
   ``skyscene track``): ``DIR/`` gets ``track.json`` (poses, map, and the crash-landing decision under
   ``"landing"``), ``trajectory.png``, ``diagnostics.png``, ``map.png`` and ``landing.png``.
3. At every frame it also takes the landing decision (``kernels.landing``: the disc of radius
   ``LANDING_RADIUS`` minimising the posterior expected cost over the view widened by
   ``LANDING_MARGIN``, and the CVaR-90 risk-averse one) and draws ``flight.gif``: the camera frames
   with the landing cost and discs, beside the growing map with the particle cloud
   (``experiments.flight_animation``).
4. Writes ``summary.txt`` (also printed): the flight, tracking accuracy against the truth, the map,
   the landing choice, and how the chosen disc fares on the TRUE world.

The whole run, JAX compilation included, is sized to finish within a minute on a 2-core CPU: the
flight filter's two big programs (frame 0 and the step) and the landing decision are compiled ahead of
time on worker threads while the flight is simulated (XLA compiles outside Python's GIL), and the
run uses those executables, each as soon as it is ready. They go into JAX's persistent compilation cache
(``experiments.compilation_cache``), so a second demo loads them: 37 s, then 15 s, measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from experiments import simulate_flight, track
from experiments.cli_support import add_common_options, atomic_path, output_folder

SHAPE = (64, 64)
NUM_FRAMES = 16
NUM_PARTICLES = 64
CAPACITY = 48
LANDING_RADIUS = 6.0
LANDING_MARGIN = 8


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Only ``--seed`` and ``--out``; everything else is embedded."""
    add_common_options(parser, default_out="skyscene-demo")


def _start_compiling(pool: ThreadPoolExecutor, config, prior, levels) -> list:
    """Lower the flight filter's init and step and the landing decision for the demo's shapes and
    compile them on the pool; returns the futures of the ``(init, step)`` executables (the landing
    decision's lands in JAX's compilation cache, where its jitted call finds it)."""
    import jax
    import jax.numpy as jnp

    from kernels.flight_filter import flight_filter_init, flight_filter_step
    from kernels.landing import decide_landing

    key = jax.random.PRNGKey(0)
    frame = jax.ShapeDtypeStruct(SHAPE, jnp.float32)
    init = flight_filter_init.lower(key, config, NUM_PARTICLES, frame)
    futures = [pool.submit(init.compile)]
    state = init.out_info[0]
    futures.append(pool.submit(flight_filter_step.lower(key, config, state, frame).compile))
    p = state.particles
    landing = decide_landing.lower(prior, jnp.asarray(levels), p.world, p.flight.pose, state.log_weights, SHAPE,
                                   LANDING_RADIUS, LANDING_MARGIN, jax.ShapeDtypeStruct((NUM_FRAMES, 3), jnp.float32),
                                   jax.ShapeDtypeStruct((NUM_FRAMES,), jnp.bool_), alpha=track.LANDING_ALPHA)
    pool.submit(landing.compile)
    return futures


def _compiled_layout(init, step):
    """``track.run``'s ``(init, step, place)`` from the futures of the ahead-of-time executables (their
    static arguments, the configuration and the particle count, are baked in). Each waits for its own
    compilation only when first called, so frame 0 runs while the step still compiles."""
    return (lambda key, config, num, frame: init.result()(key, frame),
            lambda key, config, state, frame: step.result()(key, state, frame), lambda state: state)


class _Recorder:
    """``track.run``'s per-frame listener: the landing decision and what the animation draws."""

    def __init__(self, prior, levels, costs) -> None:
        self.prior, self.levels, self.costs = prior, levels, costs
        self.history = np.zeros((NUM_FRAMES, 3), np.float32)
        self.snapshots: list[dict] = []
        self.worlds: list = []

    def __call__(self, t: int, state, info, records: list[dict]) -> None:
        import jax

        rec = records[-1]
        self.history[t] = (rec["x"], rec["y"], rec["heading"])
        decision = track.landing_decision_now(self.prior, self.levels, state, self.history, np.arange(NUM_FRAMES) <= t,
                                              SHAPE, LANDING_RADIUS, LANDING_MARGIN)
        landing = track.landing_record(decision, rec, SHAPE, LANDING_RADIUS, LANDING_MARGIN, self.costs)
        pose = state.particles.flight.pose
        log_w = np.asarray(state.log_weights)
        heaviest = int(np.argmax(log_w))
        self.worlds.append(jax.tree.map(lambda a: np.asarray(a[heaviest]), state.particles.world))
        self.snapshots.append({"t": t, "particles": np.stack([np.asarray(pose.x), np.asarray(pose.y)], axis=1),
                               "pose": np.array(self.history[t], np.float64), "landing": landing,
                               "cost_map": np.asarray(decision.cost_map)})


def map_classes(prior, worlds: list, history: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """``(T, Hb, Wb)`` map classes over ``box`` at every frame: the heaviest particle's world, ground
    counted as seen once a frame up to then (estimated poses) showed it."""
    import jax
    import jax.numpy as jnp

    from kernels.landing import pixel_classes
    from model.flight import Pose, world_visibility

    x0, y0, x1, y1 = box
    wx = jnp.arange(x1 - x0, dtype=jnp.float32)[None, :] + 0.5 + x0
    wy = jnp.arange(y1 - y0, dtype=jnp.float32)[:, None] + 0.5 + y0
    wx, wy = jnp.broadcast_arrays(wx, wy)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *worlds)
    poses = jnp.asarray(history)
    seen = world_visibility(Pose(poses[:, 0], poses[:, 1], poses[:, 2]), SHAPE, wx, wy)  # (T, Hb, Wb)
    seen_so_far = jnp.cumsum(seen.astype(jnp.int32), axis=0) > 0

    @jax.jit
    def classes(stacked, seen_so_far):
        return jax.lax.map(lambda a: pixel_classes(prior, a[0], wx, wy, a[1]), (stacked, seen_so_far))

    return np.asarray(classes(stacked, seen_so_far))


def true_disc_check(prior, flight_truth: dict, landing: dict) -> dict:
    """What the chosen disc (world coordinates) touches in the TRUE world: the classes of the pixels
    of the disc on the world's pixel grid around its centre, and their worst cost."""
    import jax.numpy as jnp

    from kernels.landing import pixel_classes
    from model.scene import scene_from_lists

    names = [t.name for t in prior.types]
    objs = flight_truth["objects"]
    field = lambda name: [o.get(name, o["size"]) if name == "size2" else o[name] for o in objs]  # noqa: E731
    world = scene_from_lists(max(len(objs), 1), [names.index(o["type"]) for o in objs], field("x"), field("y"),
                             field("size"), field("size2"), field("angle"), field("depth"))
    r = landing["radius"]
    reach = int(math.floor(r))
    d = np.arange(-reach, reach + 1, dtype=np.float32)
    dx, dy = np.meshgrid(d, d)
    inside = dx * dx + dy * dy <= r * r
    cls = np.asarray(pixel_classes(prior, world, jnp.asarray(landing["x"] + dx[inside]),
                                   jnp.asarray(landing["y"] + dy[inside]), jnp.ones(int(inside.sum()), bool)))
    levels = np.array([landing["costs"]["types"].get(n, landing["costs"]["obstacle"]) for n in names]
                      + [landing["costs"]["background"], landing["costs"]["unknown"]])
    touched = sorted({names[k] for k in cls if k < len(names)})
    return {"touched": touched, "cost": float(levels[cls].max())}


def summary_text(args, truth: dict, doc: dict, check: dict, risk_check: dict, seconds: float, cpu_seconds: float,
                 out: Path) -> str:
    """The one-screen summary."""
    frames, landing = doc["frames"], doc["landing"]
    est = np.array([[f["x"], f["y"], f["heading"]] for f in frames])
    true = np.array([[p["x"], p["y"], p["heading"]] for p in truth["poses"]])
    err = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
    kinds = {}
    for o in truth["objects"]:
        kinds[o["type"]] = kinds.get(o["type"], 0) + 1
    seen = sum(1 for o in truth["objects"] if o["visible_frames"])
    sure = sum(1 for o in doc["map"]["objects"] if o["probability"] >= 0.5)
    costs = landing["costs"]
    cost_line = ", ".join(f"{n} {c:g}" for n, c in costs["types"].items())
    ra = landing["risk_averse"]
    alpha = int(round(100 * landing["cvar_alpha"]))

    def touched(c):
        return "open ground only" if not c["touched"] else "touches " + ", ".join(c["touched"])

    lines = [
        f"skyscene demo (seed {args.seed}): a {len(frames)}-frame flight, {SHAPE[0]} x {SHAPE[1]} frames, "
        f"tracked with {NUM_PARTICLES} particles",
        f"  world      {len(truth['objects'])} objects ("
        + ", ".join(f"{v} {k}s" for k, v in sorted(kinds.items())) + f"), {seen} in view at some frame",
        f"  pose       RMSE {math.sqrt(float(np.mean(err ** 2))):.2f} px, last-frame error {err[-1]:.2f} px, "
        f"max heading error {math.degrees(float(np.max(np.abs(est[:, 2] - true[:, 2])))):.2f} deg",
        f"  filter     min ESS/N {min(f['ess'] for f in frames) / NUM_PARTICLES:.2f}, "
        f"resampled at {sum(f['resampled'] for f in frames)} frames, log evidence {doc['log_evidence']:.1f}",
        f"  map        {len(doc['map']['objects'])} detections, {sure} with probability >= 0.5",
        f"  landing    frame {landing['frame']}, disc r = {landing['radius']:g} px (costs: {cost_line}, "
        f"open ground {costs['background']:g}, unseen {costs['unknown']:g})",
        f"    Bayes (min E[cost])    at world ({landing['x']:.1f}, {landing['y']:.1f}): E[cost] "
        f"{landing['expected_cost']:.2f}, P(obstacle) {landing['obstacle_probability']:.2f}, CVaR{alpha} "
        f"{landing['cvar']:.2f}",
        f"      on the true world: {touched(check)} (cost {check['cost']:g})",
        f"    risk-averse (CVaR{alpha}) at world ({ra['x']:.1f}, {ra['y']:.1f}): E[cost] {ra['expected_cost']:.2f}, "
        f"P(obstacle) {ra['obstacle_probability']:.2f}, CVaR{alpha} {ra['cvar']:.2f}",
        f"      on the true world: {touched(risk_check)} (cost {risk_check['cost']:g})",
        f"  time       {seconds:.1f} s wall, {cpu_seconds:.1f} s CPU (all threads), JAX compilation included",
        f"files in {out}:",
        "  flight.gif (animation), landing.png, map.png, trajectory.png, diagnostics.png, track.json,",
        "  flight/ (the simulated frames, truth.json, world.png)",
    ]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """Simulate, track, decide, animate and summarise into ``args.out`` (module docstring)."""
    start = time.perf_counter()
    out = output_folder(args.out)
    print("skyscene demo: compiling the flight filter and simulating a flight ...", flush=True)
    from experiments.compilation_cache import enable_compilation_cache

    enable_compilation_cache()  # before the ahead-of-time compilations start: a second demo loads them
    from experiments.flight_animation import animation_images, write_gif

    prior = simulate_flight.default_flight_prior()
    # All 64 particles in one vmapped batch: chunks (the filter's default, for large N) cost ~10% here.
    config = dataclasses.replace(track.filter_config(prior, SHAPE, CAPACITY), particle_chunk=NUM_PARTICLES)
    costs, levels = track.landing_costs_for(None, prior)
    pool = ThreadPoolExecutor(max_workers=3)
    layout = _compiled_layout(*_start_compiling(pool, config, prior, levels))
    pool.shutdown(wait=False)  # the compilations go on; the layout waits for each when it is first used
    sim_args = argparse.Namespace(frames=NUM_FRAMES, height=SHAPE[0], width=SHAPE[1], noise_sd=0.02, prior=None,
                                  seed=args.seed, out=str(out / "flight"))
    simulate_flight.run(sim_args)
    recorder = _Recorder(prior, levels, costs)
    track_args = argparse.Namespace(frames=[str(out / "flight" / "frames.npy")], particles=NUM_PARTICLES,
                                    truth=str(out / "flight" / "truth.json"), prior=None, capacity=CAPACITY,
                                    checkpoint_every=None, resume=None, devices=1, frame0_chains=0,
                                    landing_radius=LANDING_RADIUS,
                                    landing_margin=LANDING_MARGIN, seed=args.seed, out=str(out),
                                    # its ahead-of-time executables keep no pose paths, and the pass
                                    # would add its own compilation to the demo's minute
                                    no_final_rejuvenation=True)
    track.run(track_args, on_frame=recorder, layout=layout)
    print("drawing the animation ...", flush=True)
    truth = json.loads((out / "flight" / "truth.json").read_text())
    doc = json.loads((out / "track.json").read_text())
    frames = np.load(out / "flight" / "frames.npy")
    box = tuple(int(v) for v in truth["world_box"])
    classes = map_classes(prior, recorder.worlds, recorder.history, box)
    max_cost = max(costs.obstacle, costs.unknown, *dict(costs.types).values(), 1e-6)
    images = animation_images(frames, classes, box, [t.name for t in prior.types], recorder.snapshots, truth, max_cost)
    write_gif(out / "flight.gif", images)
    check = true_disc_check(prior, truth, doc["landing"])
    risk_check = true_disc_check(prior, truth, {**doc["landing"], **doc["landing"]["risk_averse"]})
    usage = resource.getrusage(resource.RUSAGE_SELF)
    summary = summary_text(args, truth, doc, check, risk_check, time.perf_counter() - start,
                           usage.ru_utime + usage.ru_stime, out)
    with atomic_path(out / "summary.txt") as tmp:
        tmp.write_text(summary)
    print(summary, end="")
    return 0
