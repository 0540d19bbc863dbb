"""The Rao-Blackwellised flight filter: aircraft pose and world object map, frame by frame.

What a particle is
------------------
Each particle carries the aircraft's motion state (``model.flight.FlightState``: pose, velocity, turn
rate), a world scene (``C`` fixed slots in world coordinates, DESIGN.md), the poses of the last ``L + 1``
frames, and sufficient statistics. Every object's colour mean/variance and the background's stay
integrated out ACROSS frames: a component's pixels over all frames seen so far are one NIG sample
(``model.appearance``), so with ``S_c(1:t)`` the accumulated ``(n, sum z, sum z^2)`` of component ``c``

    log p(y_{0:t} | poses, objects) = sum_c log m(S_c(0:t)),
    log G_t = log p(y_t | y_{0:t-1}, ...) = sum_c [log m(S_c(0:t)) - log m(S_c(0:t-1))]

(the Rao-Blackwellisation: no colour is ever sampled; ``model.window.component_log_likelihood_change``
evaluates the increment without float32 cancellation). The per-frame statistics of the last ``L``
frames are kept separately (``lag_stats``) and older ones summed (``frozen_stats``), so objects that
first appeared within the lag can still be moved exactly: their pixels lie only in lag frames.

The filtering target
--------------------
The world prior is a homogeneous Poisson process of intensity ``Lambda = sum_m lambda_m`` per pixel^2
with iid marks (type ``lambda_m / Lambda``, uniform sizes/angle, depth ``U(0, 1)``), truncated at ``C``
objects. Only objects whose centre lies in ``D_t``, the union of the frame footprints dilated by the
largest circumradius ``R``, can touch a pixel of frames ``0..t``; the others integrate out (Poisson
independence). The target at frame ``t`` is

    pi_t(x_{0:t}, X cap D_t) propto p(x_0) prod_s p(x_s | x_{s-1}) * PP_Lambda(X cap D_t) * prod_c m(S_c(0:t)).

Frame 0's pose is ``(W/2, H/2, 0)`` by definition of world coordinates; its velocity and turn rate get
the prior ``N(0, initial_speed_sd^2)`` per axis and ``N(0, initial_turn_sd^2)``.

Frame 0
-------
Three options. By default (``initial_smc = False``) every particle is an independent reversible-jump
chain (the report's "MCMC to initialise the particle filter", §3.2): equally weighted, so frame 0 is an
MCMC *initialisation*, not an exact draw of ``pi_0``, but the particles' map errors are independent and
later frames' weights choose between them. Where the chains start:

* given ``start = prepare_frame_zero(key, config, frame)`` (what ``experiments.track`` and the
  benchmark use): from the maps of ``initial_kernel_chains`` chains of the single-image scene kernel
  (with warm-up restarts of stuck chains from the best, ``initial_kernel_restarts``; any rule may choose
  where an initialisation starts, and later weights never depend on it, ``kernels.frame_zero_map``)
  (``kernels.frame_zero_map``: frame 0's pixel coordinates are world coordinates, so its map is the
  image posterior ``p(scene | y_0)``, whose fitted births, replacements and refitting merges get within
  a few hundred nats of the true scene where this filter's own moves stay over a thousand below it;
  measured on the benchmark's first flight), particle ``i`` from chain ``i mod K``, then
  ``initial_explore_steps`` of this filter's exploration at ``b = 1``, whose births and jumps draw 60%
  of their objects whole from the image-fitted proposal (``kernels.moves.object_proposal``: sub-pixel
  refitted regions; its density enters the ratios exactly, ``_log_birth_density``) and reach the
  frame's dilated border, which the kernel's prior (centres inside the image) does not;
* with ``initial_kernel_chains = 0``: from non-overlapping draws of the fitted candidates
  (``kernels.initial_scene.draw_from_candidates``), then the same exploration;
* without ``start``: from an empty world, the likelihood annealed up from ``INITIAL_ANNEAL`` over the
  first 60% of the steps.

With ``initial_smc = True``, the exact alternative: every world is a draw of ``X cap D_0`` from the prior
(``_prior_world``), the frame's likelihood is tempered in as in step 3 below (``initial_max_stages``
stages at most) with ``initial_stage_explore_steps`` reversible-jump steps after every stage and
``initial_explore_steps`` at ``b = 1``: an SMC sampler that targets ``pi_0`` exactly, whose resampling
however collapses the population onto one map lineage within the frame (measured: on the benchmark's
default flight the chains gave pose RMSE ~1 px, the sampler 3.5 px, from a worse shared map).
Everything below holds from frame 1 on, given particles targeting ``pi_0``.

The algorithm per frame (annealed resample-move)
------------------------------------------------
1. *Shift the lag*: the oldest lag frame's statistics join ``frozen_stats``.
2. *Propagate*: ``x_t ~ p(x_t | x_{t-1})`` (constant velocity, ``model.flight.step_flight``); objects in
   the new part of ``D_t`` start absent (they are added by births below; absent = the prior's draw
   conditioned on no object, corrected exactly by the MCMC that follows, which targets ``pi_t``).
   Frame 1 is different: the velocity is known only to ``+-initial_speed_sd``, so the pose comes from
   ``q``, a Gaussian around the best pose of a coarse-to-fine search of frame 1's likelihood under
   frame 0's maps (``first_pose_search``, ``kernels.pose_search``: positions around the registration
   of frame 1 on frame 0, phase correlation over a grid of headings, ``first_pose_registration``, kept
   where it scores higher or lies in the search's basin; a function of the images and frame 0's population, so ``q`` is a fixed
   density) mixed with 5% of the prior, and the rates from their exact
   prior conditionals given it (``_first_shift_proposal``); with ``c = log q - log p`` the frame is
   tempered along ``pi_{1,b} propto q^(1-b) (p G_1)^b`` (``c`` joins the tempered increment,
   ``l - c``, and the pose moves' target, ``_pose_step``), a bridge from the proposal (``b = 0``:
   exact draws) to ``pi_1`` (``b = 1``).
3. *Weight, tempered*: ``l^i = log G_t`` is often hundreds of nats apart between particles (a pose off
   by 0.02 px moves edge pixels between objects), so one reweighting would leave ESS ~ 1 (the SIR
   baseline shows it). Instead the likelihood is brought in through ``0 = b_0 < b_1 < ... < b_K = 1``
   (annealed importance sampling inside the frame; BlackJAX's adaptive tempered SMC): each ``b_{k+1}``
   is chosen by bisection so that the ESS of ``W exp((b_{k+1} - b_k) l)`` is ``target_ess * N``,
   weights are multiplied by ``exp((b_{k+1} - b_k) l)``, ``log(L_t / L_{t-1})`` gains the log of their
   mean, and particles are resampled (always at intermediate stages; at the last stage only when ESS <
   ``resample_threshold * N``).
4. *Rejuvenate (move)* after each stage with MCMC kernels invariant for the tempered target
   ``pi_{t,b} propto pi_{t-1} p(x_t | x_{t-1}) exp(b l_t)``: random-walk Metropolis on the current pose
   (with or without the velocity shifted along, so both the position residual and the velocity
   increment can change), steps scaled to the particle cloud's spread (a mixture of three scales,
   floored), ``pose_budget`` steps per frame in all (``pose_steps`` after each intermediate stage
   while the budget lasts, the rest, at least ``final_pose_steps``, at ``b = 1``; "Cost per frame"
   below); at ``b = 1`` (and at every stage where ``stage_explore_steps > 0``) also the
   reversible-jump *exploration* of newly visible pixels: births (data-driven: blob-detector
   candidates, whole-object candidates for objects cut by the frame's edge, contrast-weighted pixels,
   uniform), deaths, local moves (location, size, angle), an
   independence "jump" of one object to a fresh proposal, an equal-area type morph and (``merge_split_weight >
   0``, off by default) a likelihood-refitted merge of two overlapping objects with its split and
   (``refit_weight > 0``, off by default) a one-object refit, all on *movable*
   objects -- those whose bounding disc meets a lag frame but misses frame ``t - L``, so their pixels
   are all in the lag frames, which are re-rendered (windowed renderer
   below, in frame coordinates: object at ``c + R(-heading)(w - (x, y))``, angle ``- heading``) to get
   the exact change of ``sum_c log m``. Older objects are frozen: moving them would need frames no
   longer held.
5. ESS (of the last stage's weights: the particle approximation of ``pi_t``), the evidence increment
   and the weighted pose moments are reported.
6. *Optional local resampling* (``local_resampling``, off by default): on an equally weighted
   population, the objects of *retired* map blocks (no lag frame of any particle meets them) are
   exchanged between particles block by block with their local weights
   (``kernels.local_resampling``), instead of following whole-particle ancestry. This is the block
   particle filter's approximation (Rebeschini & van Handel 2015): it trades a small bias (blocks are
   treated as independent given the data; each block's weight is its accumulated evidence) for
   diversity of the old map. With it on, the argument below holds for the pose and the lag region
   only; with it off (the default), for everything.

Why it targets the filtering distribution: steps 2-3 are sequential importance sampling from
``pi_{t-1} x p(x_t | x_{t-1})`` (an exact draw when the particles target ``pi_{t-1}``) to ``pi_t``
through the tempered bridge, each stage an exact importance reweighting from ``pi_{t,b_k}`` to
``pi_{t,b_{k+1}}`` (frame 1: from ``q x`` the rates' prior conditional, along its bridge; frame 0: from
the prior); resampling is unbiased; every MCMC kernel leaves the stage's target invariant (each pose or
local move picks its scale from a key independent of the state, a mixture of invariant kernels), so
a particle system targeting ``pi_{t,b_k}`` still targets it after the move (Gilks & Berzuini 2001;
Del Moral, Doucet & Jasra 2006 for adaptive tempering). The product of the stage normalisers is an
unbiased estimate of ``p(y_t | y_{0:t-1})`` up to the adaptivity of the ``b``'s.

Options weighed
---------------
* Resample-move alone (Gilks & Berzuini) keeps the weights' variance of one full step: with a
  likelihood this peaked the ESS collapses before the MCMC can act. Kept, as the move step.
* Adaptive likelihood tempering inside a frame (annealed particle filter; BlackJAX adaptive tempered
  SMC): ESS controlled by construction, cost grows with the information a frame brings (more stages
  at frame 1, where the velocity is unknown, than later). Chosen.
* The MCMC-based particle filter (Khan, Balch & Dellaert 2005) replaces importance sampling by one
  long MCMC chain on ``x_t`` against the mixture ``sum_i p(x_t | x^i_{t-1})``: no weights, but no
  evidence estimate, serial in the chain (our vmapped particles would idle), and the mixture
  prediction costs ``N`` terms per evaluation. Rejected, though its varying-number-of-targets
  reversible-jump moves are what step 4's births/deaths are.
* A refitting merge with its reverse split in the exploration (one of two overlapping movable objects
  dies, the other is refitted to the centroid and area of the pair's owned pixels, plus noise) and
  starting frame 0 without the kernel's border-crossing objects were both measured on bench_flight's
  three flights and removed: map F1 means 0.600 / 0.597 with / without the pair, no pose gain, a
  longer compile; the border drop helped flights 1-2 and lost 0.4 px on flight 0. Of 29 near-duplicate
  pairs in session 7's trace, the true object in the pair's place gained in 24, a pixel-moment refit in
  2: a merge needs a likelihood-driven refit (to ~0.05 px).
* Whole-object birth candidates for objects cut by the frame's edge (``edge_candidates``, kept):
  measured in session 9 against the same commit in one clean tree, six flights (bench_flight seed 0
  flights 0-2 and seed 3 flights 3-5): map F1 0.571 / 0.815 / 0.643 / 0.783 / 0.632 / 0.750 (mean
  0.699) -> 0.649 / 0.880 / 0.643 / 0.667 / 0.636 / 0.857 (0.722), pose RMSE 1.04 / 0.08 / 0.16 /
  0.13 / 0.09 / 0.22 -> 0.17 / 0.13 / 0.16 / 0.15 / 0.07 / 0.14 px, same speed, and the filter's own
  log evidence (the measure of how well the particles' maps explain the frames, less noisy than F1)
  higher on five of the six by 78,054 / 27,698 / 15,276 / 2,244 / 469 nats, lower on one by 58 (the
  demo's flight: +2,384). Single runs' F1 and pose are chaotic: a change of the frame-0 proposal's
  code elsewhere moved flight 0 from 1.13 to 0.40 px and flight 1's F1 from 0.815 to 0.714 with this
  filter unchanged, and the candidates on that other tree gave F1 0.486 / 0.786 / 0.600 -- an F1
  gain of this size is within one flight's run-to-run spread and needs more flights to be sure of.
* Also measured in session 9 (on the shared working tree, so against a moving base: no gain seen,
  not kept): an anchored resize move (size and centre shifted together along a frame axis, so a
  sliver at the frame edge can grow outwards; F1 0.595 / 0.714 / 0.552); ``lag = 6`` with 8
  exploration steps (the same renders; 0.571 / 0.769 / 0.696); frame 0's chains at 6,000 iterations
  (0.541 / 0.714 / 0.444); the pixel likelihood at power 0.5 (flight 0's pose RMSE 3.9 px).
  What the trace (``experiments.bench_flight --trace``) shows: every false positive is held by
  all particles (probability 1.00: the old map has one lineage, so no summary of it and no exchange
  between particles can drop it); they are stacks of two to four components on one true object: 9 of
  the 22 on objects in view at frame 0 (in the best map by frame 4: frame 0's maps), 11 on objects
  entering the view, 12-78% of them in view when the first fragment appeared, 2 on an object born
  late at full view; the pixel values owned by many of those components spread 5-18 noise sd (object
  and background pixels mixed: the geometry is wrong, not just duplicated). Flight 0's pose error
  (before the edge candidates) grew from frame 22 on (0.1 px to 2.7 px, heading to -1.7 deg): against
  the best particle's final map the drifted pose scores ~2,500 nats above the true one, nearly all of
  it the background component (a handful of object-coloured pixels, ~300 nats each at contrast /
  noise ~ 25, that the mis-fitted stacks leave in the background at the true pose), while the true
  world prefers the true pose by 5,000-12,000 nats per frame.
* Measured in session 10 (committed, then reverted on the branch: the code is in its history). A merge
  of two overlapping movable objects into one drawn whole from the birth proposal, with its reverse
  split (both pass the exploration's prior-recovery test): map F1 0.649 / 0.880 / 0.643 -> 0.611 /
  0.759 / 0.786 on bench_flight seed 0, log evidence +11,842 / -37,952 / +360 nats -- the proposal's
  candidates (centre sd 0.6 px) are too coarse to beat a stack in likelihood. Frame 0's kernel chains
  started from ``detect``'s greedy scene: frame 0's map F1 after ``flight_filter_init`` (objects
  centred in frame 0, seeds 0-5) 0.874 -> 0.912, whole flights (seeds 0 and 3) 0.722 -> 0.756 mean, but
  flight 0's pose RMSE 0.17 -> 1.80 px; on seed 6's flights (6-8) F1 0.261 / 0.688 / 0.538 -> 0.333 /
  0.800 / 0.519, where this filter itself loses flight 6 (pose RMSE 3.57 px, heading 10.8 deg; 3.00 px
  with the greedy start): over nine flights the F1 mean 0.647 -> 0.687, better on five. Also no gain on frame 0's map: 900 exploration steps at frame 0
  (0.874 -> 0.884, 3x the time), ``detect``'s annealed warm-up with a 30-nat count penalty in the
  chains (their own frame-0 F1 on seeds 0-3 0.587 / 0.779 / 0.452 / 0.706 -> 0.532 / 0.650 / 0.479 /
  0.654, best log joint lower on three). What frame 0's chains leave: their maps' F1 over frame 0 is
  0.45-0.91 (mean 0.68), because the kernel's prior keeps centres inside the image, so an object cut by
  the frame's edge is explained by fragments: the true scene restricted to centres inside scores
  1,700-6,300 nats below the chains' maps on four of the six seeds (within 90 nats on the others), the
  true scene's log likelihood with its border objects 60-650 above them. This filter's exploration,
  which reaches the dilated border, lifts the
  F1 to 0.874; its remaining errors are type swaps (a square of half-side 4 as a circle of radius 4.2),
  two touching objects of different colours as one, and border objects as two pieces.
* Session 11, flight 6 (``bench_flight --seed 6``, pose RMSE 3.57 px, heading 10.8 deg): lost at frame
  1. Frame 0 holds three objects (one faint, one cut by the edge); the registration put frame 1 0.7 px
  and 22 mrad off (its heading at the edge of its grid), in a wrong basin: under the best particle's
  map the true pose scored 1,773 nats above the filter's, whose 12 pose steps from a proposal of sd
  0.2 px never reached it; by frame 2 the map had followed the wrong pose (own pose 2,260 above the
  truth), and the turn rate fitted at frame 1 kept the heading error growing 0.9 deg per frame.
  ``first_pose_search`` (a likelihood grid search under frame 0's maps, the registration kept in
  its own basin) gives 0.25 px, 0.34 deg RMS (0.77 max), map F1 0.261 -> 0.609, log evidence +152,282
  nats; flights 0 and 7 keep the registration (identical to before: 0.17 / 0.07 px). Centring on the
  search everywhere tracked flights 0 / 7 worse (0.46-0.91 / 0.26 px: single runs are chaotic), and a
  coarser first level (0.6 px) found flight 6's frame 1 0.43 px off (0.64 px RMSE).

* Measured in session 11 (kept as an option, ``merge_split_weight``, off by default): the mode-jumping
  merge the session-10 entry asked for (``kernels.refit_merge``: two overlapping movable objects -> one
  at a deterministic compass ascent of the newest frame's candidate/background marginals from the
  pair's union, plus ``N(0, S^2)``, S = 0.03 px; reverse split from the birth proposal; exact ratio,
  prior-recovery test). bench_flight seed 0 and seed 3 (flights 0-5) against 1df1588 in the same
  minutes: at weight 0.06 each, map F1 0.649 / 0.880 / 0.643 / 0.667 / 0.636 / 0.857 (mean 0.722) ->
  0.667 / 0.880 / 0.786 / 0.833 / 0.632 / 0.857 (0.776), log evidence +61,563 / -320 / -13,830 /
  -5,755 / -883 / +983 nats, pose RMSE 0.166 / 0.127 / 0.159 / 0.146 / 0.069 / 0.143 -> 0.254 / 0.119
  / 0.305 / 0.610 / 0.059 / 0.188 px (flight 3 past the 0.5 px target), ~10% fewer frames per CPU
  second; at weight 0.03: F1 0.611 / 0.880 / 0.500 / 0.696 / 0.600 / 0.800 (0.681), log evidence
  lower on flights 0-2 by 12,735 / 11,720 / 31,427, flight 0's pose 0.574 px. A first version scoring
  every component (occlusion by depth, a 41-way scatter per evaluation) cost 2x the frame time. The F1
  gain at 0.06 is within the spread the 0.03 run shows, and the evidence and pose say no: off. Merges
  at frame 0 only (weight 0.06, seed 0): F1 0.632 / 0.846 / 0.690 (mean 0.723), log evidence +53,429 /
  +1,422 / -8,475, pose 0.44 / 0.11 / 0.20 px: no gain either. Session 10's greedy frame-0 start
  retried with frame 1's likelihood search in place (bench_flight seed 0): flight 0's pose RMSE 1.80
  px, heading max 2.27 deg, F1 0.556 / 0.786 / 0.880, as without the search: that flight's pose is
  lost later than frame 1, so the search is no safeguard for it; not kept.

* Session 12: what the map errors are, and where they are made. ``experiments.bench_flight --trace``
  plus a record of every frame's best particle (when an object near each error first entered the map,
  when it stopped changing, when it froze), bench_flight seeds 0, 3 and 6 (flights 0-8, map F1 0.649 /
  0.880 / 0.643 / 0.667 / 0.636 / 0.857 / 0.609 / 0.688 / 0.538, mean 0.685). 60 false positives, every
  one held by all particles and every one frozen before the last frame: 25 on objects in view at frame 0
  (in the best map by frame 4; 20 of them beside a correct detection of the same object), 35 on objects
  entering the view (18 born while their object was under half in view, 17 later; 26 beside a correct
  detection; 31 froze while their object was still partly outside the frame). 46 of the 60 were still
  being changed by the exploration when they froze. Of 17 misses, 6 are faint (contrast < 0.06), 6
  fragmented (best IoU 0.2-0.5), 5 with no detection near; 8 matched detections have the wrong type.
  The mechanism for the entering ones: an object can be born whole only while its disc misses frame
  ``t - L``, i.e. within ``L`` frames of first touching the view (4-10 px in, often under half of it);
  what is frozen then with a wrong type or size is later completed by fragments inside the newer
  frames, which are all that can still be born there. Measured against this baseline (quality is
  deterministic per seed; the reruns matched to the last digit), none kept: (a) the one-object moves
  choosing, with weight ``rho = 4`` against 1, the recent objects the next frame freezes (the choice
  probabilities ``w_i / W`` in every ratio): F1 mean 0.691, flight 0's pose RMSE 0.68 px (heading 2.9
  deg), log evidence lower on 6 of 9. (b) ``lag = 8`` (twice the renders: 1.45 frames per CPU second):
  flights 0-2 F1 0.556 / 0.957 / 0.621, evidence +38,395 / +7,416 / -8,885 nats; stopped there. (c)
  ``explore_steps = 16``: flights 0-2 F1 0.571 / 0.846 / 0.714, flight 0's pose 0.63 px, evidence lower
  on all three (-99,441 / -25,665 / -10,296). (d) An absorb move (a recent object dies while an
  overlapping recent neighbour takes a random-walk step in centre and size, so it can take over the
  dead one's pixels) with its reverse, emit (the neighbour steps back, a new object from the birth
  proposal; exact ratio, prior-recovery tests, committed then reverted on branch c12, d71829e), at
  0.06 each: flights 0-8 F1 mean 0.685 -> 0.719 (6 better, 3 worse), but with seed 9's flights 9-11
  (0.667 / 0.727 / 0.889 -> 0.625 / 0.800 / 0.600) 0.704 -> 0.708 over twelve, evidence higher on 3
  of 12, pose <= 0.39 px throughout. (e) ``lag = 5`` with 10 exploration steps (the same renders as 4
  with 12): flights 0-8 F1 mean 0.687, flight 6's pose RMSE 1.32 px (heading 3.4 deg), log evidence
  lower on 8 of 9. Every change moved single flights' F1 by up to +-0.15 either way:
  on these flights an F1 difference under ~0.05 in the mean of nine is not a measurement.
* Session 13, where the pose error comes from (a diagnosis; bench_flight seed 0, flights 0-2, 128
  particles). The filter with the TRUE world in every particle (all of the flight's objects in the
  slots from frame 0, the exploration off, everything else as configured: ``flight_filter_init`` with
  ``explore_steps = initial_explore_steps = initial_stage_explore_steps = initial_kernel_chains = 0``
  and ``max_visible = 32``, then ``flight.world`` written into every particle and frame 0's
  statistics re-rendered): pose RMSE 0.020 / 0.015 /
  0.016 px, of which the 5-frame moving average of the error vector (drift) 0.011 / 0.008 / 0.007 px
  RMS and the rest (jitter) 0.017 / 0.013 / 0.013, heading RMS 0.02 deg, the particles' spread
  0.005-0.006 px, log evidence 663,713 / 662,172 / 664,244 nats. The filter itself: 0.166 / 0.127 /
  0.159 px, drift 0.126 / 0.116 / 0.145, jitter 0.084 / 0.049 / 0.054 (lag-1 autocorrelation of the
  error 0.58 / 0.16 / 0.48), log evidence 510,685 / 615,474 / 620,857. So the pose moves mix (given
  the right map they find the pose to 0.02 px: a better pose proposal has nothing to gain), and the
  error is the map's: mostly a slow drift of the path, which the objects mapped under it agree with
  (chicken and egg). The other half, measured on all nine flights (seeds 0, 3, 6): the filter with
  every particle flying the TRUE path (pose and velocity set to the truth after the propagation,
  ``move_pose = False``, the exploration as configured) gives ``map_f1_filter`` 0.629 / 0.833 /
  0.733 / 0.720 / 0.700 / 1.000 / 0.640 / 0.733 / 0.538 (mean 0.725) against its own path's 0.649 /
  0.880 / 0.643 / 0.667 / 0.636 / 0.857 / 0.609 / 0.688 / 0.538 (0.685): a perfect path buys
  at most ~0.04 of map F1, within the noise. The map's errors are made by the exploration whatever
  the path (they are what the pose errors follow), so a precise pose path alone cannot give a clean
  map: the lever is the map moves (births, type and size of entering objects), not the pose kernel.
* Session 13, measured and reverted (the code is in branch c13's history, 3bf5e62 / 954d16a): a *lag
  shift*, the coupling move the diagnosis asks for. At ``b = 1`` the poses of frames ``t - L + 1 .. t``
  (after frame 0) and every movable object are translated by one ``d ~ N(0, s^2 I_2)``, velocities
  and headings kept: unit Jacobian, symmetric in ``d``; the target changes by the lag frames'
  re-rendered ``sum_c log m`` and by the one motion term at the block's boundary, ``log N(e + d;
  sigma_p^2) - log N(e; sigma_p^2)`` with ``e = x_f - x_{f-1} - v_f`` (the lag frames' velocities
  kept in the particle for it); rejected unless the set of movable objects is unchanged (so the move
  is its own reverse). Tests: with an empty world the chains recover ``e ~ N(0, sigma_p^2)`` from 6 sd
  off, and an accepted shift's cached statistics equal a fresh render. bench_flight seeds 0, 3, 6
  (flights 0-8) against this baseline in the same minutes, 4 shifts per frame at ``s = 0.03`` px x
  (1, 0.2, 0.04): pose RMSE 0.166 / 0.127 / 0.159 / 0.146 / 0.069 / 0.143 / 0.247 / 0.070 / 0.077 ->
  0.279 / 0.113 / 0.149 / 0.202 / 0.086 / 0.448 / 0.218 / 0.142 / 0.340 px (mean 0.134 -> 0.220;
  heading max 2.5 deg on flight 0), ``map_f1_filter`` mean 0.685 -> 0.693, after the final pass
  0.744 -> 0.723, log evidence lower on 8 of 9 (flight 0 -11,011, flight 8 -23,013 nats), frames per
  CPU second 3.84 -> 2.98. At ``s = 0.1`` px, 2 shifts per frame: pose mean 0.169 (flight 0 0.437 px),
  ``map_f1_filter`` 0.693, final 0.731, evidence higher on 4 of 9 (flight 0 -55,356, flight 2
  -19,405 nats), 3.42 frames per CPU second. At ``s = 0.1`` px, 4 shifts (flights 0-2 only): pose
  0.737 / 0.112 / 0.136 px, log evidence -80,224 / +7,595 / -1,012. Seen in flight 0's error trace
  there: the shift registers the recent block better for a while (frames 1-21 within 0.14 px of the
  truth, the baseline up to 0.25 px), then slides it, map and path together, along the frozen map's
  own errors (to 2 px by frame 29): the frozen map it registers against is what is wrong, so a better
  fit to it does not bring the path nearer the truth. Also tried (not committed): half of ``b = 1``'s
  pose steps after the exploration, so the pose answers the objects born in the frame: flights 0-2
  pose 0.221 / 0.083 / 0.164 px (heading max 1.9 deg on flight 0), ``map_f1_filter`` 0.647 / 0.917
  / 0.571, log evidence lower on all three (-62,974 / -26,562 / -2,051); stopped there.

Approximations, stated
----------------------
* ``D_t`` is the set of objects whose bounding disc meets some frame; an object whose disc misses
  frame ``t - L`` is taken to miss every earlier frame too (exact for straight flight: footprints are convex, so one lying between two
  others contains their intersection; a turn of a few milliradians per frame changes nothing visible).
* The void probability ``exp(-Lambda |D_t|)`` depends on the current pose through ``|D_t|``; pose moves
  ignore it (a 0.05 px move changes it by ``~Lambda * 0.05 * 2 (W + H) ~ 1e-2`` nats, against likelihood
  changes of hundreds).
* The world prior is truncated to at most ``max_visible`` objects touching any one frame (the fixed-shape
  renderer's bound): a pose or exploration move that would exceed it is rejected; a state that exceeds
  it anyway (propagation alone) is reported (``FrameInfo.overflow``), never silent.

Everything is ``vmap``-ed over particles with fixed shapes; MCMC steps are ``lax.scan``, the tempering
stages a bounded ``lax.while_loop``, and move types are drawn from keys shared by all particles so a
``lax.switch`` runs one branch. The per-particle renders and moves run ``particle_chunk`` particles at a
time (``map_particles``: a ``lax.map`` over ``vmap``-ed chunks), so their working set stays in cache and
the cost per particle does not grow with ``N`` (measured with one ``vmap`` over all particles: 2.2x
dearer per particle-stage at ``N = 1024`` than at 32, ``experiments.bench_scaling --particle-chunk 0``).

Cost per frame and the stage count
----------------------------------
A frame costs ``N x (B + explore_steps x L)`` renders plus, per stage, an ``O(N)`` reweighting (the
increments ``l^i`` are cached: every move that changes a particle updates its ``l^i``, so a stage's
reweighting renders nothing) and a resampling gather: the pose moves have a fixed per-frame budget
``B = pose_budget`` and the exploration (``L`` lag frames re-rendered per step) runs once at ``b = 1``.
So the rendering work per frame is linear in ``N`` whatever the stage count. The stage count itself rises
slowly with ``N``, and that is the algorithm, not an estimator's artefact to correct: the increments
``l^i`` are clustered by map lineage (a few particles that found an object the others lack sit hundreds
of nats above the rest), and a larger population holds rarer, better clusters, which adaptive tempering
must absorb through more stages at the same ESS target (measured: 1024 particles' first-stage
increments, subsampled to 32, give a first ``b`` up to 2.4x larger). With ``pose_steps`` after every
stage (``pose_budget = None``, the layout before the budget) the frame's cost was ``N x (pose_steps x
stages + explore_steps x L)`` renders and grew like ``N^1.04`` over ``N = 32..1024``
(``experiments.bench_scaling``). The budget keeps every stage's kernel invariant for that stage's target
(how many steps a stage runs depends only on its index within the frame's adaptive schedule, as the
temperatures do; zero steps is the identity kernel), so the argument above is unchanged. The conditional
ESS of Zhou, Johansen & Aston (2016) would not reduce the stage count: every intermediate stage
resamples, so the weights are uniform when the next increment is chosen and the conditional ESS equals
the ESS; on the first stage of a frame, whose weights may not be uniform, the ESS is kept because it
bounds the frame's final ESS (``ess >= target_ess x N``), which the conditional ESS does not.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from kernels.ess import ess_from_log_weights, normalise_log_weights
from kernels.frame_zero_map import RESTART_FRACTIONS
from kernels.initial_scene import draw_from_candidates, draw_objects
from kernels import refit_merge
from kernels.local_resampling import BlockGrid, default_grid, local_resample
from kernels.moves import object_proposal
from kernels.moves.object_proposal import ObjectProposal, as_arrays
from kernels.pose_search import first_pose_layout, grid_search, mixture_score
from kernels.resampling import get_scheme
from model.flight import (FlightDynamics, FlightState, Pose, frame_to_world, initial_pose, log_motion_density, step_flight,
                          world_to_frame)
from model.prior import ScenePrior, circumradius, inside, type_table
from model.render import ComponentStatistics, as_channels
from model.scene import Scene, empty_scene
from model.types import Array, Image, PRNGKey
from model.window import component_log_likelihood_change, window_shape

INITIAL_ANNEAL = 0.05
INITIAL_DRAWS = 48
FRAME_ZERO_KEY = 2**30
"""``fold_in`` index of the key that prepares frame 0 (frames use ``0 .. T-1``)."""

# Exploration move schedule (indices into the switch in ``_explore_step``).
BIRTH, DEATH, LOCATION, SIZE, ANGLE, JUMP, MORPH, MERGE, SPLIT, REFIT = range(10)
EXPLORE_LOG_WEIGHTS = tuple(math.log(p) for p in (0.2, 0.2, 0.22, 0.1, 0.08, 0.12, 0.08))
"""Relative probabilities of the exploration moves up to ``MORPH``; merge and split, when on, each weigh
``FlightFilterConfig.merge_split_weight`` (equally often: their ratios assume it), the one-object refit
``FlightFilterConfig.refit_weight``."""


@dataclass(frozen=True, eq=False)
class FlightFilterConfig:
    """Static choices of the flight filter (module docstring).

    prior : the scene prior (object types, appearance and background NIG priors).
    shape : ``(H, W)`` of every frame.
    capacity : world object slots per particle.
    dynamics : the motion model's noise scales.
    initial_speed_sd, initial_turn_sd : prior sd of frame 0's velocity (px/frame) and turn rate (rad/frame).
    lag : ``L``, frames over which recent objects stay movable. An object entering the view at 1-3 px
        per frame is frozen ``L`` frames later, often still partly outside: on bench_flight's three
        flights ``L = 4`` with 12 exploration steps (the same ``explore_steps x L`` renders as ``L = 3``
        with 16) tracked and mapped better on every flight (pose RMSE 1.14 / 0.17 / 0.16 px against
        1.44 / 0.31 / 0.21, map F1 0.50 / 0.67 / 0.55 against 0.46 / 0.62 / 0.48).
    max_visible : objects one frame may show (fixed-shape renderer).
    target_ess : ESS fraction each tempering stage aims at.
    resample_threshold : resample the last stage when ESS < this fraction of N.
    max_stages : bound on tempering stages per frame (the last one jumps to b = 1).
    pose_steps : pose Metropolis steps after an intermediate stage (while the frame's budget lasts).
    pose_budget : pose Metropolis steps per frame in all (``None``: ``pose_steps`` after every stage, so
        the frame's cost grows with its stage count). Intermediate stages run ``pose_steps`` each until
        ``pose_budget - final_pose_steps`` have run, later ones none; the last stage (``b = 1``) runs
        the rest, at least ``final_pose_steps``.
    final_pose_steps : the budget's share kept for the last stage.
    explore_steps : reversible-jump steps at ``b = 1`` per frame (``initial_explore_steps`` at frame 0).
    stage_explore_steps : reversible-jump steps after every intermediate stage (``initial_stage_explore_steps``
        at frame 0, where the world starts from its prior and every stage must move it).
    initial_max_stages : bound on frame 0's tempering stages.
    initial_smc : frame 0 as the tempered SMC sampler from the world prior; ``False``: the particles are
        independent reversible-jump chains from an empty world, ``initial_explore_steps`` steps each with
        the likelihood annealed up from ``INITIAL_ANNEAL`` over the first 60% (an MCMC initialisation,
        report §3.2: equally weighted, not exactly ``pi_0``, but the maps' errors are independent).
    temper : ``False`` gives one reweighting per frame from frame 1 on (the SIR baseline; frame 0 follows
        ``initial_smc`` either way, so both filters start from the same kind of map).
    move_pose : ``False`` switches pose rejuvenation off (the SIR baseline).
    scheme : resampling scheme name (``kernels.resampling.get_scheme``).
    birth_uniform_fraction : share of births with a centre uniform over the dilated frame (else
        data-driven: blob candidates, or a pixel drawn by contrast with the frame's median plus an offset).
    first_shift_proposal : propose frame 1's position around the phase-correlation shift (importance
        corrected); ``False`` keeps the motion prior (the SIR baseline).
    first_pose_search : centre that proposal on the coarse-to-fine likelihood search
        ``first_pose_search`` where it finds a better basin than the registration's (else the
        registration, as with ``False``).
    local_resampling : after each frame whose population is equally weighted, exchange the objects of
        retired blocks between particles (``kernels.local_resampling``; the block filter's
        approximation, off by default); ``block_side`` / ``block_count`` give its grid.
    particle_chunk : particles rendered and moved together (``map_particles``): the per-particle work
        runs as a loop over chunks of this many, each chunk ``vmap``-ed, so its working set stays in
        cache and the time per particle does not grow with ``N``; 0 ``vmap``s all particles at once.
    fitted_birth_fraction : share of frame 0's births (and jumps) drawn whole from the image-fitted object
        proposal (``frame_zero_candidates``) when ``flight_filter_init`` is given one.
    fitted_candidates : rows of that proposal's candidate table.
    merge_split_weight : relative probability of the exploration's refitted merge and of its split, each
        (against ``EXPLORE_LOG_WEIGHTS``, which sum to 1; 0: the moves are left out of the switch). Off by
        default: at 0.06 bench_flight's six flights (seeds 0 and 3) gave map F1 0.722 -> 0.776 mean but
        pose RMSE worse on four (flight 3: 0.146 -> 0.61 px) and log evidence lower on four; at 0.03
        F1 0.681 (Options weighed).
    refit_weight : relative probability of the one-object refit (``REFIT``: an object replaced by one drawn
        around the ascent of its own pixels, ``_explore_step``); 0 (the default) leaves it out.
    refit_all_frames : score the refits' ascents (merge, split, one-object refit) on every lag frame
        (``kernels.refit_merge``: the all-frames change of ``sum_c log m``; the final pass's choice,
        ``kernels.map_smoothing``), not on the newest frame only (the default).
    refit_merge_sd : ``S``, the refitted merge's perturbation sd around its mode (px, px, size units, rad;
        ``kernels.refit_merge``): any value keeps the move exact; the prior-recovery test widens it so
        the move is accepted without a likelihood.
    initial_kernel_chains, initial_kernel_iterations : frame 0's maps from that many ``SceneRJMCMC`` chains
        of that length (``kernels.frame_zero_map``; ``prepare_frame_zero``), particle ``i`` starting from
        chain ``i mod chains``; 0 chains start every particle from a draw of the fitted candidates.
    initial_anneal : frame 0's chains start with the likelihood raised to this power (1: no annealing).
    initial_kernel_restarts : fractions of those chains' run after which stuck chains restart from the best
        (``kernels.frame_zero_map``; empty: none).
    """

    prior: ScenePrior
    shape: tuple[int, int]
    capacity: int = 40
    dynamics: FlightDynamics = field(default_factory=FlightDynamics)
    initial_speed_sd: float = 3.0
    initial_turn_sd: float = 0.01
    lag: int = 4
    max_visible: int = 16
    target_ess: float = 0.3
    resample_threshold: float = 0.5
    max_stages: int = 24
    pose_steps: int = 2
    pose_budget: int | None = 12
    final_pose_steps: int = 4
    explore_steps: int = 12
    initial_explore_steps: int = 300
    initial_stage_explore_steps: int = 10
    initial_max_stages: int = 96
    stage_explore_steps: int = 0
    initial_smc: bool = False
    temper: bool = True
    move_pose: bool = True
    scheme: str = "systematic"
    birth_uniform_fraction: float = 0.1
    first_shift_proposal: bool = True
    first_pose_search: bool = True
    local_resampling: bool = False
    block_side: float = 32.0
    block_count: int = 16
    particle_chunk: int = 64
    fitted_birth_fraction: float = 0.6
    initial_kernel_chains: int = 8
    initial_kernel_iterations: int = 2000
    initial_kernel_restarts: tuple[float, ...] = RESTART_FRACTIONS
    initial_anneal: float = INITIAL_ANNEAL
    fitted_candidates: int = 64
    merge_split_weight: float = 0.0
    refit_merge_sd: tuple[float, float, float, float] = refit_merge.PERTURBATION_SD
    refit_weight: float = 0.0
    refit_all_frames: bool = False

    def __post_init__(self) -> None:
        if self.prior.intensity is not None:
            raise ValueError("the flight filter needs a homogeneous prior (no intensity map)")
        if self.lag < 1 or self.capacity < 1 or self.max_visible < 1 or self.max_stages < 1:
            raise ValueError("lag, capacity, max_visible and max_stages must be >= 1")
        if self.pose_budget is not None and not 0 <= self.final_pose_steps <= self.pose_budget:
            raise ValueError("final_pose_steps must lie in [0, pose_budget]")
        if self.particle_chunk < 0:
            raise ValueError("particle_chunk must be >= 0")
        if not 0 < self.fitted_birth_fraction < 1:
            raise ValueError("fitted_birth_fraction must lie in (0, 1)")
        if self.merge_split_weight < 0 or self.refit_weight < 0:
            raise ValueError("merge_split_weight and refit_weight must be >= 0")
        if not 0 < self.target_ess < 1 or not 0 < self.resample_threshold <= 1:
            raise ValueError("target_ess must lie in (0, 1) and resample_threshold in (0, 1]")
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))

    @property
    def explore_moves(self) -> tuple[int, ...]:
        """The exploration's moves that are on (``BIRTH .. MORPH``, then ``MERGE`` and ``SPLIT`` when
        ``merge_split_weight > 0``, ``REFIT`` when ``refit_weight > 0``), in switch order."""
        return (tuple(range(MERGE)) + ((MERGE, SPLIT) if self.merge_split_weight > 0 else ())
                + ((REFIT,) if self.refit_weight > 0 else ()))

    @property
    def explore_log_weights(self) -> tuple[float, ...]:
        """Log relative probabilities of ``explore_moves``, in their order."""
        extra = (((math.log(self.merge_split_weight),) * 2 if self.merge_split_weight > 0 else ())
                 + ((math.log(self.refit_weight),) if self.refit_weight > 0 else ()))
        return EXPLORE_LOG_WEIGHTS + extra

    @property
    def dilation(self) -> float:
        """``R``: the largest circumradius the prior allows."""
        return self.prior.max_circumradius()

    @property
    def window(self) -> int:
        """Side of the per-object render window (``model.window.window_shape``)."""
        return max(window_shape(self.prior, (10**6, 10**6)))


class FlightParticles(NamedTuple):
    """What every particle carries (leading axis N on every leaf).

    flight : the motion state at the current frame.
    world : the world scene, ``C`` slots in world coordinates.
    lag_poses : (L + 1, 3) ``(x, y, heading)`` of frames ``t - L .. t`` (oldest first).
    lag_stats : per-frame component statistics of frames ``t - L + 1 .. t``, leaves ``(L, C + 1, ...)``.
    frozen_stats : accumulated component statistics of frames ``0 .. t - L``.
    pose_path : ``(T_max, 3)`` poses of frames ``0 .. t`` (rows after ``t`` are zero), or ``None``: the
        particle's whole pose path, for the final map rejuvenation (``kernels.map_smoothing``); kept only
        when ``flight_filter_init`` is given ``max_frames``. Frame ``t``'s row is written when the frame
        ends (pose moves change the current pose only), so resampling carries each lineage's path.
    """

    flight: FlightState
    world: Scene
    lag_poses: Array
    lag_stats: ComponentStatistics
    frozen_stats: ComponentStatistics
    pose_path: Array | None = None


class FlightFilterState(NamedTuple):
    """The whole filter after frame ``t``.

    particles : the particles.
    log_weights : (N,) normalised log weights.
    log_evidence : running estimate of ``log p(y_{0:t})``.
    t : index of the last frame assimilated.
    lag_frames : (L, H + 2P, W + 2P, Ch) zero-padded centred frames ``t - L + 1 .. t``.
    """

    particles: FlightParticles
    log_weights: Array
    log_evidence: Array
    t: Array
    lag_frames: Array


class FrameInfo(NamedTuple):
    """Diagnostics of one frame.

    pose_mean, pose_sd : (3,) weighted mean and sd of ``(x, y, heading)`` before any final resampling.
    ess : ESS of the weights of the last stage (``b = 1``: the particle approximation of ``pi_t``),
        after reweighting, before any resampling; the tempering keeps it >= ``target_ess * N`` unless
        the stage bound forced the last step.
    ess_min_stage : smallest ESS over the frame's stages (the first stage of frame 1 starts below
        target: its proposal's particles are not equally weighted for the bridge's first step).
    ess_one_step : ESS a single full reweighting would have given (what SIR sees).
    log_evidence_increment : ``log p(y_t | y_{0:t-1})`` estimate.
    resampled : whether any stage resampled.
    num_stages : tempering stages used.
    pose_acceptance, explore_acceptance : mean acceptance rates of the pose and exploration moves.
    pose_steps : pose Metropolis steps the frame ran (``pose_budget`` from frame 1 on with a budget).
    num_objects_mean : weighted mean number of world objects.
    overflow : some particle showed more than ``max_visible`` objects in a frame.
    blocks_exchanged : retired blocks whose objects local resampling exchanged (0 when it is off).
    """

    pose_mean: Array
    pose_sd: Array
    ess: Array
    ess_min_stage: Array
    ess_one_step: Array
    log_evidence_increment: Array
    resampled: Array
    num_stages: Array
    pose_acceptance: Array
    explore_acceptance: Array
    pose_steps: Array
    num_objects_mean: Array
    overflow: Array
    blocks_exchanged: Array


class _Work(NamedTuple):
    """Per-particle within-frame carry: the particle, its previous motion state, ``l_t``, overflow, and
    ``c = log q(x_t) - log p(x_t | x_{t-1})`` of a data-driven pose proposal (0 under the motion prior)."""

    particle: FlightParticles
    previous: FlightState
    increment: Array
    overflow: Array
    log_bridge: Array


def map_particles(fn, chunk: int, *batched):
    """``jax.vmap(fn)(*batched)`` computed ``chunk`` particles at a time (``lax.map`` over chunks).

    A frame render needs ~0.3 MB of intermediates per particle (``max_visible`` windows of ``P x P``
    coverage, ownership and pixel arrays, a padded canvas); ``vmap`` over all ``N`` particles makes
    every fused operation stream ``0.3 N`` MB through memory, so the time per particle grows with
    ``N`` once that leaves the cache. Chunks keep the working set at ``0.3 chunk`` MB. Chunk ``c``
    holds particles ``c, c + N/chunk, c + 2 N/chunk, ...`` (a reshape to ``(chunk, N/chunk)``): with
    the particle axis laid over ``K`` devices in contiguous blocks (``kernels.sharding``, ``K | chunk``)
    every chunk spans all devices, so the loop runs on unsharded chunk indices and each device works
    on its own ``chunk / K`` particles per iteration. The result is the same as the plain ``vmap``
    (particles are independent); ``N <= chunk``, ``N`` not a multiple of ``chunk`` or ``chunk = 0``
    use the plain ``vmap``."""
    num = jax.tree_util.tree_leaves(batched)[0].shape[0]
    if chunk <= 0 or num <= chunk or num % chunk:
        return jax.vmap(fn)(*batched)
    groups = num // chunk

    def split(x):
        return jnp.swapaxes(x.reshape((chunk, groups) + x.shape[1:]), 0, 1)

    def merge(y):
        return jnp.swapaxes(y, 0, 1).reshape((num,) + y.shape[2:])

    out = lax.map(lambda xs: jax.vmap(fn)(*xs), jax.tree.map(split, batched))
    return jax.tree.map(merge, out)


# ------------------------------------------------------------------------------------------------
# Rendering a frame from a world scene and a pose: windowed, fixed shape
# ------------------------------------------------------------------------------------------------
_SCATTER_WINDOWS = lax.ScatterDimensionNumbers(update_window_dims=(1, 2), inserted_window_dims=(),
                                               scatter_dims_to_operand_dims=(0, 1))
_GATHER_WINDOWS = lax.GatherDimensionNumbers(offset_dims=(1, 2), collapsed_slice_dims=(), start_index_map=(0, 1))
_GATHER_WINDOWS_CH = lax.GatherDimensionNumbers(offset_dims=(1, 2, 3), collapsed_slice_dims=(),
                                                start_index_map=(0, 1, 2))


def pad_frame(config: FlightFilterConfig, frame: Image) -> Array:
    """``(H + 2P, W + 2P, Ch)`` frame minus the prior's centre, zero outside the image (``P`` = window)."""
    p = config.window
    z = as_channels(frame) - config.prior.centre
    return jnp.pad(z, ((p, p), (p, p), (0, 0)))


