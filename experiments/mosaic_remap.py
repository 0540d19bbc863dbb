"""The final map re-detected from the flight's mosaic, the path re-fitted to it, then the final pass.

Why
---
The final pass (``kernels.map_smoothing.rejuvenate_map``) moves each particle's world along its own pose
path. The likelihood is so sharp that a path error of 0.1 px costs the true world 30,000-45,000 nats,
so at the filter's paths (0.06-0.25 px RMS) the map's posterior prefers compensating pieces (slivers,
duplicates), and the greedy joint climb of session 13 (one stack at a time, then the poses) stalled at
F1 .868 because the pieces together hold the path (``kernels.map_smoothing``'s docstring). This stage
re-initialises the map globally, inheriting none of the filter's pieces:

1. from the best final particle's path ``x^f`` (largest weight), the world mosaic of the frames with its
   noise equalised to one frame's (``kernels.flight_mosaic``);
2. the single-image detector on the mosaic (``experiments.detect``'s sampler: the fitted proposal, the
   greedy start, the annealed warm-up that kills copies, ``MOSAIC_CHAINS`` chains of ``MOSAIC_WARMUP`` +
   ``MOSAIC_DRAWS`` iterations), its detections of posterior probability >= 1/2, smaller objects in front,
   then pruned (``PRUNE``): removed one at a time while a removal raises the log joint of the frames'
   pixels on the world grid along ``x^f`` -- the moment mosaic's count-weighted likelihood, on its
   homogeneous pixels (``kernels.flight_mosaic.flight_moments``, ``homogeneous_moments``;
   ``experiments.greedy_start.prune_scene``) -- and moved into world coordinates;
3. ``ROUNDS`` rounds of: every object refitted to all frames given the path
   (``kernels.object_refit``), the structural climb -- pairs of touching objects replaced by one, objects
   large enough replaced by two, refitted on all frames, where that raises ``log PP(X) + sum_c log m``
   (``kernels.structure_refit``, ``RESTRUCTURE``; session 17, below) --, every object re-typed where another
   type of equal area, refitted, raises ``log PP(X) + sum_c log m`` (``kernels.type_refit``, ``RETYPE``;
   session 16, below), then the path re-fitted given the map (``kernels.path_refit``, three sweeps), giving
   ``(X*, x*)``: a deterministic climb, each of its steps raising its objective given the rest;
4. the normal final pass from ``X*`` at ``x*`` for every particle, the caller's ``num_steps x num_particles``
   spent as ``num_steps / PASS_SPLIT`` steps on ``PASS_SPLIT x num_particles`` particles (session 15, below).

What the final map targets
--------------------------
Steps 1-3 are a deterministic function of the frames and ``x^f`` (plus the detector's and the noise's
keys): ``x*`` is a plug-in estimate of the path (a coordinate-ascent mode of the joint given the start),
not a draw, and ``X*`` only the pass's starting point. Step 4 is exact: a reversible-jump MCMC kernel
leaving ``p(X | x*, y_{0:T-1}) propto PP(X) prod_c m(S_c(0:T-1))`` invariant (``map_smoothing``'s
argument with every particle's path set to ``x*``), so the map reported is an MCMC approximation of the
map's posterior GIVEN THE RE-FITTED PATH ``x*`` -- not of the filter's joint posterior ``pi_T``, whose
path uncertainty it drops (the track's poses, sds and evidence stay the filter's).

Measured (session 14; scratch runs on the saved final filter states of ``bench_flight``'s nine flights,
seeds 0 / 3 / 6; the truth enters the scores only). Map F1 after the normal pass .703 1.00 .741 .643 .636
.857 .667 .828 .621 (mean .744); of the mosaic's map (step 2) .743 .833 .690 .818 .800 1.00 .778 1.00
.909 (.841); after step 3 .800 .957 .714 .818 .842 1.00 .824 1.00 .857 (.868, the session-13 greedy
climb's figure, here without inheriting a piece); after step 4 .848 .815 .741 .750 .696 .923 .800 .923
.800 (.811). The best particle's path RMS error .165 .126 .161 .134 .063 .143 .246 .069 .083 -> .111
.095 .147 .127 .048 .082 .204 .039 .061 px; ``sum_c log m`` after step 3 667-683k nats, the truth's at the
true path 688.5-689.3k. The pass re-adds pieces at ``x*`` (still 0.04-0.2 px off): the posterior given
that path prefers them, which is why step 4 scores below step 3.

The product (``python -m experiments.bench_flight --flights 3 --filters rbpf --seed S --json
--final-map mosaic|pass``, S = 0, 3, 6). Helper B's runs, with the pass's newest-frame refit merge of
session 13: map F1 .933 .846 .714 .750 .667 .857 .818 .889 .833 (mean .812) against the pass alone's
.703 1.00 .741 .643 .636 .857 .667 .828 .621 (.744). On the merge with the pass's all-frames refits
(``kernels.map_smoothing``, session 14; the two modes run side by side on the shared 2-core machine):
**.933 .917 .741 .818 .696 .857 .842 .960 .870 (mean .848)** against the pass alone's .750 .957 .741
.720 .667 .923 .800 .857 .750 (.796): better on six flights, equal on one, worse on two (flights 1 and
5). The stage took 18-30 s a flight once compiled (detection 9-17 s, climb 3-7 s, pass 5-9 s; 37-62 s on
a process's first flight, compilation included) against 7-9 s for the pass alone; the filter itself is
unchanged (frames/s as before).

Where the route falls short of 0.9 (same saved states, scratch): (a) the detector on the mosaic, even
at the TRUE path: F1 of its map .765 .957 .714 .857 .762 1.00 .947 .960 .750 (mean .857), after the
object refit .874, after the pass .835 (the pass from the true world at the true path: .993), ``sum_c log m``
3,000-20,000 nats below the truth's -- clusters of overlapping objects and objects at the flight's edge
(equal noise also discards the mosaic's averaging gain: its pixels carry one frame's noise); (b) the
path re-fit converges only partly (.134 -> .127 px on flight 3; a third round and a second pass moved it
by < 0.01 px and gave mean F1 .805); (c) the pass at ``x*`` re-adds pieces (.868 -> .811).

Step 2's pruning (session 15, same saved states, scratch; the mosaic detector's map F1 before and after):
at the true path .788 .833 .800 .800 .727 1.00 .941 1.00 .833 (mean .858) -> .839 .870 .800 .800 .800 1.00
.941 1.00 .833 (.876); at the best particle's path .765 .769 .714 .857 .762 1.00 .778 .960 .870 (.831) ->
.839 .833 .714 .857 .842 1.00 .778 1.00 .870 (.859): 0-3 objects removed per flight, better on four flights,
worse on none. The false positives it leaves are mostly pieces beside a found object (IoU .3-.7 with it)
and objects at the flight's edges seen in 1-9 frames; the misses are objects under 1 sd of contrast
(4 of 12 at the true path) and members of clusters of touching objects.

What did not work (session 15, same saved states, the mosaic detector's map at the true path): the
detector's chains on the moment mosaic itself (its likelihood instead of the equal-noise image's, the
mean image feeding the proposals): F1 mean .596 (.722 .541 .595 .621 .452 .444 .727 .727 .533), 12-22
objects: the edge pixels' mixed observations make pieces along every object's rim win (flight 1: the map
found scored 50,000 nats above the truth); on the homogeneous pixels only, .677 on flights 0 1 4 8
(.933 .606 .500 .667): the truth then scores 9,600-11,600 nats above the maps found, so the chains (their
annealed warm-up and count penalty tuned for one frame's gains) no longer reach it; with the likelihood
tempered to ``beta = 0.1`` no better (flights 1 4: .552 .667), at ``beta = 1/30`` flight 1 as before (.833).
Greedy additions of the fitted candidates after the pruning, on the same moments: .634 .800 .688 .692 on
flights 0-3 (pieces again).

What did not work (same saved states): the filter's own frame-0 kernel chains (no annealed warm-up)
on the mosaic: 16-36 objects, duplicates and rings, so frames overflowed the renderer's 16 visible
objects and the pass and the pose search stalled (F1 .40-.84); the mosaic without equal noise: 36
objects on flight 3, along its one-frame edges; re-fitting the path to the mosaic's map before the
objects (flight 4: .063 -> .116 px, flight 8: .083 -> .179 px: the map's own errors pull the poses).

Session 15: the joint pass and the pass's shape (step 4 only; ``kernels.map_smoothing``, "The joint pass",
has the table). On the nine saved states with steps 1-3 cached: the pose sweeps that make step 4 an exact
MCMC kernel for the joint ``p(x, X | y)`` leave the map F1 where it was (800 x 4: .848 with and without;
400 x 8: .878 with, .880 without) and move the path by 0.003-0.01 px (the likelihood is a step function of
one frame's pose, and the map holds the path's error): off here (``FRAME_SWEEP_WEIGHT``,
``BLOCK_SWEEP_WEIGHT``), so step 4 still targets the map given ``x*``. Half the steps on twice the
particles (``PASS_SPLIT = 2``) gave .933 .917 .741 .857 .762 1.00 .842 1.00 .870 (mean .880) against the
product's .848, better on four flights, worse on none (200 x 16: .867; 1600 x 2 with the sweeps: .795):
kept. The climb (step 3) was not tried without: it brings the path 0.01-0.05 px closer to the truth on
eight of nine flights (RMS .165 .126 .161 .134 .063 .143 .246 .069 .083 -> .123 .113 .143 .111 .065 .093
.210 .053 .042 px), where the pass's pose moves manage 0.003-0.01, so they cannot stand in for it.

Session 15, both changes together (step 2's pruning, ``PRUNE``, and step 4's ``PASS_SPLIT``; the lead's
merge, quiet machine, ``python -m experiments.bench_flight --flights 3 --filters rbpf --seed S --json``,
S = 0, 3, 6): map F1 **.966 .870 .741 .857 .889 1.00 .842 1.00 .870 (mean .893)** against .848 before, the
pruning alone .856 (helper B's runs) and the split alone .880: better than the split alone on flights 0 and
4, worse on flight 1 (.917 -> .870), equal on six; still below 0.9 on six flights. The final stage took
17-21 s a flight once compiled (detection 10-12 s, climb 2-4 s, pass 5-6 s) and 38-43 s on a process's
first flight; the filter's figures are unchanged (its code is).

Session 16: re-typing in step 3 (``RETYPE``, ``kernels.type_refit``). At the TRUE path (the nine saved states,
steps 1-3 with the object refits only; scratch, the truth enters the scores only) the map after step 3 scored
F1 .903 .957 .833 .900 .800 1.00 .824 1.00 .833 (mean .894), ``sum_c log m`` 2,400-20,900 nats below the true
world's. Per error, the all-frames gain of the single-object fix (``log PP`` change included): of the 9 misses,
7 gain when the true object is added (+25 to +1,851 nats; two of them, flight 6, are the two halves of one map
object across a touching pair) and 2 lose (-9: flight 3's, between two map objects; -16: flight 4's, 0.2 sd of
contrast in 4 frames); of the 12 false positives only
2 gain when removed (+9, +19): the others hold pixels (removal -88 to -36,719 nats), being duplicates beside a
found object or objects of the WRONG TYPE's missing corners -- flight 0's true square of half side 5.5 held as a
circle of radius 7.8 (the true object in its place: +7,758 nats), its square of 6.0 as a circle of 6.8 (+1,111).
Re-typing at the true path: F1 .933 .957 .833 .900 .800 1.00 .941 1.00 .833 (mean .911), the gap to the truth
closed by 194-6,415 nats on seven flights, lowered on none. The product's stage on the saved states (steps
1-2 shared, then step 3 and step 4 with the product's keys; main's figures are reproduced exactly), map F1
after step 4, main -> re-typing: .966 -> .966, .870 -> .957, .741 -> .769, .857 -> .952, .889 -> .842, 1.00 ->
1.00, .842 -> .889, 1.00 -> 1.00, .870 -> .870 (mean .893 -> .916): better on four flights, worse on one (flight 4: step 3
equal at .842, the pass's draw differs), equal on the rest. Step 3 took 64-165 s against 9-23 s on the loaded
shared machine (load ~10 on 2 cores; before the own-type branch was skipped, which halves the ascents).

The product (``python -m experiments.bench_flight --flights 3 --filters rbpf --seed S --json``, S = 0, 3, 6,
with session 16's summary of visible objects, ``kernels.detection_summary``): map F1 **.966 .957 .769 .952 .889
1.00 .889 1.00 .870 (mean .921)** against .893; the filter unchanged (pose, heading, ESS bit-identical). On a
slow, quiet machine the stage took 38-67 s a flight once compiled, 77-126 s on a process's first flight
(detection 13-29 s, climb 10-52 s, pass 8-46 s); main's stage in the same minutes 29-30 s (seed 0, flights 1-2;
climb 6-7 s).

Re-typing in the first round only (the same product runs, same machine, later minutes): the same F1 on eight
flights, flight 6 .889 -> .842, the climb about 25-50% shorter; so both rounds re-type.

What did not work (session 16, same states): residual-driven births on all frames -- candidates from a matched
filter ``|sum_D e|^2 / (2 sigma^2 sum_D n)`` of the moment mosaic's residual ``e = a - n mu_owner`` against the
map's fitted colours (homogeneous pixels), screened by their unrefitted all-frames gain, the best refitted on all
frames (``kernels.object_refit``) and added in front, behind, or in place of the map objects they cover when
``log PP + sum_c log m`` rose. At the true path they added pieces, not the misses: flights 0 2 8 .903 .833 .833
-> .824 .759 .815 (+1,300 to +7,200 nats: the likelihood prefers the pieces that fill a wrong-typed or misplaced
object's edges); restricted to candidates lying >= 80% on the background, flight 2 .833 -> .759, flight 8 .833
-> .815 (the miss found, two edge objects with it); after re-typing, flights 2 8 0 6 .833 .833 .933 .941 -> .786
.846 .933 .941. Not kept.

Session 17: the structural climb in step 3 (``RESTRUCTURE``, ``kernels.structure_refit``: pairs of touching objects
replaced by one, objects large enough replaced by two, refitted on all frames, kept when ``log PP + sum_c log m``
rises). At the TRUE path (session 16's step-3 worlds with re-typing, one sweep, then refit, re-typing and a
second sweep; scratch) flights 2 4 6 8: map F1 .833 .800 .941 .833 -> .917 .889 1.00 .833, the gap of ``log PP +
sum_c log m`` to the true world's closed by 1,472 / 57 / 2,131 / 0 nats (flight 6: the object over the touching
pair split; flight 2: two merges, two splits; flight 4: one merge; flight 8: its span of two, a circle of
radius 7.7 over two true circles, is not split from the halves' starts, -1,045 nats at the particle path).
The product's stage on the nine saved states (steps 1-2 cached and shared, then step 3 and step 4 with the
product's keys; main's figures reproduced exactly), map F1 after step 4, main -> climb: .966 -> .966, .957 -> .917, .769 -> .880, .952 -> .952,
.889 -> .889, 1.00 -> 1.00, .889 -> .947, 1.00 -> 1.00, .870 -> .870 (mean .921 -> .936); after step 3 .966 .870
.769 .952 .842 1.00 .778 1.00 .870 -> .966 .957 .846 .952 .842 1.00 .947 1.00 .870: better on two flights after
the pass (three after step 3), worse on one by one object (flight 1: step 3 .870 -> .957, the pass's draw then
differs). Step 3 on flight 6, compiled, in the same minutes on the loaded machine (load ~5): 21.4 s -> 34.7 s
(the two sweeps 13.6 s), +31 s on a process's first flight (compilation). A first version that required the
split's halves to lie a LARGER equal-area radius apart rejected flight 6's true pair (centres 4.4 px apart,
radii 4.6 and 3.8): .889 there, the same elsewhere.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from kernels.flight_filter import FlightFilterConfig, FlightFilterState
    from kernels.map_smoothing import MapRejuvenationInfo
    from model.scene import Scene
    from model.types import PRNGKey

MOSAIC_CHAINS = 4
MOSAIC_WARMUP = 1500
MOSAIC_DRAWS = 500
ROUNDS = 2
PRUNE = True
"""Step 2's pruning of the detections under the frames' moments (module docstring); ``False``: none."""
PATH_SWEEPS = 3
RESTRUCTURE = True
"""Step 3 runs the structural climb (merges 2 -> 1, splits 1 -> 2; ``kernels.structure_refit``, session 17, module
docstring) after the object refit."""
RETYPE = True
"""Step 3 re-types every object after its refit (``kernels.type_refit``, session 16, module docstring)."""
PASS_SPLIT = 2
"""Step 4 spends the caller's ``num_steps x num_particles`` as ``num_steps / PASS_SPLIT`` steps on
``PASS_SPLIT x num_particles`` particles (the same particle-steps): the pass from ``X*`` re-adds fewer pieces
in shorter chains, and more chains average them out of the map summary (session 15, module docstring)."""
FRAME_SWEEP_WEIGHT = 0.0
BLOCK_SWEEP_WEIGHT = 0.0
"""The joint pass's pose sweeps in step 4 (``kernels.map_smoothing``, "The joint pass"): off, as they left the
map F1 where it was (session 15, module docstring)."""


class MosaicTooLarge(ValueError):
    """The flight's mosaic holds more objects than the scene prior's slots can (``mosaic_world``)."""


class RemapInfo(NamedTuple):
    """Diagnostics of the stage.

    num_detections : objects taken from the mosaic (probability >= 1/2, after the capacity cut).
    log_likelihood_mosaic, log_likelihood_climbed : ``sum_c log m`` over all frames of the mosaic's map
        at ``x^f`` and of ``(X*, x*)``.
    path_change : RMS position change (px) from ``x^f`` to ``x*`` over frames 1..T-1.
    seconds : wall seconds of the mosaic and detection, the climb, and the pass.
    pass_info : the final pass's ``MapRejuvenationInfo``.
    """

    num_detections: int
    log_likelihood_mosaic: float
    log_likelihood_climbed: float
    path_change: float
    seconds: dict[str, float]
    pass_info: MapRejuvenationInfo


def mosaic_world(key: PRNGKey, config: FlightFilterConfig, frames: np.ndarray, path: np.ndarray, seed: int
                 ) -> tuple[Scene, int]:
    """Steps 1-2 (module docstring): the world scene (``config.capacity`` slots) detected on the mosaic of
    ``frames`` along ``path`` ``(T, 3)``, and how many objects it holds. ``MosaicTooLarge`` when the mosaic is so
    large that the prior expects more than half its slots' objects in it (a long flight: the detector's
    scene would fill up)."""
    import jax
    import jax.numpy as jnp

    from experiments.detect import sample_sequential
    from experiments.greedy_start import prune_scene
    from kernels.detection_summary import summarise_scene_posterior
    from kernels.flight_mosaic import (equalise_noise, flight_moments, flight_mosaic, footprint_box, frame_noise_sd,
                                       homogeneous_moments, mosaic_scene_to_world)
    from model.pixel_moments import PixelMoments
    from model.scene import scene_from_lists

    prior = config.prior
    box = footprint_box(path, tuple(frames.shape[1:3]))
    mosaic_shape = (box[3] - box[1], box[2] - box[0])
    if prior.expected_count(mosaic_shape) > prior.capacity / 2:
        raise MosaicTooLarge(f"the flight's mosaic ({mosaic_shape[0]} x {mosaic_shape[1]} px) is too large for the scene "
                         f"prior's {prior.capacity} slots (expected {prior.expected_count(mosaic_shape):.0f} objects)")
    mosaic = flight_mosaic(frames, path)
    noise = frame_noise_sd(frames)
    image = equalise_noise(key, mosaic, noise)
    run = sample_sequential(image, prior, seed=seed, chains=MOSAIC_CHAINS, warmup=MOSAIC_WARMUP, draws=MOSAIC_DRAWS)
    samples = {name: np.asarray(value) for name, value in run.get_samples(group_by_chain=True).items()}
    found = [d for d in summarise_scene_posterior(samples, prior, min_probability=0.5).detections]
    if len(found) > config.capacity:
        warnings.warn(f"the mosaic held {len(found)} objects for {config.capacity} world slots: the most probable kept",
                      RuntimeWarning, stacklevel=2)
    found = sorted(found, key=lambda d: -d.probability)[:config.capacity]
    names = [t.name for t in prior.types]
    rank = np.argsort([d.size for d in found], kind="stable")  # smaller objects in front
    depth = np.empty(len(found))
    depth[rank] = (np.arange(len(found)) + 0.5) / max(len(found), 1)
    fields = ([names.index(d.type) for d in found], [d.x for d in found], [d.y for d in found],
              [d.size for d in found], [d.size2 for d in found], [d.angle for d in found], depth.tolist())
    if PRUNE and 1 < len(found) <= prior.capacity:
        moments, _ = flight_moments(frames, path, prior.centre)
        moments = PixelMoments(*(jnp.asarray(a) for a in homogeneous_moments(moments, noise)))
        pruned, _ = prune_scene(moments, prior, scene_from_lists(prior.capacity, *fields))
        keep = np.asarray(pruned.active)[:len(found)]
        fields = tuple([v for v, k in zip(field, keep) if k] for field in fields)
    scene = scene_from_lists(config.capacity, *fields)
    return jax.tree.map(jnp.asarray, mosaic_scene_to_world(scene, mosaic.origin)), len(fields[0])


def mosaic_remap(key: PRNGKey, config: FlightFilterConfig, state: FlightFilterState, frames: np.ndarray, seed: int,
                 num_steps: int, num_particles: int) -> tuple[FlightFilterState, RemapInfo]:
    """The stage (module docstring) on the filter's final ``state`` (with pose paths) and its ``frames``
    ``(T, H, W[, Ch])``: returns ``rejuvenate_map``'s state (``num_particles`` equally weighted particles
    whose worlds the pass moved, all at the path ``x*``) and a ``RemapInfo``."""
    import jax
    import jax.numpy as jnp

    from kernels import flight_filter as ff
    from kernels.map_smoothing import rejuvenate_map
    from kernels.object_refit import flight_log_likelihood, refit_objects
    from kernels.path_refit import path_rms_error, refit_path
    from kernels.structure_refit import restructure_objects
    from kernels.type_refit import retype_objects

    num_frames = int(frames.shape[0])
    if state.particles.pose_path is None:
        raise ValueError("mosaic_remap needs the particles' pose paths (flight_filter_init(..., max_frames=T))")
    best = int(np.argmax(np.asarray(state.log_weights)))
    start = jnp.asarray(state.particles.pose_path[best, :num_frames])
    k_noise, k_pass = jax.random.split(key)
    t0 = time.perf_counter()
    world, found = mosaic_world(k_noise, config, np.asarray(frames, np.float32), np.asarray(start), seed)
    seconds = {"mosaic_detect": time.perf_counter() - t0}
    t0 = time.perf_counter()
    padded = jax.vmap(lambda f: ff.pad_frame(config, f))(jnp.asarray(frames, jnp.float32))
    ll_mosaic = float(flight_log_likelihood(config, world, start, padded))
    path = start
    for _ in range(ROUNDS):
        world, _ = refit_objects(config, world, path, padded)
        if RESTRUCTURE:
            world, _ = restructure_objects(config, world, path, padded)
        if RETYPE:
            world, _ = retype_objects(config, world, path, padded)
        path = refit_path(config, world, path, padded, PATH_SWEEPS)
    ll_climbed = float(flight_log_likelihood(config, world, path, padded))
    seconds["climb"] = time.perf_counter() - t0
    num = state.log_weights.shape[0]
    every = lambda a: jnp.broadcast_to(a, (num,) + a.shape)  # noqa: E731
    paths = state.particles.pose_path.at[:, :num_frames].set(every(path))
    moved = state._replace(particles=state.particles._replace(world=jax.tree.map(every, world), pose_path=paths),
                           log_weights=jnp.full((num,), -math.log(num), jnp.float32))
    t0 = time.perf_counter()
    out, info = rejuvenate_map(k_pass, config, moved, jnp.asarray(frames), num_steps // PASS_SPLIT,
                               num_particles * PASS_SPLIT, frame_sweep_weight=FRAME_SWEEP_WEIGHT,
                               block_sweep_weight=BLOCK_SWEEP_WEIGHT)
    jax.block_until_ready(out)
    seconds["pass"] = time.perf_counter() - t0
    return out, RemapInfo(found, ll_mosaic, ll_climbed, path_rms_error(np.asarray(path), np.asarray(start)), seconds, info)
