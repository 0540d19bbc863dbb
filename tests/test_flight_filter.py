"""The flight filter: its windowed renderer against the full render, its collapsed increments against a
float64 reference, the phase-correlation shift, the birth proposal's density, the pose budget and the
exploration moves' prior recovery. The short run of the whole filter is in ``test_track.py`` (``test_the_track_filter_keeps_healthy_weights``),
where it shares the programs the ``track`` runs compile."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import gammaln

from kernels.flight_filter import (FlightFilterConfig, log_marginal_change,
                                   map_particles, pad_frame, phase_correlation_shift, render_frame_statistics)
from model.flight import Pose, frame_owner_map, simulate_flight
from model.render import component_statistics
from model.scene import Scene
from model.shapes import circle, square
from model.prior import ScenePrior
from quick_compile import full_optimisations, quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)
PRIOR = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))), capacity=16)
SHAPE = (40, 48)


def _random_world(rng, n=10, cap=16):
    kind = rng.integers(0, 2, cap)
    size = np.where(kind == 0, rng.uniform(3, 8, cap), rng.uniform(3, 6, cap))
    return Scene(kind=jnp.asarray(kind, jnp.int32), x=jnp.asarray(rng.uniform(-10, 60, cap), jnp.float32),
                 y=jnp.asarray(rng.uniform(-10, 50, cap), jnp.float32), size=jnp.asarray(size, jnp.float32),
                 size2=jnp.asarray(size, jnp.float32), angle=jnp.asarray(rng.uniform(0, math.pi / 2, cap), jnp.float32),
                 depth=jnp.asarray(rng.random(cap), jnp.float32), active=jnp.asarray(np.arange(cap) < n))


def test_windowed_render_equals_full_render():
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=16, max_visible=16)
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.random(SHAPE), jnp.float32)
    padded = pad_frame(config, image)
    render = jax.jit(lambda w, p: render_frame_statistics(config, w, p, padded))
    for trial in range(4):
        world = _random_world(rng)
        pose = Pose(*(jnp.float32(v) for v in (24 + rng.normal(0, 3), 20 + rng.normal(0, 3), rng.normal(0, 0.5))))
        stats, overflow = render(world, pose)
        ref = component_statistics(frame_owner_map(PRIOR, world, pose, SHAPE), image, 17, PRIOR.centre)
        assert not bool(overflow)
        np.testing.assert_array_equal(np.asarray(stats.n), np.asarray(ref.n))
        np.testing.assert_allclose(np.asarray(stats.s1), np.asarray(ref.s1), atol=2e-4)
        np.testing.assert_allclose(np.asarray(stats.s2), np.asarray(ref.s2), atol=2e-4)


def test_chunked_particle_map_equals_vmap():
    """``map_particles`` renders chunk by chunk (particles ``c, c + N/B, ...`` together) and puts every
    particle's result back in its place: the same statistics as one ``vmap`` over all particles."""
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=16, max_visible=16)
    rng = np.random.default_rng(3)
    padded = pad_frame(config, jnp.asarray(rng.random(SHAPE), jnp.float32))
    worlds = [_random_world(rng) for _ in range(12)]
    world = jax.tree.map(lambda *leaves: jnp.stack(leaves), *worlds)
    poses = Pose(*(jnp.asarray(v, jnp.float32) for v in (24 + rng.normal(0, 3, 12), 20 + rng.normal(0, 3, 12),
                                                          rng.normal(0, 0.5, 12))))
    render = lambda wd, ps: render_frame_statistics(config, wd, ps, padded)  # noqa: E731
    whole = jax.jit(lambda wd, ps: map_particles(render, 0, wd, ps))(world, poses)
    chunked = jax.jit(lambda wd, ps: map_particles(render, 4, wd, ps))(world, poses)
    for a, b in zip(jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(chunked)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-5)


