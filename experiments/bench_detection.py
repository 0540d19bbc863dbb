"""Detection benchmark: skyscene against the Hough transform and LoG blobs on simulated scenes.

``python -m experiments.bench_detection [--json] [--scenes N]`` draws ``N`` scenes (default 40, split evenly
over the noise levels 0.02, 0.05, 0.1 and 0.2) from a simulation prior with circles (radius 4-12) and
squares (half side 4-10) on a 128 x 128 image (``model.simulate.simulate_scene``: flat colours, depth-ordered
occlusion, Gaussian noise). The scene density gives ~6 objects per image, so overlapping (occluded) objects
are common; their number is reported.

skyscene runs as ``skyscene detect`` does -- background handling (flat here: one component), the default
prior for the image size (it does not know the simulation prior), the greedy start, the detector's move
mixture and annealed warm-up (``detect.build_kernel``), its warm-up restarts of stuck chains (``detect.restart_schedule``;
``--no-restart`` leaves them out), chains, warm-up and draws -- through ``experiments.sequential_sampler``
(chains one after another) so that all scenes share one compilation. Its detections are the posterior
summary's clusters with their existence probabilities. The classical detectors
(``experiments.classical_detectors``) get the true radius range (4-12 px, squares included) and are
type-blind: they are scored on detection only.

Scores (``experiments.detection_metrics``), per noise level: precision, recall and F1 at IoU >= 0.5 for
detections with probability >= 0.5 against the identifiable true objects -- a true object whose visible pixels
differ from their surroundings by under ``MIN_SNR`` standard errors, or with under half its area visible, is
*difficult* and ignored (PASCAL VOC's rule; the simulation draws colours independently, so some objects have
the background's colour: the same test is made against the background's colour, since such an object
touching others passes the ring test but is invisible where it meets the background) -- with the F1 against
every true object beside it (``F1all``), skyscene's type accuracy over matched objects, mean absolute count
error, and seconds per image (skyscene: wall time of the whole batch, compilation included, divided by the
number of scenes). The calibration table bins all of skyscene's detections by probability and gives the
fraction that match a true object; its largest gap to the diagonal is printed.

A posterior probability is calibrated under the prior the scenes come from, and the detector's default
prior is another one (sizes 2.5-16 for every type, ~15 objects expected, against the scenes' radius 4-12,
half side 4-10, ~6.6 objects): its probabilities are calibrated to scenes drawn from *it*. So by default
(``--calibration-prior simulation``; ``none`` leaves it out) the benchmark runs skyscene a second time on
the same scenes with the same keys, under ``simulation_prior()`` given as ``skyscene detect --prior``
gives a prior (``detect.prepare``; the rest as above), and prints its scores (``sky@sim`` rows) and its
own calibration table beside the default prior's. The default prior's rows stay the headline detection
scores (the shipping detector); the simulation prior's table is the calibration claim. It adds about half to
the run time (quiet: 3.75 against 7.37 s per image). ``--details`` records, per detection, each chain's fraction
of draws holding it (``chain_probabilities``): a detection held by one chain of ``M`` for all its draws
has probability ``1/M``, the mark of chains that disagree rather than of posterior uncertainty.
``--existence-odds`` reports ``kernels.existence_odds``'s bridge-sampling estimate as each detection's
probability and scores the share of draws too, from the same run (rows and tables ``sky-freq``,
``sim-freq``); off by default, as measured (that module's docstring).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings as py_warnings

import numpy as np

NOISE_LEVELS = (0.02, 0.05, 0.1, 0.2)
SHAPE = (128, 128)
RADIUS = (4.0, 12.0)
HALF_SIDE = (4.0, 10.0)
MIN_SNR = 10.0
"""A true object is *difficult* (ignored in the scores, ``experiments.detection_metrics``) when its visible
pixels differ from their surroundings by less than this many standard errors, ``sqrt(n) |c| / sigma``
(the log likelihood gain of an object is about ``n c^2 / (2 sigma^2)``, here < 50 nats) ..."""
MIN_VISIBLE = 0.5
"""... or when less than this fraction of its area (inside the image) is visible."""
RATE = 2e-4
"""Per type, objects per pixel^2: ~6.6 objects expected in a 128 x 128 image."""
SIMULATION_PRIOR_RUN = "sky@sim"
"""The name of skyscene's run under the scenes' own prior (``--calibration-prior simulation``)."""
FREQUENCY_RUNS = {"skyscene": "sky-freq", SIMULATION_PRIOR_RUN: "sim-freq"}
"""With ``--existence-odds``, rows of the skyscene runs scored with each detection's share of draws as its
probability (the ``frequency`` the bridge estimate of ``kernels.existence_odds`` replaces): the same run's
baseline."""
EXISTENCE_ODDS_STREAM = 0x0DD5
"""``fold_in`` tag of the key of ``--existence-odds``'s proposals (apart from the sampler's keys)."""


def simulation_prior():
    """The prior the scenes are drawn from (not the detector's prior)."""
    from model.prior import ScenePrior
    from model.shapes import circle, square

    return ScenePrior(types=(circle(rate=RATE, radius=RADIUS), square(rate=RATE, half_side=HALF_SIDE)), capacity=24)


def simulate_scenes(seed: int, num_scenes: int) -> list[dict]:
    """``num_scenes`` scenes cycling through ``NOISE_LEVELS``: image, true objects, noise, occluded count."""
    import jax

    from model.render import owner_map
    from model.scene import compact
    from model.simulate import simulate_scene

    prior = simulation_prior()
    names = [t.name for t in prior.types]
    scenes = []
    for i in range(num_scenes):
        noise = NOISE_LEVELS[i % len(NOISE_LEVELS)]
        image, scene = simulate_scene(jax.random.fold_in(jax.random.PRNGKey(seed), i), prior, SHAPE, noise_sd=noise)
        scene = compact(scene)
        k = int(scene.active.sum())
        owner = np.asarray(owner_map(prior, scene, SHAPE))
        truth, occluded = [], 0
        img = np.asarray(image, np.float64)
        grey = img.mean(axis=-1) if img.ndim == 3 else img
        for j in range(k):
            obj = {"type": names[int(scene.kind[j])], "x": float(scene.x[j]), "y": float(scene.y[j]),
                   "size": float(scene.size[j]), "angle": float(scene.angle[j])}
            visible = owner == j
            area = math.pi * obj["size"] ** 2 if obj["type"] == "circle" else 4 * obj["size"] ** 2
            shown = float(visible.sum()) / max(area * _inside_fraction(obj), 1.0)
            occluded += int(shown < 0.95)
            obj["difficult"] = bool(shown < MIN_VISIBLE or _snr(grey, visible, noise) < MIN_SNR
                                    or _background_snr(grey, visible, owner == prior.capacity, noise) < MIN_SNR)
            truth.append(obj)
        scenes.append({"image": np.asarray(image, np.float32), "truth": truth, "noise": noise, "occluded": occluded,
                       "index": i})
    return scenes


def _snr(grey: np.ndarray, visible: np.ndarray, noise: float) -> float:
    """``sqrt(n) |mean(visible) - mean(ring)| / sigma``: the evidence of an object's ``n`` visible pixels
    against the 2-pixel ring around them (whatever lies there: background or other objects)."""
    from scipy import ndimage

    n = int(visible.sum())
    ring = ndimage.binary_dilation(visible, iterations=2) & ~visible
    if n == 0 or not ring.any():
        return 0.0
    return math.sqrt(n) * abs(float(grey[visible].mean() - grey[ring].mean())) / noise


def _background_snr(grey: np.ndarray, visible: np.ndarray, background: np.ndarray, noise: float) -> float:
    """``sqrt(n) |mean(visible) - median(background pixels)| / sigma``: the evidence of an object's ``n``
    visible pixels against the background's colour. An object of the background's colour that touches
    other objects passes the ring test (its ring is theirs) yet is invisible where it meets the background:
    its pixels are explained as background showing through, and no detector can find it. Infinite when the
    scene has no background pixels."""
    n = int(visible.sum())
    if n == 0:
        return 0.0
    if not background.any():
        return math.inf
    return math.sqrt(n) * abs(float(grey[visible].mean() - np.median(grey[background]))) / noise


def _inside_fraction(obj: dict) -> float:
    """Rough fraction of an object's area inside the image (objects near the border are cut, not occluded)."""
    r = obj["size"] * (1.0 if obj["type"] == "circle" else math.sqrt(2.0))
    fx = min(1.0, max(0.0, (min(obj["x"], SHAPE[1] - obj["x"]) + r) / (2 * r)))
    fy = min(1.0, max(0.0, (min(obj["y"], SHAPE[0] - obj["y"]) + r) / (2 * r)))
    return fx * fy


def run_skyscene(scenes: list[dict], *, seed: int, chains: int, warmup: int, draws: int, thin: int,
                 progress: bool, moves: dict[str, float] | None = None, restart: bool = True,
                 prior=None, replicas: int = 1, swap_every: int = 10, min_beta: float = 0.3,
                 swap_log: list | None = None, existence_odds: bool = False) -> tuple[list[list[dict]], float, int]:
    """Detections of every scene (one compiled sampler for all scenes), the wall time per image and the
    number of warm-up restarts of stuck chains made (``restart``: as ``skyscene detect`` does). ``prior``:
    a given prior, passed as ``skyscene detect --prior`` passes one (``detect.prepare``); by default the
    detector's default prior for the image. ``existence_odds``: each detection's probability is
    ``kernels.existence_odds``'s bridge estimate (the share of draws stays as ``frequency``)."""
    import jax

    from experiments import detect
    from experiments.sequential_sampler import SequentialSampler
    from kernels.detection_summary import detection_record, summarise_scene_posterior
    from kernels.existence_odds import with_existence_odds

    start = time.perf_counter()
    prepared = [detect.prepare(s["image"], prior=prior) for s in scenes]
    # a given prior is the same for every scene, and so is the default prior (it depends on the image shape
    # only, and the benchmark's white noise keeps the exact likelihood: power 1, one background component)
    prior = prepared[0][1]
    power = prior.likelihood_power
    sampler = SequentialSampler(detect.build_kernel(seed, moves, likelihood_power=power), prior, chains=chains,
                                thin=thin, chunk=detect.SEQUENTIAL_CHUNK, replicas=replicas, swap_every=swap_every,
                                min_beta=min_beta)
    detections, restarted = [], 0
    for b, ((image, _), scene) in enumerate(zip(prepared, scenes)):
        # the object proposal is fitted once per image and shared by the greedy start and the chains' tables
        proposal = detect.fitted_proposal(image, prior)
        # keyed by the scene's index in the full set, so a --levels subset reruns the full run's chains
        run = sampler.run(jax.random.fold_in(jax.random.PRNGKey(seed), scene.get("index", b)), image, warmup=warmup,
                          draws=draws,
                          initial=detect.initial_scene(image, prior, proposal=proposal), progress=progress,
                          description=f"scene {b + 1}/{len(scenes)}",
                          restart_at=detect.restart_schedule(warmup) if restart else (),
                          init_kernel=detect.build_kernel(seed, moves, proposal=proposal,
                                                          likelihood_power=power))
        restarted += run.num_restarted
        if swap_log is not None and run.betas is not None:
            swap_log.append((run.betas, run.swap_acceptance))
        summary = summarise_scene_posterior(run.samples, prior, min_probability=detect.MIN_REPORTED_PROBABILITY)
        if existence_odds:
            summary = with_existence_odds(jax.random.fold_in(jax.random.PRNGKey(seed), EXISTENCE_ODDS_STREAM), prior,
                                          np.asarray(image, np.float32), run.samples, summary)
        # the per-chain probabilities and the share of draws travel along (for --details: chain
        # disagreement; the frequency's own scores, FREQUENCY_RUN); scoring ignores them
        detections.append([dict(detection_record(d), chain_probabilities=list(d.chain_probabilities),
                                frequency=d.frequency, overlap=d.overlap) for d in summary.detections])
    return detections, (time.perf_counter() - start) / len(scenes), restarted


def run_classical(scenes: list[dict]) -> dict[str, tuple[list[list[dict]], float]]:
    """Hough circles and LoG blobs on every scene, and their seconds per image."""
    from experiments.classical_detectors import hough_circles, log_blobs

    radius = (RADIUS[0], max(RADIUS[1], HALF_SIDE[1]))
    out = {}
    for name, fn in (("hough", hough_circles), ("log", log_blobs)):
        start = time.perf_counter()
        found = [fn(s["image"], radius) for s in scenes]
        out[name] = (found, (time.perf_counter() - start) / len(scenes))
    return out


def score(scenes: list[dict], detections: list[list[dict]], seconds: float, typed: bool) -> dict:
    """Scores per noise level (and over all scenes) of one detector: against the identifiable objects
    (difficult ones ignored), with the F1 against every true object beside it (``f1_all``)."""
    from experiments.detection_metrics import aggregate, evaluate_image

    matches = [evaluate_image(d, s["truth"]) for s, d in zip(scenes, detections)]
    every = [evaluate_image(d, [dict(t, difficult=False) for t in s["truth"]]) for s, d in zip(scenes, detections)]
    table = {}
    for level in (*sorted({s["noise"] for s in scenes}), "all"):
        chosen = [i for i, s in enumerate(scenes) if level == "all" or s["noise"] == level]
        scores = aggregate([matches[i] for i in chosen])
        table[str(level)] = {"precision": scores.precision, "recall": scores.recall, "f1": scores.f1,
                             "type_accuracy": scores.type_accuracy if typed else None,
                             "count_error": scores.mean_abs_count_error, "tp": scores.tp, "fp": scores.fp,
                             "fn": scores.fn, "scenes": scores.num_images,
                             "f1_all": aggregate([every[i] for i in chosen]).f1}
    return {"by_noise": table, "seconds_per_image": seconds, "matches": matches}


def calibration(matches) -> tuple[list[dict], float]:
    """skyscene's calibration table over all scenes and its largest gap to the diagonal (the table's extra
    entries: ``calibration_summary``)."""
    from experiments.detection_metrics import calibration_error, calibration_table

    probabilities = np.concatenate([m.probabilities for m in matches]) if matches else np.zeros(0)
    real = np.concatenate([m.real for m in matches]) if matches else np.zeros(0, bool)
    table = calibration_table(probabilities, real, num_bins=10)
    return table, calibration_error(table)


def calibration_summary(table: list[dict]) -> dict:
    """The calibration table's ECE (count-weighted mean gap) and its middle bins (0.1-0.9) pooled: count,
    mean probability, fraction real and that fraction's Wilson 95% interval."""
    from experiments.detection_metrics import expected_calibration_error, pooled_bins

    return {"ece": expected_calibration_error(table), "middle": pooled_bins(table, 0.1, 0.9)}


def tempering_summary(log: list) -> dict:
    """Parallel tempering over a run's scenes: the mean final ladder and the mean kept-phase swap acceptance
    of each adjacent pair (over chains and scenes)."""
    betas = np.concatenate([b for b, _ in log])
    accept = np.concatenate([a for _, a in log])
    return {"betas": betas.mean(axis=0).round(4).tolist(), "swap_acceptance": accept.mean(axis=0).round(4).tolist()}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print (or dump as JSON) its tables."""
    from experiments import detect

    parser = argparse.ArgumentParser(prog="python -m experiments.bench_detection", description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40, help="number of scenes (default 40, >= 4)")
    parser.add_argument("--chains", type=int, default=detect.DEFAULT_CHAINS)
    parser.add_argument("--warmup", type=int, default=detect.DEFAULT_WARMUP)
    parser.add_argument("--draws", type=int, default=detect.DEFAULT_DRAWS)
    parser.add_argument("--thin", type=int, default=2, help="keep every n-th draw (memory), default 2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--moves", default=None, metavar="NAME:WEIGHT,...",
                        help="skyscene's move mixture (default: the detector's, as skyscene detect)")
    parser.add_argument("--no-restart", action="store_true",
                        help="no warm-up restarts of stuck chains (skyscene detect restarts them by default)")
    parser.add_argument("--levels", default=None, metavar="SD,...",
                        help="run and score only the scenes at these noise levels (the full run's scenes and chains)")
    parser.add_argument("--calibration-prior", choices=("simulation", "none"), default="simulation",
                        help="simulation (default): also run skyscene under the scenes' own prior "
                             "(simulation_prior(), given as skyscene detect --prior gives one) and print its scores "
                             "and calibration table as 'sky@sim' beside the default prior's (about 1.5x the run time); "
                             "none: the default prior only")
    parser.add_argument("--replicas", type=int, default=detect.DEFAULT_REPLICAS,
                        help="parallel tempering: tempered replicas per chain "
                             f"(default {detect.DEFAULT_REPLICAS}; 1: none)")
    parser.add_argument("--swap-every", type=int, default=detect.SWAP_EVERY,
                        help=f"iterations between replica swap rounds (default {detect.SWAP_EVERY})")
    parser.add_argument("--min-beta", type=float, default=detect.MIN_BETA,
                        help=f"the initial ladder's lowest likelihood power (default {detect.MIN_BETA})")
    parser.add_argument("--existence-odds", action="store_true",
                        help="probabilities from kernels.existence_odds (bridge-sampling Bayes factors of adding or "
                             "deleting each detection) instead of the share of draws; the share of draws is then "
                             "scored too, as the same run's sky-freq / sim-freq rows and tables")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--details", default=None, metavar="PATH",
                        help="also write every scene's true objects and skyscene's detections to this JSON file")
    parser.add_argument("--errors", action="store_true",
                        help="print skyscene's errors: each false positive, miss and type error of every scene")
    args = parser.parse_args(argv)
    if args.scenes < len(NOISE_LEVELS):
        parser.error(f"--scenes must be >= {len(NOISE_LEVELS)}")
    if args.replicas < 1 or args.swap_every < 1 or not 0.0 < args.min_beta < 1.0:
        parser.error("--replicas and --swap-every must be >= 1 and --min-beta in (0, 1)")
    tempering = {"replicas": args.replicas, "swap_every": args.swap_every, "min_beta": args.min_beta}
    swaps: dict[str, list] = {"skyscene": [], SIMULATION_PRIOR_RUN: []}

    moves = detect.parse_moves(args.moves) if args.moves else None
    scenes = simulate_scenes(args.seed, args.scenes)
    if args.levels:
        try:
            levels = {float(v) for v in args.levels.split(",")}
        except ValueError:
            parser.error(f"--levels: expected noise levels like 0.02,0.05, got {args.levels!r}")
        scenes = [s for s in scenes if s["noise"] in levels]
        if not scenes:
            parser.error(f"--levels: no scene has noise sd in {sorted(levels)} (levels: {NOISE_LEVELS})")
    classical = run_classical(scenes)
    with py_warnings.catch_warnings():
        py_warnings.simplefilter("ignore")
        sky_detections, sky_seconds, restarted = run_skyscene(
            scenes, seed=args.seed, chains=args.chains, warmup=args.warmup, draws=args.draws // args.thin,
            thin=args.thin, progress=not args.json, moves=moves, restart=not args.no_restart, **tempering,
            swap_log=swaps["skyscene"], existence_odds=args.existence_odds)
    results = {"skyscene": score(scenes, sky_detections, sky_seconds, typed=True)}
    restarted = {"skyscene": restarted}
    details = {"skyscene": sky_detections}
    if args.calibration_prior == "simulation":
        with py_warnings.catch_warnings():
            py_warnings.simplefilter("ignore")
            sim_detections, sim_seconds, sim_restarted = run_skyscene(
                scenes, seed=args.seed, chains=args.chains, warmup=args.warmup, draws=args.draws // args.thin,
                thin=args.thin, progress=not args.json, moves=moves, restart=not args.no_restart,
                prior=simulation_prior(), **tempering, swap_log=swaps[SIMULATION_PRIOR_RUN],
                existence_odds=args.existence_odds)
        results[SIMULATION_PRIOR_RUN] = score(scenes, sim_detections, sim_seconds, typed=True)
        details[SIMULATION_PRIOR_RUN] = sim_detections
        restarted[SIMULATION_PRIOR_RUN] = sim_restarted
    # the same runs scored with the share of draws as the probability (the summary's own, before
    # kernels.existence_odds): a same-run baseline of the existence probabilities
    frequency_runs = {}
    for name in list(details) if args.existence_odds else ():
        as_frequency = [[dict(d, probability=d["frequency"]) for d in found] for found in details[name]]
        frequency_runs[FREQUENCY_RUNS[name]] = name
        results[FREQUENCY_RUNS[name]] = score(scenes, as_frequency, results[name]["seconds_per_image"], typed=True)
    for name, (found, seconds) in classical.items():
        results[name] = score(scenes, found, seconds, typed=False)
    calibrations = {name: calibration(results[name]["matches"]) for name in (*details, *frequency_runs)}
    table, gap = calibrations["skyscene"]
    report = {
        "scenes": len(scenes), "shape": list(SHAPE), "objects": sum(len(s["truth"]) for s in scenes),
        "occluded_objects": sum(s["occluded"] for s in scenes),
        "difficult_objects": sum(t["difficult"] for s in scenes for t in s["truth"]),
        "settings": {"chains": args.chains, "warmup": args.warmup, "draws": args.draws, "thin": args.thin,
                     "seed": args.seed, "moves": moves or detect.kernel_moves(),
                     "restarts": [] if args.no_restart else list(detect.restart_schedule(args.warmup)),
                     **tempering},
        "chains_restarted": restarted,
        "detectors": {k: {kk: vv for kk, vv in v.items() if kk != "matches"} for k, v in results.items()},
        "calibration": table, "calibration_max_gap": gap,
        "calibration_summary": calibration_summary(table),
        "tempering": {name: tempering_summary(log) for name, log in swaps.items() if log},
    }
    if SIMULATION_PRIOR_RUN in calibrations:
        report["calibration_simulation_prior"], report["calibration_simulation_prior_max_gap"] = \
            calibrations[SIMULATION_PRIOR_RUN]
        report["calibration_simulation_prior_summary"] = calibration_summary(calibrations[SIMULATION_PRIOR_RUN][0])
    report["calibration_frequency"] = {name: {"table": calibrations[name][0], "max_gap": calibrations[name][1],
                                              "summary": calibration_summary(calibrations[name][0])}
                                       for name in frequency_runs}
    if args.details:
        from experiments.cli_support import write_json

        write_json(args.details, {"scenes": [{"noise": s["noise"], "truth": s["truth"],
                                              **{name: found[i] for name, found in details.items()}}
                                             for i, s in enumerate(scenes)]})
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report))
    if args.errors:
        print("\n".join(error_lines(scenes, sky_detections)))
    return 0


def error_lines(scenes: list[dict], detections: list[list[dict]]) -> list[str]:
    """One line per skyscene error (detections with probability >= 0.5 against the identifiable objects):
    false positives with their best IoU to any true object (a copy of a real object, or a spurious one) and
    their distance to the image border; misses with their visibility; type errors."""
    from experiments.detection_metrics import PROBABILITY_THRESHOLD, iou_matrix, match_objects

    lines = ["skyscene errors (scene, noise): kind, object, probability, best IoU with a true object, "
             "distance to the border (px)"]
    for i, (scene, found) in enumerate(zip(scenes, detections)):
        shown = [d for d in found if d["probability"] >= PROBABILITY_THRESHOLD]
        truth = scene["truth"]
        pairs = match_objects(shown, truth)
        matched_p = {p for p, _ in pairs}
        matched_t = {t for _, t in pairs}
        iou = iou_matrix(shown, truth) if shown and truth else np.zeros((len(shown), len(truth)))

        def where(o):
            border = min(o["x"], o["y"], SHAPE[1] - o["x"], SHAPE[0] - o["y"]) - o["size"]
            return f"{o['type']:<6} x {o['x']:6.1f} y {o['y']:6.1f} size {o['size']:5.1f} border {border:6.1f}"

        for p, d in enumerate(shown):
            if p not in matched_p:
                best = float(iou[p].max()) if truth else 0.0
                lines.append(f"  scene {i:2d} ({scene['noise']}): FP   {where(d)} p {d['probability']:.2f} "
                             f"best IoU {best:.2f}")
        for t, o in enumerate(truth):
            if t not in matched_t and not o["difficult"]:
                best = float(iou[:, t].max()) if shown else 0.0
                lines.append(f"  scene {i:2d} ({scene['noise']}): MISS {where(o)} best IoU {best:.2f}")
        for p, t in pairs:
            if shown[p]["type"] != truth[t]["type"] and not truth[t]["difficult"]:
                lines.append(f"  scene {i:2d} ({scene['noise']}): TYPE {where(truth[t])} called "
                             f"{shown[p]['type']} ({shown[p]['type_probabilities']})")
    return lines


def format_report(report: dict) -> str:
    """The benchmark as text tables."""
    def f(value, digits=3):
        return "   -" if value is None else f"{value:.{digits}f}"

    lines = [f"{report['scenes']} scenes {report['shape'][0]}x{report['shape'][1]}, {report['objects']} objects "
             f"({report['occluded_objects']} partly occluded, {report['difficult_objects']} difficult: ignored in the scores "
             f"except F1all); skyscene: {report['settings']}",
             "",
             f"{'detector':<9} {'noise':>5} {'prec':>6} {'recall':>6} {'F1':>6} {'F1all':>6} {'type':>6} {'|dK|':>6} {'s/img':>7}"]
    for name, res in report["detectors"].items():
        for level, row in res["by_noise"].items():
            lines.append(f"{name:<9} {level:>5} {f(row['precision']):>6} {f(row['recall']):>6} {f(row['f1']):>6} {f(row['f1_all']):>6} "
                         f"{f(row['type_accuracy']):>6} {f(row['count_error'], 2):>6} "
                         f"{res['seconds_per_image']:>7.2f}")
    tables = [("skyscene, default prior", report["calibration"], report["calibration_max_gap"],
               report.get("calibration_summary"))]
    if "calibration_simulation_prior" in report:
        tables.append((f"{SIMULATION_PRIOR_RUN}: skyscene under the scenes' own prior, simulation_prior()",
                       report["calibration_simulation_prior"], report["calibration_simulation_prior_max_gap"],
                       report.get("calibration_simulation_prior_summary")))
    for name, entry in report.get("calibration_frequency", {}).items():
        tables.append((f"{name}: the same run, probability = share of draws with the detection (before "
                       "kernels.existence_odds)", entry["table"], entry["max_gap"], entry["summary"]))
    for title, table, largest, summary in tables:
        lines += ["", f"calibration ({title}; all detections): bin, count, mean probability, fraction real, gap, "
                      "its standard error if calibrated (se_cal = sqrt(sum p(1-p))/n), the measured fraction's "
                      "binomial se, gap beyond 2 se_cal, Wilson 95% interval of the fraction real"]
        for row in table:
            gap = None if not row["count"] else row["fraction_real"] - row["mean_probability"]
            flag = "" if not row["count"] else ("  BEYOND 2 SE" if row["beyond_2se"] else "  within 2 SE")
            lines.append(f"  [{row['bin_lo']:.1f}, {row['bin_hi']:.1f})  {row['count']:>4}  "
                         f"{f(row['mean_probability'])}  {f(row['fraction_real'])}  {f(gap):>6}  "
                         f"{f(row['se_calibrated'])}  {f(row['se_observed'])}{flag}"
                         + ("" if not row["count"] else f"  [{row['wilson_lo']:.3f}, {row['wilson_hi']:.3f}]"))
        beyond = [f"[{r['bin_lo']:.1f}, {r['bin_hi']:.1f})" for r in table if r["beyond_2se"]]
        lines.append(f"largest gap to the diagonal: {largest:.3f}; bins beyond 2 se_cal: {', '.join(beyond) or 'none'}")
        if summary is not None:
            mid = summary["middle"]
            pooled = ("no detections" if not mid["count"] else
                      f"{mid['count']} detections, mean p {mid['mean_probability']:.3f}, fraction real "
                      f"{mid['fraction_real']:.3f} (Wilson 95% [{mid['wilson_lo']:.3f}, {mid['wilson_hi']:.3f}])")
            lines.append(f"ECE (count-weighted mean gap): {summary['ece']:.3f}; "
                         f"middle bins [0.1, 0.9) pooled: {pooled}")
    for name, t in report.get("tempering", {}).items():
        lines.append(f"parallel tempering ({name}): mean ladder {t['betas']}, mean swap acceptance per pair "
                     f"{t['swap_acceptance']}")
    restarted = ", ".join(f"{name} {n}" for name, n in report["chains_restarted"].items())
    lines.append(f"warm-up restarts at {report['settings']['restarts']}: chains restarted over {report['scenes']} "
                 f"scenes: {restarted}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