def _pose_of(row: Array) -> Pose:
    return Pose(row[..., 0], row[..., 1], row[..., 2])


class FrameOwnership(NamedTuple):
    """Which pixels of one frame each visible object owns (``frame_ownership``).

    order : (V,) world slots of the ``V = max_visible`` rendered objects (visible ones first).
    own : (V, P, P) pixels of each object's window that it owns (front-most, inside the image).
    rows, cols : (V, P) image row / column of each window's pixels.
    starts : (V, 2) window corners in the padded frame.
    overflow : more than ``V`` objects meet the frame.
    """

    order: Array
    own: Array
    rows: Array
    cols: Array
    starts: Array
    overflow: Array


def frame_ownership(config: FlightFilterConfig, world: Scene, pose: Pose) -> FrameOwnership:
    """The owner of every pixel of one frame seen from ``pose``, object window by object window.

    World objects go to frame coordinates (centre ``c + R(-heading)(w - (x, y))``, angle ``- heading``:
    the same inside-tests as ``model.flight.frame_owner_map``). The ``max_visible`` objects whose disc
    meets the frame are rendered on ``P x P`` windows; a scatter-min of their depth ranks gives the
    front-most owner of each pixel (ties to the lower slot, as ``model.render.owner_from_coverage``).
    """
    prior, (h, w), p = config.prior, config.shape, config.window
    vmax = min(config.max_visible, world.active.shape[0])
    fx, fy = world_to_frame(pose, (h, w), world.x, world.y)
    radius = circumradius(prior, world.kind, world.size, world.size2)
    visible = world.active & (fx + radius >= 0) & (fx - radius <= w) & (fy + radius >= 0) & (fy - radius <= h)
    order = jnp.argsort(~visible, stable=True)[:vmax]
    overflow = jnp.sum(visible) > vmax
    on = visible[order]
    kind, size, size2 = world.kind[order], world.size[order], world.size2[order]
    sx, sy, angle = fx[order], fy[order], world.angle[order] - pose.heading
    depth = jnp.where(on, world.depth[order], jnp.inf)
    rank = jnp.zeros((vmax,), jnp.int32).at[jnp.argsort(depth, stable=True)].set(jnp.arange(vmax, dtype=jnp.int32))
    half = config.dilation
    r0 = jnp.clip(jnp.floor(jnp.where(on, sy, -2.0 * p) - half - 0.5), -p, h).astype(jnp.int32)
    c0 = jnp.clip(jnp.floor(jnp.where(on, sx, -2.0 * p) - half - 0.5), -p, w).astype(jnp.int32)
    rows = r0[:, None] + jnp.arange(p, dtype=jnp.int32)  # (V, P) image rows
    cols = c0[:, None] + jnp.arange(p, dtype=jnp.int32)
    dx = (cols[:, None, :] + 0.5) - sx[:, None, None]
    dy = (rows[:, :, None] + 0.5) - sy[:, None, None]
    ca, sa = jnp.cos(angle)[:, None, None], jnp.sin(angle)[:, None, None]
    u, v = ca * dx + sa * dy, -sa * dx + ca * dy
    cover = inside(prior, kind[:, None, None], u, v, size[:, None, None], size2[:, None, None]) & on[:, None, None]
    # Window-shaped scatter/gather (one index pair per object, P x P blocks): several times faster on
    # CPU than element-wise indexing.
    starts = jnp.stack([r0 + p, c0 + p], axis=-1)
    key = jnp.where(cover, rank[:, None, None], vmax)
    canvas = lax.scatter_min(jnp.full((h + 2 * p, w + 2 * p), vmax, jnp.int32), starts, key, _SCATTER_WINDOWS)
    in_image = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
    own = (lax.gather(canvas, starts, _GATHER_WINDOWS, (p, p)) == rank[:, None, None]) & cover & in_image
    return FrameOwnership(order, own, rows, cols, starts, overflow)


