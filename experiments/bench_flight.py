"""Benchmark: the Rao-Blackwellised flight filter against the plain SIR filter on simulated flights.

    python -m experiments.bench_flight [--flights K] [--frames T] [--particles N] [--filters F,..] [--json] [--trace]
                                       [--oracle] [--final-map {mosaic,pass}]

Each flight: 96 x 96 frames, ``T = 30``, speed ``U(1.5, 2.5)`` px/frame, turn rate ``N(0, 0.005^2)``
rad/frame (``model.flight.simulate_flight`` with the default flight prior), noise sd 0.02. For each filter
(``rbpf``: ``kernels.flight_filter``; ``rbpf_local``: the same with local resampling of retired map
blocks, ``kernels.local_resampling``; ``sir``: ``kernels.bootstrap_flight``) it prints

* ``pose_rmse``: RMS over frames 1..T-1 of the weighted-mean position's error (pixels);
* ``heading_rms_deg`` / ``heading_max_deg``: heading error (degrees);
* ``map_f1``: F1 of the map (detections with probability >= 0.5) against the true objects whose centre
  some frame saw, predictions restricted to centres inside some true footprint (IoU >= 0.5 matches,
  ``experiments.detection_metrics``, against all the world's objects: a prediction matched to an object
  whose centre no frame saw, one overlapping the flight's edge, counts neither way); ``map_f1_distinct``
  also leaves out true objects whose colour is within 3 noise sd of the background (no detector can see
  them) and the predictions matched to them;
* ``min_ess_frac``: the smallest ESS/N over frames 1..T-1 (per frame, the ESS of its last stage's
  weights, ``b = 1``, before resampling: track.json's ``ess``); ``min_stage_ess_frac``: the smallest
  over all stages;
* ``map_distinct``: how many distinct maps (sets of seen objects, centres rounded to 0.1 px) the final
  particles hold -- what local resampling keeps that copying whole particles loses; ``blocks_exchanged``:
  retired blocks exchanged per frame (local resampling);
* ``frames_per_s`` (wall) and ``frames_per_cpu_s`` (frames per second of this process's CPU time: the
  machine is shared, so wall time is noisy) over frames 2..T-1 (frame 1 compiles), and the frame-0 and
  frame-1 times (``frame0_s``, ``frame1_s``: each includes its compilation when not cached; ``frame0_s``
  also holds frame 0's map from the scene kernel's chains, ``kernels.flight_filter.prepare_frame_zero``,
  which both filters start from).

The map is scored after the final stage (``experiments.track``'s ``--final-map``, default ``FINAL_MAP``):
with ``mosaic`` (``experiments.mosaic_remap``) a row also holds ``remap_seconds`` (the stage's parts:
mosaic and detection, climb, pass; ``rejuvenation_s`` is their sum), ``remap_detections`` and
``remap_path_rmse`` (the re-fitted path's RMS position error against the truth, frames 1..T-1).

With ``--trace`` every row also holds ``trace`` (``map_trace``): the pose error per frame and, per true
object seen and per false positive, where it is, its IoU with the nearest map detection or true object,
the share of particles holding it (``probability``: 1.0 means every particle shares the error, so no
summary of the map can drop it), the frames the true object is in view and first fully in view, and
the first frame an object within 1.5 px of the false positive was in the best particle's map (that
frame's best particle, not the final lineage: a guide to when the error was made).

With ``--oracle`` (a diagnosis of the final map pass, ``kernels.map_smoothing``; the truth enters only
here, never the product) every rbpf row also holds ``oracle`` (``oracle_passes``): the pass run from the
filter's final particles as they are (``own``), with every particle's pose path replaced by the true
one (``true_path``), with every world replaced by the true one seen along the particle's own path
(``true_world``) and along the true path (``truth``): each with its F1 after the pass (``map_scores``)
and the largest ``sum_c log m`` over all frames of the moved particles before and after it; and
``path_rmse``, the weighted RMS over the particles of their paths' position error (frames 1..T-1).

``--json`` prints one line ``{"flights": [...], "summary": {"rbpf": {...}, "rbpf_local": {...}, "sir": {...}}}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time

import numpy as np


from experiments.track import FINAL_MAP, REJUVENATION_PARTICLES, REJUVENATION_STEPS


def _footprint_contains(poses: np.ndarray, shape, x: float, y: float) -> bool:
    """Whether some frame (``poses`` ``(T, 3)``) sees the world point ``(x, y)`` (``model.flight.in_frame``)."""
    from model.flight import Pose, in_frame

    pose = Pose(*(np.asarray(poses[:, i], np.float32) for i in range(3)))
    return bool(np.any(np.asarray(in_frame(pose, tuple(shape), np.float32(x), np.float32(y)))))


def map_scores(objects: list[dict], truth_objects: list[dict], poses: np.ndarray, shape, background: float,
               noise_sd: float) -> tuple[float, float]:
    """``(F1 over objects seen, F1 over distinguishable objects seen)`` (module docstring).

    Seen means the centre lies in some frame, for true objects and predictions alike. A prediction is
    matched against every true object of the world, and one matched to a true object whose centre no
    frame saw (an object overlapping the flight's edge, part of it in view) counts neither way -- a
    don't-care object, as the faint ones in the second score: its centre can be anywhere the pixels
    allow, and a map that places it correctly must not be charged a false positive."""
    from experiments.detection_metrics import iou_matrix, match_objects

    truth = list(truth_objects)
    seen = [bool(o["visible_frames"]) for o in truth]
    pred = [o for o in objects if o["probability"] >= 0.5 and _footprint_contains(poses, shape, o["x"], o["y"])]
    matches = match_objects(pred, truth, iou=iou_matrix(pred, truth)) if pred and truth else []
    tp = sum(seen[t] for _, t in matches)
    fp = len(pred) - len(matches)
    fn = sum(seen) - tp
    f1 = 2 * tp / max(2 * tp + fp + fn, 1)
    distinct = [s and abs(o["colour"][0] - background) >= 3 * noise_sd for s, o in zip(seen, truth)]
    tp_d = sum(distinct[t] for _, t in matches)
    fn_d = sum(distinct) - tp_d
    f1_d = 2 * tp_d / max(2 * tp_d + fp + fn_d, 1)  # predictions matched to faint objects count neither way
    return f1, f1_d


def distinct_maps(state) -> int:
    """Distinct maps among the particles: sets of seen objects' centres rounded to 0.1 px."""
    from kernels.flight_filter import accumulated_statistics

    world = state.particles.world
    seen = np.asarray(world.active) & (np.asarray(accumulated_statistics(state.particles).n)[:, :-1] > 0)
    x, y = np.round(np.asarray(world.x) * 10).astype(int), np.round(np.asarray(world.y) * 10).astype(int)
    return len({tuple(sorted(zip(x[i][seen[i]], y[i][seen[i]]))) for i in range(seen.shape[0])})


def _fraction_in_view(pose, shape, obj: dict) -> float:
    """Share of a true object's bounding disc (sampled on a 21 x 21 grid) inside the frame at ``pose``."""
    from model.flight import Pose, in_frame

    r = float(obj["size"]) * (math.sqrt(2.0) if obj["type"] == "square" else 1.0)
    g = np.linspace(-1.0, 1.0, 21)
    gx, gy = np.meshgrid(g, g)
    disc = gx ** 2 + gy ** 2 <= 1.0
    wx, wy = obj["x"] + r * gx[disc], obj["y"] + r * gy[disc]
    inside = in_frame(Pose(*(np.float32(v) for v in pose)), tuple(shape), wx.astype(np.float32), wy.astype(np.float32))
    return float(np.mean(np.asarray(inside)))


def map_trace(objects: list[dict], truth_objects: list[dict], poses: np.ndarray, estimates: np.ndarray, shape,
              best_maps: list) -> dict:
    """The per-object error trace (module docstring): ``{"pose_error", "truth", "false_positives"}``.

    ``best_maps[t - 1]`` is frame ``t``'s best particle's world scene (NumPy leaves)."""
    from experiments.detection_metrics import iou_matrix, match_objects

    seen = [bool(o["visible_frames"]) for o in truth_objects]
    pred = [o for o in objects if o["probability"] >= 0.5 and _footprint_contains(poses, shape, o["x"], o["y"])]
    iou = iou_matrix(pred, truth_objects) if pred and truth_objects else np.zeros((len(pred), len(truth_objects)))
    matches = dict(match_objects(pred, truth_objects, iou=iou)) if pred and truth_objects else {}
    matched_truth = {t: p for p, t in matches.items()}
    view = np.array([[_fraction_in_view(p, shape, o) for p in poses] for o in truth_objects]).reshape(len(truth_objects), -1)
    truth_rows = []
    for j, o in enumerate(truth_objects):
        if not seen[j]:
            continue
        full = np.flatnonzero(view[j] > 0.999)
        best = int(np.argmax(iou[:, j])) if pred else -1
        truth_rows.append({"index": j, "type": o["type"], "x": o["x"], "y": o["y"], "size": o["size"],
                           "found": j in matched_truth, "iou": float(iou[best, j]) if best >= 0 else 0.0,
                           "frames": [o["visible_frames"][0], o["visible_frames"][-1]],
                           "fully_in_view_from": int(full[0]) if full.size else None})
    false_rows = []
    for i, q in enumerate(pred):
        if i in matches and seen[matches[i]]:
            continue
        j = int(np.argmax(iou[i])) if truth_objects else -1
        first = None
        for t, world in enumerate(best_maps, start=1):
            near = np.asarray(world.active) & (np.hypot(np.asarray(world.x) - q["x"], np.asarray(world.y) - q["y"]) < 1.5)
            if near.any():
                first = t
                break
        false_rows.append({"type": q["type"], "x": q["x"], "y": q["y"], "size": q["size"], "probability": q["probability"],
                           "nearest_truth": j, "iou": float(iou[i, j]) if j >= 0 else 0.0,
                           "nearest_truth_found": j in matched_truth, "first_frame_in_best_map": first,
                           "truth_in_view_then": float(view[j, first]) if j >= 0 and first is not None else None})
    error = np.hypot(estimates[:, 0] - poses[:, 0], estimates[:, 1] - poses[:, 1])
    return {"pose_error": [round(float(e), 3) for e in error],
            "heading_error_deg": [round(float(np.degrees(e)), 3) for e in estimates[:, 2] - poses[:, 2]],
            "truth": truth_rows, "false_positives": false_rows}


def true_world_slots(config, world, poses: np.ndarray):
    """The true world's objects whose bounding disc meets some frame at ``poses`` ``(T, 3)`` (the others
    touch no pixel), in ``config.capacity`` slots (``ValueError`` if they do not fit)."""
    import jax
    import jax.numpy as jnp

    from kernels.flight_filter import _pose_of, disc_meets_frame
    from model.prior import circumradius
    from model.scene import scene_from_lists

    w = jax.tree.map(np.asarray, world)
    radius = np.asarray(circumradius(config.prior, jnp.asarray(w.kind), jnp.asarray(w.size), jnp.asarray(w.size2)))
    meets = jax.vmap(lambda p: disc_meets_frame(config, _pose_of(p), jnp.asarray(w.x), jnp.asarray(w.y),
                                                jnp.asarray(radius)))(jnp.asarray(poses, jnp.float32))
    k = np.flatnonzero(w.active & np.asarray(jnp.any(meets, axis=0)))
    return scene_from_lists(config.capacity, w.kind[k].tolist(), w.x[k].tolist(), w.y[k].tolist(), w.size[k].tolist(),
                            w.size2[k].tolist(), w.angle[k].tolist(), w.depth[k].tolist())


def oracle_passes(key, config, state, frames: np.ndarray, flight, truth_objects, seed: int,
                  rejuvenation: tuple[int, int]) -> dict:
    """The ``--oracle`` diagnosis (module docstring) of the final pass from the filter's final ``state``."""
    import jax
    import jax.numpy as jnp

    from experiments.track import map_objects
    from kernels.map_smoothing import rejuvenate_map

    num, frames_n = state.log_weights.shape[0], len(frames)
    background = float(np.asarray(flight.appearance.background)[0])
    path = state.particles.pose_path
    true_path = path.at[:, :frames_n].set(jnp.broadcast_to(jnp.asarray(flight.poses, jnp.float32),
                                                           (num, frames_n, 3)))
    world = true_world_slots(config, flight.world, flight.poses)
    true_worlds = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a), (num,) + a.shape), world)
    parts = state.particles
    variants = {"own": parts, "true_path": parts._replace(pose_path=true_path),
                "true_world": parts._replace(world=true_worlds),
                "truth": parts._replace(world=true_worlds, pose_path=true_path)}
    own = np.asarray(path[:, 1:frames_n])
    error2 = np.mean((own[..., 0] - flight.poses[None, 1:, 0]) ** 2 + (own[..., 1] - flight.poses[None, 1:, 1]) ** 2,
                     axis=1)
    weights = np.exp(np.asarray(state.log_weights, np.float64))
    out = {"path_rmse": float(np.sqrt(np.sum(weights * error2) / np.sum(weights)))}
    for name, particles in variants.items():
        moved, info = rejuvenate_map(key, config, state._replace(particles=particles), jnp.asarray(frames), *rejuvenation)
        f1, _ = map_scores(map_objects(config.prior, moved, seed), truth_objects, flight.poses, config.shape,
                           background, 0.02)
        out[name] = {"map_f1": f1, "log_likelihood_before": float(np.max(np.asarray(info.log_likelihood_before))),
                     "log_likelihood_after": float(np.max(np.asarray(info.log_likelihood_after)))}
    return out


