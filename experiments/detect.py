"""``skyscene detect IMAGE``: a calibrated posterior over the objects in one image.

Pipeline
--------
1. **Validate everything first** -- the image (``experiments.image_io.read_image``), the type names or the
   prior file (``load_prior_or_fail``), the prior against the image shape -- so a user's mistake ends in one
   line and no output folder is touched.
2. **Prior and background.** Without ``--prior`` the defaults of ``experiments.default_prior`` are used
   (sizes and rates scaled to the image, appearance prior from the image's noise level). Where the
   sigma-clipped mesh estimate finds a varying background, ``--background auto`` (the default) subtracts
   that smooth estimate (``flatten_background``) and the default prior models what is left inside the
   likelihood with background tiles (``ScenePrior.background_tile``, side = the largest object's radius), so
   a slowly varying background in a photograph is not explained by spurious objects; ``--background
   flatten`` only subtracts the mesh estimate (also what ``auto`` does with ``--prior``), ``tiles`` only
   tiles the image as it is. The default prior's
   likelihood power is ``1 / tau``, ``tau`` the correlation area of the background residual
   (``default_prior.correlation_area``): 1 for white noise, ~1/69 for the coins photograph, whose
   residual texture would otherwise be explained by dozens of background-coloured discs.
3. **Sampling.** The kernel (``SceneRJMCMC`` with the mixture ``kernel_moves()``, the kernel's default) runs
   its chains one after another in one compiled loop (``experiments.sequential_sampler``; vectorised chains
   would run every branch of the window engine for every chain), with one tqdm progress bar on stderr. Every
   chain starts from the greedy scene of the fitted object candidates (``KERNEL_INIT``,
   ``experiments.greedy_start``; the proposal is fitted once and shared with the kernel) and warms up annealed
   (``KERNEL_OPTIONS``); where the annealing ends, chains stuck more than 10 nats of log joint below the best
   chain continue from a copy of it (``RESTART_FRACTIONS``, ``kernels.chain_restart``; warm-up only,
   ``--no-restart`` turns it off). With ``--replicas R > 1`` each chain is a parallel-tempering chain (``R``
   replicas at likelihood powers adapted in warm-up, swapping scenes every ``SWAP_EVERY`` iterations,
   ``kernels.replica_exchange``; off by default: ``DEFAULT_REPLICAS``). The sampler's program compiles in a
   background thread while the start and the chains' initial states are built
   (``SequentialSampler.precompile``). The command line keeps compiled programs in a persistent cache
   (``enable_compilation_cache``), so a second image of the same shape skips compilation. With ``--devices K``
   the chains instead run vectorised (``numpyro.infer.MCMC``, ``chain_method="vectorized"``) with the chain
   axis laid over a mesh of ``K`` local devices (``kernels.sharding``): the per-chain keys numpyro would split
   itself are placed ``chains / K`` per device and the compiled sampler is partitioned along them, so each
   device advances its own chains (the same draws as on one device; no tempering).
4. **Summaries.** Label-invariant detections (``kernels.detection_summary``: Hungarian clustering of the
   object samples across draws and chains), the occupancy map (``kernels.occupancy``), ArviZ
   ``InferenceData`` and its R-hat/ESS of the object count and the log likelihood.
5. **Outputs** (each written to a temporary name and renamed): ``detections.json`` (DESIGN.md's contract),
   ``overlay.png``, ``trace.png`` (trace and rank plots of the count and the log likelihood),
   ``posterior.nc`` and ``diagnostics.txt`` (with a ``WARNING`` line when R-hat > 1.01 or the chains
   disagree on the count).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings as py_warnings
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from experiments.cli_support import (UserError, add_common_options, atomic_path, load_prior_or_fail,
                                     non_negative_int, output_folder, positive_int, save_figure, write_json)
from experiments.compilation_cache import enable_compilation_cache

DEFAULT_CHAINS = 4
DEFAULT_WARMUP = 1500
DEFAULT_DRAWS = 1000
DEFAULT_REPLICAS = 1
"""Tempered replicas per chain (``experiments.sequential_sampler``'s parallel tempering; 1: none). Off by
default, as measured in session 12 (``bench_detection``, 40 scenes, and the coins photograph): two chains of
four replicas, 1000 warm-up iterations and 500 draws (12,000 replica-iterations against the default's 4 x
2,500 = 10,000) gave, against the untempered default, middle bins 0.1-0.9 pooled at mean probability 0.353
with 0.194 real (default 0.243 / 0.105), largest gap 0.660 (0.462), ECE 0.032 (0.035); under the simulation
prior 0.361 / 0.218 (0.333 / 0.229), largest gap 0.367 (0.507), ECE 0.041 (0.049). 90% of its middle-bin
detections were still held by one chain for >= 90% of the draws, and on the coins photograph seed 1 it made
4 false positives (the target allows 1). On the 20 scenes at sd 0.1 / 0.2 (``--levels 0.1,0.2``) two chains of
four replicas with the default 1500 + 1000 iterations did best (middle bins 0.335 mean against 0.258 real,
largest gap 0.245, against 0.232 / 0.040 and 0.732 untempered) at twice the sampling cost; without warm-up
restarts 0.342 / 0.279, largest gap 0.276: the restarts neither help nor hurt under tempering, within the
noise. ``--replicas R`` (and ``bench_detection --replicas``) runs it."""
SWAP_EVERY = 10
"""Iterations between the replicas' swap rounds."""
MIN_BETA = 0.2
"""The initial geometric ladder's lowest likelihood power (adapted in warm-up towards 30% swap acceptance)."""
RHAT_LIMIT = 1.01
MIN_REPORTED_PROBABILITY = 0.01
"""Detections rarer than this (transient births) are left out of ``detections.json``."""

def kernel_moves() -> dict[str, float]:
    """Move mixture of the detector and its weights (``SceneRJMCMC(moves=..., weights=...)``): the kernel's
    default mixture (``kernels.rjmcmc.DEFAULT_WEIGHTS``) -- births, replacements and refitting merges drawn
    from the image-fitted object proposal, polished by cheap local moves. (Session 1's own mixture, with
    data-driven and uniform births and slice moves, reached F1 0.57-0.86 on the benchmark; a slice move costs
    20-50 local moves.) Imported when needed, so ``--help`` and input errors do not load JAX.

    Session 14 (issue 5's calibration). The not-real detections with p >= 0.1 on ``bench_detection``'s 40
    scenes were sorted by cause: default prior 39 / scenes' prior 32. (i) A second detection on a true
    object another one matches: 10 / 17. (ii) A difficult true object matched at IoU < 0.5: 10 / 8.
    (iii) A small piece inside a matched true object: 13 / 6. (iv) Nothing true near: 6 / 1. 25 / 16 of
    them are held by one chain. Pieces probed in scenes 5, 26 and 28 were circles behind a correct disc,
    whose parameters agree to 0.01 px with or without the piece. Each was one spell of 44-61% of a chain's
    draws, with likelihood +0.7 / +1.3 / -9.6 nats and log prior 14 / 15 / 10 nats (about one object's
    ``log f``) below that chain's other draws. So they are slow births and deaths of nearly invisible
    objects, not the summary's clustering. Tried (40 and 120 benchmark scenes; the baselines are main's,
    which repeat to the digit):

    - ``split_merge_close`` at weight 1. Largest gap .462 -> .626 (default prior) and .507 -> .730 (scenes'
      prior); ECE .036 -> .039 and .049 -> .052; sky@sim F1 .969 -> .952.
    - A birth/death behind another object (an anchor drawn uniformly, the centre in its box, depth behind it,
      no larger than it; exact ratio, prior recovery passed). The code is in branch c14's history (4f3948c);
      its SBC of the summed centres failed (U-shaped ranks, p 5e-6), left undiagnosed. Over 40 scenes the
      pieces (iii) fell 13 -> 7 (one chain: 10 -> 3), but type (iv) rose 6 -> 13; largest gap .462 -> .759
      and .507 -> .750, ECE .036 -> .039 and .049 -> .047. Without the size limit it was worse (type (iv) 16).
    - That move plus prior births ``birth_death`` at weight 1, over 120 scenes against session 12/13's table:
      largest gap .876 -> .510 (default prior) and .518 -> .519 (scenes'); ECE .036 -> .045 and .034 -> .038;
      middle bins pooled 98 / .247 / .122 -> 115 / .324 / .183 (n / mean p / real) and 109 / .336 / .220 ->
      107 / .338 / .262; F1 .965 -> .959. Over its first 40 scenes: gap .696 / .628, ECE .045 / .047, and
      F1 at sd 0.02 .950.

    - Prior births ``birth_death`` at weight 1 alone, 40 scenes: largest gap .876 / .668, ECE .040 / .044;
      pieces (iii) 13 -> 7 and type (iv) 6 -> 13 here too.

    None is better on both priors, so the mixture is unchanged. Every changed mixture gave 7-9 pieces
    and 11-16 of type (iv) on the 40 scenes, where main gives 13 and 6: the change of random streams alone
    moves these counts that much, so 40 scenes cannot separate a move's effect on them from chance.

    Session 15: ``birth_death_hidden`` (births behind existing objects from q = p0 f + (1 - p0) / K sum_a g_a,
    g_a's centre uniform in anchor a's box and its depth behind a; deaths choosing object j with probability
    proportional to eps + exp(-n_j / tau), n_j its visible pixels; exact ratio, prior recovery, Geweke and SBC
    passed; the module, ``kernels/moves/hidden_objects.py``, and its tests are in main's history, merged with
    branch c15 and removed right after). Why the pieces stay (kept draws of main's chains, seed 0, default
    prior; three pieces showing 5-10 / 0 / 0 pixels): the death of a given piece is proposed 0.007-0.015 times
    an iteration and accepted with log A -3.9 / -2.1 / -1.6, the fitted proposal's prior floor q/f = 0.2 at
    the piece (no candidate there), so the expected wait, 700-3,400 iterations, is as long as the kept phase;
    with the behind-births log A would be -0.55 / +0.58 / +0.60. The move at weight 2 beside this mixture,
    judged on ``bench_detection --seed 0`` and ``--seed 1`` (the seed also draws the scenes: 80 scenes), both
    priors, against main. Pooled: largest gap .656 -> .516
    (default prior) and .592 -> .323 (scenes' prior); ECE .041 -> .043 and .043 -> .036; middle bins pooled
    75 / .266 / .093 -> 81 / .314 / .185 and 71 / .350 / .254 -> 82 / .338 / .268 (n / mean p / real);
    pieces (a detection's centre inside a matched, larger true object) 28 -> 21 and 25 -> 23. But F1 at
    sd 0.02 (default prior) fell .965 -> .943 pooled (.964 -> .931 on seed 0), under issue 5's 0.95: on
    scene 0 three of four chains sat ~100 nats below main's chains (K 8 against 6), each holding a large
    square behind a true one that shows 2-3 pixels the true square's fit misses -- at sd 0.02 those pixels
    are worth ~500 nats, so neither object can move alone: a local trap that the hidden births open (the
    three held copies of one state, the warm-up restart's copy). At weight 1 (seed 0) F1 at sd 0.02 was
    .937, largest gap .856, ECE .049. With prior births only (``p_prior = 1``: no births behind objects;
    weight 2, seed 0, default prior) F1 stayed .957 / 1.000 / .989 / .947 but the largest gap went
    .462 -> .834 and ECE .036 -> .039 (pieces 17 -> 11, nothing near 4 -> 8). So the move stays out of the
    mixture and out of the code. Session 14's SBC failure of ``birth_death_behind`` was probably not a wrong
    ratio: at that test's appearance prior (kappa = 1, capacity 2) the trusted moves alone also give U-shaped
    ranks of the summed centres (p 4e-11): stuck chains.

    Session 17: what the over-confident detections are (saved draws of ``bench_detection``'s sampler, 40
    scenes, seeds 0 and 1 pooled). Under the scenes' prior, of the 26 detections at p 0.3-0.9 (7 real) the 19
    unreal are: (a) chains that disagree (a chain's share >= 0.5 above another's) 13 -- the best chain (mean
    log joint) lacks the object and is > 10 nats above the chains that hold it 6, it holds it 4, within 10
    nats 3 --; (b) one object's draws split into two clusters that no draw holds together 3; (c) an IoU of
    0.3-0.5 with an otherwise unmatched true object 2; every chain holding it part of the time 1. Of the 33
    unreal at 0.1-0.3: (a) 16, (b) 11, (c) 4, shared 2. 11 of the 19 and 20 of the 33 sit on a *difficult*
    true object. The reported mean shape is not the cause: of the 52 unreal detections at 0.1-0.9 those with
    most of their member samples at IoU >= 0.5 with the true object (9) have a mean shape at IoU >= 0.5 too
    (second copies of an object another detection matched). The match rule is part of it: scored at IoU >=
    0.3 the same detections give largest gap .592 -> .460, ECE .0455 -> .0373 and the middle bins 70 at mean
    p .353 with .257 -> .357 real (default prior: .656 -> .462, .0400 -> .0278, 65 at .293 with .108 ->
    .215 real); the benchmark keeps IoU >= 0.5. Measured on the sampler's side, scenes' prior, seeds 0 and 1
    pooled, against largest gap .592, ECE .0455, middle bins 70 / .353 / .257 (n / mean p / real): a second
    warm-up restart at the warm-up's end (``RESTART_FRACTIONS`` (0.8, 1.0)) .670, .0475, 59 / .349 / .237;
    8 chains of 500 draws (1.6 times the iterations) .870, .0500, 56 / .304 / .214, F1 at sd 0.2 .965 ->
    .924; a warm-up of 3000 (annealed over 80%, restart at 2500; 1.6 times the iterations) .631 (a bin of one
    detection), .0402, 50 / .386 / .380 -- the middle bins within 0.01, but F1 at sd 0.2 .965 -> .945 and
    the top bin .971 -> .963 real (default prior, seed 0: .462 -> .569, ECE .0357 -> .0326, middle bins
    35 / .263 / .114 -> 39 / .238 / .179, F1 at sd 0.2 .960 -> .935; coins and cold start not measured);
    merging clusters that no draw holds together when their centres lie within the smaller's size
    (``kernels.detection_summary``), all pairs (seed 1): ECE .050 -> .057; only pairs one chain holds both
    of: .592, .0443, 64 / .343 / .234, default prior ECE .0400 -> .0417 -- merged descriptions of a faint
    object from different modes become one unmatched detection at a higher probability. None kept.

    Session 18 (``bench_detection --warmup 2500 --seed 0`` and ``--seed 1``: 80 scenes, both priors; main's
    figures as above, seeds 0 and 1 pooled; load 9-12 on the shared 2 cores). A warm-up of 2500 (annealed
    over 80%, restart at 2000, 500 iterations for the copies to decorrelate; 1.4 times the iterations):
    default prior largest gap .656 -> .865 (a 2-detection bin at .865, none real), ECE .0400 -> .0400,
    middle bins 65 / .293 / .108 -> 83 / .311 / .193 (n / mean p / real); scenes' prior .592 -> .607, ECE
    .0455 -> .0424, middle 70 / .353 / .257 -> 74 / .390 / .351, the [0.1, 0.2) bin 15 at .142 with .400
    real (now under-confident). F1 at sd 0.02 / 0.05 / 0.1 / 0.2 .965 / .989 / .975 / .905 (default
    prior; seed 0 against main's .964 / 1.000 / 1.000 / .960: .971 / 1.000 / .977 / .935), type accuracy
    .992 / 1.000 / 1.000 / .970. Better middle bins under both priors, but the largest gap is worse under
    both: not kept. Also measured on those runs' draws (a summary change, the chains untouched): each
    chain's draws weighted by an estimate of the posterior mass of the region it explores -- chains whose
    every cluster's share of draws agrees within 0.5 form one region g, ``w_c = Z_g / n_g``, ``log Z``
    by the Gibbs identity ``log Z = E[log p~] + H`` (H from each cluster's presence, type and Gaussian
    parameter entropies, plus ``log K!``), or ``H`` left out (``w_c ~ exp`` of the mean log joint). The
    weights are decisive (chains tens of nats apart) and often choose the wrong chain: ECE .0400 ->
    .0481 / .0561 (Gibbs / log joint) under the default prior and .0424 -> .0496 / .0456 under the
    scenes', the top bin .976 -> .953 / .943 real and .971 -> .959 / .959 (largest gap .450 / .461 and
    .550 / .562, a one- or two-detection bin). Not kept. (A swap of one region's objects between two
    chains at the same temperature is exact on the product of the chains' targets but only exchanges
    descriptions, so it cannot move the pooled probabilities; only a move within a chain can.)"""
    from kernels.rjmcmc import DEFAULT_WEIGHTS

    return dict(DEFAULT_WEIGHTS)


KERNEL_OPTIONS: dict[str, float] = {"anneal_warmup": 0.8, "anneal_count_penalty": 30.0}
"""Warm-up of the detector's chains (``SceneRJMCMC``'s annealed warm-up): over the first 80% of warm-up a
per-object penalty falling from 30 nats to 0 makes copies that explain little beyond their twin die (or
not be born) while the local moves polish the survivor; the kept draws are the posterior's either way.
Chains started greedily otherwise keep such copies, or one chain keeps a spurious object for the whole
run (a detection of probability ~1/chains that is rarely real). On 12 benchmark scenes: F1 0.913 ->
0.939, detections in the calibration bin [0.2, 0.3) 26 -> 17."""

SEQUENTIAL_CHUNK = 250
"""Iterations per compiled call of the sequential sampler (the progress bar advances between calls)."""
RESTART_FRACTIONS = (0.8,)
"""Warm-up restarts of stuck chains (``kernels.chain_restart``) at these fractions of warm-up, rounded to the
sequential sampler's chunk ends (``restart_schedule``; 1250 of the default 1500): where the annealed
warm-up's penalty has reached 0 (``KERNEL_OPTIONS``), so the chains' log joints compare the posterior's own
density, with a fifth of warm-up left for the copies to decorrelate. A chain that held its own description
of a crowded cluster or part of an object for its whole run (more than 10 nats below the best chain) made
a detection of probability ~1/chains that was rarely real: the calibration bin [0.2, 0.3) held 61
detections, 5% real, over 40 benchmark scenes; with the restart 21, 10% real (F1 0.917 -> 0.934 on 16 of
the scenes, paired). On the coins photograph the best chain of the coarsened posterior holds more
background discs than the others, and copying it raised the false positives from 5 to 10 (all 24 coins
found either way): that posterior itself prefers them."""
LEVEL0_MAX_WORK = 30e6
"""The one-image sampler's program compiles at XLA optimisation level 0 (``SequentialSampler``'s
``optimization_level``) when its sampling work -- ``chains replicas (warmup + draws) (2 R)^2`` pixel-iterations,
``R`` the prior's largest circumradius (the side of the likelihood windows scales with it) -- is below this;
else at XLA's default (2). Level 0 compiles ~2-3x faster and samples up to ~2x slower, computing the same
kernel (only float32 rounding of fused arithmetic may differ), so it pays where compilation dominates, as
on a small image. Measured cold (``SKYSCENE_COMPILATION_CACHE=off``, load ~4-5 on the shared 2 cores),
level 0 against 2: the 128 x 128 cold-start scene (work 20.5e6) 49.4 s -> 40.7 s for the whole command
(the wait for the compiler 22.9 s -> 9.8 s), the same detections; the coins photograph (work 57e6)
114 s -> 142 s. The line through the two savings (+8.7 s, -28 s) crosses zero at ~30e6. (The benchmark,
whose 40 images share one compilation, keeps the default.)"""
KERNEL_INIT = "greedy"
"""Chains start from ``experiments.greedy_start`` (greedy selection of the fitted object candidates);
"segmentation" (one object per blob, ``experiments.segmentation_start``), "empty" and "saturated" are the
other starts."""


class DetectionResult(NamedTuple):
    """Everything one detection run produces.

    document : the ``detections.json`` dict.
    summary : the ``PosteriorSummary`` (detections, count distribution).
    samples : per-draw sample sites, arrays of shape ``(chains, draws, ...)``.
    occupancy : (H, W) posterior probability that a pixel is covered by an object.
    idata : ArviZ ``InferenceData`` of the run.
    diagnostics : the diagnostics dict (also in ``document``).
    image : the image the sampler saw (background flattened, if it was).
    prior : the prior used.
    seconds : wall time of sampling (compilation included) and summarising.
    """

    document: dict
    summary: Any
    samples: dict
    occupancy: np.ndarray
    idata: Any
    diagnostics: dict
    image: np.ndarray
    prior: Any
    seconds: float


# -- command line --------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``skyscene detect``."""
    parser.add_argument("image", metavar="IMAGE", help="the image: PNG/JPEG (anything Pillow reads) or .npy")
    parser.add_argument("--types", default=None, metavar="NAMES",
                        help="comma-separated object types for the default prior (default circle,square)")
    parser.add_argument("--prior", default=None, metavar="PRIOR.toml",
                        help="a prior file (ScenePrior TOML) instead of the defaults scaled to the image")
    parser.add_argument("--chains", type=positive_int, default=DEFAULT_CHAINS,
                        help=f"number of chains (default {DEFAULT_CHAINS})")
    parser.add_argument("--warmup", type=non_negative_int, default=DEFAULT_WARMUP,
                        help=f"warm-up iterations per chain (default {DEFAULT_WARMUP})")
    parser.add_argument("--draws", type=positive_int, default=DEFAULT_DRAWS,
                        help=f"posterior draws per chain (default {DEFAULT_DRAWS})")
    parser.add_argument("--moves", default=None, metavar="NAME:WEIGHT,...",
                        help="the move mixture, e.g. birth_death_data:3,location:3,resize:2 "
                             "(default: the detector's tuned mixture)")
    parser.add_argument("--background", choices=BACKGROUND_MODES, default="auto",
                        help="a varying background: modelled by background tiles (tiles), subtracted first as a "
                             "smooth mesh estimate (flatten), neither (raw), or auto (default: the mesh estimate "
                             "subtracted, and background tiles where the default prior sees a varying background)")
    parser.add_argument("--no-restart", action="store_true",
                        help="do not restart stuck chains from the best chain during warm-up (restarts are "
                             "on by default; one-device runs only)")
    parser.add_argument("--replicas", type=positive_int, default=DEFAULT_REPLICAS, metavar="R",
                        help=f"parallel tempering: tempered replicas per chain (default {DEFAULT_REPLICAS}; 1 turns it "
                             "off; one-device runs only)")
    parser.add_argument("--devices", type=positive_int, default=1, metavar="K",
                        help="lay the chains over K local devices (default 1; --chains must be a multiple of K)")
    add_common_options(parser, default_out="detect_out")


def run(args: argparse.Namespace) -> int:
    """Validate the inputs, sample, and write the outputs into ``args.out``."""
    from experiments.image_io import read_image

    image = read_image(args.image)
    if args.prior is not None and args.types is not None:
        raise UserError("give either --types (for the default prior) or --prior, not both")
    types = parse_types(args.types) if args.types is not None else None
    moves = parse_moves(args.moves) if args.moves is not None else None
    if args.replicas > 1 and moves is not None and any(m.startswith("slice") for m in moves):
        raise UserError("--moves: the slice moves ignore the tempered replicas' likelihood power; "
                        "give --replicas 1 with them")
    if args.replicas > 1 and args.devices > 1:
        raise UserError("--replicas: parallel tempering runs on one device only; give --devices 1 with it")
    user_prior = load_prior_or_fail(args.prior) if args.prior is not None else None
    out = output_folder(args.out)
    check_devices(args.chains, args.devices)
    prepared, prior = prepare(image, types=types, prior=user_prior, background=args.background)

    enable_compilation_cache()
    result = detect(prepared, prior, seed=args.seed, chains=args.chains, warmup=args.warmup, draws=args.draws,
                    moves=moves, progress=True, devices=args.devices, restart=not args.no_restart,
                    replicas=args.replicas)
    write_outputs(out, image, result, source=str(args.image))
    count = sum(1 for o in result.document["objects"] if o["probability"] >= 0.5)
    print(f"{count} objects with probability >= 0.5 (posterior mean count {result.document['count_mean']:.2f}); "
          f"outputs in {out}/")
    for line in warning_lines(result.diagnostics):
        print(line)
    return 0


def check_devices(chains: int, devices: int) -> None:
    """``UserError`` unless ``devices`` local devices exist and divide ``chains``."""
    if devices == 1:
        return
    from kernels.sharding import check_layout

    try:
        check_layout(chains, devices, what="chains")
    except ValueError as err:
        raise UserError(f"--devices: {err}") from None


def parse_types(text: str) -> tuple[str, ...]:
    """``"circle,square"`` -> ``("circle", "square")``; ``UserError`` for unknown or repeated names."""
    from model.shapes import BUILTIN_TYPES

    names = tuple(n.strip() for n in text.split(","))
    if not names or any(not n for n in names):
        raise UserError(f"--types: expected comma-separated type names like circle,square, got {text!r}")
    unknown = [n for n in names if n not in BUILTIN_TYPES]
    if unknown:
        raise UserError(f"--types: unknown type(s) {', '.join(unknown)} (known: {', '.join(sorted(BUILTIN_TYPES))})")
    if len(set(names)) != len(names):
        raise UserError(f"--types: a type is listed twice in {text!r}")
    return names


def parse_moves(text: str) -> dict[str, float]:
    """``"location:3,resize"`` -> ``{"location": 3.0, "resize": 1.0}``; ``UserError`` for unknown moves or
    weights that are not positive numbers."""
    from kernels.move_registry import MOVES

    moves: dict[str, float] = {}
    for item in text.split(","):
        name, _, weight = item.strip().partition(":")
        if name not in MOVES:
            raise UserError(f"--moves: unknown move {name!r} (known: {', '.join(MOVES)})")
        try:
            value = float(weight) if weight else 1.0
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"--moves: the weight of {name} must be a positive number, got {weight!r}")
        moves[name] = value
    return moves


