"""Posterior accuracy of the reversible-jump sampler on simulated scenes (issue 4).

    python -m experiments.accuracy_rjmcmc [--scenes 10] [--scene-ids 5,6,7] [--chains 4] [--warmup 1000]
                                          [--samples 1000] [--size 128] [--noise-sd 0.05] [--seed 0]
                                          [--chain-seed S] [--close-pair-weight W] [--no-occlusion-fits]
                                          [--no-context-refits] [--json] [--out DIR]

For each of ``--scenes`` simulated ``size x size`` images (circles and squares like the report's
Figure 4, drawn from the study's prior, with the true count spread evenly over 3..10 and flat colours
plus ``N(0, noise_sd^2)`` noise, ``model.simulate``; every object identifiable: at least half of it
visible and its colour ``MIN_CONTRAST`` away from the background's and its neighbours', see ``simulate``), run ``SceneRJMCMC`` from an EMPTY scene with
``--chains`` vectorised chains of ``warmup + samples`` iterations (default 4 x 2,000; warm-up annealed, and
where the annealing ends every chain more than 10 nats below its scene's best continues from a copy of
it, ``kernels.chain_restart``; the kept draws are the exact kernel's), and report

* the posterior mode of the object count against the truth (the target: right in at least 9 of 10),
* the posterior probability of the true count,
* R-hat of the count and of the log likelihood (ArviZ, rank-normalised split R-hat),
* the wall time: all scenes run as one compiled batch (``experiments.batched_posterior``, the images
  traced arguments of the kernel, ``--chains`` chains per scene vectorised), so the total includes one
  compilation and the per-scene figure is the total over the number of scenes.

``--scene-ids`` runs only those scenes of the ``--scenes`` layout (each scene's image depends only on its
number and ``--scenes``; the chains' random numbers depend on the subset and on ``--chain-seed``, so a
failing scene can be rerun with other chains). ``--close-pair-weight W`` puts the close-pair merge/split
(``CLOSE_PAIR_MOVE``) in the mixture at weight ``W`` (default ``CLOSE_PAIR_WEIGHT``; 0 leaves it out). The
object proposal is fitted with its occlusion fits on (``fit_object_proposal(occlusion_fits=True)``;
``--no-occlusion-fits``: off, the library default) and, by default, with the greedy scene's objects refitted
in context added to it (``experiments.context_refit``; ``--no-context-refits``: without). Prints a table (or
one JSON line with ``--json``) and writes ``accuracy.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from experiments.cli_support import (UserError, add_common_options, output_folder, positive_float, positive_int,
                                     write_json)

MIN_COUNT, MAX_COUNT = 3, 10
# Births from the refitted object proposal land on the likelihood's plateau; the plain prior-driven births
# (uniform or from the residual map) only made rough fragments here, so they are left out. Chains then
# settled on pairs of slightly-off copies of one object, which only a move that removes one copy AND refits
# the other resolves: the local moves (kernels.moves.local_refit) draw from the candidates near the pair,
# where the global replace/split_merge_fit hit the right one of ~100 rows about 1 % of the time. Local and
# slice moves polish what the fitted moves propose (fewer of them, for more merges, got 2/10 instead of 7/10).
MOVES = ("birth_death_fit", "replace_local", "split_merge_pair", "replace", "morph", "location",
         "slice_location", "slice_size", "resize", "rotate", "depth_swap")
WEIGHTS = (3.0, 3.0, 4.0, 1.0, 0.5, 2.0, 2.0, 2.0, 1.0, 1.0, 1.0)
# Annealed warm-up (kernels.rjmcmc): a per-object penalty of 30 nats falling to 0 over the first 80 % of
# warm-up kills copies that explain little beyond their twin while the slice moves polish the survivor
# (on scene 6 of 10, P(true count) 0.39 -> 0.96); the kept draws are the posterior's either way.
ANNEALING = {"anneal_warmup": 0.8, "anneal_count_penalty": 30.0}
# Warm-up restart (kernels.chain_restart): when the annealing ends (80 % of warm-up) every chain more than
# 10 nats below its scene's best chain continues from a copy of it. On seed 1 single chains sat 35-600 nats
# below the best for the whole run, and the count's mode followed them. An earlier restart (at half of
# warm-up) only cut the chains' diversity: the copies, still searching, spread out again by 80 nats.
RESTART_FRACTIONS = (0.8,)
# split_merge_close (kernels.moves.local_refit) aims the merge at near-duplicate pairs: split_merge_pair picks
# the pair's first object uniformly among ~9, so on seed 2's scene 6 the gainful merge (~15 nats) was proposed
# ~0.003 times per iteration. Added at weight 3 (--close-pair-weight 3) it gave 9/8/8 of 10 on seeds 0/1/2
# (fixing seed 2's scenes 6 or 8 in turn) against 10/9/7 without; on seeds 0 and 1 its splits left chains
# with a small circle hidden inside a slightly-off copy of a true one (16 nats below the truth), so it was
# left out. The object proposal's OCCLUSION_FITS (true objects with no candidate within
# 0.25 px: 15 -> 8 over seeds 0-2) places the candidates its merges and splits land on: with both, seeds 0/1/2
# gave 10/9/8 of 10 (OCCLUSION_FITS alone 10/8/8, neither 10/9/7), so the study uses both.
CLOSE_PAIR_MOVE = "split_merge_close"
CLOSE_PAIR_WEIGHT = 3.0
# Context refits (experiments.context_refit): the greedy scene's objects refitted, as every type, by the exact
# log joint with the other objects in place, added to each image's proposal at half its candidate mass. The
# table's own refit cannot see occluders or the border: seed 2 scene 8's circle behind another at the image
# border had no candidate within 56 nats of the truth (3 of 4 chains held it as a square), seed 1 scene 5's
# square behind a circle none within 98; with the refits both have one at the truth's log joint. Seeds
# 0/1/2/3: 10/10/10/10 of 10 (seed 2 scenes 6/8 P(true) 0.33/0.22 -> 0.97/0.92, seed 1 scene 5 -> 0.80)
# against 10/9/8/8 without (seed 3 held out: its scenes 6/8 P(true) 0.00/0.38 -> 0.83/0.59). The refits
# cost ~3-11 s per image on the loaded 2-core CPU; --no-context-refits leaves them out.
CONTEXT_REFITS = True
"""Add the context refits (``experiments.context_refit``) to every image's fitted proposal."""
CHUNK = 200
"""Iterations per compiled call of the batch sampler; restarts happen at multiples of it."""