def render_frame_statistics(config: FlightFilterConfig, world: Scene, pose: Pose, padded: Array
                            ) -> tuple[ComponentStatistics, Array]:
    """Per-component ``(n, sum z, sum z^2)`` of one frame seen from ``pose``, and an overflow flag
    (``frame_ownership``): each object's statistics are summed over its own window, the background's are
    the frame's totals minus the objects' (every frame pixel has exactly one owner)."""
    (h, w), p = config.shape, config.window
    cap = world.active.shape[0]
    order, own, _, _, starts, overflow = frame_ownership(config, world, pose)
    zw = lax.gather(padded, jnp.concatenate([starts, jnp.zeros_like(starts[:, :1])], axis=-1), _GATHER_WINDOWS_CH,
                    (p, p, padded.shape[-1]))  # (V, P, P, Ch)
    ownf = own.astype(jnp.float32)
    n_obj = jnp.sum(ownf, axis=(1, 2))
    s1_obj = jnp.einsum("vab,vabc->vc", ownf, zw)
    s2_obj = jnp.einsum("vab,vabc->vc", ownf, zw * zw)
    # the background owns the rest of the frame: its statistics are the frame's totals minus the objects'
    # (no pass over the frame per particle; the totals do not depend on the particle)
    zi = padded[p:p + h, p:p + w]
    n_bg = jnp.float32(h * w) - jnp.sum(n_obj)
    s1_bg = jnp.sum(zi, axis=(0, 1)) - jnp.sum(s1_obj, axis=0)
    s2_bg = jnp.sum(zi * zi, axis=(0, 1)) - jnp.sum(s2_obj, axis=0)
    ch = padded.shape[-1]
    n = jnp.zeros((cap + 1,), jnp.float32).at[order].set(n_obj).at[cap].set(n_bg)
    s1 = jnp.zeros((cap + 1, ch), jnp.float32).at[order].set(s1_obj).at[cap].set(s1_bg)
    s2 = jnp.zeros((cap + 1, ch), jnp.float32).at[order].set(s2_obj).at[cap].set(s2_bg)
    return ComponentStatistics(n, s1, s2), overflow


def frame_owner_slots(config: FlightFilterConfig, world: Scene, pose: Pose) -> Array:
    """``(H, W)`` int32 owner slot of every pixel of one frame (``C`` for the background), from
    ``frame_ownership``'s windows (each pixel is owned in at most one window: a scatter-min places it)."""
    (h, w), p = config.shape, config.window
    cap = world.active.shape[0]
    order, own, _, _, starts, _ = frame_ownership(config, world, pose)
    slots = jnp.where(own, order[:, None, None], cap).astype(jnp.int32)
    canvas = lax.scatter_min(jnp.full((h + 2 * p, w + 2 * p), cap, jnp.int32), starts, slots, _SCATTER_WINDOWS)
    return canvas[p:p + h, p:p + w]


def _add(a: ComponentStatistics, b: ComponentStatistics) -> ComponentStatistics:
    return ComponentStatistics(a.n + b.n, a.s1 + b.s1, a.s2 + b.s2)


def _sub(a: ComponentStatistics, b: ComponentStatistics) -> ComponentStatistics:
    return ComponentStatistics(a.n - b.n, a.s1 - b.s1, a.s2 - b.s2)


def log_marginal_change(prior: ScenePrior, stats: ComponentStatistics, change: ComponentStatistics) -> Array:
    """``sum_c [log m(S_c + dS_c) - log m(S_c)]`` (cancellation-free, ``model.window``)."""
    return jnp.sum(component_log_likelihood_change(prior, stats, change.n, change.s1, change.s2))


def _lag_valid(config: FlightFilterConfig, t: Array) -> Array:
    """(L,) whether lag frame ``j`` (frame ``t - L + 1 + j``) exists."""
    return t - config.lag + 1 + jnp.arange(config.lag) >= 0