BACKGROUND_MODES = ("auto", "tiles", "flatten", "raw")
"""``--background``: ``auto`` (default) -- the mesh background subtracted, and for the default prior
background tiles on top where the mesh estimate finds a varying background (``default_prior``, "Background
tiles": the tiles' constant levels cannot follow the gradient inside a tile, the smooth estimate can); a
flat background keeps one component, and its flattening changes nothing; with ``--prior``, as ``flatten``.
``tiles`` -- background tiles (a given prior's ``[background] tile_size``, else of the largest object's
radius: ``default_prior.background_tile_size``), the image as it is. ``flatten`` -- the mesh background
subtracted. ``raw`` -- neither."""


def prepare(image: np.ndarray, *, types: Sequence[str] | None = None, prior=None, background: str = "auto"):
    """The image the sampler sees and the prior: ``(prepared_image, prior)``.

    ``background`` (``BACKGROUND_MODES``) says how a varying background is handled: by subtracting the
    smooth mesh background first (``experiments.default_prior``), in the likelihood by background tiles (the
    default prior's ``background_tile``), or both (``auto`` on a varying background). Without ``prior`` the
    default prior for ``types`` is built from the image, its likelihood power from the mesh background
    residual's correlation area (``default_prior.likelihood_power``: 1 for white noise). ``UserError`` if a
    given prior does not fit the image (an intensity map of another shape).
    """
    import dataclasses

    from experiments.default_prior import (DEFAULT_TYPES, background_tile_size, correlation_area, default_prior,
                                           estimate_background, flatten_background, likelihood_power)

    if background not in BACKGROUND_MODES:
        raise ValueError(f"background must be one of {BACKGROUND_MODES}, got {background!r}")
    # the mesh background serves the mode choice, the flattening and the correlation area: estimated once
    estimate = estimate_background(image) if background != "raw" or prior is None else None
    tiles = background == "tiles" or (prior is None and background == "auto" and not estimate.flat)
    flatten = background in ("auto", "flatten")
    prepared = flatten_background(image, estimate)[0] if flatten else np.asarray(image, np.float32)
    if prior is not None and tiles and prior.background_tile <= 0:
        prior = dataclasses.replace(prior, background_tile=background_tile_size(image.shape[:2]))
    if prior is None:
        # a photograph's residual texture is correlated over many pixels: the default prior coarsens the
        # likelihood by its measured correlation area (1 for white noise: the exact likelihood)
        prior = dataclasses.replace(default_prior(image.shape[:2], types if types is not None else DEFAULT_TYPES),
                                    likelihood_power=likelihood_power(correlation_area(image, estimate)),
                                    background_tile=background_tile_size(image.shape[:2]) if tiles else 0)
    try:
        prior.check_shape(tuple(image.shape[:2]))
    except ValueError as err:
        raise UserError(f"the prior does not fit the image: {err}") from None
    return prepared, prior