def restart_iterations(warmup: int) -> tuple[int, ...]:
    """``RESTART_FRACTIONS`` of ``warmup`` rounded to multiples of ``CHUNK`` (those inside the warm-up)."""
    its = {int(round(f * warmup / CHUNK)) * CHUNK for f in RESTART_FRACTIONS}
    return tuple(sorted(t for t in its if 0 < t < warmup))


def study_prior(size: int, noise_sd: float):
    """Circles (radius 4-12) and squares (half side 4-10), ~6.5 objects per 128 x 128; NIG tied to the noise."""
    from model.appearance import NormalInverseGamma
    from model.prior import ScenePrior
    from model.shapes import circle, square

    scale = (size / 128.0) ** 2
    # colour prior sd 0.3 at the noise variance (experiments.default_prior's rule), noise variance ~ sd^2
    nig = NormalInverseGamma(mean=0.5, kappa=noise_sd ** 2 / 0.09, alpha=2.0, beta=noise_sd ** 2)
    return ScenePrior(types=(circle(rate=2.2e-4, radius=(4.0, 12.0)), square(rate=1.8e-4, half_side=(4.0, 10.0))),
                      appearance=nig, background=nig, capacity=max(24, int(24 * scale)))


def true_counts(num_scenes: int) -> list[int]:
    """Counts spread evenly over ``MIN_COUNT..MAX_COUNT``."""
    return [int(round(c)) for c in np.linspace(MIN_COUNT, MAX_COUNT, num_scenes)]