def _render_lag(config: FlightFilterConfig, world: Scene, lag_poses: Array, lag_frames: Array, valid: Array,
                rendered: int) -> tuple[ComponentStatistics, Array]:
    """Statistics of every lag frame (frames before 0 give zeros); only the last ``rendered`` (static)
    are rendered, the others are known to precede frame 0."""
    stats, overflow = jax.vmap(lambda pose, frame: render_frame_statistics(config, world, _pose_of(pose), frame)
                               )(lag_poses[-rendered:], lag_frames[-rendered:])
    skipped = config.lag - rendered
    stats = jax.tree.map(lambda s: jnp.concatenate([jnp.zeros((skipped,) + s.shape[1:], s.dtype), s])
                         * valid.reshape((-1,) + (1,) * (s.ndim - 1)), stats)
    return stats, jnp.any(overflow & valid[-rendered:])


def _split_lag(stats: ComponentStatistics, frozen: ComponentStatistics) -> tuple[ComponentStatistics, ComponentStatistics]:
    """``(S(0:t-1), s_t)``: everything before the current frame, and the current frame."""
    before = jax.tree.map(lambda f, s: f + jnp.sum(s[:-1], axis=0), frozen, stats)
    return before, jax.tree.map(lambda s: s[-1], stats)


# ------------------------------------------------------------------------------------------------
# Regions: which objects are recent (movable) and relevant (touch a lag frame)
# ------------------------------------------------------------------------------------------------
def disc_meets_frame(config: FlightFilterConfig, pose: Pose, wx: Array, wy: Array, radius: Array) -> Array:
    """Whether discs (world centre, radius) meet the frame rectangle ``[0, W] x [0, H]`` at ``pose``."""
    h, w = config.shape
    fx, fy = world_to_frame(pose, (h, w), wx, wy)
    dx = jnp.maximum(jnp.abs(fx - w / 2) - w / 2, 0.0)
    dy = jnp.maximum(jnp.abs(fy - h / 2) - h / 2, 0.0)
    return dx * dx + dy * dy <= radius * radius


def _recent(config: FlightFilterConfig, particle: FlightParticles, t: Array, wx: Array, wy: Array,
            radius: Array) -> Array:
    """The object's disc misses frame ``t - L``. With ``_relevant`` (it meets a lag frame) this makes
    it movable: by convexity of the swept footprints it then misses every earlier frame too, so its
    pixels all lie in the lag frames. Everything is recent before frame L."""
    old = disc_meets_frame(config, _pose_of(particle.lag_poses[0]), wx, wy, radius)
    return ~old | (t - config.lag < 0)


def _relevant(config: FlightFilterConfig, particle: FlightParticles, t: Array, wx: Array, wy: Array,
              radius: Array) -> Array:
    """The object's disc meets some lag frame (the part of ``D_t`` recent objects may occupy)."""
    valid = _lag_valid(config, t)
    meets = jax.vmap(lambda pose: disc_meets_frame(config, _pose_of(pose), wx, wy, radius))(particle.lag_poses[1:])
    return jnp.any(meets & valid.reshape((-1,) + (1,) * (meets.ndim - 1)), axis=0)


def _movable(config: FlightFilterConfig, particle: FlightParticles, t: Array, wx: Array, wy: Array,
             radius: Array) -> Array:
    """Recent and relevant: the objects the exploration may move. An object left behind (seen in old
    frames only) misses frame ``t - L`` too, but its pixels are all frozen: moving it would change no
    lag statistic, so the moves would see only its prior (a rotation would always be accepted)."""
    return _recent(config, particle, t, wx, wy, radius) & _relevant(config, particle, t, wx, wy, radius)


def _radius(config: FlightFilterConfig, world: Scene) -> Array:
    return circumradius(config.prior, world.kind, world.size, world.size2)


# ------------------------------------------------------------------------------------------------
# Pose Metropolis (tempered)
# ------------------------------------------------------------------------------------------------
def _pose_step(key: PRNGKey, config: FlightFilterConfig, work: _Work, t: Array, beta: Array, scales: Array,
               with_velocity: Array, lag_frames: Array, bridge: tuple[Array, Array] | None) -> tuple[_Work, Array]:
    """Random-walk MH on ``(x, y, heading)`` of the current frame (velocity shifted along when
    ``with_velocity``): symmetric proposal, target ``log p(x_t | x_{t-1}) + (1 - b) c + b l_t`` (``c`` the
    proposal bridge of frame 1, ``_first_pose_log_ratio`` around ``bridge = (centre, on)`` where
    ``on``; 0 otherwise)."""
    k_step, k_acc = jax.random.split(key)
    part = work.particle
    d = scales * jax.random.normal(k_step, (3,))
    f = part.flight
    shift = with_velocity.astype(jnp.float32)
    new_flight = FlightState(Pose(f.pose.x + d[0], f.pose.y + d[1], f.pose.heading + d[2]),
                             f.vx + shift * d[0], f.vy + shift * d[1], f.omega + shift * d[2])
    before, _ = _split_lag(part.lag_stats, part.frozen_stats)
    stats_t, overflow = render_frame_statistics(config, part.world, new_flight.pose, lag_frames[-1])
    new_increment = log_marginal_change(config.prior, before, stats_t)
    dyn = config.dynamics
    if bridge is None:
        new_bridge = work.log_bridge
    else:
        centre, on = bridge
        row = jnp.stack([new_flight.pose.x, new_flight.pose.y, new_flight.pose.heading])
        new_bridge = jnp.where(on, _first_pose_log_ratio(config, row, work.previous, centre), 0.0)
    log_ratio = (log_motion_density(dyn, work.previous, new_flight) - log_motion_density(dyn, work.previous, f)
                 + beta * (new_increment - work.increment) + (1.0 - beta) * (new_bridge - work.log_bridge))
    new_row = jnp.stack([new_flight.pose.x, new_flight.pose.y, new_flight.pose.heading])
    moved = part._replace(lag_poses=part.lag_poses.at[-1].set(new_row))
    world = part.world
    radius = _radius(config, world)
    # a pose move must not push a movable object out of every lag frame (its pixels would be lost)
    movable = _movable(config, part, t, world.x, world.y, radius)
    stay = _relevant(config, moved, t, world.x, world.y, radius)
    valid = jnp.all(~(world.active & movable) | stay)
    log_ratio = jnp.where(valid & ~overflow & ~jnp.isnan(log_ratio), log_ratio, -jnp.inf)
    accept = jnp.log(jax.random.uniform(k_acc)) < log_ratio
    new_particle = moved._replace(flight=new_flight,
                                  lag_stats=jax.tree.map(lambda s, x: s.at[-1].set(x), part.lag_stats, stats_t))
    pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
    out = _Work(jax.tree.map(pick, new_particle, part), work.previous, pick(new_increment, work.increment),
                work.overflow | (accept & overflow), pick(new_bridge, work.log_bridge))
    return out, accept


# ------------------------------------------------------------------------------------------------
# Reversible-jump exploration of recent objects (tempered)
# ------------------------------------------------------------------------------------------------
class BirthProposal(NamedTuple):
    """A frame's data-driven birth proposal (shared by all particles; depends on the image only).

    pixel_cdf : (H * W,) cumulative pixel probabilities (row-major): a pixel is drawn by inverting it
        with one ``searchsorted`` per particle (a categorical over ``H W`` logits would draw ``H W``
        Gumbel variates per particle and cost more than the move's renders).
    log_box : (H + 2E, W + 2E) log of the box-summed pixel probabilities around each grid cell.
    centres : (M, 2) blob-detector candidate centres (frame coordinates).
    radii : (M,) candidate radii (equal-area circle radius).
    log_cand : (M,) normalised log probabilities of the candidates (``-inf`` for none).
    fitted : the image-fitted whole-object proposal (``kernels.moves.object_proposal``, frame coordinates;
        frame 0 only, fitted on the host by ``frame_zero_candidates``), or ``None``.
    log_fitted_fraction : ``log e_f``, the share of births drawn from ``fitted`` (``-inf`` without it).
    """

    pixel_cdf: Array
    log_box: Array
    centres: Array
    radii: Array
    log_cand: Array
    fitted: ObjectProposal | None = None
    log_fitted_fraction: Array | float = -math.inf


NUM_CANDIDATES = 24
POSE_SCALE_FLOOR = (0.004, 0.004, 1e-4)
POSE_SCALE_FACTORS = (0.25, 1.0, 4.0)
LOCAL_SCALE_FACTORS = (1.0, 0.2, 0.04)
CANDIDATE_FRACTION = 0.6
CANDIDATE_CENTRE_SD = 0.6
CANDIDATE_SIZE_SD = 0.6


def _gaussian_blur(image: Array, sigma: float) -> Array:
    """Separable Gaussian blur with zero fill outside the image (``convolve2d(mode="same")``'s result),
    written as zero padding plus a 'valid' 1-D convolution per row and column, so any image size works
    (``jax.scipy.signal.convolve2d`` refuses a kernel longer than the image in some dimension)."""
    half = int(math.ceil(3 * sigma))
    x = jnp.arange(-half, half + 1, dtype=jnp.float32)
    g = jnp.exp(-0.5 * (x / sigma) ** 2)
    g = g / jnp.sum(g)

    def blur_rows(a: Array) -> Array:
        padded = jnp.pad(a, ((0, 0), (half, half)))
        return jax.vmap(lambda row: jnp.convolve(row, g, mode="valid"))(padded)

    return blur_rows(blur_rows(image).T).T


def blob_candidates(config: FlightFilterConfig, contrast: Array, emphasis: Array) -> tuple[Array, Array, Array]:
    """Scale-normalised Laplacian-of-Gaussian blobs of the contrast map: the ``M`` strongest local maxima
    over space and scale (Lindeberg), radius ``sigma sqrt 2``; weights favour ``emphasis`` pixels."""
    lo = min(t.size_range[0] for t in config.prior.types)
    hi = max(t.size_range[1] for t in config.prior.types)
    radii = [lo + (hi - lo) * i / 4 for i in range(5)]
    responses = []
    for r in radii:
        sigma = r / math.sqrt(2.0)
        b = jnp.pad(_gaussian_blur(contrast, sigma), 1, mode="edge")
        lap = b[:-2, 1:-1] + b[2:, 1:-1] + b[1:-1, :-2] + b[1:-1, 2:] - 4 * b[1:-1, 1:-1]
        responses.append(-sigma * sigma * lap)
    resp = jnp.stack(responses)
    peak = lax.reduce_window(resp, -jnp.inf, lax.max, (3, 3, 3), (1, 1, 1), "SAME")
    score = jnp.where((resp >= peak) & (resp > 0.05 * jnp.max(resp)), resp, -jnp.inf)
    top, idx = lax.top_k(score.reshape(-1), NUM_CANDIDATES)
    h, w = config.shape
    si, rest = idx // (h * w), idx % (h * w)
    row, col = rest // w, rest % w
    centres = jnp.stack([col + 0.5, row + 0.5], axis=-1).astype(jnp.float32)
    logw = jnp.where(jnp.isfinite(top), jnp.log1p(30.0 * emphasis[row, col].astype(jnp.float32)), -jnp.inf)
    # a blank frame has no peaks: the candidates are then M arbitrary pixels, still a proper density
    logw = jnp.where(jnp.any(jnp.isfinite(top)), logw - jax.nn.logsumexp(logw), -math.log(NUM_CANDIDATES))
    return centres, jnp.asarray(radii, jnp.float32)[si], logw


EDGE_RUNS = 3
"""Runs of contrast per frame edge that give whole-object candidates (``edge_candidates``)."""
EDGE_CONTRAST = 0.1
"""A pixel's contrast (absolute difference from the frame's median) above which it is in a run."""
EDGE_SHARE = 0.5
"""The edge candidates' share of the birth candidates' mass when some edge run exists (``birth_proposal``)."""


def edge_candidates(config: FlightFilterConfig, contrast: Array, emphasis: Array) -> tuple[Array, Array, Array]:
    """Whole-object candidates for objects cut by the frame's edge: per edge, the ``EDGE_RUNS`` longest
    runs of contrast ``> EDGE_CONTRAST`` along the edge's pixel row give a chord ``2a`` and, at the
    run's middle, a depth ``h`` into the frame (the run of contrast inwards); a circle through the cap
    has radius ``R = (a^2 + h^2) / (2h)`` and centre ``R - h`` outside the edge, an edge-aligned square
    half-side ``a`` and centre ``a - h`` outside. Both are candidates (centre, equal-area radius), so an
    object entering the view is proposed whole, its centre outside the frame, where a blob detector
    places a small one inside (the fragment that later frames stack others on). The weights favour
    ``emphasis`` pixels at the run's middle, like the blobs'. Data only: a fixed part of the proposal."""
    h, w = config.shape
    lo = min(t.size_range[0] for t in config.prior.types)
    hi = max(t.size_range[1] for t in config.prior.types)
    # (oriented contrast, oriented emphasis, map (along u, inward v) -> frame (x, y), outward sign)
    edges = [(contrast, emphasis, lambda u, v: (u, v)),
             (contrast[::-1], emphasis[::-1], lambda u, v: (u, h - v)),
             (contrast.T, emphasis.T, lambda u, v: (v, u)),
             (contrast.T[::-1], emphasis.T[::-1], lambda u, v: (w - v, u))]
    centres, radii, logw = [], [], []
    for a_img, e_img, to_frame in edges:
        mask = a_img > EDGE_CONTRAST
        row = mask[0]
        m = row.shape[0]
        idx = jnp.arange(m)
        # next non-contrast pixel at or after i (a reverse running minimum): a run starting at i has
        # length next_false[i] - i
        next_false = lax.cummin(jnp.where(row, m, idx), axis=0, reverse=True)
        start = row & ~jnp.concatenate([jnp.zeros((1,), bool), row[:-1]])
        length, first = lax.top_k(jnp.where(start, next_false - idx, 0), EDGE_RUNS)
        half = 0.5 * length.astype(jnp.float32)
        mid = first.astype(jnp.float32) + half
        col = jnp.clip(jnp.floor(mid).astype(jnp.int32), 0, m - 1)
        depth_mask = mask[:, col]  # (D, K)
        depth = jnp.where(jnp.all(depth_mask, axis=0), depth_mask.shape[0],
                          jnp.argmin(depth_mask, axis=0)).astype(jnp.float32)
        hh = jnp.maximum(depth, 1.0)
        circle_r = jnp.clip((half * half + hh * hh) / (2.0 * hh), lo, hi)
        square_s = jnp.clip(half, lo, hi)
        ok = (length >= 2) & (depth >= 1)
        weight = jnp.where(ok, jnp.log1p(30.0 * e_img[0, col].astype(jnp.float32)), -jnp.inf)
        for v, r in ((hh - circle_r, circle_r), (hh - square_s, square_s * 2.0 / math.sqrt(math.pi))):
            x, y = to_frame(mid, v)
            centres.append(jnp.stack([jnp.broadcast_to(x, mid.shape), jnp.broadcast_to(y, mid.shape)], axis=-1))
            radii.append(r)
            logw.append(weight)
    centres, radii, logw = jnp.concatenate(centres), jnp.concatenate(radii), jnp.concatenate(logw)
    any_run = jnp.any(jnp.isfinite(logw))
    logw = jnp.where(any_run, logw - jax.nn.logsumexp(jnp.where(any_run, logw, 0.0)), -jnp.inf)
    return centres.astype(jnp.float32), radii.astype(jnp.float32), logw


def _offset_half(config: FlightFilterConfig) -> int:
    return int(math.ceil(config.dilation / 2.0))


def _box_margin(config: FlightFilterConfig) -> int:
    return int(math.ceil(config.dilation)) + 2


def birth_proposal(config: FlightFilterConfig, frame_padded: Array, new_pixels: Array,
                   fitted: ObjectProposal | None = None) -> BirthProposal:
    """With probability ``e_f`` (``config.fitted_birth_fraction`` when ``fitted`` has a candidate, else 0)
    a whole object from the fitted table ``g`` (``kernels.moves.object_proposal``), otherwise: pixel weights ``(10^-3 + |y - median|^2) (1 + 30 [pixel new])``; a centre is a drawn pixel's centre
    plus an offset uniform on ``[-(k + 1/2), k + 1/2]^2``, whose density at ``c`` is the box sum of
    pixel probabilities over the ``(2k + 1)^2`` cells around ``floor(c)`` divided by ``(2k + 1)^2``; or a
    candidate: the blob detector's (``blob_candidates``) and, with ``EDGE_SHARE`` of the candidates' mass
    when some edge run exists, the whole objects cut by the frame's edge (``edge_candidates``)."""
    h, w = config.shape
    p = config.window
    z = frame_padded[p:p + h, p:p + w]
    contrast = jnp.mean(jnp.abs(z - jnp.median(z.reshape(-1, z.shape[-1]), axis=0)), axis=-1)
    weight = (1e-3 + contrast * contrast) * (1.0 + 30.0 * new_pixels.astype(jnp.float32))
    prob = weight / jnp.sum(weight)
    k, e = _offset_half(config), _box_margin(config)
    padded = jnp.pad(prob, ((e + k, e + k), (e + k, e + k)))
    box = lax.reduce_window(padded, 0.0, lax.add, (2 * k + 1, 2 * k + 1), (1, 1), "VALID")
    centres, radii, log_cand = blob_candidates(config, contrast, new_pixels)
    e_centres, e_radii, e_log = edge_candidates(config, contrast, new_pixels)
    # candidates: the blobs and, where some edge run exists, the cut objects' whole-object candidates
    # (EDGE_SHARE of the candidate mass); the mixture's density is a logsumexp over both
    has_edge = jnp.any(jnp.isfinite(e_log))
    share = jnp.where(has_edge, EDGE_SHARE, 0.0)
    centres = jnp.concatenate([centres, e_centres])
    radii = jnp.concatenate([radii, e_radii])
    log_cand = jnp.concatenate([log_cand + jnp.log1p(-share), jnp.where(has_edge, e_log + jnp.log(share), -jnp.inf)])
    cdf = jnp.cumsum(prob.reshape(-1))
    if fitted is None:
        return BirthProposal(cdf, jnp.log(box), centres, radii, log_cand)
    # the table's own prior share is switched off: the other components keep q > 0 wherever f > 0
    fitted = as_arrays(fitted)._replace(log_p_prior=jnp.float32(-jnp.inf))
    any_candidate = jnp.any(jnp.isfinite(fitted.log_weight))
    log_ef = jnp.where(any_candidate, math.log(config.fitted_birth_fraction), -jnp.inf)
    return BirthProposal(cdf, jnp.log(box), centres, radii, log_cand, fitted, log_ef)


def _equal_area_factors(config: FlightFilterConfig) -> Array:
    """Per type, the size whose area equals a unit circle's (candidate radius -> type size)."""
    return refit_merge.equal_area_factors(config.prior)