def _log_m64(n, s1, s2, nig, centre):
    d = centre - nig.mean
    t1, t2 = s1 + n * d, s2 + 2 * d * s1 + n * d * d
    kn, an = nig.kappa + n, nig.alpha + n / 2
    bn = nig.beta + 0.5 * (t2 - t1 * t1 / kn)
    return (gammaln(an) - gammaln(nig.alpha) + nig.alpha * np.log(nig.beta) - an * np.log(bn)
            + 0.5 * (np.log(nig.kappa) - np.log(kn)) - 0.5 * n * np.log(2 * np.pi))


def test_increment_matches_float64_accumulated_marginals():
    """``log G_t = sum_c log m(S + s) - log m(S)`` for statistics accumulated over many frames."""
    from model.render import ComponentStatistics

    rng = np.random.default_rng(1)
    cap = 5
    means = rng.uniform(0.1, 0.9, cap + 1)
    frames = [rng.normal(means[:, None], 0.02, (cap + 1, 300)) for _ in range(30)]
    stats = [(np.full(cap + 1, 300.0), (f - 0.5).sum(1), ((f - 0.5) ** 2).sum(1)) for f in frames]
    before = [sum(s[i] for s in stats[:-1]) for i in range(3)]
    now = stats[-1]
    ref = sum(_log_m64(before[0][c] + now[0][c], before[1][c] + now[1][c], before[2][c] + now[2][c], PRIOR.appearance, 0.5)
              - _log_m64(before[0][c], before[1][c], before[2][c], PRIOR.appearance, 0.5) for c in range(cap + 1))
    as32 = lambda t: ComponentStatistics(jnp.asarray(t[0], jnp.float32), jnp.asarray(t[1][:, None], jnp.float32),  # noqa: E731
                                         jnp.asarray(t[2][:, None], jnp.float32))
    got = float(log_marginal_change(PRIOR, as32(before), as32(now)))
    assert abs(got - ref) < 0.05 * max(1.0, 1e-4 * abs(ref))


def test_phase_correlation_recovers_the_shift():
    config = FlightFilterConfig(prior=PRIOR, shape=(48, 48), capacity=16)
    rng = np.random.default_rng(2)
    big = np.kron(rng.random((16, 16)), np.ones((6, 6))).astype(np.float32)  # blocky texture
    a, b = big[10:58, 10:58], big[13:61, 8:56]  # b(p) = a(p + (dx, dy)) with (dx, dy) = (-2, 3)
    d = np.asarray(phase_correlation_shift(config, pad_frame(config, a), pad_frame(config, b)))
    np.testing.assert_allclose(d, [-2.0, 3.0], atol=0.3)


def test_blob_blur_matches_scipy_on_images_smaller_than_its_kernel():
    """The birth proposal's Gaussian blur is scipy's zero-filled 'same' convolution, whatever the image
    size (a 32 x 32 frame once failed: jax's convolve2d refused a kernel longer than the image)."""
    from scipy.signal import convolve2d

    from kernels.flight_filter import _gaussian_blur

    sigma = 2.0
    half = math.ceil(3 * sigma)
    g = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    g /= g.sum()
    for shape in [(40, 50), (9, 12), (5, 30)]:
        image = np.random.default_rng(0).random(shape).astype(np.float32)
        expected = convolve2d(convolve2d(image, g[None, :], mode="same"), g[:, None], mode="same")
        np.testing.assert_allclose(np.asarray(_gaussian_blur(jnp.asarray(image), sigma)), expected, atol=1e-6)