MIN_CONTRAST = 0.15
"""Least colour difference (3 noise sds at sd 0.05) between an object and the background or an object it
overlaps: a fainter object is not in the data (removing it RAISES the log joint), so no sampler could
count it and the study would test the simulator instead."""
MIN_VISIBLE = 0.5
"""Least visible fraction of every object's area (the rest may be hidden by objects in front)."""


def simulate(seed: int, prior, size: int, noise_sd: float, count: int):
    """An image whose scene is a prior draw with exactly ``count`` objects: ``(image, scene)``.

    Scenes are redrawn until every object shows at least ``MIN_VISIBLE`` of its area, and colours
    (``U(0.05, 0.95)``) until each object differs by ``MIN_CONTRAST`` from the background and from the
    objects it overlaps, so that every true object is identifiable from the image.
    """
    import jax
    import jax.numpy as jnp

    from model.prior import circumradius, object_area
    from model.render import owner_map
    from model.simulate import Appearance, paint, sample_scene

    key = jax.random.PRNGKey(seed)
    k_scene, k_colour, k_noise = jax.random.split(key, 3)
    for attempt in range(1000):
        scene = sample_scene(jax.random.fold_in(k_scene, attempt), prior, (size, size))
        scene = scene._replace(active=jnp.arange(prior.capacity) < count)  # the objects are iid given K
        owner = np.asarray(owner_map(prior, scene, (size, size)))
        visible = np.bincount(owner.reshape(-1), minlength=prior.capacity + 1)[:count]
        area = np.asarray(object_area(prior, scene.kind, scene.size, scene.size2))[:count]
        if np.all(visible >= MIN_VISIBLE * area):
            break
    radius = np.asarray(circumradius(prior, scene.kind, scene.size, scene.size2))
    xy = np.stack([np.asarray(scene.x), np.asarray(scene.y)], axis=-1)
    rng = np.random.default_rng(int(np.asarray(jax.random.randint(k_colour, (), 0, 2 ** 30))))
    background = rng.uniform(0.05, 0.95)
    colours = np.full(prior.capacity, 0.5)
    for i in range(count):
        overlaps = [j for j in range(i) if np.hypot(*(xy[i] - xy[j])) < radius[i] + radius[j]]
        for _ in range(1000):
            c = rng.uniform(0.05, 0.95)
            if abs(c - background) >= MIN_CONTRAST and all(abs(c - colours[j]) >= MIN_CONTRAST for j in overlaps):
                break
        colours[i] = c
    appearance = Appearance(jnp.asarray(colours[:, None], jnp.float32), jnp.asarray([background], jnp.float32))
    return paint(k_noise, prior, scene, appearance, (size, size), noise_sd), scene


def move_weights(close_pair_weight: float = CLOSE_PAIR_WEIGHT) -> dict[str, float]:
    """``{move: weight}`` of the study: ``MOVES``/``WEIGHTS``, plus ``CLOSE_PAIR_MOVE`` when its weight is > 0."""
    weights = dict(zip(MOVES, WEIGHTS))
    if close_pair_weight > 0:
        weights[CLOSE_PAIR_MOVE] = float(close_pair_weight)
    return weights


def fitted_proposal(image: np.ndarray, prior, occlusion_fits: bool = True, context_refits: bool = CONTEXT_REFITS):
    """The object proposal of the fitted moves for ``image``: ``fit_object_proposal`` with the kernel's
    number of rows and ``occlusion_fits`` (the study's default on); ``context_refits``: with the greedy
    scene's objects refitted in context added (``experiments.context_refit``)."""
    from kernels.moves.object_proposal import default_num_candidates, fit_object_proposal

    prop = fit_object_proposal(np.asarray(image), prior, num_candidates=default_num_candidates(prior),
                               occlusion_fits=occlusion_fits)
    if not context_refits:
        return prop
    from experiments.context_refit import context_proposal

    return context_proposal(np.asarray(image), prior, prop)