def _log_birth_density(config: FlightFilterConfig, proposal: BirthProposal, fx: Array, fy: Array, kind: Array,
                       size: Array, size2: Array, angle: Array) -> Array:
    """``log [q(nu) / f(nu)]``: the birth proposal density of an object (centre ``c`` in frame coordinates,
    frame angle ``angle``) divided by the prior mark density ``f`` (type, sizes, angle, depth). With
    ``e_f`` the fitted share and ``g`` the fitted table's density,

        q(nu) = (1 - e_f) [(e_u U_Q(c) + e_p q_pix(c)) f(nu)
                           + e_c sum_j w_j N(c; m_j, sc^2) N(s; a_k r_j, ss^2) f(nu) / f(s)] + e_f g(nu),

    so the first part's ``q / f`` depends on ``(c, s)`` only (type, second size, angle and depth are drawn
    from the prior and cancel) and the fitted part contributes ``e_f g(nu) / f(nu)``."""
    h, w = config.shape
    r = config.dilation
    k, e = _offset_half(config), _box_margin(config)
    in_q = (fx >= -r) & (fx <= w + r) & (fy >= -r) & (fy <= h + r)
    area = (w + 2 * r) * (h + 2 * r)
    row = jnp.clip(jnp.floor(fy).astype(jnp.int32) + e, 0, proposal.log_box.shape[0] - 1)
    col = jnp.clip(jnp.floor(fx).astype(jnp.int32) + e, 0, proposal.log_box.shape[1] - 1)
    eps_u = config.birth_uniform_fraction
    eps_c = CANDIDATE_FRACTION
    eps_p = 1.0 - eps_u - eps_c
    log_pix = math.log(eps_p) + proposal.log_box[row, col] - 2.0 * math.log(2 * k + 1)
    log_uniform = math.log(eps_u) - math.log(area)
    tab = type_table(config.prior)
    lo, hi = jnp.asarray(tab["size_lo"])[kind], jnp.asarray(tab["size_hi"])[kind]
    log_f = -jnp.log(hi - lo)
    target_size = proposal.radii * _equal_area_factors(config)[kind]
    sc, ss = CANDIDATE_CENTRE_SD, CANDIDATE_SIZE_SD
    log_c = (proposal.log_cand - 0.5 * ((fx - proposal.centres[:, 0]) ** 2 + (fy - proposal.centres[:, 1]) ** 2) / sc ** 2
             - math.log(2 * math.pi * sc * sc) - 0.5 * ((size - target_size) / ss) ** 2 - math.log(ss * math.sqrt(2 * math.pi)))
    log_cand = math.log(eps_c) + jax.nn.logsumexp(log_c) - log_f
    log_ratio = jnp.logaddexp(jnp.logaddexp(log_pix, log_uniform), log_cand)
    if proposal.fitted is not None:
        log_g = object_proposal.log_density(config.prior, proposal.fitted, _one_object(kind, fx, fy, size, size2, angle),
                                            0, config.shape)
        log_fitted = proposal.log_fitted_fraction + log_g - log_mark_density(config, kind, size, size2, angle)
        log_ratio = jnp.logaddexp(jnp.log1p(-jnp.exp(proposal.log_fitted_fraction)) + log_ratio, log_fitted)
    return jnp.where(in_q, log_ratio, -jnp.inf)


def _one_object(kind: Array, x: Array, y: Array, size: Array, size2: Array, angle: Array) -> Scene:
    """A one-slot scene holding the object (for ``object_proposal.log_density``)."""
    one = lambda v, dtype=jnp.float32: jnp.asarray(v, dtype).reshape(1)  # noqa: E731
    return Scene(kind=one(kind, jnp.int32), x=one(x), y=one(y), size=one(size), size2=one(size2), angle=one(angle),
                 depth=one(0.5), active=jnp.ones((1,), bool))


def log_mark_density(config: FlightFilterConfig, kind: Array, size: Array, size2: Array, angle: Array) -> Array:
    """``log f(nu)`` without the location: type probability, uniform sizes and angle, depth ``U(0, 1)``
    (the object's values are taken inside the support; a proposal outside it is rejected anyway)."""
    tab = {name: jnp.asarray(v) for name, v in type_table(config.prior).items()}
    period = tab["angle_period"][kind]
    return (tab["log_type_prob"][kind] - jnp.log(tab["size_hi"][kind] - tab["size_lo"][kind])
            - jnp.where(tab["has_size2"][kind], jnp.log(tab["size2_hi"][kind] - tab["size2_lo"][kind]), 0.0)
            - jnp.where(period > 0, jnp.log(jnp.where(period > 0, period, 1.0)), 0.0))