# -- sampling and summaries ----------------------------------------------------------------------------
def fitted_proposal(image: np.ndarray, prior):
    """The image-fitted object proposal (``kernels.moves.object_proposal``), fitted once per image: the
    greedy start's candidates and the kernel's fitted moves share it.

    With one background component (``prior.background_tile == 0``) every region is also refitted as in
    front of its neighbours and with its off-colour pixels as an occluder's (``occlusion_fits``): those
    scores compare pixels with ONE background colour, which is what that model says. With background tiles
    the model's background colour varies, the single-colour rules misfire, and they stay off. Measured
    (quiet, ``python -m experiments.bench_detection``, 40 flat scenes): F1 0.917 / 0.965 / 0.941 / 0.960
    at noise sd 0.02 / 0.05 / 0.1 / 0.2 without them, 0.936 / 1.000 / 1.000 / 0.960 with them, at 7.4
    against 4.3 s per image; on the coins photograph (tiles) they took 24 found / 2 false positives in
    88 s to 22 / 3 in 151 s. For the same reason the colour parts of two-colour regions are proposed too
    (``colour_splits``: an object beside one of a colour a noise sd or two away had no candidate of its
    own; the front fit keeps a part's candidate off its neighbour). Measured (load ~4, the same command,
    one run after the other): F1 0.936 / 1.000 / 1.000 / 0.960 -> 0.964 / 1.000 / 1.000 / 0.960, type accuracy 0.955 / 1.000
    / 0.977 / 0.972 -> 0.970 / 1.000 / 1.000 / 0.944, errors listed by ``--errors`` 17 -> 12 (scene 28's
    group: 5 false positives, a miss and a type error gone; scene 32's border group: 1 -> 3 false
    positives; at sd 0.2 one small circle cut by the border is called a square at p 0.68), 12.1 -> 11.3 s
    per image."""
    from kernels.moves.object_proposal import default_num_candidates, fit_object_proposal

    one_colour = prior.background_tile == 0
    return fit_object_proposal(np.asarray(image), prior, num_candidates=default_num_candidates(prior),
                               occlusion_fits=one_colour, colour_splits=one_colour)