def run_scenes(seed: int, images: np.ndarray, prior, chains: int, warmup: int, samples: int,
               close_pair_weight: float = CLOSE_PAIR_WEIGHT, proposals: list | None = None) -> list[dict]:
    """Empty-start runs of every scene in one compiled batch (``experiments.batched_posterior``: the images
    are traced arguments of one compilation): per scene the count posterior and R-hats. ``proposals``: the
    images' fitted object proposals (default: ``fit_object_proposal``'s defaults, inside the kernel)."""
    import arviz as az
    import jax

    from experiments.batched_posterior import sample_batch

    draws = sample_batch(jax.random.PRNGKey(seed), images, prior, move_weights(close_pair_weight), chains=chains,
                         warmup=warmup, draws=samples, chunk=CHUNK, progress=True, sequential=True,
                         kernel_options=ANNEALING, restart_at=restart_iterations(warmup), proposals=proposals)
    out = []
    for b in range(images.shape[0]):
        counts = np.asarray(draws["num_objects"][b])
        rhat = az.rhat(az.convert_to_dataset({"num_objects": counts,
                                              "log_likelihood": np.asarray(draws["log_likelihood"][b])}))
        freq = np.bincount(counts.reshape(-1), minlength=prior.capacity + 1) / counts.size
        out.append({"mode": int(np.argmax(freq)), "count_probabilities": freq,
                    "rhat_count": float(rhat["num_objects"]), "rhat_log_lik": float(rhat["log_likelihood"])})
    return out