def test_birth_proposal_density_matches_its_sampler():
    """``_log_birth_density`` is the density of ``draw_birth_object`` over the prior marks: with the
    fitted whole-object component (frame 0; the mixture holds every other component too),
    ``E_q[f(nu) / q(nu)]`` over draws in the prior's support is the area of the centre region (``q > 0``
    on all of it), within 4 MCSE."""
    from kernels.flight_filter import _log_birth_density, birth_proposal, draw_birth_object, frame_zero_candidates

    flight = simulate_flight(jax.random.PRNGKey(3), PRIOR, SHAPE, 1)
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=16)
    frame = jnp.asarray(flight.frames[0])
    candidates = frame_zero_candidates(config, frame)
    assert np.isfinite(np.asarray(candidates.log_weight)).any()
    h, w = SHAPE
    r = config.dilation
    area = (w + 2 * r) * (h + 2 * r)
    lo = jnp.asarray([t.size_range[0] for t in PRIOR.types])
    hi = jnp.asarray([t.size_range[1] for t in PRIOR.types])
    for fitted in (candidates,):
        # one compiled program (op by op, the blob detector costs seconds of small compiles)
        proposal = jax.jit(lambda f, c: birth_proposal(config, pad_frame(config, f), jnp.ones(SHAPE, bool), c)
                           )(frame, fitted)

        @jax.jit
        def weights(keys):
            def one(k):
                kind, fx, fy, size, size2, angle, _ = draw_birth_object(k, config, proposal)
                ok = (size >= lo[kind]) & (size <= hi[kind])
                log_ratio = _log_birth_density(config, proposal, fx, fy, kind, size, size2, angle)
                return jnp.where(ok, jnp.exp(-log_ratio), 0.0)

            return jax.vmap(one)(keys)

        wts = np.asarray(weights(jax.random.split(jax.random.PRNGKey(5), 20000)), np.float64)
        mcse = wts.std() / math.sqrt(wts.size)
        assert abs(wts.mean() - area) < 4 * mcse, (fitted is None, wts.mean(), area, mcse)


def test_edge_candidates_propose_cut_objects_whole():
    """A circle cut by the top edge and a square cut by the right edge (SHAPE is 40 x 48, H x W) come
    back as whole-object candidates: centre outside the frame, within a pixel of the truth, radius
    within a pixel (the chord and depth are measured on pixel centres)."""
    from kernels.flight_filter import edge_candidates

    h, w = SHAPE
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    contrast = np.zeros(SHAPE, np.float32)
    contrast[(xx - 20.0) ** 2 + (yy + 2.0) ** 2 <= 36.0] = 0.5  # circle r 6, centre (20, -2)
    contrast[(np.abs(yy - 22.0) <= 4.0) & (xx >= w - 3.0)] = 0.5  # square half-side 4, centre (w + 1, 22)
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=16)
    centres, radii, log_w = (np.asarray(a) for a in jax.jit(lambda c: edge_candidates(config, c, jnp.ones(SHAPE, bool))
                                                            )(jnp.asarray(contrast)))
    live = np.isfinite(log_w)
    assert abs(np.exp(log_w[live]).sum() - 1.0) < 1e-5
    for centre, radius in (((20.0, -2.0), 6.0), ((w + 1.0, 22.0), 4.0 * 2.0 / math.sqrt(math.pi))):
        d = np.hypot(centres[live, 0] - centre[0], centres[live, 1] - centre[1]) + np.abs(radii[live] - radius)
        assert d.min() < 1.5, (centre, centres[live], radii[live])


def test_pose_step_schedule_spends_the_budget_whatever_the_stage_count():
    """A frame of K stages (the last at b = 1) runs exactly ``pose_budget`` pose steps, at least
    ``final_pose_steps`` of them at b = 1 and at most ``pose_steps`` after an intermediate stage; without a
    budget every stage runs ``pose_steps``."""
    import dataclasses

    from kernels.flight_filter import pose_step_schedule

    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=16, pose_steps=2, pose_budget=12, final_pose_steps=4)
    schedule = jax.jit(lambda used, final: pose_step_schedule(config, used, final))
    for stages in range(1, 30):
        used, counts = 0, []
        for k in range(stages):
            n = int(schedule(jnp.int32(used), jnp.bool_(k == stages - 1)))
            counts.append(n)
            used += n
        assert used == 12, (stages, counts)
        assert counts[-1] >= 4 and all(0 <= n <= 2 for n in counts[:-1]), (stages, counts)
    unbudgeted = dataclasses.replace(config, pose_budget=None)
    assert int(pose_step_schedule(unbudgeted, jnp.int32(40), jnp.bool_(True))) == 2


