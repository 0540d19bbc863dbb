"""Final map rejuvenation: every object movable, every frame of the flight in the likelihood.

Why
---
The flight filter (``kernels.flight_filter``) moves an object only while its pixels lie in the last
``L`` lag frames; older objects are frozen, so an error made when an object first appears (a fragment
at the frame's edge, a square taken for a circle) stays in the map although later frames show the
object whole. After the last frame ``T - 1`` the whole flight is at hand, and one pass of
reversible-jump MCMC over the map against all frames can correct it.

The target and why the pass is valid
------------------------------------
With ``x_{0:T-1}`` a particle's pose path, ``X`` its world and ``S_c(0:T-1)`` the accumulated
statistics of component ``c`` over all frames, the filter's target after the last frame is

    pi_T(x_{0:T-1}, X) propto p(x_{0:T-1}) PP_Lambda(X cap D_T) prod_c m(S_c(0:T-1))

(``kernels.flight_filter``, "The filtering target"). A Metropolis-Hastings kernel ``K_x`` on ``X``
alone, with the pose path held fixed and the acceptance ratio using the exact change of
``sum_c log m(S_c(0:T-1))`` over ALL frames and the Poisson prior's change, leaves the conditional
``pi_T(X | x_{0:T-1})`` invariant, hence ``pi_T`` itself. A particle system targeting ``pi_T`` (the
filter's final weighted particles) therefore still targets it after (i) drawing ``M`` of them by
systematic resampling (unbiased; equally weighted copies) and (ii) moving each with ``K_x``: a
resample-move step (Gilks & Berzuini 2001). The map summary of the moved, equally weighted particles
(``experiments.track.map_objects``) is again a particle approximation of the map's posterior.

The kernel
----------
Each step is the flight filter's own exploration move (``flight_filter._explore_step``: births,
deaths, location / size / angle random walks, the independence jump, the equal-area type morph and,
here on, the likelihood-refitted merge of two overlapping objects with its split and the one-object
refit, ``kernels.refit_merge``, whose ascents score the all-frames change of ``sum_c log m``:
``refit_all_frames``), run with the lag stretched over the whole flight (``lag = T``, ``b = 1``):

* every object is *movable* (``t - L < 0``: recent), the prior's region is ``D_T`` (its disc meets some
  frame of the path), and each move re-renders all ``T`` frames of the new world (the windowed renderer,
  ``render_frame_statistics``) for the exact change of ``sum_c log m`` over the flight -- a sum of
  per-frame differences against the cached per-frame statistics, so float32 does not cancel;
* the data-driven parts of a move (the birth and jump proposal's candidates and contrast-weighted
  pixels; the refits' coordinates) come from one *reference frame* ``f`` drawn uniformly from the
  flight (the refits' modes are ascents of the score over the frames that see the stack, all of the
  flight's: a deterministic function of the stack, the rest of the world and the data for fixed ``f``)
  with a key shared by all particles and independent of the state. For fixed ``f`` the move is
  an exact reversible-jump move (its ratio derived in ``_explore_step`` and ``kernels.refit_merge``,
  with the birth density ``q_f`` of frame ``f``'s proposal in frame ``f``'s coordinates: a rigid map of
  the world, unit Jacobian; an object outside ``q_f``'s support can be neither born nor killed by
  that move, which keeps birth and death a reversible pair); the ``b = 1`` target does not depend on
  which frame is the reference (all frames enter ``sum_c log m``), so the step is a state-independent
  mixture over ``f`` and move type of ``pi_T``-invariant kernels, itself invariant.

The reference frame is put last in the (rotated) lag the exploration sees; the other frames' order
does not enter the ``b = 1`` ratio. Cost: ``M x steps x T`` frame renders (``rejuvenate_map``'s
``num_particles`` and ``num_steps`` bound it). The pass may run on a subset (``M < N``) because the
final particles mostly share one map lineage (``kernels.flight_filter``, "Options weighed").

Options weighed (session 12, on the final states of bench_flight's nine flights, seeds 0 / 3 / 6,
whose filter maps score F1 0.649 0.880 0.643 / 0.667 0.636 0.857 / 0.609 0.688 0.538, mean 0.685)
-------------------------------------------------------------------------------------------------
* Steps x particles (mean F1 after the pass; pass time per flight, 2 shared cores, compiled): 100 x 16:
  0.703 (3.0-4.2 s); 400 x 4: 0.725 (2.2-4.2 s); 400 x 8: 0.724 (3.5-4.2 s); 800 x 4: 0.744 (3.3-6.6
  s; kept as ``experiments.track``'s default); merge/split weight 0.2 instead of 0.06 at 400 x 4: 0.722.
  The filter's frames 1..29 take 11-21 s on these flights.
* Random-walk Metropolis on every frame's pose in turn (frame 0 fixed), with the path's prior in
  closed form (velocities integrated out: a Gaussian with a banded precision), one frame render per
  move: at 400 x 4, F1 0.705 and 6.5-8.9 s per flight; not kept. It raised the likelihood and brought
  the path closer to the truth only slowly (flight 3: path RMSE 0.133 -> 0.113-0.125 px; flight 8:
  0.082 -> 0.061-0.080 px).
* A mode-jumping refit of one object (``refit_merge.refit`` from the object itself, any type, the
  reverse ascent evaluated from the new object; exact ratio), 30% of the steps: at 800 x 4, F1 0.732,
  4.3-7.8 s, more likelihood gained on eight of nine flights (flight 0: +66,656 against +56,166 nats);
  not kept.
* Why more likelihood does not give more F1: the pass holds each particle's pose path, and the maps
  fit THAT path. Against all 30 frames (``sum_c log m``), the true world at the true poses scores
  688,799 / 689,205 / 689,248 nats on flights 3 / 4 / 8, the best particle's map at its own path
  681,539 / 670,295 / 656,566, but the true world at that particle's path only 652,015 / 656,443 /
  644,302: path errors of 0.08-0.13 px RMS cost the true world 30,000-45,000 nats, so the likelihood
  the pass climbs rewards the map's compensating errors (stacks along edges) as much as the truth.
  At 800 x 4 the pass raised F1 on flights 0, 1, 2, 6, 7, 8, left 4 and 5 and lowered 3 (0.667 ->
  0.643); a map F1 of 0.9 needs better pose paths, or moves of the path and the map together.

Oracle diagnosis (session 13; ``python -m experiments.bench_flight --filters rbpf --seed S --oracle``,
S = 0, 3, 6; the truth enters the diagnosis only, never the product)
-----------------------------------------------------------------------------------------------------
The pass (800 x 4, from the filter's final particles of the nine flights) run from: ``own``, the
particles as they are (the product); ``true_path``, every particle's pose path replaced by the true
one, its map the filter's; ``true_world``, every world replaced by the true one, seen along the
particle's own path; ``truth``, the true world along the true path. Map F1 after the pass; the largest
``sum_c log m`` over all frames after it (``log m``, nats minus 600,000); ``path``, the particles'
weighted RMS position error (px, frames 1..29; the pass does not move it):

    flight          0     1     2     3     4     5     6     7     8    mean
    path px      .165  .125  .161  .134  .063  .143  .244  .068  .083
    own          .703  1.00  .741  .643  .636  .857  .667  .828  .621   .744
    true_path    .667  .917  .741  .741  .636  .923  .667  .800  .643   .748
    true_world   .903  .917  .923  .759  .762  .800  .720  1.00  .857   .849
    truth        1.00  1.00  1.00  1.00  .941  1.00  1.00  1.00  1.00   .993
    log m own   34043 56944 63949 83613 73752 82596 76178 78659 67610
     true_path  24761 56675 62415 82715 73553 84038 77693 78635 70475
     true_world 56442 57916 68370 82370 78376 84447 72381 78143 69937
     truth      89087 89036 88523 88809 89221 89161 89316 88962 89251

* The path is not THE bottleneck: given the true path the pass's map moves leave F1 where it was
  (mean .748 against .744) and the likelihood 4,000-64,000 nats below the true world's at that same
  path (flight 0: 624,761 against 689,087): from the filter's maps they cannot reach the mode the
  data prefer even when the path is right. Longer runs only creep up: 4,000 steps at the true path
  give flights 3 / 8 F1 .769 / .714, log m 685,871 / 681,145 (truth 688,809 / 689,251).
* Local surgery on the best particle after the true-path pass (the map objects whose discs overlap a
  true object's replaced by that object, the rest kept): +9,515 / +6,867 / +5,709 / +5,471 / +2,744 /
  +2,318 nats for flight 0's six best, +1,592 / +774 for flight 3's, +5,119 / +5,104 / +2,488 / +1,228
  for flight 8's, most of them 1-3 objects replaced by one. The same surgery at the particle's OWN path
  after its own pass gains at most +1,535 (flight 0), +166 (3), +2,761 (8) and loses on most objects
  (session 12's finding: at the own path the map's compensating pieces are as good as the truth).
* Without the truth in the fit: the same stacks (the pieces overlapping a true object) replaced by ONE
  object whose type (circle or square, the better) and ``(x, y, size, angle)`` come from a compass
  ascent of ``sum_c log m`` over ALL 30 frames (24 rounds, steps 1 px / 1 px / 1 / 0.25 rad halving,
  from the pieces' area-weighted centre and enclosing radius): +5,440 / +4,262 / +4,178 / +1,771 / +547
  nats on flight 0 (centres 0.00-0.32 px from the true object's), +1,503 / +1,150 / +502 / +223 on
  flight 8, +532 / +472 / +332 / +178 on flight 3 (0.01-0.03 px). Others lose: ascents from a start
  too large ending in a worse optimum (-466 to -3,454 on three of flight 0's single objects; an MH
  move would reject them) and clusters of overlapping true objects (-2,539 to -7,027: one object
  cannot explain two).
* So two obstacles, in this order: the map moves lack one that replaces a stack of 1-3 pieces by one
  object fitted to the pixels of ALL frames (``refit_merge`` merges two, refitted on one reference
  frame; session 12's one-object refit also used one frame); and such a move would gain little at the
  particle's own path, where the truth is not locally better, so it needs moves of the path with it.
  The ``true_world`` row (.849) bounds what map moves alone can reach at the filter's paths.
* Measured on the same final states (map moves only; not kept): 3,200 steps x 4 at b = 1: F1 .684 /
  .957 / .815 / .621 / .636 / .857 / .762 / .857 / .741 (mean .770; better on 4 flights, worse on 3),
  log m higher on all nine, 16-19 s per flight against 3.6-4.8 s for 800 steps (same minutes, shared
  machine); a tempered start (the power likelihood ``ScenePrior.likelihood_power`` at b = 0.03 for
  400 steps, 0.15 for 400, then 2,400 at b = 1: an MCMC run from a chosen start, exact at b = 1 only):
  .650 / .957 / .846 / .720 / .583 / .800 / .900 / .923 / .593 (mean .775; better on 4, worse on 5),
  log m higher on all nine, 11-20 s per flight. More likelihood, no clear F1: the pass climbs within
  the compensating mode.

Joint climb of path and map (session 13, diagnosis only; a deterministic greedy ascent, an upper bound on
what an MCMC version could find; the truth enters the scores only; scratch scripts, not in the product)
-----------------------------------------------------------------------------------------------------
From the best particle after the pass above (800 x 4, own path), rounds of: (1) every frame's pose
(1..29, frame 0 fixed) by a compass search of ``sum_c log m`` over all frames given the map plus the
constant-velocity path prior (velocities integrated out), two Gauss-Seidel sweeps, steps 0.1 px / 1e-3
rad halving; (2) every candidate stack (an object alone, with one overlapping neighbour, or with its two
most-overlapping ones: overlap depth > 0.3 x the smaller circumradius) replaced by ONE object refitted by
a compass ascent of ``sum_c log m`` over ALL frames (circle and square, two starts each), accepted
greedily when the exact gain in ``sum_c log m`` + the Poisson prior's change is positive on the current
world; then this pass (800 x 4) at the new path. Map F1 of the pass's output after each round (round 0
= the pass alone); for flights 0 / 3 / 4 / 8 rounds 4-6 (the best particle's world scored alone):

    flight          0     1     2     3     4     5     6     7     8    mean
    round 0      .703  1.00  .741  .643  .636  .857  .667  .828  .621   .744
    round 1      .897  .917  .800  .783  .700  .923  .842  .960  .750   .841
    round 2      .839  1.00  .880  .783  .800  .923  .889  1.00  .720   .870
    round 3      .867  .957  .846  .750  .800  .923  .947  1.00  .720   .868
    round 6      .903              .720  .800                    .750
    log m r0    34047 56941 63946 83610 73752 82600 76178 78659 67608   (nats - 600,000)
    log m r3    78805 75578 80942 87117 83810 86916 84380 86412 81998   (truth at the true path
    log m r6    82533             87370 86541                   82790    88522-89291)
    path r0      .165  .125  .161  .134  .063  .143  .244  .069  .083   (RMS px, frames 1..29)
    path r3      .082  .121  .139  .110  .047  .051  .184  .053  .056
    path r6      .072              .110  .047                    .051

* The gain is the map step's, not the alternation's: the same rounds without the pose step give F1
  .867 / .750 / .762 / .783 on flights 0 / 3 / 4 / 8 at round 3 (joint: .867 / .750 / .800 / .720),
  log m 74-10,600 nats lower. Most accepted replacements are single objects refitted over all
  frames (+8,477 / +5,583 / +4,733 nats on flight 0's first three, +4,355 on flight 8's), the rest
  2-3 -> 1 merges. The pose step lowers the path error (above) and raises log m, but F1 no more.
* It stalls on flights 3, 4, 8 (round 6: +107 to +616 nats, F1 no higher than at round 2, path error
  flat). What is left (flights 0 / 3 / 4 / 8 after round 6: 3 / 5 / 3 / 3 false and 0 / 2 / 1 / 3
  missed objects):
  (a) duplicate pieces beside a matched true object: their best merge (on flight 0 it lands 0.04-0.4
  px from the true object's centre) loses 1,362 / 1,449 / 2,566 nats on flight 0 and 496 / 402 on
  flight 4 at the climbed path, but -387 / +6,688 / +1,708 and +697 / +245 at the true path (map
  held); re-fitting every frame's pose after the merge (three sweeps) does not recover it (-1,259 to
  -2,527 on flight 0): the path's remaining 0.05-0.11 px error is held by the whole map, not one stack; the
  truth at the climbed path is still 18,000-33,000 nats below the climbed map (given the true world
  the same pose step reaches 0.022-0.027 px, 0.077 on flight 3; a rigid move of map and path together,
  frame 0 fixed, gains 0-11 nats, so it is not a gauge drift); (b) clusters of 2-3 overlapping true
  objects (flight 3's three circles carry four unmatched pieces, a circle and three squares, beside
  two matched ones; flight 8's two circles are missed and a small circle is two squares; flight 4's
  two squares have a third piece): one object cannot explain them, a k -> m refit could; (c) objects
  at the flight's edge seen in 4-7 frames. The pass after the map step re-adds pieces (1-3 objects) and
  sometimes costs F1 (flight 0 round 3, best particle: .897 -> .839).
* So: an exact all-frames refit move (one object, and a stack of 2-3 merged into one) is the largest
  F1 gain measured on these states (mean .868 from .744 as a greedy bound); per-frame pose moves in
  the pass are not worth building for F1; reaching 0.9 on every flight needs moves of the path that
  are not per-frame given the map, and k -> m refits of clusters.

The exact all-frames refits (session 14: the moves the diagnosis above asks for)
---------------------------------------------------------------------------------
``refit_all_frames``: the refitted merge / split and the one-object refit (``flight_filter._explore_step``,
ratios derived there; ``kernels.refit_merge``) ascend the all-frames change of ``sum_c log m`` of a
candidate behind the rest of the world (each frame's window around the candidate, ``vmap``-ed over
at most ``FOCUS_FRAMES = 10`` of the frames that see the stack, the background's statistics over all
frames; no frame is re-rendered per compass point), and choose the type by the two ascents' scores
(``TYPE_FLOOR`` of it uniform). Measured on the nine saved final states (the pass's key as in
``experiments.bench_flight``, so these F1 equal the benchmark's; pass seconds on the shared 2 cores
under load, where the baseline pass took 4.2-4.7 s):

* newest-frame score, merge/split 0.06 (the baseline): flights 0 / 3 / 8 F1 .703 / .643 / .621.
* all-frames merge/split 0.06 and the one-object refit 0.1, type by the prior (merge) / scores
  (refit), ascents on all 30 frames: flight 0 F1 .686, log m +22,857 nats; refit at 0.3: .722 / .692
  / .615, 18-30 s.
* the merge's type by the scores too: .722 / .692 / .769 (mean .728 against .656), 7-9 s; merge /
  split 0.15: .839 / .692 / .720 (.750), 14-15 s; ascents focused on 10 frames (kept): .750 / .720 /
  .750, 8-11 s; all nine flights (kept: merge / split 0.15 each, refit 0.1, 800 x 4): F1 .750 / .957 /
  .741 / .720 / .667 / .923 / .800 / .857 / .750 (mean .796 against .744; 7 better, 1 worse, 1 the
  same), the best particle's ``sum_c log m`` higher on all nine (+24,729 / +8,515 / +5,768 / +544 /
  +3,899 / +1,510 / +2,924 / +2,004 / +9,532 nats), 10.5-14.6 s against 4.2-4.7 s.
* Acceptance (all nine): one-object refit 7-22%, merge 3-9%, split 0% (its pieces come from the
  birth proposal, far from a stack that would merge back: it only keeps the merge reversible).
* ``python -m experiments.bench_flight --flights 3 --filters rbpf --seed S --json``, S = 0, 3, 6, this
  against its base in the same minutes: map F1 as above (the filter's own map, pose, ESS unchanged:
  the refit is off in the filter); the pass's CPU seconds (flights after the first of a run, whose
  figure holds the compilation) 2.6-2.9 -> 7.6-8.7 s, wall 7.9-12.8 s on the loaded machine.
* What the pass leaves (nine flights, predictions against the truth as ``map_scores`` matches them;
  baseline in brackets): 33 (51) false positives, 30 (48) of them beside a matched true object
  (duplicates or fragments of it: merges of 2 pieces only, and the split can never help them), 2 (2)
  on a missed object, 1 (1) alone; 12 (11) misses, 7 (6) in clusters of overlapping true objects (one
  object cannot replace a cluster: the k -> m refits of the diagnosis above), 3 (3) edge objects seen
  in <= 7 frames, 2 (2) others; 3 (4) matched with the wrong type. A 3 -> 1 merge and a split whose
  pieces come from the merge's mode (so it can undo a merge) are the next moves to try.
* The same one-object refit inside the filter too (``refit_weight`` on the filter's configuration,
  ``refit_all_frames``: scored on the 4 lag frames), bench_flight seed 0 (flights 0-2; baseline pose
  RMSE .166 / .127 / .159 px, heading max .36 / .18 / .24 deg, final F1 .703 / 1.00 / .741): at 0.06,
  final F1 .897 / .917 / .846 but pose .423 / .242 / .158 px, heading max 1.25 deg on flight 0 (past
  the 1 deg target), 1.9-2.5 frames per CPU second (from 3.3-3.9), log evidence -46,306 / +4,368 /
  -3,385 nats; at 0.02: F1 .765 / .917 / .759, pose .745 / .060 / .120 px (heading max 2.2 deg), log
  evidence lower on all three (-75,115 / -19,545 / -10,112). Off in the filter (the default).

The joint pass (session 15: the path moves with the map)
--------------------------------------------------------
With ``frame_sweep_weight`` / ``block_sweep_weight`` > 0 that share of the steps (drawn from a key shared by
all particles, so the ``lax.switch`` stays unbatched and runs one branch) is a sweep of pose moves instead
of a map move (``kernels.path_moves``): ``frame_sweep`` moves frames ``1 .. T-1`` one at a time, ``block_sweep``
``(T - 1) // BLOCK_SIZE`` runs of ``BLOCK_SIZE`` consecutive frames together; a move re-renders only the frames
it moves (a sweep costs about one map move, which renders all ``T``), its ratio is the exact change of
``sum_c log m`` over all frames plus the constant-velocity path prior's change in closed form (velocities
integrated out, the filter's ``initial_speed_sd`` / ``initial_turn_sd`` for frame 0's velocity), and the
region ``D(x)`` the Poisson prior lives on moves with the path (an auxiliary Poisson draw;
``kernels.path_moves`` derives the ratio and the invariance). The map moves leave ``pi_T(X | x)`` invariant
(above), the pose moves ``pi_T(x_{1:T-1} | X)``, so the state-independent mixture leaves the JOINT smoothing
posterior ``pi_T(x_{1:T-1}, X)`` invariant (the velocities marginalised): the pass's target changes from
the map given the path to the joint, and the map reported is a particle approximation of the map's
marginal smoothing posterior. The returned particles carry the moved path (``pose_path``, the flight
state's pose; the velocity stays the filter's, drawn given the old path). ``track.json``'s poses stay the
filter's. Off by default, and off in ``experiments.mosaic_remap`` (figures below).

Measured on the nine saved final states of session 14 (the mosaic stage's steps 1-3 run once per flight and
cached, then only step 4 from ``(X*, x*)`` with ``experiments.bench_flight``'s pass key, so the first row
equals the product's figures; map F1 per flight, mean; ``path``: mean over the pass's particles of the RMS
position error, frames 1..29, against .1058 at ``x*``; acceptance of the frame and block moves; pass
seconds on the loaded 2 cores, compiled):

    steps x particles, sweeps (frame/block)   F1 per flight                                  mean   path
    800 x 4, none (the product before)        .933 .917 .741 .818 .696 .857 .842 .960 .870  .848  .1058
    800 x 4, 0.2 / 0.1                        .933 .846 .714 .857 .762 .923 .800 .923 .870  .848  .1018
    800 x 4, 0.35 / 0.05                      .933 .800 .714 .857 .727 1.00 .800 .960 .833  .847  .1016
    1600 x 2, 0.2 / 0.05                      .903 .769 .690 .818 .593 .857 .727 1.00 .800  .795  .0964
    400 x 8, 0.2 / 0.05                       .933 .870 .769 .857 .800 1.00 .842 .960 .870  .878  .1029
    400 x 8, none (kept: mosaic_remap)        .933 .917 .741 .857 .762 1.00 .842 1.00 .870  .880  .1058
    200 x 16, none                            .933 .833 .769 .818 .800 1.00 .824 .960 .870  .867  .1058

Frame moves accept 19-31%, block moves 1-7%; 9-16 s per pass either way (noise of the shared machine
dominates the sweeps' cost). The gain of 400 x 8 is the split's (shorter chains re-add fewer pieces, more
of them average out of the summary), not the pose moves': with them F1 is the same within one object per
flight and the path moves by 0.003-0.01 px. Why it moves so little: in one frame's pose the likelihood is a
step function (pixel centres enter and leave objects). On flight 8 at ``x*`` moving frame 10 by +-0.003 px
costs 17-245 nats, by 0.01 px 290-480, by 0.02 px 290-1,050 (3e-5-2e-4 rad of heading: 18-750); a run of
5 frames 355-1,900. The random walk explores within the current cell; the path's remaining 0.04-0.2 px
error is held by the whole map (its compensating pieces), and moving one frame, or a rigid run of frames,
given the map cannot leave that joint mode: the same finding as session 13's greedy climb, now for exact
MCMC moves.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from kernels import flight_filter as ff
from kernels.path_moves import block_sweep, filter_path_precisions, frame_sweep
from kernels.resampling import systematic
from model.flight import Pose
from model.render import ComponentStatistics
from model.types import Array, PRNGKey

MERGE_SPLIT_WEIGHT = 0.15
"""Relative probability of the refitted merge and of its split in the pass (each; the filter's others sum
to 1). Off in the filter, where it hurt the pose; here the poses are fixed."""
REFIT_WEIGHT = 0.1
"""Relative probability of the one-object refit (``flight_filter._explore_step``'s ``refit``) in the pass."""
BLOCK_SIZE = 5
"""Frames a block move of the path shifts together (``kernels.path_moves.block_sweep``)."""


class MapRejuvenationInfo(NamedTuple):
    """Diagnostics of the pass.

    acceptance : (num_moves + 2,) acceptance rate of each exploration move type, then of the frame sweep's
        and the block sweep's pose moves (``NaN`` if never tried).
    tried : (num_moves + 2,) steps that tried each move type (a sweep counts once).
    log_likelihood_before, log_likelihood_after : (M,) ``sum_c log m(S_c(0:T-1))`` of each moved particle.
    num_objects_before, num_objects_after : (M,) active world objects of each moved particle.
    overflow : some particle showed more than ``max_visible`` objects in some frame before the pass
        (its moves that keep it so are rejected: the filter's truncation of the prior).
    path_change : (M,) RMS position change (px, frames 1..T-1) of each particle's path by the pass.
    """

    acceptance: Array
    tried: Array
    log_likelihood_before: Array
    log_likelihood_after: Array
    num_objects_before: Array
    num_objects_after: Array
    overflow: Array
    path_change: Array


@lru_cache(maxsize=16)
def smoothing_config(config: ff.FlightFilterConfig, num_frames: int, merge_split_weight: float = MERGE_SPLIT_WEIGHT,
                     refit_weight: float = REFIT_WEIGHT) -> ff.FlightFilterConfig:
    """The filter's configuration with the lag over the whole flight (``lag = num_frames``), the refitted
    merge/split and the one-object refit on, their ascents scored on all frames (one shared instance per
    choice, so the pass compiles once)."""
    return dataclasses.replace(config, lag=int(num_frames), merge_split_weight=float(merge_split_weight),
                               refit_weight=float(refit_weight), refit_all_frames=True)


def _total(stats: ComponentStatistics) -> ComponentStatistics:
    return ComponentStatistics(*(jnp.sum(s, axis=0) for s in stats))


def statistics_log_likelihood(prior, per_frame: ComponentStatistics) -> Array:
    """``sum_c log m(S_c)`` of a particle's per-frame statistics ``(T, C + 1, ...)``."""
    total = _total(per_frame)
    zero = jax.tree.map(jnp.zeros_like, total)
    return ff.log_marginal_change(prior, ComponentStatistics(*zero), total)


def render_flight_statistics(config: ff.FlightFilterConfig, world, poses: Array, padded: Array
                             ) -> tuple[ComponentStatistics, Array]:
    """Per-frame component statistics ``(T, C + 1, ...)`` of a world seen along ``poses`` ``(T, 3)`` in the
    padded frames ``(T, H + 2P, W + 2P, Ch)``, and whether some frame overflowed ``max_visible``."""
    stats, overflow = jax.vmap(lambda p, f: ff.render_frame_statistics(config, world, ff._pose_of(p), f))(poses, padded)
    return stats, jnp.any(overflow)


def rejuvenate_map(key: PRNGKey, config: ff.FlightFilterConfig, state: ff.FlightFilterState, frames: Array,
                   num_steps: int = 800, num_particles: int = 4, merge_split_weight: float = MERGE_SPLIT_WEIGHT,
                   refit_weight: float = REFIT_WEIGHT, frame_sweep_weight: float = 0.0,
                   block_sweep_weight: float = 0.0) -> tuple[ff.FlightFilterState, MapRejuvenationInfo]:
    """The final map rejuvenation (module docstring): ``num_particles`` particles drawn from ``state`` by
    systematic resampling, each world moved ``num_steps`` reversible-jump steps against all ``frames``
    (``(T, H, W[, Ch])``, the frames ``0 .. T-1`` the state has assimilated) along its own pose path; with
    ``frame_sweep_weight`` / ``block_sweep_weight`` > 0 that share of the steps are sweeps of pose moves
    instead (``kernels.path_moves``: the path moves with the map, module docstring "The joint pass").

    Returns a filter state of ``num_particles`` equally weighted particles (worlds moved, statistics
    re-rendered: its lag and frozen sums are those of the moved worlds, so it could go on filtering; the
    flight states, poses and evidence are the input's) and the pass's diagnostics. ``ValueError`` if the
    state holds no pose path (``flight_filter_init(..., max_frames=)``) or another number of frames."""
    path = state.particles.pose_path
    if path is None:
        raise ValueError("rejuvenate_map needs the particles' pose paths: start the filter with "
                         "flight_filter_init(..., max_frames=T)")
    num_frames = int(frames.shape[0])
    if int(state.t) + 1 != num_frames or path.shape[1] < num_frames:
        raise ValueError(f"rejuvenate_map: the state has assimilated {int(state.t) + 1} frames (paths of "
                         f"{path.shape[1]}), {num_frames} frames were given")
    if num_steps < 0 or num_particles < 1:
        raise ValueError("rejuvenate_map: num_steps must be >= 0 and num_particles >= 1")
    if not (0.0 <= frame_sweep_weight and 0.0 <= block_sweep_weight and frame_sweep_weight + block_sweep_weight < 1.0):
        raise ValueError("rejuvenate_map: the sweep weights must be >= 0 and sum to less than 1")
    return _rejuvenate(key, config, state, jnp.asarray(frames, jnp.float32), int(num_steps), int(num_particles),
                       float(merge_split_weight), True, float(refit_weight), float(frame_sweep_weight),
                       float(block_sweep_weight))


@partial(jax.jit, static_argnums=(1, 4, 5, 6, 7, 8, 9, 10))
def _rejuvenate(key: PRNGKey, config: ff.FlightFilterConfig, state: ff.FlightFilterState, frames: Array,
                num_steps: int, num_particles: int, merge_split_weight: float, likelihood: bool = True,
                refit_weight: float = REFIT_WEIGHT, frame_sweep_weight: float = 0.0, block_sweep_weight: float = 0.0
                ) -> tuple[ff.FlightFilterState, MapRejuvenationInfo]:
    """``rejuvenate_map``'s jitted core. ``likelihood = False`` runs the exploration at ``b = 0``, whose
    target is the reference frame's tempered-away likelihood times the others': with ONE frame, the
    world prior alone (the prior-recovery test's case); the pose sweeps are only for ``likelihood = True``
    (``kernels.path_moves``' tests check them alone)."""
    num_frames = frames.shape[0]
    beta = jnp.float32(1.0 if likelihood else 0.0)
    smooth = smoothing_config(config, num_frames, merge_split_weight, refit_weight)
    prior, chunk, lag = config.prior, config.particle_chunk, config.lag
    k_pick, k_run = jax.random.split(key)
    k_kinds = jax.random.fold_in(key, 1)
    idx = systematic(k_pick, jnp.exp(state.log_weights), num_particles)
    parts = jax.tree.map(lambda leaf: leaf[idx], state.particles)
    padded = jax.vmap(lambda f: ff.pad_frame(config, f))(frames)  # (T, H + 2P, W + 2P, Ch)
    poses = parts.pose_path[:, :num_frames]  # (M, T, 3)
    stats, overflow = ff.map_particles(lambda w, p: render_flight_statistics(config, w, p, padded), chunk,
                                       parts.world, poses)
    everywhere = jnp.ones(config.shape, bool)
    proposals = jax.vmap(lambda f: ff.birth_proposal(smooth, f, everywhere))(padded)
    zero = jax.tree.map(lambda s: jnp.zeros_like(s[:, 0]), stats)
    # the exploration's lag: row 0 of its poses is frame t - L, never consulted before frame L (t - L < 0)
    lag_poses = jnp.concatenate([poses[:, :1], poses], axis=1)
    work = ff._Work(ff.FlightParticles(parts.flight, parts.world, lag_poses, stats, ComponentStatistics(*zero)),
                    parts.flight, jnp.zeros((num_particles,), jnp.float32), overflow,
                    jnp.zeros((num_particles,), jnp.float32))
    t_last = jnp.int32(num_frames - 1)
    weights = jnp.asarray(smooth.explore_log_weights)
    num_moves = weights.shape[0]
    frame_index = jnp.arange(num_frames)
    sweeps = num_frames > 1 and likelihood and frame_sweep_weight + block_sweep_weight > 0
    precisions = filter_path_precisions(config, num_frames) if sweeps else None
    block = min(BLOCK_SIZE, num_frames - 1)

    def rotate(part: ff.FlightParticles, order: Array) -> ff.FlightParticles:
        return part._replace(lag_poses=jnp.concatenate([part.lag_poses[:1], part.lag_poses[1:][order]]),
                             lag_stats=jax.tree.map(lambda s: s[order], part.lag_stats))

    def map_step(w, k_sel, k_ref, k_move):
        ref = jax.random.randint(k_ref, (), 0, num_frames)
        order = jnp.mod(frame_index + ref + 1, num_frames)  # the reference frame last
        back = jnp.mod(frame_index - ref - 1, num_frames)
        proposal = jax.tree.map(lambda leaf: leaf[ref], proposals)
        rotated_frames = padded[order]

        def one(k, wk):
            moved, accepted = ff._explore_step(k_sel, k, smooth, wk._replace(particle=rotate(wk.particle, order)),
                                               t_last, beta, rotated_frames, proposal, num_frames)
            return moved._replace(particle=rotate(moved.particle, back)), accepted.astype(jnp.float32)

        w, accepted = ff.map_particles(one, chunk, jax.random.split(k_move, num_particles), w)
        return w, jax.random.categorical(k_sel, weights), jnp.mean(accepted)

    def pose_step(sweep, move_id):
        def step(w, k_sel, k_ref, k_move):
            def one(k, wk):
                part = wk.particle
                path, stats, rate = sweep(k, part.world, part.lag_poses[1:], part.lag_stats)
                lag_poses = jnp.concatenate([part.lag_poses[:1], path])
                return wk._replace(particle=part._replace(lag_poses=lag_poses, lag_stats=stats)), rate

            w, rates = ff.map_particles(one, chunk, jax.random.split(k_move, num_particles), w)
            return w, jnp.int32(move_id), jnp.mean(rates)
        return step

    branches = [map_step]
    if sweeps:
        branches += [pose_step(lambda k, world, path, stats: frame_sweep(k, config, precisions, world, path, stats,
                                                                         padded), num_moves),
                     pose_step(lambda k, world, path, stats: block_sweep(k, config, precisions, world, path, stats,
                                                                         padded, block), num_moves + 1)]
    cut = jnp.asarray([1.0 - frame_sweep_weight - block_sweep_weight, 1.0 - block_sweep_weight], jnp.float32)

    def body(w, i):
        k_sel, k_ref, k_move = jax.random.split(jax.random.fold_in(k_run, i), 3)
        k_kind = jax.random.fold_in(k_kinds, i)
        if not sweeps:
            w, move, rate = map_step(w, k_sel, k_ref, k_move)
            return w, (move, rate)
        # the step's kind from a key shared by all particles: an unbatched switch runs one branch only
        kind = jnp.sum(jax.random.uniform(k_kind) >= cut)
        w, move, rate = lax.switch(kind, branches, w, k_sel, k_ref, k_move)
        return w, (move, rate)

    work, (moves, rates) = lax.scan(body, work, jnp.arange(num_steps))
    one_hot = moves[:, None] == jnp.arange(num_moves + 2)[None, :]
    tried = jnp.sum(one_hot, axis=0)
    acceptance = jnp.sum(one_hot * rates[:, None], axis=0) / jnp.where(tried > 0, tried, jnp.nan)
    moved_stats = work.particle.lag_stats
    like = jax.vmap(lambda s: statistics_log_likelihood(prior, s))
    moved_poses = work.particle.lag_poses[:, 1:]
    change = jnp.sqrt(jnp.mean(jnp.sum((moved_poses[:, 1:, :2] - poses[:, 1:, :2]) ** 2, axis=-1), axis=1))
    info = MapRejuvenationInfo(acceptance, tried, like(stats), like(moved_stats), jnp.sum(parts.world.active, axis=1),
                               jnp.sum(work.particle.world.active, axis=1), jnp.any(overflow), change)
    # back to the filter's layout: the last L frames' statistics in the lag, the earlier ones frozen
    if num_frames >= lag:
        lag_stats = jax.tree.map(lambda s: s[:, num_frames - lag:], moved_stats)
        frozen = jax.tree.map(lambda s: jnp.sum(s[:, :num_frames - lag], axis=1), moved_stats)
    else:
        lag_stats = jax.tree.map(lambda s: jnp.concatenate([jnp.zeros((num_particles, lag - num_frames) + s.shape[2:],
                                                                      s.dtype), s], axis=1), moved_stats)
        frozen = ComponentStatistics(*zero)
    # the moved path (the flight state's pose is its last frame; its velocity stays the filter's)
    last = moved_poses[:, -1]
    flight = parts.flight._replace(pose=Pose(last[:, 0], last[:, 1], last[:, 2]))
    particles = parts._replace(world=work.particle.world, lag_stats=ComponentStatistics(*lag_stats),
                               frozen_stats=ComponentStatistics(*frozen), flight=flight,
                               pose_path=parts.pose_path.at[:, :num_frames].set(moved_poses))
    log_w = jnp.full((num_particles,), -math.log(num_particles), jnp.float32)
    return ff.FlightFilterState(particles, log_w, state.log_evidence, state.t, state.lag_frames), info