def _scene_ids(text: str) -> list[int]:
    try:
        ids = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated scene numbers, got {text!r}") from None
    if not ids or ids[0] < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative scene numbers, got {text!r}")
    return ids


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the accuracy study."""
    parser.add_argument("--scenes", type=positive_int, default=10, help="number of simulated scenes (default 10)")
    parser.add_argument("--scene-ids", type=_scene_ids, default=None,
                        help="comma-separated scene numbers of the --scenes layout to run (default all), e.g. 5,6,7")
    parser.add_argument("--chains", type=positive_int, default=4, help="chains per scene (default 4)")
    parser.add_argument("--warmup", type=positive_int, default=1000, help="warm-up iterations (default 1000)")
    parser.add_argument("--samples", type=positive_int, default=1000, help="kept iterations (default 1000)")
    parser.add_argument("--size", type=positive_int, default=128, help="image side in pixels (default 128)")
    parser.add_argument("--noise-sd", type=positive_float, default=0.05, help="pixel noise sd (default 0.05)")
    parser.add_argument("--chain-seed", type=int, default=None,
                        help="seed of the chains' random numbers (default 1000 * --seed + 500); the images follow "
                             "--seed alone, so repeats of a scene with other chains differ only here")
    parser.add_argument("--close-pair-weight", type=float, default=CLOSE_PAIR_WEIGHT,
                        help=f"weight of the {CLOSE_PAIR_MOVE} move in the mixture (default {CLOSE_PAIR_WEIGHT:g}; "
                             "0: not used)")
    parser.add_argument("--no-occlusion-fits", dest="occlusion_fits", action="store_false",
                        help="fit the object proposal without its occlusion fits "
                             "(fit_object_proposal(occlusion_fits=False))")
    parser.add_argument("--context-refits", dest="context_refits", action="store_true", default=CONTEXT_REFITS,
                        help="add the greedy scene's objects refitted in context to the fitted proposal "
                             "(experiments.context_refit; the default)")
    parser.add_argument("--no-context-refits", dest="context_refits", action="store_false",
                        help="the fitted proposal without the context refits")
    parser.add_argument("--json", action="store_true", help="print one JSON line instead of the table")
    add_common_options(parser, default_out="accuracy")


def run(args: argparse.Namespace) -> int:
    """Run the study; print the table or JSON; write ``accuracy.json``."""
    if args.size < 32:
        raise UserError(f"--size must be at least 32, got {args.size}")
    if args.close_pair_weight < 0 or not np.isfinite(args.close_pair_weight):
        raise UserError(f"--close-pair-weight must be a finite number >= 0, got {args.close_pair_weight}")
    if args.chains < 2:
        raise UserError("--chains must be at least 2 (R-hat needs several chains)")
    ids = args.scene_ids if args.scene_ids is not None else list(range(args.scenes))
    if ids[-1] >= args.scenes:
        raise UserError(f"--scene-ids: scene {ids[-1]} is not among the {args.scenes} scenes (0..{args.scenes - 1})")
    out = output_folder(args.out)
    prior = study_prior(args.size, args.noise_sd)
    # scene i is the same image whichever subset runs (its seed and count follow from i and --scenes)
    counts = [true_counts(args.scenes)[i] for i in ids]
    images = np.stack([np.asarray(simulate(args.seed * 1000 + i, prior, args.size, args.noise_sd, count)[0])
                       for i, count in zip(ids, counts)])
    start = time.perf_counter()
    chain_seed = args.seed * 1000 + 500 if args.chain_seed is None else args.chain_seed
    proposals = [fitted_proposal(image, prior, args.occlusion_fits, args.context_refits) for image in images]
    results = run_scenes(chain_seed, images, prior, args.chains, args.warmup, args.samples, args.close_pair_weight,
                         proposals)
    wall = time.perf_counter() - start
    rows = []
    for i, count, res in zip(ids, counts, results):
        rows.append({"scene": i, "true_count": count, "posterior_mode": res["mode"],
                     "p_true_count": float(res["count_probabilities"][count]), "correct": res["mode"] == count,
                     "rhat_count": res["rhat_count"], "rhat_log_lik": res["rhat_log_lik"],
                     "wall_seconds": wall / len(counts)})
    # R-hat is inf (chains constant at different counts) or NaN (all constant, equal): JSON gets null
    finite = lambda v: v if np.isfinite(v) else None  # noqa: E731
    rows = [dict(r, rhat_count=finite(r["rhat_count"]), rhat_log_lik=finite(r["rhat_log_lik"])) for r in rows]
    rhat_k = [r["rhat_count"] for r in rows if r["rhat_count"] is not None]
    rhat_ll = [r["rhat_log_lik"] for r in rows if r["rhat_log_lik"] is not None]
    summary = {
        "num_scenes": len(rows), "num_correct": int(sum(r["correct"] for r in rows)),
        "chains": args.chains, "iterations_per_chain": args.warmup + args.samples, "size": args.size,
        "noise_sd": args.noise_sd, "chain_seed": chain_seed, "close_pair_weight": args.close_pair_weight,
        "occlusion_fits": bool(args.occlusion_fits), "context_refits": bool(args.context_refits),
        "total_wall_seconds": wall,
        "max_rhat_count": max(rhat_k) if rhat_k else None, "max_rhat_log_lik": max(rhat_ll) if rhat_ll else None,
        "scenes": rows,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "accuracy.json", summary)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{'scene':>5} {'true K':>6} {'mode':>5} {'P(true)':>8} {'R-hat K':>8} {'R-hat LL':>9} {'wall s':>7}")
    for r in rows:
        rk, rl = (f"{v:.3f}" if v is not None else "-" for v in (r["rhat_count"], r["rhat_log_lik"]))
        print(f"{r['scene']:>5} {r['true_count']:>6} {r['posterior_mode']:>5} {r['p_true_count']:>8.3f} "
              f"{rk:>8} {rl:>9} {r['wall_seconds']:>7.1f}")
    print(f"posterior mode = truth in {summary['num_correct']}/{summary['num_scenes']} scenes; "
          f"{args.chains} chains x {args.warmup + args.samples} iterations; "
          f"total wall {summary['total_wall_seconds']:.0f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.accuracy_rjmcmc``."""
    parser = argparse.ArgumentParser(prog="python -m experiments.accuracy_rjmcmc", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