def draw_birth_object(key: PRNGKey, config: FlightFilterConfig, proposal: BirthProposal) -> tuple[Array, ...]:
    """An object from the birth proposal ``q`` (``_log_birth_density`` is its density over ``f``):
    ``(kind, fx, fy, size, size2, angle, depth)``, centre and angle in frame coordinates."""
    prior = config.prior
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    h, w = config.shape
    ks = jax.random.split(key, 13)
    kind = jax.random.categorical(ks[5], jnp.log(jnp.asarray(prior.type_probabilities, jnp.float32))).astype(jnp.int32)
    which = jax.random.uniform(ks[0])
    use_uniform = which < config.birth_uniform_fraction
    use_cand = which >= 1.0 - CANDIDATE_FRACTION
    r = config.dilation
    ux = jax.random.uniform(ks[1], minval=-r, maxval=w + r)
    uy = jax.random.uniform(ks[2], minval=-r, maxval=h + r)
    cdf = proposal.pixel_cdf
    # inverse CDF: P(pix = i) = cdf[i] - cdf[i - 1], the pixel's probability
    pix = jnp.minimum(jnp.searchsorted(cdf, jax.random.uniform(ks[3]) * cdf[-1], side="right"), cdf.shape[0] - 1)
    k = _offset_half(config) + 0.5
    off = jax.random.uniform(ks[4], (2,), minval=-k, maxval=k)
    dx = (pix % w).astype(jnp.float32) + 0.5 + off[0]
    dy = (pix // w).astype(jnp.float32) + 0.5 + off[1]
    j = jax.random.categorical(ks[10], proposal.log_cand)
    cxy = proposal.centres[j] + CANDIDATE_CENTRE_SD * jax.random.normal(ks[11], (2,))
    csize = proposal.radii[j] * _equal_area_factors(config)[kind] + CANDIDATE_SIZE_SD * jax.random.normal(ks[12])
    fx = jnp.where(use_uniform, ux, jnp.where(use_cand, cxy[0], dx))
    fy = jnp.where(use_uniform, uy, jnp.where(use_cand, cxy[1], dy))
    size = jnp.where(use_cand, csize, jax.random.uniform(ks[6], minval=tab["size_lo"][kind], maxval=tab["size_hi"][kind]))
    size2 = jnp.where(tab["has_size2"][kind],
                      jax.random.uniform(ks[7], minval=tab["size2_lo"][kind], maxval=tab["size2_hi"][kind]), size)
    angle = jax.random.uniform(ks[8]) * tab["angle_period"][kind]
    depth = jax.random.uniform(ks[9])
    obj = (kind, fx, fy, size, size2, angle, depth)
    if proposal.fitted is None:
        return obj
    k_fit, k_pick = jax.random.split(jax.random.fold_in(key, 1))
    fit = object_proposal.draw(k_fit, prior, proposal.fitted, config.shape)
    from_fit = jnp.log(jax.random.uniform(k_pick)) < proposal.log_fitted_fraction
    fitted_obj = (fit["kind"], fit["x"], fit["y"], fit["size"], fit["size2"], fit["angle"], fit["depth"])
    return tuple(jnp.where(from_fit, a, b) for a, b in zip(fitted_obj, obj))


def _explore_step(select_key: PRNGKey, key: PRNGKey, config: FlightFilterConfig, work: _Work, t: Array,
                  beta: Array, lag_frames: Array, proposal: BirthProposal, rendered: int) -> tuple[_Work, Array]:
    """One reversible-jump move on recent objects; the move type comes from the shared ``select_key``
    (drawn with ``config.explore_log_weights``).

    Target (tempered): ``(1 - b) log pi_{t-1} + b log pi_t`` in the objects, i.e. the change
    ``(1 - b) D(0:t-1) + b D(0:t)`` of ``sum_c log m`` plus the Poisson prior change. With ``K_R``
    recent objects, ``Lambda`` the total rate and ``q`` the birth centre density (frame coordinates;
    the rigid map to the world has unit Jacobian) and marks drawn from their prior (so they cancel),

        birth:  log r = dL + log Lambda - log[q(c, s) / f(s)] - log(K_R + 1),
        death:  log r = dL - log Lambda + log[q(c, s) / f(s)] + log K_R   (a uniformly chosen recent object),

    where ``q(c, s)`` is the density of the proposed centre and first size and ``f(s)`` the size prior
    (type, second size, angle and depth are drawn from their prior and cancel),

    the Geyer-Moller ratios for a Poisson process restricted to the recent region (birth and death are
    chosen equally often; a birth with no free slot or outside the recent region is rejected).
    Location / size / angle moves are symmetric random walks (scale ``0.7 / 0.4 / 0.15`` times one of
    ``LOCAL_SCALE_FACTORS``) on one uniformly chosen recent object (for the angle, one with an angle):
    ``log r = dL`` when the result stays in the prior's support and the recent region. Jump, morph,
    the refitted merge and its split derive their ratios in their own docstrings.
    """
    prior = config.prior
    part = work.particle
    world = part.world
    tab = {name: jnp.asarray(v) for name, v in type_table(prior).items()}
    pose_t = _pose_of(part.lag_poses[-1])
    ks = jax.random.split(key, 10)
    radius = _radius(config, world)
    recent = world.active & _movable(config, part, t, world.x, world.y, radius)
    num_recent = jnp.sum(recent)
    log_rate = math.log(prior.total_rate)
    h, w = config.shape
    # random-walk scale: one of LOCAL_SCALE_FACTORS, from the shared key (a state-independent mixture
    # of symmetric kernels): the coarse one finds, the fine ones refine at b ~ 1, where one pixel
    # changing owner costs ~ (contrast / noise)^2 / 2 ~ 100 nats
    scale = jnp.asarray(LOCAL_SCALE_FACTORS, jnp.float32)[
        jax.random.randint(jax.random.fold_in(select_key, 1), (), 0, len(LOCAL_SCALE_FACTORS))]
    valid = _lag_valid(config, t)

    def propose_object():
        return draw_birth_object(jax.random.fold_in(ks[9], 13), config, proposal)

    def to_world(kind, fx, fy, angle):
        """Frame centre and angle to world ones (a rigid map: unit Jacobian); angles wrap at the period."""
        wx, wy = frame_to_world(pose_t, (h, w), fx, fy)
        period = tab["angle_period"][kind]
        safe = jnp.where(period > 0, period, 1.0)
        return wx, wy, jnp.where(period > 0, jnp.mod(angle + pose_t.heading, safe), 0.0)

    def frame_angle(kind, angle):
        period = tab["angle_period"][kind]
        safe = jnp.where(period > 0, period, 1.0)
        return jnp.where(period > 0, jnp.mod(angle - pose_t.heading, safe), 0.0)

    def in_support(kind, size, size2):
        return ((size >= tab["size_lo"][kind]) & (size <= tab["size_hi"][kind])
                & (size2 >= jnp.where(tab["has_size2"][kind], tab["size2_lo"][kind], size))
                & (size2 <= jnp.where(tab["has_size2"][kind], tab["size2_hi"][kind], size)))

    def birth():
        slot = jnp.argmin(world.active.astype(jnp.int32))
        has_free = ~world.active[slot]
        kind, fx, fy, size, size2, fangle, depth = propose_object()
        wx, wy, angle = to_world(kind, fx, fy, fangle)
        new_world = Scene(*(getattr(world, name).at[slot].set(value) for name, value in
                            (("kind", kind), ("x", wx), ("y", wy), ("size", size), ("size2", size2),
                             ("angle", angle), ("depth", depth), ("active", True))))
        r_new = circumradius(prior, kind, size, size2)
        ok = (has_free & in_support(kind, size, size2) & _recent(config, part, t, wx, wy, r_new)
              & _relevant(config, part, t, wx, wy, r_new))
        extra = (log_rate - _log_birth_density(config, proposal, fx, fy, kind, size, size2, fangle)
                 - jnp.log(num_recent + 1.0))
        return new_world, ok, extra

    def jump():
        """Independence MH: one recent object redrawn whole from the birth proposal (depth kept, so the
        occlusion order does not change): ``log r = dL + log[q(old)/f(old)] - log[q(new)/f(new)]``
        (the prior ratio ``f(new)/f(old)`` times the proposal ratio ``q(old)/q(new)``; depth's prior
        and proposal are both ``U(0, 1)``)."""
        slot = pick_recent(jax.random.fold_in(ks[9], 3))
        kind, fx, fy, size, size2, fangle, _ = propose_object()
        wx, wy, angle = to_world(kind, fx, fy, fangle)
        new_world = world._replace(kind=world.kind.at[slot].set(kind), x=world.x.at[slot].set(wx),
                                   y=world.y.at[slot].set(wy), size=world.size.at[slot].set(size),
                                   size2=world.size2.at[slot].set(size2), angle=world.angle.at[slot].set(angle))
        r_new = circumradius(prior, kind, size, size2)
        ofx, ofy = world_to_frame(pose_t, (h, w), world.x[slot], world.y[slot])
        okind = world.kind[slot]
        ok = ((num_recent > 0) & in_support(kind, size, size2) & _recent(config, part, t, wx, wy, r_new)
              & _relevant(config, part, t, wx, wy, r_new))
        extra = (_log_birth_density(config, proposal, ofx, ofy, okind, world.size[slot], world.size2[slot],
                                    frame_angle(okind, world.angle[slot]))
                 - _log_birth_density(config, proposal, fx, fy, kind, size, size2, fangle))
        return new_world, ok, extra

    def pick_recent(k):
        logits = jnp.where(recent, 0.0, -jnp.inf)
        return jax.random.categorical(k, logits)

    def death():
        slot = pick_recent(ks[0])
        ok = num_recent > 0
        fx, fy = world_to_frame(pose_t, (h, w), world.x[slot], world.y[slot])
        new_world = world._replace(active=world.active.at[slot].set(False))
        kind = world.kind[slot]
        extra = (-log_rate + _log_birth_density(config, proposal, fx, fy, kind, world.size[slot], world.size2[slot],
                                                frame_angle(kind, world.angle[slot]))
                 + jnp.log(jnp.maximum(num_recent, 1.0)))
        return new_world, ok, extra

    def location():
        slot = pick_recent(ks[0])
        d = 0.7 * scale * jax.random.normal(ks[1], (2,))
        nx, ny = world.x[slot] + d[0], world.y[slot] + d[1]
        new_world = world._replace(x=world.x.at[slot].set(nx), y=world.y.at[slot].set(ny))
        r = radius[slot]
        ok = (num_recent > 0) & _recent(config, part, t, nx, ny, r) & _relevant(config, part, t, nx, ny, r)
        return new_world, ok, jnp.float32(0.0)

    def resize():
        slot = pick_recent(ks[0])
        kind = world.kind[slot]
        ds = 0.4 * scale * jax.random.normal(ks[1], (2,))
        s = world.size[slot] + ds[0]
        s2 = jnp.where(tab["has_size2"][kind], world.size2[slot] + ds[1], s)
        new_world = world._replace(size=world.size.at[slot].set(s), size2=world.size2.at[slot].set(s2))
        r = circumradius(prior, kind, s, s2)
        x, y = world.x[slot], world.y[slot]
        ok = ((num_recent > 0) & (s >= tab["size_lo"][kind]) & (s <= tab["size_hi"][kind])
              & (s2 >= tab["size2_lo"][kind]) & (s2 <= tab["size2_hi"][kind])
              & _recent(config, part, t, x, y, r) & _relevant(config, part, t, x, y, r))
        return new_world, ok, jnp.float32(0.0)

    def rotate():
        # among the recent objects that have an angle (a circle's rotation would be a wasted render); the
        # set does not change under the move, so the choice is symmetric
        turnable = recent & (tab["angle_period"][world.kind] > 0)
        slot = jax.random.categorical(ks[0], jnp.where(turnable, 0.0, -jnp.inf))
        period = tab["angle_period"][world.kind[slot]]
        a = jnp.where(period > 0, jnp.mod(world.angle[slot] + 0.15 * scale * jax.random.normal(ks[1]),
                                          jnp.where(period > 0, period, 1.0)), 0.0)
        new_world = world._replace(angle=world.angle.at[slot].set(a))
        return new_world, jnp.any(turnable) & (period > 0), jnp.float32(0.0)

    def morph():
        """Type switch at equal area (one-size types): ``s' = s a_k'/a_k``, a fresh angle from the new
        type's prior; ``log r = dL + log(lambda_k' f_k'(s') / (lambda_k f_k(s))) + log(a_k'/a_k)`` (the
        angle's prior and proposal cancel; the new type is uniform among the others, a symmetric choice)."""
        slot = pick_recent(ks[0])
        kind = world.kind[slot]
        m = prior.num_types
        shift = jax.random.randint(ks[1], (), 1, max(m, 2))
        new_kind = jnp.mod(kind + shift, m).astype(jnp.int32)
        factors = _equal_area_factors(config)
        ratio = factors[new_kind] / factors[kind]
        s_new = world.size[slot] * ratio
        angle = jax.random.uniform(ks[2]) * tab["angle_period"][new_kind]
        new_world = world._replace(kind=world.kind.at[slot].set(new_kind), size=world.size.at[slot].set(s_new),
                                   size2=world.size2.at[slot].set(s_new), angle=world.angle.at[slot].set(angle))
        lo, hi = tab["size_lo"], tab["size_hi"]
        ok = ((num_recent > 0) & (m > 1) & ~tab["has_size2"][kind] & ~tab["has_size2"][new_kind]
              & (s_new >= lo[new_kind]) & (s_new <= hi[new_kind]))
        r_new = circumradius(prior, new_kind, s_new, s_new)
        x, y = world.x[slot], world.y[slot]
        ok = ok & _recent(config, part, t, x, y, r_new) & _relevant(config, part, t, x, y, r_new)
        extra = (tab["log_type_prob"][new_kind] - tab["log_type_prob"][kind] - jnp.log(hi[new_kind] - lo[new_kind])
                 + jnp.log(hi[kind] - lo[kind]) + jnp.log(ratio))
        return new_world, ok, extra

    def place(wd, slot, obj):
        """``wd`` with the object ``(kind, fx, fy, size, size2, frame angle, depth)`` active in ``slot``,
        and its world centre."""
        kind, fx, fy, size, size2, fangle, depth = obj
        wx, wy, angle = to_world(kind, fx, fy, fangle)
        placed = Scene(*(getattr(wd, name).at[slot].set(value) for name, value in
                         (("kind", kind), ("x", wx), ("y", wy), ("size", size), ("size2", size2),
                          ("angle", angle), ("depth", depth), ("active", True))))
        return placed, wx, wy

    def neighbours(wd, rad, slot, movable):
        """Movable objects other than ``slot`` whose bounding disc meets ``slot``'s (a symmetric relation)."""
        dist = jnp.hypot(wd.x - wd.x[slot], wd.y - wd.y[slot])
        return movable & (dist < rad + rad[slot]) & (jnp.arange(movable.shape[0]) != slot)

    def log_q_over_f(wd, slot):
        """``g = log[q(nu) / f(nu)]`` of the object in ``slot`` (``_log_birth_density``, frame coordinates)."""
        ofx, ofy = world_to_frame(pose_t, (h, w), wd.x[slot], wd.y[slot])
        kind = wd.kind[slot]
        return _log_birth_density(config, proposal, ofx, ofy, kind, wd.size[slot], wd.size2[slot],
                                  frame_angle(kind, wd.angle[slot]))

    def pair_terms(wd, rad, movable, i, j):
        """``log 2 - log(1/n_i + 1/n_j) + g(i) + g(j)`` of the two-object state (``merge``)."""
        n_i = jnp.sum(neighbours(wd, rad, i, movable))
        n_j = jnp.sum(neighbours(wd, rad, j, movable))
        choose = jnp.log(1.0 / jnp.maximum(n_i, 1) + 1.0 / jnp.maximum(n_j, 1))
        return math.log(2.0) - choose + log_q_over_f(wd, i) + log_q_over_f(wd, j)

    def refit_context(rest):
        """The refits' score context given ``rest``, the world the move leaves untouched
        (``kernels.refit_merge``): the background's pixels and statistics of the frames scored (every
        rendered lag frame with ``refit_all_frames``, else the current one) plus the frozen ones, in the
        current frame's coordinates. The same on both sides of a move: ``rest`` is."""
        used = rendered if config.refit_all_frames else 1
        p, cap = config.window, world.active.shape[0]
        z = lag_frames[-used:, p:p + h, p:p + w]
        poses = part.lag_poses[-used:]
        on = valid[-used:]
        free = jax.vmap(lambda row: frame_owner_slots(config, rest, _pose_of(row)))(poses) == cap
        mask = (free & on[:, None, None]).astype(jnp.float32)[..., None]
        frozen = part.frozen_stats
        background = ComponentStatistics(frozen.n[cap:] + jnp.sum(mask),
                                         frozen.s1[cap:] + jnp.sum(mask * z, axis=(0, 1, 2)),
                                         frozen.s2[cap:] + jnp.sum(mask * z * z, axis=(0, 1, 2)))
        return refit_merge.RefitContext(free, background, z, poses, part.lag_poses[-1], on.astype(jnp.float32))

    def merged_modes(wd, rest, pieces):
        """``(mu, log p)``: the refitted modes of one object of each type, ascended from the start of the
        pieces (slots ``pieces`` of ``wd``) against ``rest``, the world without them (``refit_context``),
        and the type choice (``kernels.refit_merge.typed_modes``): a function of ``rest``, the pieces and
        the data only, so merge and split compute the same ones for the same pair."""
        fx, fy = world_to_frame(pose_t, (h, w), wd.x[pieces], wd.y[pieces])
        kinds = wd.kind[pieces]
        return refit_merge.typed_modes(prior, refit_context(rest), fx, fy, kinds, wd.size[pieces],
                                       frame_angle(kinds, wd.angle[pieces]))

    def merge():
        """Two overlapping recent objects ``i, j`` (a stack of fragments) become one object ``c`` at the
        likelihood-refitted mode of the pair, plus a small Gaussian perturbation (a mode-jumping
        proposal, ``kernels.refit_merge``).

        Choice: ``i`` uniform among the ``K`` recent objects, ``j`` uniform among the ``n_i`` recent
        objects whose bounding disc meets ``i``'s; the unordered pair is chosen with probability
        ``(1/n_i + 1/n_j) / K`` (either may be picked first; ``n_i``, ``n_j`` counted in the two-object
        state). ``c``'s type ``k ~ p(k | i, j)`` (the two ascents' scores, ``merged_modes``) and depth
        ``d ~ U(0, 1)``, then ``theta = (x, y, size, angle) ~ N(mu_k(i, j), S^2)``, ``mu_k`` the
        deterministic ascent of ``merged_modes`` (no Jacobian: ``c`` is drawn with a density), so
        ``q_m(c | i, j) = p(k | i, j) N(theta; mu_k, S^2)``; ``c`` takes ``i``'s slot, ``j``'s is freed.
        The reverse, ``split``, picks ``c`` uniformly
        among the ``K - 1`` recent objects of the merged state and draws both pieces from the birth
        proposal ``q``: the unordered pair has density ``2 q(i) q(j) / (K - 1)``. With the Poisson
        density ``Lambda^K prod f(nu) L`` (as for births), ``g = log(q / f)`` (``_log_birth_density``,
        evaluated on the pieces as they stand, which is what a split would have to draw) and merge and
        split equally likely,

            log r = dL - log Lambda + log f(c) - log q_m(c | i, j) + g(i) + g(j) + log 2 + log K
                    - log(K - 1) - log(1/n_i + 1/n_j),

        rejected unless ``c`` is recent, relevant and in the prior's support (one-size types only)."""
        i = pick_recent(ks[0])
        near_i = neighbours(world, radius, i, recent)
        j = jax.random.categorical(ks[1], jnp.where(near_i, 0.0, -jnp.inf))
        k_kind, k_depth, k_theta = jax.random.split(jax.random.fold_in(ks[9], 31), 3)
        depth = jax.random.uniform(k_depth)
        rest = world._replace(active=world.active.at[i].set(False).at[j].set(False))
        modes, log_p = merged_modes(world, rest, jnp.stack([i, j]))
        kind = jax.random.categorical(k_kind, log_p).astype(jnp.int32)
        mu = modes[kind]
        theta = refit_merge.draw_perturbation(k_theta, prior, kind, mu, config.refit_merge_sd)
        size = theta[2]
        new_world, wx, wy = place(rest, i, (kind, theta[0], theta[1], size, size, theta[3], depth))
        r_new = circumradius(prior, kind, size, size)
        ok = ((num_recent >= 2) & jnp.any(near_i) & ~tab["has_size2"][kind] & in_support(kind, size, size)
              & _recent(config, part, t, wx, wy, r_new) & _relevant(config, part, t, wx, wy, r_new))
        log_q_merge = log_p[kind] + refit_merge.log_perturbation_density(prior, kind, theta, mu, config.refit_merge_sd)
        extra = (-log_rate + log_mark_density(config, kind, size, size, theta[3]) - log_q_merge
                 + pair_terms(world, radius, recent, i, j)
                 + jnp.log(jnp.maximum(num_recent, 2.0)) - jnp.log(jnp.maximum(num_recent - 1.0, 1.0)))
        return new_world, ok, extra

    def split():
        """The reverse of ``merge``: one recent object ``c`` (uniform among ``K``) becomes two objects
        drawn independently from the birth proposal, in ``c``'s slot and the first free one; rejected
        unless they are both recent, relevant and in the support and their bounding discs meet (else no
        merge could undo it). ``mu`` and the type choice are recomputed from the drawn pieces against the
        same rest of the world (``merged_modes``), at ``c``'s own type. With ``n_i``, ``n_j`` counted in the new
        state (``K + 1`` recent objects),

            log r = dL + log Lambda - log f(c) + log q_m(c | i, j) - g(i) - g(j) - log 2 - log(K + 1)
                    + log K + log(1/n_i + 1/n_j)."""
        c = pick_recent(ks[0])
        free = jnp.argmin(world.active.astype(jnp.int32))
        has_free = ~world.active[free]
        k_a, k_b = jax.random.fold_in(ks[9], 21), jax.random.fold_in(ks[9], 22)
        drawn = [draw_birth_object(k, config, proposal) for k in (k_a, k_b)]
        rest = world._replace(active=world.active.at[c].set(False))
        new_world, ok = rest, (num_recent > 0) & has_free
        for slot, obj in zip((c, free), drawn):
            new_world, wx, wy = place(new_world, slot, obj)
            kind, _, _, size, size2, _, _ = obj
            r_new = circumradius(prior, kind, size, size2)
            ok = (ok & in_support(kind, size, size2) & _recent(config, part, t, wx, wy, r_new)
                  & _relevant(config, part, t, wx, wy, r_new))
        new_radius = _radius(config, new_world)
        new_recent = recent.at[c].set(True).at[free].set(True)
        ok = ok & neighbours(new_world, new_radius, c, new_recent)[free]
        kind = world.kind[c]
        modes, log_p = merged_modes(new_world, rest, jnp.stack([c, free]))
        fx, fy = world_to_frame(pose_t, (h, w), world.x[c], world.y[c])
        theta = jnp.stack([fx, fy, world.size[c], frame_angle(kind, world.angle[c])])
        log_q_merge = log_p[kind] + refit_merge.log_perturbation_density(prior, kind, theta, modes[kind],
                                                                         config.refit_merge_sd)
        ok = ok & ~tab["has_size2"][kind]
        extra = (log_rate - log_mark_density(config, kind, world.size[c], world.size2[c], world.angle[c]) + log_q_merge
                 - pair_terms(new_world, new_radius, new_recent, c, free)
                 - jnp.log(num_recent + 1.0) + jnp.log(jnp.maximum(num_recent, 1.0)))
        return new_world, ok, extra

    def refit():
        """The one-object refit, a mode-jumping proposal (Tjelmeland & Hegstad 2001; ``kernels.refit_merge``):
        a recent object ``i`` (uniform among the ``K`` recent ones) is replaced by ``c`` drawn around the
        ascent of its own pixels, in ``i``'s slot with ``i``'s depth.

        Forward: with ``rest`` the world without ``i`` (the same before and after: the score context
        ``refit_context(rest)`` is shared by both directions), ``typed_modes`` ascends from ``i``'s
        centre, equal-area size and angle for every type ``k`` (a deterministic start given ``i``), giving
        modes ``mu_k(i)`` and the type choice ``p(k | i)`` (their scores' softmax mixed with ``e / M``);
        ``c``'s type ``k ~ p(. | i)`` and ``theta_c ~ N(mu_k(i), S^2)`` (``S = refit_merge_sd``; the current
        frame's coordinates, a rigid map of the world's: unit Jacobian; no angle for a type without one).
        The reverse is the same move from ``c``: ``i`` is among ``c``'s choices (``K`` unchanged, ``rest``
        the same), its type drawn with ``p(kind_i | c)`` and its ``theta_i`` with density ``N(theta_i;
        mu_{kind_i}(c), S^2)``, both recomputed from ``c``'s side. The count and the uniform location
        density are unchanged, the depth is kept, so the Poisson prior's ratio is the marks' ``f(c) /
        f(i)`` (type probability, size and angle densities), and

            log r = dL + log f(c) - log f(i) + log p(kind_i | c) + log N(theta_i; mu_{kind_i}(c), S^2)
                    - log p(kind_c | i) - log N(theta_c; mu_{kind_c}(i), S^2),

        rejected unless ``c`` is recent, relevant and in the prior's support (one-size types only). The
        reverse density is what makes a jump out of a poor fit pay: with ``S`` ~ 0.03 px an ``i`` that is
        ``delta`` away from ``c``'s own mode costs ``delta^2 / 2 S^2`` (~550 nats per px), which the
        likelihood gain of a stack's fragment refitted over all frames (thousands of nats) covers."""
        i = pick_recent(jax.random.fold_in(ks[9], 41))
        k_kind, k_theta = jax.random.split(jax.random.fold_in(ks[9], 43))
        rest = world._replace(active=world.active.at[i].set(False))
        context = refit_context(rest)
        old_kind = world.kind[i]
        ofx, ofy = world_to_frame(pose_t, (h, w), world.x[i], world.y[i])
        theta_i = jnp.stack([ofx, ofy, world.size[i], frame_angle(old_kind, world.angle[i])])

        def modes(kind, theta):
            one = lambda v: jnp.reshape(v, (1,))  # noqa: E731
            return refit_merge.typed_modes(prior, context, one(theta[0]), one(theta[1]), one(kind), one(theta[2]),
                                           one(theta[3]))

        mu_i, log_p_i = modes(old_kind, theta_i)
        kind = jax.random.categorical(k_kind, log_p_i).astype(jnp.int32)
        theta = refit_merge.draw_perturbation(k_theta, prior, kind, mu_i[kind], config.refit_merge_sd)
        size = theta[2]
        mu_c, log_p_c = modes(kind, theta)
        new_world, wx, wy = place(rest, i, (kind, theta[0], theta[1], size, size, theta[3], world.depth[i]))
        r_new = circumradius(prior, kind, size, size)
        ok = ((num_recent > 0) & ~tab["has_size2"][kind] & ~tab["has_size2"][old_kind] & in_support(kind, size, size)
              & _recent(config, part, t, wx, wy, r_new) & _relevant(config, part, t, wx, wy, r_new))
        sd = config.refit_merge_sd
        log_forward = log_p_i[kind] + refit_merge.log_perturbation_density(prior, kind, theta, mu_i[kind], sd)
        log_reverse = log_p_c[old_kind] + refit_merge.log_perturbation_density(prior, old_kind, theta_i,
                                                                                mu_c[old_kind], sd)
        extra = (log_mark_density(config, kind, size, size, theta[3])
                 - log_mark_density(config, old_kind, world.size[i], world.size2[i], world.angle[i])
                 + log_reverse - log_forward)
        return new_world, ok, extra

    branches = [birth, death, location, resize, rotate, jump, morph, merge, split, refit]
    move = jax.random.categorical(select_key, jnp.asarray(config.explore_log_weights))
    new_world, ok, extra = lax.switch(move, [branches[m] for m in config.explore_moves])
    new_lag, overflow = _render_lag(config, new_world, part.lag_poses, lag_frames, valid, rendered)
    before, now = _split_lag(part.lag_stats, part.frozen_stats)
    new_before, new_now = _split_lag(new_lag, part.frozen_stats)
    # a sum of per-frame differences, not a difference of sums: no large cancellation
    d_before = jax.tree.map(lambda a, b: jnp.sum(a[:-1] - b[:-1], axis=0), new_lag, part.lag_stats)
    d_before = ComponentStatistics(*d_before)
    change_before = log_marginal_change(prior, before, d_before)
    change_all = log_marginal_change(prior, _add(before, now), _add(d_before, _sub(new_now, now)))
    log_ratio = (1.0 - beta) * change_before + beta * change_all + extra
    # more than max_visible objects in a frame would not all be rendered: such a state is outside the
    # filter's support (a truncation of the prior), so the move is rejected rather than mis-scored
    log_ratio = jnp.where(ok & ~overflow & ~jnp.isnan(log_ratio), log_ratio, -jnp.inf)
    accept = jnp.log(jax.random.uniform(jax.random.fold_in(key, 7))) < log_ratio
    new_particle = part._replace(world=new_world, lag_stats=new_lag)
    new_increment = log_marginal_change(prior, new_before, new_now)
    pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
    return _Work(jax.tree.map(pick, new_particle, part), work.previous, pick(new_increment, work.increment),
                 work.overflow | (accept & overflow), work.log_bridge), accept


# ------------------------------------------------------------------------------------------------
# One frame
# ------------------------------------------------------------------------------------------------
def _weighted_pose_moments(log_weights: Array, lag_poses: Array) -> tuple[Array, Array]:
    wts = jnp.exp(log_weights)
    pose = lag_poses[:, -1]
    mean = wts @ pose
    sd = jnp.sqrt(jnp.maximum(wts @ (pose - mean) ** 2, 0.0))
    return mean, sd


def _choose_increment(log_weights: Array, increment: Array, room: Array, target: float) -> Array:
    """Largest ``delta <= room`` with ESS(``log W + delta l``) >= ``target`` (bisection, 30 halvings)."""

    finite = jnp.isfinite(increment)
    centred = jnp.where(finite, increment - jnp.max(jnp.where(finite, increment, -jnp.inf)), -1e30)

    def ess(delta):
        return ess_from_log_weights(log_weights + delta * centred)

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        good = ess(mid) >= target
        return jnp.where(good, mid, lo), jnp.where(good, hi, mid)

    lo, _ = lax.fori_loop(0, 30, body, (jnp.float32(0.0), room))
    return jnp.where(ess(room) >= target, room, jnp.maximum(lo, 1e-6 * room))


def pose_step_schedule(config: FlightFilterConfig, used: Array, final: Array) -> Array:
    """Pose Metropolis steps of a stage, given the ``used`` steps of the frame's earlier stages and whether
    this stage reaches ``b = 1`` (``FlightFilterConfig.pose_budget``): ``min(pose_steps, B - F - used)``
    (at least 0) at an intermediate stage, ``B - used`` at the last, so a frame runs exactly ``B`` steps
    whatever its stage count; ``pose_steps`` every stage without a budget. A function of the stage's place
    in the frame's adaptive schedule only, like the temperatures: every stage's kernel stays invariant
    for its target (zero steps is the identity)."""
    if config.pose_budget is None:
        return jnp.int32(config.pose_steps)
    budget = config.pose_budget
    early = jnp.clip(budget - config.final_pose_steps - used, 0, config.pose_steps)
    return jnp.where(final, budget - used, early).astype(jnp.int32)


def _assimilate(key: PRNGKey, config: FlightFilterConfig, work: _Work, log_weights: Array, t: Array,
                lag_frames: Array, new_pixels: Array, pose_moves: bool, rendered: int, stage_explore_steps: int,
                final_explore_steps: int, max_stages: int, bridge: tuple[Array, Array] | None = None,
                frame_zero: bool = False, ramp: bool = False, fitted: ObjectProposal | None = None
                ) -> tuple[_Work, Array, FrameInfo]:
    """Tempered reweighting, resampling and MCMC for frame ``t`` (module docstring, steps 3-5).

    The tempered quantity is ``l_t - c`` (``c = work.log_bridge``, 0 except on frame 1's proposal
    bridge), so stage ``b`` targets ``pi_{t-1} p(x_t | x_{t-1}) exp((1 - b) c + b l_t)``. Exploration
    runs ``stage_explore_steps`` reversible-jump steps after every intermediate stage and
    ``final_explore_steps`` at ``b = 1``; at most ``max_stages`` stages (the last jumps to ``b = 1``).
    ``fitted`` (frame 0) adds the image-fitted object proposal to the births (``birth_proposal``)."""
    num = log_weights.shape[0]
    scheme = get_scheme(config.scheme)
    target = config.target_ess * num
    proposal = birth_proposal(config, lag_frames[-1], new_pixels, fitted)
    chunk = config.particle_chunk

    def pose_stepper(keys, w, b, s, v):
        return map_particles(lambda k, wk: _pose_step(k, config, wk, t, b, s, v, lag_frames, bridge), chunk, keys, w)

    def explore_stepper(k_sel, keys, w, b):
        return map_particles(lambda k, wk: _explore_step(k_sel, k, config, wk, t, b, lag_frames, proposal, rendered),
                             chunk, keys, w)

    def tempered(w):
        if frame_zero and not config.initial_smc:
            # frame 0 as independent MCMC chains: equally weighted whatever their start (their start
            # differs between particles when drawn from the fitted candidates), so nothing is reweighted
            return jnp.zeros_like(w.increment)
        return w.increment - w.log_bridge

    one_step_ess = ess_from_log_weights(log_weights + tempered(work) - jnp.max(tempered(work)))

    def explore(k, w, beta, steps):
        """``steps`` (traced) reversible-jump steps: one loop body whatever the count, so frame 0's
        stage and final counts compile it once."""

        def body(i, carry):
            w, acc = carry
            k_sel, k_run = jax.random.split(jax.random.fold_in(k, i))
            b = beta
            if ramp:  # frame 0 as independent chains: the likelihood annealed up over 60% of the steps
                b = beta * jnp.minimum(config.initial_anneal + (1.0 - config.initial_anneal) * i / (0.6 * steps), 1.0)
            w, a = explore_stepper(k_sel, jax.random.split(k_run, num), w, b)
            return w, acc + jnp.mean(a)

        w, acc = lax.fori_loop(0, steps, body, (w, jnp.float32(0.0)))
        return w, acc / jnp.maximum(steps, 1)

    def mcmc(k, work, beta, log_weights, final, pose_count):
        mean, sd = _weighted_pose_moments(log_weights, work.particle.lag_poses)
        # Random-walk scales follow the cloud's spread, floored at the pose posterior's typical width
        # (a collapsed cloud must still move), and each step picks one of POSE_SCALE_FACTORS with a key
        # shared by all particles: a mixture of symmetric kernels, each invariant, that keeps working
        # when the spread misjudges the target's width (too wide early in a frame, too narrow after a
        # resampling).
        scales = jnp.maximum(2.38 / math.sqrt(3.0) * sd, jnp.asarray(POSE_SCALE_FLOOR, jnp.float32))
        k_pose, k_explore = jax.random.split(k)
        pose_acc = jnp.float32(0.0)  # summed over the steps
        if pose_enabled:
            def pose_body(i, carry):
                w, acc_sum = carry
                k_sel, k_run, k_fac = jax.random.split(jax.random.fold_in(k_pose, i), 3)
                with_velocity = jax.random.bernoulli(k_sel)
                factor = jnp.asarray(POSE_SCALE_FACTORS, jnp.float32)[
                    jax.random.randint(k_fac, (), 0, len(POSE_SCALE_FACTORS))]
                w, acc = pose_stepper(jax.random.split(k_run, num), w, beta, scales * factor, with_velocity)
                return w, acc_sum + jnp.mean(acc)

            # a traced count: one loop body whatever the stage's share of the budget
            moved, pose_acc = lax.fori_loop(0, pose_count, pose_body, (work, jnp.float32(0.0)))
        else:
            moved = work
        if stage_explore_steps == 0 and final_explore_steps == 0:
            explore_acc = jnp.float32(0.0)
        else:
            steps = jnp.where(final, final_explore_steps, stage_explore_steps).astype(jnp.int32)
            moved, explore_acc = explore(k_explore, moved, beta, steps)
        return moved, pose_acc, explore_acc

    pose_enabled = pose_moves and config.move_pose and config.pose_steps + (config.pose_budget or 0) > 0

    class Carry(NamedTuple):
        key: PRNGKey
        work: _Work
        log_weights: Array
        beta: Array
        stage: Array
        min_ess: Array
        final_ess: Array
        log_increment: Array
        resampled: Array
        pose_mean: Array
        pose_sd: Array
        pose_acc: Array
        pose_used: Array
        explore_acc: Array

    def cond(c):
        return c.beta < 1.0

    def body(c):
        k_next, k_res, k_mcmc = jax.random.split(c.key, 3)
        room = 1.0 - c.beta
        last = c.stage >= max_stages - 1
        inc = tempered(c.work)
        if config.temper or (frame_zero and config.initial_smc):
            delta = jnp.where(last, room, _choose_increment(c.log_weights, inc, room, target))
        else:
            delta = room
        beta = jnp.where(delta >= room, 1.0, c.beta + delta)
        # centre the increments (they are ~1e4 at frame 0: float32 weights would lose 1e-3 in the sum)
        top = jnp.max(jnp.where(jnp.isfinite(inc), inc, -jnp.inf))
        unnorm = c.log_weights + delta * jnp.where(jnp.isfinite(inc), inc - top, -jnp.inf)
        log_w, total = normalise_log_weights(unnorm)
        total = total + delta * top
        ess = ess_from_log_weights(log_w)
        mean, sd = _weighted_pose_moments(log_w, c.work.particle.lag_poses)
        final = beta >= 1.0
        do_resample = (~final) | (ess < config.resample_threshold * num)

        def resample(args):
            work, lw = args
            idx = scheme(k_res, jnp.exp(lw), num)
            return jax.tree.map(lambda leaf: leaf[idx], work), jnp.full((num,), -math.log(num), jnp.float32)

        work, log_w = lax.cond(do_resample, resample, lambda a: a, (c.work, log_w))
        pose_count = pose_step_schedule(config, c.pose_used, final)
        work, pose_acc, explore_acc = mcmc(k_mcmc, work, beta, log_w, final, pose_count)
        return Carry(k_next, work, log_w, beta, c.stage + 1, jnp.minimum(c.min_ess, ess), ess, c.log_increment + total,
                     c.resampled | do_resample, mean, sd, c.pose_acc + pose_acc, c.pose_used + pose_count,
                     jnp.where(final, explore_acc, c.explore_acc))

    init = Carry(key, work, log_weights, jnp.float32(0.0), jnp.int32(0), jnp.float32(num), jnp.float32(num),
                 jnp.float32(0.0), jnp.bool_(False), jnp.zeros(3), jnp.zeros(3), jnp.float32(0.0), jnp.int32(0),
                 jnp.float32(0.0))
    out = lax.while_loop(cond, body, init)
    count = jnp.sum(jnp.exp(out.log_weights) * jnp.sum(out.work.particle.world.active, axis=-1))
    info = FrameInfo(pose_mean=out.pose_mean, pose_sd=out.pose_sd, ess=out.final_ess, ess_min_stage=out.min_ess,
                     ess_one_step=one_step_ess, log_evidence_increment=out.log_increment, resampled=out.resampled,
                     num_stages=out.stage, pose_acceptance=out.pose_acc / jnp.maximum(out.pose_used, 1),
                     explore_acceptance=out.explore_acc,
                     pose_steps=jnp.where(pose_enabled, out.pose_used, 0),
                     num_objects_mean=count, overflow=jnp.any(out.work.overflow), blocks_exchanged=jnp.int32(0))
    return out.work, out.log_weights, info


def _new_pixels(config: FlightFilterConfig, particles: FlightParticles, log_weights: Array, t: Array) -> Array:
    """(H, W) frame-t pixels outside frame ``t - L``'s footprint under the weighted mean poses (the
    birth proposal's emphasis; a function of the population before the moves, so a valid proposal)."""
    from model.flight import newly_visible_pixels

    wts = jnp.exp(log_weights)
    old = _pose_of(wts @ particles.lag_poses[:, 0])
    now = _pose_of(wts @ particles.lag_poses[:, -1])
    fresh = newly_visible_pixels(old, now, config.shape)
    return fresh | (t - config.lag < 0)


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------
def _prior_world(key: PRNGKey, config: FlightFilterConfig) -> Scene:
    """A draw of ``X cap D_0`` from the world prior: a Poisson count over the frame dilated by ``R``
    (marks iid from the prior, ``kernels.initial_scene.draw_objects``), thinned to the discs that meet
    frame 0 (a thinned Poisson process is the process restricted to ``D_0``), truncated at ``C``."""
    h, w = config.shape
    r = config.dilation
    box = (int(math.ceil(h + 2 * r)), int(math.ceil(w + 2 * r)))
    prior = dataclasses.replace(config.prior, capacity=config.capacity)
    k_n, k_o = jax.random.split(key)
    count = jnp.minimum(jax.random.poisson(k_n, prior.expected_count(box)), config.capacity)
    world = draw_objects(k_o, prior, box, count)
    off_x, off_y = (box[1] - w) / 2, (box[0] - h) / 2
    world = world._replace(x=world.x - off_x, y=world.y - off_y)
    meets = disc_meets_frame(config, initial_pose(config.shape), world.x, world.y, _radius(config, world))
    return world._replace(active=world.active & meets)


def _initial_particles(key: PRNGKey, config: FlightFilterConfig, num_particles: int, channels: int,
                       candidates: ObjectProposal | None = None, worlds: Scene | None = None,
                       max_frames: int = 0) -> FlightParticles:
    h, w = config.shape
    k_v, k_o = jax.random.split(key)
    vel = config.initial_speed_sd * jax.random.normal(k_v, (num_particles, 2))
    omega = config.initial_turn_sd * jax.random.normal(k_o, (num_particles,))
    x = jnp.full((num_particles,), w / 2, jnp.float32)
    y = jnp.full((num_particles,), h / 2, jnp.float32)
    zero = jnp.zeros((num_particles,), jnp.float32)
    flight = FlightState(Pose(x, y, zero), vel[:, 0], vel[:, 1], omega)
    if config.initial_smc:
        world = jax.vmap(lambda k: _prior_world(k, config))(jax.random.split(jax.random.fold_in(key, 2), num_particles))
    elif worlds is not None:
        world = jax.tree.map(lambda leaf: leaf[jnp.arange(num_particles) % leaf.shape[0]], worlds)
        world = world._replace(active=world.active & (jnp.cumsum(world.active, axis=-1) <= config.max_visible))
    elif candidates is not None:
        # each chain starts from its own non-overlapping draw of the fitted candidates (frame 0's pixel
        # coordinates are world coordinates)
        world = jax.vmap(lambda k: draw_from_candidates(k, config.prior, candidates, config.capacity, INITIAL_DRAWS)
                         )(jax.random.split(jax.random.fold_in(key, 3), num_particles))
        world = world._replace(active=world.active & (jnp.cumsum(world.active, axis=-1) <= config.max_visible))
    else:
        world = jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, (num_particles,) + leaf.shape),
                             empty_scene(config.capacity))
    row = jnp.array([w / 2, h / 2, 0.0], jnp.float32)
    lag_poses = jnp.broadcast_to(row, (num_particles, config.lag + 1, 3))
    cap = config.capacity + 1
    stats = lambda lead: ComponentStatistics(jnp.zeros(lead + (cap,)), jnp.zeros(lead + (cap, channels)),  # noqa: E731
                                             jnp.zeros(lead + (cap, channels)))
    path = None
    if max_frames > 0:
        path = jnp.zeros((num_particles, max_frames, 3), jnp.float32).at[:, 0].set(row)
    return FlightParticles(flight, world, lag_poses, stats((num_particles, config.lag)), stats((num_particles,)), path)