@pytest.mark.slow
def test_exploration_recovers_the_poisson_prior_without_likelihood():
    """At frame 0 and ``b = 0`` the exploration's target is the world prior restricted to ``D_0`` (no
    earlier frame, the likelihood tempered away), whatever the data-driven birth proposal: from empty
    worlds, the moves (every one of ``config.explore_log_weights``, the refitted merge and split and the
    one-object refit on, scored on all lag frames) keep the object count Poisson with mean
    ``sum_m lambda_m E[|frame + disc(r)|]`` (``r`` the circumradius), and the circles' share of it. The
    move type is shared by all chains (one switch branch runs), so the chains' mean count moves
    together: the tolerance is 4 MCSE from batch means over the steps after burn-in. The refitted merge's
    perturbation is widened (its ratio holds for any width, and its refit ``mu`` is still a deterministic
    function of the pair and the frame): at the default width a merge drawn around a mode of the frame
    is almost never accepted without the likelihood, and its split never."""
    from jax import lax

    from kernels.flight_filter import _explore_step, _initial_particles, _start_frame, birth_proposal

    # merge, split and refit on, tried often: without the likelihood few are accepted
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=16, max_visible=16,
                                refit_merge_sd=(6.0, 6.0, 2.0, 0.5), merge_split_weight=0.3, refit_weight=0.2,
                                refit_all_frames=True)
    frame = jnp.asarray(simulate_flight(jax.random.PRNGKey(3), PRIOR, SHAPE, 1).frames[0])
    padded = pad_frame(config, frame)
    lag_frames = jnp.zeros((config.lag,) + padded.shape, jnp.float32).at[-1].set(padded)
    chains, steps, burn, t = 64, 1000, 200, jnp.int32(0)
    weights = config.explore_log_weights

    @jax.jit
    def run(key):
        proposal = birth_proposal(config, padded, jnp.ones(SHAPE, bool))
        work = _start_frame(config, _initial_particles(jax.random.PRNGKey(0), config, chains, 1), t, lag_frames)

        def body(w, i):
            k_sel, k_run = jax.random.split(jax.random.fold_in(key, i))
            w, a = jax.vmap(lambda k, wk: _explore_step(k_sel, k, config, wk, t, jnp.float32(0.0), lag_frames,
                                                         proposal, 1))(jax.random.split(k_run, chains), w)
            world = w.particle.world
            move = jax.random.categorical(k_sel, jnp.asarray(weights))  # the step's move (_explore_step)
            return w, (jnp.mean(jnp.sum(world.active, axis=1)), jnp.mean(jnp.sum(world.active & (world.kind == 0), axis=1)),
                       jnp.sum(a), move)

        return lax.scan(body, work, jnp.arange(steps))[1]

    # the default compilation: this program is small, and its 1,000 steps run 4x slower without optimisations
    with full_optimisations():
        count, circles, accepted, move = (np.asarray(a, np.float64) for a in run(jax.random.PRNGKey(11)))
    from rjmcmc_checks import dilated_frame_means

    means = dilated_frame_means(PRIOR, SHAPE)
    per_move = [accepted[move == m].sum() for m in range(len(weights))]
    assert min(per_move) > 20, per_move  # every move type was tried and accepted
    for series, expected in ((count, sum(means)), (circles, means[0])):
        batches = series[burn:].reshape(20, -1).mean(axis=1)
        mcse = batches.std(ddof=1) / math.sqrt(batches.size)
        assert abs(batches.mean() - expected) < 4 * mcse, (batches.mean(), expected, mcse)