def initial_scene(image: np.ndarray, prior, init: str = KERNEL_INIT, proposal=None):
    """The chains' start: the greedy candidate scene of ``image`` (from ``proposal``, default fitted here)
    for ``"greedy"``, its blob segmentation for ``"segmentation"``, else ``init`` itself (``"empty"`` /
    ``"saturated"``)."""
    if init == "greedy":
        from experiments.greedy_start import candidate_table, greedy_scene

        return greedy_scene(image, prior, candidate_table(image, prior, proposal))
    if init != "segmentation":
        return init
    from experiments.default_prior import noise_sd
    from experiments.segmentation_start import segmentation_scene

    return segmentation_scene(image, prior, noise_sd(image))


def build_kernel(seed: int = 0, moves: Mapping[str, float] | None = None, init="empty", proposal=None,
                 likelihood_power: float = 1.0):
    """The detector's ``SceneRJMCMC``: ``moves`` (default ``kernel_moves()``) with their weights, started
    from ``init`` (a ``Scene``, "empty" or "saturated"), its fitted moves drawing from ``proposal``
    (default: fitted to the image by the kernel), with the annealed warm-up ``KERNEL_OPTIONS``; under a
    prior with ``likelihood_power`` ``beta < 1`` the warm-up's per-object penalty is ``beta`` times as
    large (it is measured against likelihood gains, which the power scales by ``beta``)."""
    from kernels.rjmcmc import SceneRJMCMC
    from model.scene_model import scene_model

    moves = kernel_moves() if moves is None else moves
    options = dict(KERNEL_OPTIONS)
    options["anneal_count_penalty"] = options["anneal_count_penalty"] * float(likelihood_power)
    return SceneRJMCMC(scene_model, moves=tuple(moves), weights=dict(moves), init=init, seed=seed,
                       proposal=proposal, **options)