class FrameZeroStart(NamedTuple):
    """What frame 0's exploration starts from (``prepare_frame_zero``; host-side, from the image only).

    candidates : the image-fitted object proposal (births and jumps).
    worlds : ``(K, C)`` start scenes (the scene kernel's chains), or ``None``: draws of the candidates.
    """

    candidates: ObjectProposal
    worlds: Scene | None


def prepare_frame_zero(key: PRNGKey, config: FlightFilterConfig, frame: Image) -> FrameZeroStart | None:
    """Fit frame 0's candidate table and, with ``config.initial_kernel_chains > 0``, run the scene kernel's
    chains on it (``kernels.frame_zero_map.frame_zero_maps``) for ``flight_filter_init(..., start=)``.
    ``None`` (with a warning) when the fit fails on this image: the filter then explores from empty."""
    import warnings

    from kernels.frame_zero_map import frame_zero_maps

    try:
        candidates = frame_zero_candidates(config, frame)
    except ValueError as err:  # the NumPy region fit can fail on a degenerate region; frame 0 still runs
        warnings.warn(f"frame 0's fitted object proposal failed ({err}); exploring it from an empty world",
                      RuntimeWarning, stacklevel=2)
        return None
    worlds = None
    if config.initial_kernel_chains > 0 and config.initial_kernel_iterations > 0:
        worlds = frame_zero_maps(key, config.prior, jnp.asarray(frame), config.initial_kernel_chains,
                                 config.initial_kernel_iterations, config.capacity,
                                 restart_fractions=config.initial_kernel_restarts)
    return FrameZeroStart(candidates, worlds)


def frame_zero_candidates(config: FlightFilterConfig, frame: Image) -> ObjectProposal:
    """The image-fitted whole-object proposal of frame 0 (``kernels.moves.object_proposal``: flat regions
    refitted to the pixels, sub-pixel centres), fitted on the host in NumPy; frame 0's pixel coordinates
    are world coordinates. A function of the image only, so a valid proposal for ``flight_filter_init``."""
    import numpy as np

    table = object_proposal.fit_object_proposal(np.asarray(frame), config.prior, num_candidates=config.fitted_candidates)
    return as_arrays(table)


@partial(jax.jit, static_argnums=(1, 2), static_argnames=("max_frames",))
def flight_filter_init(key: PRNGKey, config: FlightFilterConfig, num_particles: int, frame: Image,
                       start: FrameZeroStart | None = None, max_frames: int = 0) -> tuple[FlightFilterState, FrameInfo]:
    """Assimilate frame 0: pose ``(W/2, H/2, 0)``, velocity from its prior, the world explored by
    independent annealed reversible-jump chains from empty, or (``config.initial_smc``) by the tempered
    SMC sampler from the world prior (module docstring, "Frame 0"). ``start``
    (``prepare_frame_zero(key, config, frame)``) starts the chains from the scene kernel's maps (or from
    draws of the fitted candidates) and adds whole fitted objects to the births; the chains then run at
    ``b = 1`` without annealing. ``max_frames > 0`` keeps every particle's pose path for that many
    frames (``FlightParticles.pose_path``, the final map rejuvenation's input)."""
    candidates = None if start is None else start.candidates
    k_init, k_run = jax.random.split(key)
    frame = as_channels(frame)
    particles = _initial_particles(k_init, config, num_particles, frame.shape[-1], candidates,
                                   None if start is None else start.worlds, max_frames)
    padded = pad_frame(config, frame)
    lag_frames = jnp.zeros((config.lag,) + padded.shape, jnp.float32).at[-1].set(padded)
    t = jnp.int32(0)
    work = _start_frame(config, particles, t, lag_frames)
    log_w = jnp.full((num_particles,), -math.log(num_particles), jnp.float32)
    fresh = jnp.ones(config.shape, bool)
    work, log_w, info = _assimilate(k_run, config, work, log_w, t, lag_frames, fresh, False, 1,
                                    config.initial_stage_explore_steps, config.initial_explore_steps,
                                    config.initial_max_stages, frame_zero=True,
                                    ramp=not config.initial_smc and candidates is None, fitted=candidates)
    state = FlightFilterState(work.particle, log_w, info.log_evidence_increment, t, lag_frames)
    return state, info


def _start_frame(config: FlightFilterConfig, particles: FlightParticles, t: Array, lag_frames: Array,
                 previous: FlightState | None = None) -> _Work:
    """Render the current frame for every particle and compute ``l_t``."""

    def one(part):
        before, _ = _split_lag(part.lag_stats, part.frozen_stats)
        stats_t, overflow = render_frame_statistics(config, part.world, _pose_of(part.lag_poses[-1]), lag_frames[-1])
        part = part._replace(lag_stats=jax.tree.map(lambda s, x: s.at[-1].set(x), part.lag_stats, stats_t))
        return part, log_marginal_change(config.prior, before, stats_t), overflow

    parts, increment, overflow = map_particles(one, config.particle_chunk, particles)
    previous = particles.flight if previous is None else previous
    return _Work(parts, previous, increment, overflow, jnp.zeros_like(increment))


@partial(jax.jit, static_argnums=(1,))
def flight_filter_step(key: PRNGKey, config: FlightFilterConfig, state: FlightFilterState, frame: Image
                       ) -> tuple[FlightFilterState, FrameInfo]:
    """Assimilate the next frame (module docstring, steps 1-5). ``key`` should be ``fold_in(key, t)``."""
    k_move, k_run = jax.random.split(key)
    t = state.t + 1
    num = state.log_weights.shape[0]
    parts = state.particles
    padded = pad_frame(config, frame)
    lag_frames = jnp.concatenate([state.lag_frames[1:], padded[None]], axis=0)
    # 1. shift the lag: frame t - L's statistics join the frozen sum
    frozen = jax.tree.map(lambda f, s: f + s[:, 0], parts.frozen_stats, parts.lag_stats)
    lag_stats = jax.tree.map(lambda s: jnp.concatenate([s[:, 1:], jnp.zeros_like(s[:, :1])], axis=1), parts.lag_stats)
    # 2. propagate the motion state
    previous = parts.flight
    flight = jax.vmap(lambda k, f: step_flight(k, config.dynamics, f))(jax.random.split(k_move, num), previous)
    row = jnp.stack([flight.pose.x, flight.pose.y, flight.pose.heading], axis=-1)
    lag_poses = jnp.concatenate([parts.lag_poses[:, 1:], row[:, None]], axis=1)
    # frame 1: the velocity is unknown to +-initial_speed_sd; propose the pose from the registration of
    # frame 1 on frame 0 and temper from that proposal (``_first_shift_proposal``)
    k_first = jax.random.fold_in(k_move, 1)
    on = (t == 1) & config.first_shift_proposal
    flight, previous, log_bridge, centre = lax.cond(
        on, lambda: _first_shift_proposal(k_first, config, flight, previous, lag_frames,
                                          FlightParticles(previous, parts.world, lag_poses, lag_stats, frozen,
                                                          parts.pose_path)),
        lambda: (flight, previous, jnp.zeros((num,), jnp.float32), jnp.zeros((3,), jnp.float32)))
    row = jnp.stack([flight.pose.x, flight.pose.y, flight.pose.heading], axis=-1)
    lag_poses = jnp.concatenate([parts.lag_poses[:, 1:], row[:, None]], axis=1)
    moved = FlightParticles(flight, parts.world, lag_poses, lag_stats, frozen, parts.pose_path)
    work = _start_frame(config, moved, t, lag_frames, previous)._replace(log_bridge=log_bridge)
    log_weights = state.log_weights
    fresh = _new_pixels(config, moved, log_weights, t)
    bridge = (centre, on) if config.first_shift_proposal else None
    work, log_w, info = _assimilate(k_run, config, work, log_weights, t, lag_frames, fresh, True, config.lag,
                                    config.stage_explore_steps, config.explore_steps, config.max_stages, bridge)
    particles = work.particle
    if particles.pose_path is not None:  # the frame's final poses join each lineage's path
        particles = particles._replace(pose_path=lax.dynamic_update_slice_in_dim(
            particles.pose_path, particles.lag_poses[:, -1:], jnp.minimum(t, particles.pose_path.shape[1] - 1), axis=1))
    if config.local_resampling:
        # only on an equally weighted population (the last stage resampled): the exchange replaces the
        # copying of whole particles for the retired blocks
        uniform = jnp.max(log_w) - jnp.min(log_w) < 1e-5
        particles, exchanged = lax.cond(uniform, lambda p: exchange_retired_blocks(jax.random.fold_in(key, 5), config, p, t),
                                        lambda p: (p, jnp.int32(0)), particles)
        info = info._replace(blocks_exchanged=exchanged)
    new_state = FlightFilterState(particles, log_w, state.log_evidence + info.log_evidence_increment, t, lag_frames)
    return new_state, info