def run_filter(name: str, config, flight, truth_objects, num_particles: int, seed: int, trace: bool = False,
               rejuvenation: tuple[int, int] | None = None, oracle: bool = False, final_map: str = "pass") -> dict:
    """Filter one flight and score it (with ``trace``, also ``map_trace``'s per-object trace). With
    ``rejuvenation = (steps, particles)`` the map is scored after the final map rejuvenation
    (``kernels.map_smoothing.rejuvenate_map``; ``map_f1_filter`` is the filter's own map before it; with
    ``oracle`` too, ``oracle_passes``' diagnosis, outside the timed spans)."""
    import jax
    import jax.numpy as jnp

    from experiments.track import FINAL_REJUVENATION_KEY, map_objects
    from kernels.flight_filter import FRAME_ZERO_KEY, flight_filter_init, flight_filter_step, prepare_frame_zero

    key = jax.random.PRNGKey(seed)
    frames = flight.frames
    t0, c0 = time.perf_counter(), time.process_time()
    start = prepare_frame_zero(jax.random.fold_in(key, FRAME_ZERO_KEY), config, jnp.asarray(frames[0]))
    state, info = flight_filter_init(jax.random.fold_in(key, 0), config, num_particles, jnp.asarray(frames[0]), start,
                                     max_frames=len(frames) if rejuvenation else 0)
    infos = [jax.device_get(info)]
    frame0_s = time.perf_counter() - t0
    wall, cpu, best_maps = [], [], []
    for t in range(1, len(frames)):
        t0, c0 = time.perf_counter(), time.process_time()
        state, info = flight_filter_step(jax.random.fold_in(key, t), config, state, jnp.asarray(frames[t]))
        infos.append(jax.device_get(info))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if trace:  # outside the timed span
            best = int(np.argmax(np.asarray(state.log_weights)))
            best_maps.append(jax.tree.map(lambda a: np.asarray(a)[best], jax.device_get(state.particles.world)))
    est = np.array([np.asarray(i.pose_mean, np.float64) for i in infos])
    true = flight.poses
    err = np.hypot(est[1:, 0] - true[1:, 0], est[1:, 1] - true[1:, 1])
    head = np.degrees(np.abs(est[1:, 2] - true[1:, 2]))
    background = float(np.asarray(flight.appearance.background)[0])
    extra = {}
    if rejuvenation:
        from kernels.map_smoothing import rejuvenate_map

        if oracle:
            extra["oracle"] = oracle_passes(jax.random.fold_in(key, FINAL_REJUVENATION_KEY), config, state, frames,
                                            flight, truth_objects, seed, rejuvenation)
        filter_objects = map_objects(config.prior, state, seed)
        extra["map_f1_filter"], _ = map_scores(filter_objects, truth_objects, true, config.shape, background, 0.02)
        t0, c0 = time.perf_counter(), time.process_time()
        if final_map == "mosaic":
            from experiments.mosaic_remap import mosaic_remap
            from kernels.path_refit import path_rms_error

            smoothed, remap = mosaic_remap(jax.random.fold_in(key, FINAL_REJUVENATION_KEY), config, state,
                                           np.asarray(frames), seed, *rejuvenation)
            smooth_info = remap.pass_info
            extra.update(remap_seconds=remap.seconds, remap_detections=remap.num_detections,
                         remap_path_rmse=path_rms_error(np.asarray(smoothed.particles.pose_path[0, :len(frames)]), true))
        else:
            smoothed, smooth_info = rejuvenate_map(jax.random.fold_in(key, FINAL_REJUVENATION_KEY), config, state,
                                                   jnp.asarray(frames), *rejuvenation)
        jax.block_until_ready(smoothed)
        extra.update(rejuvenation_s=time.perf_counter() - t0, rejuvenation_cpu_s=time.process_time() - c0,
                     filter_s=sum(wall),
                     rejuvenation_log_likelihood_gain=float(np.mean(np.asarray(smooth_info.log_likelihood_after)
                                                                    - np.asarray(smooth_info.log_likelihood_before))))
        state = smoothed
    objects = map_objects(config.prior, state, seed)
    f1, f1_d = map_scores(objects, truth_objects, true, config.shape, background, 0.02)
    ess = np.array([float(i.ess) for i in infos[1:]]) / num_particles
    stage_ess = np.array([float(i.ess_min_stage) for i in infos[1:]]) / num_particles
    row = {"filter": name, "pose_rmse": float(np.sqrt(np.mean(err ** 2))), "pose_max_error": float(err.max()),
            "heading_rms_deg": float(np.sqrt(np.mean(head ** 2))), "heading_max_deg": float(head.max()),
            "map_f1": f1, "map_f1_distinct": f1_d, "map_objects": len(objects),
            "min_ess_frac": float(ess.min()), "min_stage_ess_frac": float(stage_ess.min()),
            "mean_stages": float(np.mean([int(i.num_stages) for i in infos[1:]])),
            "map_distinct": distinct_maps(state),
            "blocks_exchanged": float(np.mean([int(i.blocks_exchanged) for i in infos[1:]])),
            "frames_per_s": float((len(wall) - 1) / max(sum(wall[1:]), 1e-9)),
            "frames_per_cpu_s": float((len(cpu) - 1) / max(sum(cpu[1:]), 1e-9)),
            "frame0_s": frame0_s, "frame1_s": wall[0], "log_evidence": float(sum(float(i.log_evidence_increment) for i in infos)),
            **extra}
    if trace:
        row["trace"] = map_trace(objects, truth_objects, true, est, config.shape, best_maps)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=1)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--particles", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--filters", default="rbpf,rbpf_local,sir", help="comma-separated subset of rbpf,rbpf_local,sir")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--trace", action="store_true", help="add each flight's per-object error trace (map_trace)")
    parser.add_argument("--oracle", action="store_true",
                        help="diagnose the final map pass with the true path / world (oracle_passes; rbpf rows)")
    parser.add_argument("--no-final-rejuvenation", action="store_true",
                        help="score the filter's own map, without the final map rejuvenation (kernels.map_smoothing)")
    parser.add_argument("--final-map", choices=("mosaic", "pass"), default=None,
                        help="the final map stage (experiments.track's --final-map; default track's FINAL_MAP)")
    parser.add_argument("--rejuvenation-steps", type=int, default=None, help="steps of the final map rejuvenation")
    parser.add_argument("--rejuvenation-particles", type=int, default=None, help="particles it moves")
    args = parser.parse_args(argv)

    import jax

    from experiments.simulate_flight import default_flight_prior, object_records
    from experiments.track import filter_config
    from kernels.bootstrap_flight import bootstrap_config
    from model.flight import simulate_flight

    prior = default_flight_prior()
    shape = (96, 96)
    rbpf = filter_config(prior, shape, 48)
    sir = bootstrap_config(rbpf)
    local = dataclasses.replace(rbpf, local_resampling=True)
    chosen = args.filters.split(",")
    filters = [(name, c) for name, c in (("rbpf", rbpf), ("rbpf_local", local), ("sir", sir)) if name in chosen]
    steps = REJUVENATION_STEPS if args.rejuvenation_steps is None else args.rejuvenation_steps
    moved = REJUVENATION_PARTICLES if args.rejuvenation_particles is None else args.rejuvenation_particles
    final_map = FINAL_MAP if args.final_map is None else args.final_map
    rows = []
    for k in range(args.flights):
        flight = simulate_flight(jax.random.PRNGKey(1000 + args.seed + k), prior, shape, args.frames)
        truth_objects = object_records(prior, flight, shape)
        for name, config in filters:
            smooth = None if args.no_final_rejuvenation or name == "sir" else (steps, moved)
            row = run_filter(name, config, flight, truth_objects, args.particles, args.seed + k, args.trace, smooth,
                             args.oracle and name == "rbpf", final_map)
            row["flight"] = k
            rows.append(row)
            if not args.json:
                print(json.dumps(row), flush=True)
    keys = ["pose_rmse", "heading_rms_deg", "heading_max_deg", "map_f1", "map_f1_distinct", "map_distinct",
            "min_ess_frac", "min_stage_ess_frac", "mean_stages", "blocks_exchanged", "frames_per_s",
            "frames_per_cpu_s", "frame0_s", "frame1_s"]
    names = [name for name, _ in filters]
    keys += [k for k in ("map_f1_filter", "rejuvenation_s", "filter_s") if any(k in r for r in rows)]
    summary = {name: {k: float(np.mean([r.get(k, np.nan) for r in rows if r["filter"] == name])) for k in keys}
               for name in names}
    if args.json:
        print(json.dumps({"flights": rows, "summary": summary}))
    else:
        print(f"\n{args.flights} flight(s), {args.frames} frames of 96x96, {args.particles} particles, "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        print(f"{'metric':<20}" + "".join(f"{name:>12}" for name in names))
        for k in keys:
            print(f"{k:<20}" + "".join(f"{summary[name][k]:>12.3f}" for name in names))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