def sample(image: np.ndarray, prior, *, seed: int = 0, chains: int = DEFAULT_CHAINS, warmup: int = DEFAULT_WARMUP,
           draws: int = DEFAULT_DRAWS, moves: Mapping[str, float] | None = None, progress: bool = False,
           devices: int = 1):
    """Run the kernel: a ``numpyro.infer.MCMC`` after ``run`` (chains vectorised, move ids and acceptances
    collected as extra fields); with ``devices > 1`` the chains are laid over that many devices."""
    import jax
    import numpyro

    kernel = build_kernel(seed, moves, initial_scene(image, prior), likelihood_power=prior.likelihood_power)
    key = jax.random.PRNGKey(seed)
    if devices > 1:
        from kernels.sharding import device_mesh, shard_leading_axis

        # the per-chain keys numpyro splits from one key, laid over the mesh: the vectorised sampler is
        # then partitioned along the chains. NumPyro's progress bar dispatches one compiled step per
        # iteration; on forced host devices that stream of multi-device launches stalled a collective
        # (an XLA CPU rendezvous timeout), so the bar is off and the whole run is one compiled loop.
        key = shard_leading_axis(jax.random.split(key, chains), device_mesh(devices))
        if progress:
            print(f"sampling {chains} chains on {devices} devices ({warmup} warm-up + {draws} draws each)",
                  file=sys.stderr, flush=True)
        progress = False
    mcmc = numpyro.infer.MCMC(kernel, num_warmup=warmup, num_samples=draws, num_chains=chains,
                              chain_method="vectorized", progress_bar=progress)
    mcmc.run(key, np.asarray(image, np.float32), prior, extra_fields=("move_id", "accepted", "log_accept_ratio"))
    return mcmc