def block_grid(config: FlightFilterConfig) -> BlockGrid:
    """The local resampling's block grid (``kernels.local_resampling.default_grid``)."""
    return default_grid(config.shape, config.block_side, config.block_count)


def retired_blocks(config: FlightFilterConfig, grid: BlockGrid, lag_poses: Array, t: Array) -> Array:
    """(G*G,) blocks that no lag frame (``t - L + 1 .. t``) of any particle meets: the bounding box, in
    frame coordinates, of each block's corners misses the frame (a superset of the block's image, so
    retired is conservative). ``lag_poses`` is (N, L + 1, 3)."""
    h, w = config.shape
    x0, y0 = grid.origin
    g, b = grid.count, grid.side
    bx, by = jnp.meshgrid(jnp.arange(g, dtype=jnp.float32), jnp.arange(g, dtype=jnp.float32))
    cx = x0 + b * (bx.reshape(-1)[:, None] + jnp.array([0.0, 1.0, 0.0, 1.0]))  # (G*G, 4) corners
    cy = y0 + b * (by.reshape(-1)[:, None] + jnp.array([0.0, 0.0, 1.0, 1.0]))
    valid = _lag_valid(config, t)

    def meets(row):
        fx, fy = world_to_frame(_pose_of(row), (h, w), cx, cy)
        return ((jnp.max(fx, axis=1) >= 0) & (jnp.min(fx, axis=1) <= w) & (jnp.max(fy, axis=1) >= 0)
                & (jnp.min(fy, axis=1) <= h))

    hit = jax.vmap(jax.vmap(meets))(lag_poses[:, 1:])  # (N, L, G*G)
    return ~jnp.any(hit & valid[None, :, None], axis=(0, 1))


def exchange_retired_blocks(key: PRNGKey, config: FlightFilterConfig, particles: FlightParticles, t: Array
                            ) -> tuple[FlightParticles, Array]:
    """Local resampling of the retired blocks' objects (``kernels.local_resampling.local_resample`` on
    the frozen statistics; their lag statistics are zero, each particle keeps its own background lag
    statistics). Returns the particles and how many blocks took part."""
    grid = block_grid(config)
    retired = retired_blocks(config, grid, particles.lag_poses, t)
    prior = dataclasses.replace(config.prior, capacity=config.capacity)
    world, frozen, source, info = local_resample(key, grid, prior, particles.world, particles.frozen_stats, retired)
    src_k, src_j = jnp.maximum(source[..., 0], 0), jnp.maximum(source[..., 1], 0)  # (N, C)
    ok = source[..., 0] >= 0

    def gather(leaf):  # (N, L, C + 1, ...): slots from their sources, the background from the particle
        moved = jnp.moveaxis(leaf[:, :, :-1], 2, 1)[src_k, src_j]  # (N, C, L, ...)
        moved = jnp.where(ok.reshape(ok.shape + (1,) * (moved.ndim - 2)), moved, 0.0)
        return jnp.concatenate([jnp.moveaxis(moved, 1, 2), leaf[:, :, -1:]], axis=2)

    lag_stats = jax.tree.map(gather, particles.lag_stats)
    return particles._replace(world=world, frozen_stats=frozen, lag_stats=lag_stats), jnp.sum(info.exchanged).astype(jnp.int32)


FIRST_SHIFT_SD = 0.2
FIRST_HEADING_SD = 0.004
FIRST_SHIFT_DEFENSIVE = 0.05
HEADING_CANDIDATES = 13
FIRST_SEARCH_MAPS = 8
"""Frame 0 maps scored by ``first_pose_search`` (the default ``initial_kernel_chains``: particles
``0 .. 7`` start from distinct chains)."""
HEADING_SPAN_SDS = 3.0


def _rotate_about_centre(config: FlightFilterConfig, image: Array, angle: Array) -> Array:
    """``g(q) = image(c + R(-angle)(q - c))`` (bilinear; pixel ``(i, j)`` has its centre at ``(j + 1/2, i + 1/2)``)."""
    h, w = config.shape
    qy, qx = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32) + 0.5, jnp.arange(w, dtype=jnp.float32) + 0.5, indexing="ij")
    ca, sa = jnp.cos(angle), jnp.sin(angle)
    dx, dy = qx - w / 2, qy - h / 2
    px, py = w / 2 + ca * dx + sa * dy, h / 2 - sa * dx + ca * dy
    return jax.scipy.ndimage.map_coordinates(image, [py - 0.5, px - 0.5], order=1, mode="nearest")


def _phase_peak(a: Array, b: Array) -> tuple[Array, Array]:
    """``(d, height)``: the phase-correlation shift with ``b(p) ~ a(p + d)`` (sub-pixel by a parabola
    through the peak and its neighbours) and the peak's height (1 for a pure translation)."""
    h, w = a.shape
    fa, fb = jnp.fft.fft2(a - jnp.mean(a)), jnp.fft.fft2(b - jnp.mean(b))
    cross = fa * jnp.conj(fb)
    corr = jnp.real(jnp.fft.ifft2(cross / (jnp.abs(cross) + 1e-6)))
    peak = jnp.argmax(corr)
    r, c = peak // w, peak % w

    def refine(m, z0, idx, size):
        zm = m(jnp.mod(idx - 1, size))
        zp = m(jnp.mod(idx + 1, size))
        denom = zm - 2 * z0 + zp
        off = jnp.where(jnp.abs(denom) > 1e-9, 0.5 * (zm - zp) / denom, 0.0)
        return jnp.clip(off, -0.5, 0.5)

    z0 = corr[r, c]
    dy = r + refine(lambda i: corr[i, c], z0, r, h)
    dx = c + refine(lambda j: corr[r, j], z0, c, w)
    dy = jnp.where(dy > h / 2, dy - h, dy)
    dx = jnp.where(dx > w / 2, dx - w, dx)
    return jnp.stack([dx, dy]), z0


def phase_correlation_shift(config: FlightFilterConfig, previous: Array, current: Array) -> Array:
    """``(dx, dy)`` with ``current(p) ~ previous(p + d)``: the peak of the phase correlation (sub-pixel
    by a parabola through the peak and its neighbours). Frames are padded centred images."""
    h, w = config.shape
    p = config.window
    a = jnp.mean(previous[p:p + h, p:p + w], axis=-1)
    b = jnp.mean(current[p:p + h, p:p + w], axis=-1)
    return _phase_peak(a, b)[0]


def first_pose_registration(config: FlightFilterConfig, previous: Array, current: Array) -> Array:
    """``(dx, dy, dheading)`` of frame 1 against frame 0 (pose ``(W/2, H/2, 0)``): for candidate headings
    ``a`` (``HEADING_CANDIDATES`` over +-``HEADING_SPAN_SDS`` prior sd), frame 1 turned back,
    ``g(q) = y_1(c + R(-a)(q - c))``, is a pure translation of frame 0 by the world displacement, so the
    phase-correlation peak is highest near the true heading; a parabola through the best candidate and
    its neighbours refines it, and the shift is re-read at the refined heading. A function of the two
    images only (a valid proposal centre)."""
    h, w = config.shape
    p = config.window
    a = jnp.mean(previous[p:p + h, p:p + w], axis=-1)
    b = jnp.mean(current[p:p + h, p:p + w], axis=-1)
    dyn = config.dynamics
    sd = math.sqrt(config.initial_turn_sd ** 2 + dyn.turn_sd ** 2 + dyn.heading_sd ** 2)
    grid = jnp.linspace(-HEADING_SPAN_SDS * sd, HEADING_SPAN_SDS * sd, HEADING_CANDIDATES)
    heights = jax.vmap(lambda ang: _phase_peak(a, _rotate_about_centre(config, b, ang))[1])(grid)
    k = jnp.clip(jnp.argmax(heights), 1, HEADING_CANDIDATES - 2)
    zm, z0, zp = heights[k - 1], heights[k], heights[k + 1]
    denom = zm - 2 * z0 + zp
    off = jnp.where(denom < -1e-9, jnp.clip(0.5 * (zm - zp) / denom, -1.0, 1.0), 0.0)
    heading = grid[k] + off * (grid[1] - grid[0])
    d, _ = _phase_peak(a, _rotate_about_centre(config, b, heading))
    return jnp.concatenate([d, heading[None]])


def _first_pose_axes(config: FlightFilterConfig) -> tuple[Array, Array]:
    """Per pose axis ``(x, y, heading)``: the prior marginal sd of ``x_1 - x_0`` and the proposal sd."""
    dyn = config.dynamics
    marg = [math.sqrt(config.initial_speed_sd ** 2 + dyn.velocity_sd ** 2 + dyn.position_sd ** 2)] * 2 + [
        math.sqrt(config.initial_turn_sd ** 2 + dyn.turn_sd ** 2 + dyn.heading_sd ** 2)]
    return jnp.asarray(marg, jnp.float32), jnp.asarray([FIRST_SHIFT_SD, FIRST_SHIFT_SD, FIRST_HEADING_SD], jnp.float32)


def _log_normal(z: Array, sd: Array) -> Array:
    return jnp.sum(-0.5 * (z / sd) ** 2 - jnp.log(sd * math.sqrt(2 * math.pi)), axis=-1)


def _first_pose_log_ratio(config: FlightFilterConfig, pose: Array, previous: FlightState, centre: Array) -> Array:
    """``c = log q(x_1) - log p(x_1 | x_0)`` for poses ``(..., 3)`` (``p`` the prior's pose marginal,
    ``q`` the proposal of ``_first_shift_proposal`` around ``centre``)."""
    marg_sd, prop_sd = _first_pose_axes(config)
    before = jnp.stack([previous.pose.x, previous.pose.y, previous.pose.heading], axis=-1)
    log_p = _log_normal(pose - before, marg_sd)
    log_q = jnp.logaddexp(math.log(1 - FIRST_SHIFT_DEFENSIVE) + _log_normal(pose - centre, prop_sd),
                          math.log(FIRST_SHIFT_DEFENSIVE) + log_p)
    return log_q - log_p


def first_pose_search(config: FlightFilterConfig, particles: FlightParticles, frame_padded: Array, before: Array,
                      registered: Array) -> Array:
    """The centre of frame 1's pose proposal: the coarse-to-fine maximum (``kernels.pose_search``) of
    ``log sum_i exp(l_1^i(x)) + log p(x | x_0)`` over the maps of the first ``FIRST_SEARCH_MAPS``
    particles (``l_1^i`` their frame-1 increment at pose ``x``; frame 0's particles are equally
    weighted), positions around the ``registered`` pose, headings around frame 0's; the registration
    is kept where it scores higher, and where the search's best lies within one first-level grid cell
    of it (its basin: on ``bench_flight``'s flights 0 and 7, where the registration tracked (flight 0's
    0.32 px off), always centring on the search gave pose RMSE 0.46-0.91 and 0.26 px against 0.17 and
    0.07 from the registration; on flight 6, registered in a wrong basin 0.7 px and 22 mrad off, 0.25
    px against 3.57).
    A function of the images and frame 0's population only: a valid proposal centre
    (``_first_shift_proposal``). ``particles`` hold frame 0's statistics in their lag."""
    m = min(FIRST_SEARCH_MAPS, particles.world.active.shape[0])
    maps = jax.tree.map(lambda a: a[:m], particles)
    stats_before = jax.vmap(lambda p: _split_lag(p.lag_stats, p.frozen_stats)[0])(maps)
    marg_sd, _ = _first_pose_axes(config)

    def log_likelihoods(x: Array) -> Array:
        def one(world, stats):
            s, overflow = render_frame_statistics(config, world, _pose_of(x), frame_padded)
            return jnp.where(overflow, -jnp.inf, log_marginal_change(config.prior, stats, s))

        return jax.vmap(one)(maps.world, stats_before)

    score = mixture_score(log_likelihoods, lambda x: _log_normal(x - before, marg_sd), chunk=max(1, config.particle_chunk // m))
    start = jnp.stack([registered[0], registered[1], before[2]])
    dyn = config.dynamics
    heading_sd = math.sqrt(config.initial_turn_sd ** 2 + dyn.turn_sd ** 2 + dyn.heading_sd ** 2)
    layout = first_pose_layout(HEADING_SPAN_SDS * heading_sd)
    best, _ = grid_search(score, start, layout, registered[None])
    # the registration stays the centre where the search finds its basin (within one first-level cell):
    # there the tempering and the pose moves refine it as they always did; elsewhere it is a wrong basin
    cell = jnp.asarray([2.0 * h / (n - 1) for h, n in zip(layout.half, layout.counts)], jnp.float32)
    same_basin = jnp.all(jnp.abs(best - registered) <= cell)
    return jnp.where(same_basin, registered, best)


def _first_shift_proposal(key: PRNGKey, config: FlightFilterConfig, flight: FlightState, previous: FlightState,
                          lag_frames: Array, particles: FlightParticles
                          ) -> tuple[FlightState, FlightState, Array, Array]:
    """Frame 1's pose from ``q = 0.95 N(x_0 + r, diag(0.2^2, 0.2^2, 0.004^2)) + 0.05 p(x_1 | x_0)``
    (``r`` the registration ``first_pose_registration``; the prior share keeps the frame safe if it
    fails), then velocity and turn rate from their exact prior conditionals given it. Returns the new
    states, ``c = log q(x_1) - log p(x_1 | x_0)`` (``p`` the prior's pose marginal) and the centre.

    Per position axis, with ``v_0 ~ N(0, s0^2)``, ``v_1 = v_0 + N(0, sv^2)``, ``x_1 = x_0 + v_1 + N(0,
    sp^2)``: ``x_1 - x_0 ~ N(0, A + sp^2)`` (``A = s0^2 + sv^2``); ``v_1 | x_1 ~ N(A D / (A + sp^2),
    A sp^2 / (A + sp^2))`` and ``v_0 | v_1 ~ N(s0^2 v_1 / A, s0^2 sv^2 / A)``. The heading, turn rate
    and their noises (``initial_turn_sd``, ``turn_sd``, ``heading_sd``) have the same structure, and
    position and heading are independent a priori. So the joint proposal density over the pose and
    the rates is ``q(x_1)`` times the prior's conditional of the rates, and its ratio to the prior is
    ``exp(-c)``: frame 1 is tempered along ``q^(1-b) (p G)^b`` (``_assimilate``), not reweighted by
    ``exp(-c)`` up front -- before the likelihood acts, that weight would hand the whole population to
    the few particles of the wide prior share.
    """
    dyn = config.dynamics
    num = flight.vx.shape[0]
    reg = first_pose_registration(config, lag_frames[-2], lag_frames[-1])
    ks = jax.random.split(key, 4)
    before = jnp.stack([previous.pose.x, previous.pose.y, previous.pose.heading], axis=-1)  # (N, 3)
    centre = before[0] + reg  # frame 0's pose is the same in every particle
    if config.first_pose_search:
        centre = first_pose_search(config, particles, lag_frames[-1], before[0], centre)
    marg_sd, prop_sd = _first_pose_axes(config)
    use_prior = jax.random.uniform(ks[0], (num, 1)) < FIRST_SHIFT_DEFENSIVE
    eps = jax.random.normal(ks[1], (num, 3))
    pose = jnp.where(use_prior, before + marg_sd * eps, centre + prop_sd * eps)
    step = pose - before
    rate1, rate0 = [], []
    e1, e0 = jax.random.normal(ks[2], (3, num)), jax.random.normal(ks[3], (3, num))
    axes = [(config.initial_speed_sd, dyn.velocity_sd, dyn.position_sd)] * 2 + [
        (config.initial_turn_sd, dyn.turn_sd, dyn.heading_sd)]
    for i, (s0, sv, sp) in enumerate(axes):
        a = s0 * s0 + sv * sv
        gain, sd1 = a / (a + sp * sp), math.sqrt(a * sp * sp / (a + sp * sp))
        r1 = gain * step[:, i] + sd1 * e1[i]
        rate1.append(r1)
        rate0.append(s0 * s0 / a * r1 + math.sqrt(s0 * s0 * sv * sv / a) * e0[i])
    new_prev = previous._replace(vx=rate0[0], vy=rate0[1], omega=rate0[2])
    new = FlightState(Pose(pose[:, 0], pose[:, 1], pose[:, 2]), rate1[0], rate1[1], rate1[2])
    return new, new_prev, _first_pose_log_ratio(config, pose, previous, centre), centre


def accumulated_statistics(particles: FlightParticles) -> ComponentStatistics:
    """``S_c(0:t)`` per particle: frozen plus lag statistics."""
    return jax.tree.map(lambda f, s: f + jnp.sum(s, axis=1), particles.frozen_stats, particles.lag_stats)


def run_flight_filter(key: PRNGKey, config: FlightFilterConfig, frames: Array, num_particles: int,
                      progress=None) -> tuple[FlightFilterState, list[FrameInfo]]:
    """Filter a whole sequence (frames ``(T, H, W[, Ch])``) with per-frame keys ``fold_in(key, t)``.

    ``progress(t, info)`` is called after each frame (a progress bar); returns the final state and
    the per-frame infos (host-side NumPy)."""
    first = jnp.asarray(frames[0])
    start = prepare_frame_zero(jax.random.fold_in(key, FRAME_ZERO_KEY), config, first)
    state, info = flight_filter_init(jax.random.fold_in(key, 0), config, num_particles, first, start)
    infos = [jax.device_get(info)]
    if progress is not None:
        progress(0, infos[-1])
    for t in range(1, len(frames)):
        state, info = flight_filter_step(jax.random.fold_in(key, t), config, state, jnp.asarray(frames[t]))
        infos.append(jax.device_get(info))
        if progress is not None:
            progress(t, infos[-1])
    return state, infos