def restart_schedule(warmup: int, chunk: int = SEQUENTIAL_CHUNK) -> tuple[int, ...]:
    """The warm-up iterations at which stuck chains restart (``RESTART_FRACTIONS`` of ``warmup`` at the
    nearest chunk ends inside the warm-up; none for a warm-up of under about a chunk)."""
    from experiments.sequential_sampler import restart_iterations

    return restart_iterations(warmup, chunk, RESTART_FRACTIONS)


def optimization_level(prior, chains: int, warmup: int, draws: int) -> int | None:
    """0 when the sampling work ``chains (warmup + draws) (2 R)^2`` (``chains``: all replicas of all chains) is
    below ``LEVEL0_MAX_WORK``, else ``None`` (XLA's default level)."""
    work = chains * (warmup + draws) * (2.0 * prior.max_circumradius()) ** 2
    return 0 if work < LEVEL0_MAX_WORK else None


def sample_sequential(image: np.ndarray, prior, *, seed: int = 0, chains: int = DEFAULT_CHAINS,
                      warmup: int = DEFAULT_WARMUP, draws: int = DEFAULT_DRAWS,
                      moves: Mapping[str, float] | None = None, progress: bool = False, restart: bool = True,
                      replicas: int = DEFAULT_REPLICAS):
    """Run the kernel's chains one after another in one compiled loop (``experiments.sequential_sampler``):
    a ``ChainRun`` with ``get_samples``/``get_extra_fields`` like a finished ``numpyro.infer.MCMC``; with
    ``restart``, stuck chains restart from the best one at ``restart_schedule(warmup)``; ``replicas > 1``:
    parallel tempering (``SWAP_EVERY``, ``MIN_BETA``)."""
    import jax

    from experiments.sequential_sampler import SequentialSampler
    from kernels.moves.object_proposal import default_num_candidates, prior_only_proposal
    from model.scene import empty_scene

    init = KERNEL_INIT if KERNEL_INIT in ("empty", "saturated") else "empty"
    power = prior.likelihood_power
    # the compiled program reads the proposal from the chains' states, so it depends on the proposal's
    # shapes only: it compiles (most of a cold run) from a stand-in of the same shapes while the image's
    # proposal is fitted, the greedy start and the initial states are built
    shapes_only = prior_only_proposal(default_num_candidates(prior))
    stand_in = build_kernel(seed, moves, init, shapes_only, likelihood_power=power)
    sampler = SequentialSampler(stand_in, prior, chains=chains, chunk=SEQUENTIAL_CHUNK,
                                optimization_level=optimization_level(prior, chains * replicas, warmup, draws),
                                replicas=replicas, swap_every=SWAP_EVERY, min_beta=MIN_BETA)
    sampler.precompile(image, warmup=warmup, initial=empty_scene(prior.capacity))
    proposal = fitted_proposal(image, prior)
    kernel = build_kernel(seed, moves, init, proposal, likelihood_power=power)
    start = initial_scene(image, prior, proposal=proposal)
    _import_summary_modules()  # 1-2 s of imports, also while the compiler works
    return sampler.run(jax.random.PRNGKey(seed), image, warmup=warmup, draws=draws,
                       initial=None if isinstance(start, str) else start, progress=progress,
                       restart_at=restart_schedule(warmup) if restart else (), init_kernel=kernel)


def _import_summary_modules() -> None:
    """Import what the summaries and figures need (ArviZ, xarray, matplotlib), so that the imports run
    while the sampler compiles in its background thread rather than after sampling."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401

    import kernels.arviz_conversion  # noqa: F401  (ArviZ, xarray)


def detect(image: np.ndarray, prior, *, seed: int = 0, chains: int = DEFAULT_CHAINS, warmup: int = DEFAULT_WARMUP,
           draws: int = DEFAULT_DRAWS, moves: Mapping[str, float] | None = None,
           progress: bool = False, devices: int = 1, restart: bool = True,
           replicas: int = DEFAULT_REPLICAS) -> DetectionResult:
    """Sample the posterior of ``image`` under ``prior`` and summarise it (module docstring, steps 3-4);
    ``restart``: warm-up restarts of stuck chains (``RESTART_FRACTIONS``; the one-device sampler only)."""
    start = time.perf_counter()
    if devices > 1 and replicas > 1:
        raise ValueError("parallel tempering (replicas > 1) runs on one device only")
    if devices > 1:
        mcmc = sample(image, prior, seed=seed, chains=chains, warmup=warmup, draws=draws, moves=moves,
                      progress=progress, devices=devices)
    else:
        mcmc = sample_sequential(image, prior, seed=seed, chains=chains, warmup=warmup, draws=draws, moves=moves,
                                 progress=progress, restart=restart, replicas=replicas)
    from kernels.arviz_conversion import to_inference_data
    from kernels.detection_summary import detections_document, summarise_scene_posterior
    from kernels.occupancy import occupancy_map

    samples = {name: np.asarray(value) for name, value in mcmc.get_samples(group_by_chain=True).items()}
    extra = {name: np.asarray(value) for name, value in mcmc.get_extra_fields(group_by_chain=True).items()}
    move_names = mcmc.sampler.move_names
    # the occupancy map comes from kernels.occupancy (windowed rasterisation), not a full render per draw
    idata = to_inference_data(mcmc, occupancy=False)
    summary = summarise_scene_posterior(samples, prior, min_probability=MIN_REPORTED_PROBABILITY)
    shape = tuple(image.shape[:2])
    occupancy = occupancy_map(prior, samples, shape)
    seconds = time.perf_counter() - start
    diagnostics = diagnostics_dict(idata, samples, extra, move_names, prior.capacity, warmup=warmup, seconds=seconds,
                                   likelihood_power=prior.likelihood_power,
                                   restarts={int(t): src.tolist() for t, src in getattr(mcmc, "restarts", {}).items()},
                                   tempering=tempering_dict(mcmc))
    document = detections_document(summary, shape, diagnostics)
    return DetectionResult(document, summary, samples, occupancy, idata, diagnostics, np.asarray(image), prior, seconds)


def tempering_dict(run) -> dict | None:
    """Parallel tempering of a ``ChainRun``: replicas, every chain's final ladder and kept-phase swap
    acceptance per adjacent pair (``None`` without tempering)."""
    betas = getattr(run, "betas", None)
    if betas is None:
        return None
    return {"replicas": int(betas.shape[1]), "betas": np.round(betas, 4).tolist(),
            "swap_acceptance": np.round(run.swap_acceptance, 4).tolist()}


def diagnostics_dict(idata, samples: Mapping[str, np.ndarray], extra: Mapping[str, np.ndarray],
                     move_names: Sequence[str], capacity: int, *, warmup: int, seconds: float,
                     likelihood_power: float = 1.0, restarts: Mapping[int, Sequence[int]] | None = None,
                     tempering: Mapping[str, Any] | None = None) -> dict:
    """R-hat and bulk ESS (ArviZ, rank-normalised) of the count and the log likelihood, acceptance per move
    over the collected draws, each chain's most frequent count, capacity hits, the likelihood power the
    posterior was sampled under, the warm-up restarts (``{iteration: source chain of each chain}``), and
    warnings."""
    import arviz as az

    def stat(fn, var):
        value = float(fn(idata, var_names=[var])[var].values)
        return value if math.isfinite(value) else None

    counts = samples["num_objects"]
    chains, draws = counts.shape
    modes = [int(np.bincount(c).argmax()) for c in counts]
    move_id, accepted = extra["move_id"].reshape(-1), extra["accepted"].reshape(-1)
    acceptance = {}
    for m, name in enumerate(move_names):
        used = move_id == m
        acceptance[name] = float(accepted[used].mean()) if used.any() else None
    diag = {
        "rhat_count": stat(az.rhat, "num_objects") if chains > 1 else None,
        "ess_count": stat(az.ess, "num_objects"),
        "rhat_log_lik": stat(az.rhat, "log_likelihood") if chains > 1 else None,
        "ess_log_lik": stat(az.ess, "log_likelihood"),
        "acceptance": acceptance,
        "chain_count_modes": modes,
        "num_chains": int(chains), "num_draws": int(draws), "num_warmup": int(warmup),
        "capacity": int(capacity), "capacity_reached": bool(counts.max() >= capacity),
        "seconds": float(seconds), "likelihood_power": float(likelihood_power),
        "restarts": {str(t): [int(c) for c in src] for t, src in (restarts or {}).items()},
        "tempering": None if tempering is None else dict(tempering),
    }
    if chains > 1 and all(np.all(c == c[0]) for c in counts) and len(set(modes)) == 1:
        # every chain sat at the same count: R-hat is undefined (no variance) but the chains agree
        diag["rhat_count"] = diag["rhat_count"] if diag["rhat_count"] is not None else 1.0
    diag["warnings"] = warnings(diag)
    return diag


def warnings(diag: Mapping[str, Any]) -> list[str]:
    """Human-readable convergence problems: R-hat above ``RHAT_LIMIT`` (or undefined), chains whose most
    frequent counts differ, the capacity reached."""
    out = []
    for key, what in (("rhat_count", "object count"), ("rhat_log_lik", "log likelihood")):
        value = diag.get(key)
        if diag.get("num_chains", 1) > 1 and (value is None or value > RHAT_LIMIT):
            shown = "undefined" if value is None else f"{value:.3f}"
            out.append(f"R-hat of the {what} is {shown} (> {RHAT_LIMIT}): the chains have not converged; "
                       f"run longer (--warmup/--draws)")
    modes = diag.get("chain_count_modes", [])
    if len(set(modes)) > 1:
        out.append(f"the chains disagree on the number of objects (most frequent count per chain: {modes})")
    if diag.get("capacity_reached"):
        out.append(f"the object count reached the slot capacity ({diag['capacity']}); raise 'capacity' in the prior")
    return out


def warning_lines(diag: Mapping[str, Any]) -> list[str]:
    """``WARNING: ...`` lines for ``diagnostics.txt`` and the terminal."""
    return [f"WARNING: {w}" for w in diag.get("warnings", [])]


# -- outputs -------------------------------------------------------------------------------------------
def write_outputs(out: Path, image: np.ndarray, result: DetectionResult, source: str = "image") -> None:
    """Write the five outputs into ``out`` (each atomically)."""
    from experiments.overlay_plot import plot_overlay

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "detections.json", result.document)
    plot_overlay(image, result.document["objects"], result.occupancy, out / "overlay.png",
                 title=f"skyscene detect: {Path(source).name}")
    plot_trace(result.idata, out / "trace.png")
    with atomic_path(out / "posterior.nc") as tmp:
        result.idata.to_netcdf(str(tmp))
    with atomic_path(out / "diagnostics.txt") as tmp:
        tmp.write_text(diagnostics_text(result.diagnostics, source))


def plot_trace(idata, path: Path) -> None:
    """ArviZ trace plots (density and trace) and rank plots of the count and the log likelihood.

    A variable that never changed (e.g. a count stuck at one value) has no ranks or density to draw; its
    row says so instead of failing the whole figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import arviz as az
    import matplotlib.pyplot as plt

    names = ["num_objects", "log_likelihood"]
    # the log likelihood (~1e4-1e5 nats, float32) is drawn relative to its median in float64: its spread
    # can be a few nats, too narrow for ArviZ's density bins at that magnitude
    values = {name: np.asarray(idata.posterior[name].values, np.float64) for name in names}
    offset = float(np.median(values["log_likelihood"]))
    values["log_likelihood"] = values["log_likelihood"] - offset
    with py_warnings.catch_warnings():
        # the log likelihood is drawn as a posterior variable on purpose (a trace, not for LOO/WAIC)
        py_warnings.filterwarnings("ignore", message="log_likelihood variable found in posterior group")
        shown = az.from_dict(posterior=values)
    fig, axes = plt.subplots(len(names), 3, figsize=(13, 5.5), constrained_layout=True)
    for row, name in zip(axes, names):
        values = np.asarray(shown.posterior[name].values, float)
        if np.ptp(values) == 0:
            for ax in row:
                ax.text(0.5, 0.5, f"{name} constant at {values.flat[0]:g}", ha="center", va="center",
                        transform=ax.transAxes)
                ax.set_title(name)
            continue
        az.plot_trace(shown, var_names=[name], axes=row[None, :2], compact=True)
        az.plot_rank(shown, var_names=[name], ax=row[2])
        if name == "log_likelihood":
            for ax in row:
                ax.set_title(f"log_likelihood - {offset:.1f}")
    save_figure(fig, path, dpi=100)


def restart_text(restarts: Mapping[str, Sequence[int]]) -> str:
    """One line on the warm-up restarts: which chains continued from which, at which iteration."""
    if not restarts:
        return "warm-up restarts of stuck chains: none scheduled (off, or a warm-up of under a chunk)"
    parts = []
    for t, src in restarts.items():
        moved = [f"{c}<-{s}" for c, s in enumerate(src) if s != c]
        parts.append(f"iteration {t}: " + (", ".join(moved) + " (chain<-best chain)" if moved else "none stuck"))
    return "warm-up restarts of stuck chains: " + "; ".join(parts)


def tempering_text(tempering: Mapping[str, Any] | None) -> str:
    """One line on parallel tempering: each chain's ladder and swap acceptance per adjacent pair."""
    if not tempering:
        return "parallel tempering: off (one replica per chain)"
    parts = [f"chain {c}: powers {', '.join(f'{b:.3g}' for b in betas)}, swaps accepted "
             f"{', '.join(f'{a:.2f}' for a in acc)}"
             for c, (betas, acc) in enumerate(zip(tempering["betas"], tempering["swap_acceptance"]))]
    return f"parallel tempering, {tempering['replicas']} replicas per chain (replica 1.0 kept): " + "; ".join(parts)


def diagnostics_text(diag: Mapping[str, Any], source: str = "image") -> str:
    """The ``diagnostics.txt`` report."""

    def fmt(value, digits=3):
        return "undefined" if value is None else f"{value:.{digits}f}"

    lines = [f"skyscene detect: {source}",
             f"chains {diag['num_chains']}, warm-up {diag['num_warmup']}, draws {diag['num_draws']} per chain; "
             f"{diag['seconds']:.1f} s",
             "",
             f"object count     R-hat {fmt(diag['rhat_count'])}   ESS {fmt(diag['ess_count'], 0)}",
             f"log likelihood   R-hat {fmt(diag['rhat_log_lik'])}   ESS {fmt(diag['ess_log_lik'], 0)}",
             f"most frequent count per chain: {diag['chain_count_modes']}",
             f"capacity {diag['capacity']}" + (" (reached)" if diag["capacity_reached"] else " (not reached)"),
             f"likelihood power {diag.get('likelihood_power', 1.0):.4g}"
             + (" (coarsened: the background residual is spatially correlated)"
                if diag.get("likelihood_power", 1.0) < 1.0 else " (exact likelihood)"),
             restart_text(diag.get("restarts", {})),
             tempering_text(diag.get("tempering")),
             "",
             "acceptance rate per move (collected draws):"]
    for name, rate in diag["acceptance"].items():
        lines.append(f"  {name:<18} {'not used' if rate is None else f'{rate:.3f}'}")
    lines.append("")
    warn = warning_lines(diag)
    lines.extend(warn if warn else [f"OK: R-hat <= {RHAT_LIMIT} for the count and the log likelihood, "
                                    f"and the chains agree on the count"])
    return "\n".join(lines) + "\n"
