"""The final map rejuvenation (``kernels.map_smoothing``): prior recovery without the likelihood, exact
statistics over all frames, and the correction of a planted type swap and fragment pair."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.track import map_objects
from kernels import flight_filter as ff
from kernels.map_smoothing import _rejuvenate, rejuvenate_map, render_flight_statistics
from model.flight import Pose, paint_frame
from model.prior import ScenePrior
from model.scene import scene_from_lists
from model.shapes import circle, square
from model.simulate import Appearance
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)
PRIOR = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))), capacity=16)
SHAPE = (40, 48)
CAP = 16


def _state(config: ff.FlightFilterConfig, worlds, poses: np.ndarray, frames: np.ndarray) -> ff.FlightFilterState:
    """A filter state after the last of ``frames`` whose particles hold ``worlds`` (leaves ``(N, C)``) and
    the pose path ``poses`` ``(T, 3)`` (the filter's statistics are not needed: the pass renders its own)."""
    num = worlds.active.shape[0]
    parts = ff._initial_particles(jax.random.PRNGKey(0), config, num, 1, max_frames=len(frames))
    path = jnp.broadcast_to(jnp.asarray(poses, jnp.float32), (num,) + poses.shape)
    parts = parts._replace(world=worlds, pose_path=path)
    padded = jax.vmap(lambda f: ff.pad_frame(config, f))(jnp.asarray(frames))
    lag = jnp.zeros((config.lag,) + padded.shape[1:], jnp.float32).at[-min(config.lag, len(frames)):].set(
        padded[-config.lag:])
    return ff.FlightFilterState(parts, jnp.full((num,), -math.log(num), jnp.float32), jnp.float32(0.0),
                                jnp.int32(len(frames) - 1), lag)


@pytest.mark.slow
def test_rejuvenation_recovers_the_poisson_prior_without_likelihood():
    """Likelihood off (one frame, ``b = 0``: ``_rejuvenate(..., likelihood=False)``), every move of the
    pass (birth, death, local moves, jump, morph, refitted merge and split, one-object refit, the refits widened as in
    ``test_flight_filter``'s prior test) keeps the world's count Poisson with mean ``sum_m lambda_m
    E[|frame + disc(r)|]`` and the circles' share of it, from empty worlds. 32 chains continue over
    repeated calls (equally weighted, so the pass's systematic draw keeps every chain); the tolerance is
    4 MCSE of batch means (two calls each) over the calls after burn-in."""
    config = ff.FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=CAP, max_visible=16,
                                   refit_merge_sd=(6.0, 6.0, 2.0, 0.5))
    rng = np.random.default_rng(0)
    frame = np.clip(0.5 + 0.05 * rng.standard_normal(SHAPE), 0, 1).astype(np.float32)
    chains, calls, steps, burn = 32, 16, 50, 4
    empty = jax.tree.map(lambda a: jnp.broadcast_to(a, (chains,) + a.shape), scene_from_lists(CAP, [], [], [], []))
    state = _state(config, empty, np.array([[SHAPE[1] / 2, SHAPE[0] / 2, 0.0]]), frame[None])
    counts, circles, accepted = [], [], 0.0
    for i in range(calls):
        state, info = _rejuvenate(jax.random.PRNGKey(i), config, state, jnp.asarray(frame[None]), steps, chains, 0.3,
                                  False)
        world = jax.device_get(state.particles.world)
        counts.append(world.active.sum(axis=1).mean())
        circles.append((world.active & (world.kind == 0)).sum(axis=1).mean())
        if i >= burn:
            accepted = accepted + np.nan_to_num(np.asarray(info.acceptance)) * np.asarray(info.tried) * chains
    # every move type was tried and accepted (the last two are the joint pass's pose sweeps, off here)
    assert np.all(accepted[:-2] > 20), accepted
    from rjmcmc_checks import dilated_frame_means

    means = dilated_frame_means(PRIOR, SHAPE)
    for series, expected in ((counts, sum(means)), (circles, means[0])):
        batches = np.asarray(series[burn:]).reshape(-1, 2).mean(axis=1)
        mcse = batches.std(ddof=1) / math.sqrt(batches.size)
        assert abs(batches.mean() - expected) < 4 * mcse, (batches.mean(), expected, mcse)


def _planted_flight(config: ff.FlightFilterConfig):
    """Four frames over a square (half side 5) and a circle (radius 6), moving 2.5 px per frame with a
    slow turn; returns the frames, the poses and the true world."""
    truth = scene_from_lists(CAP, [1, 0], [18.0, 36.0], [20.0, 22.0], [5.0, 6.0], angle=[0.3, 0.0], depth=[0.3, 0.6])
    colours = jnp.asarray([[0.85], [0.2]] + [[0.5]] * (CAP - 2), jnp.float32)
    appearance = Appearance(colours, jnp.asarray([0.5], jnp.float32))
    poses = np.array([[SHAPE[1] / 2 + 2.5 * t, SHAPE[0] / 2 + 0.5 * t, 0.01 * t] for t in range(4)], np.float32)
    frames = np.stack([np.asarray(paint_frame(jax.random.PRNGKey(t), PRIOR, truth, appearance, Pose(*p), SHAPE))
                       for t, p in enumerate(poses)])
    return frames, poses, truth


def test_rejuvenation_fixes_a_type_swap_and_a_fragment_pair_with_exact_statistics():
    """A map seen whole in all four frames, but with the square taken for a circle of its area and the
    circle held as two overlapping fragments in every particle (one lineage: no summary of the filter's
    particles could drop them): after the pass, with every object movable against all frames, the map
    summary (``experiments.track.map_objects``) holds the two true objects and no wrong one. Its statistics are exact: each moved particle's lag and frozen
    sums equal a fresh render of all frames, and its reported log likelihood their ``sum_c log m``."""
    config = ff.FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=CAP, max_visible=16, lag=2)
    frames, poses, truth = _planted_flight(config)
    wrong = scene_from_lists(CAP, [0, 0, 0], [18.0, 34.2, 38.0], [20.0, 22.0, 22.2],
                             [5.0 * 2 / math.sqrt(math.pi), 4.5, 4.0], depth=[0.3, 0.6, 0.7])
    num = 8
    worlds = jax.tree.map(lambda a: jnp.broadcast_to(a, (num,) + a.shape), wrong)
    state = _state(config, worlds, poses, frames)
    new, info = rejuvenate_map(jax.random.PRNGKey(4), config, state, jnp.asarray(frames), 400, num)
    info = jax.device_get(info)
    # every particle's fit over the flight gains thousands of nats (the planted map is ~7,000 below truth)
    assert np.all(info.log_likelihood_after > info.log_likelihood_before + 5000), info
    # the map summary of the moved particles finds both true objects, and every object it holds sits on
    # a true one with its type: the circle for the square and the two fragments are gone (a duplicate
    # of a true object, a stack the pass does not always undo, is allowed)
    found = [(o["type"], o["x"], o["y"]) for o in map_objects(PRIOR, new, 0) if o["probability"] >= 0.5]
    true = [("square", 18.0, 20.0), ("circle", 36.0, 22.0)]
    for kind, x, y in found:
        assert any(kind == k and math.hypot(x - tx, y - ty) < 0.5 for k, tx, ty in true), found
    for k, tx, ty in true:
        assert any(kind == k and math.hypot(x - tx, y - ty) < 0.5 for kind, x, y in found), found
    # exact statistics: lag + frozen sums against a fresh render of every frame along the path
    padded = jax.vmap(lambda f: ff.pad_frame(config, f))(jnp.asarray(frames))
    total = ff.accumulated_statistics(new.particles)
    for i in range(num):
        one = jax.tree.map(lambda a: a[i], new.particles.world)
        fresh, overflow = render_flight_statistics(config, one, jnp.asarray(poses), padded)
        assert not bool(overflow)
        for a, b in zip(total, fresh):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(jnp.sum(b, axis=0)), rtol=1e-4, atol=1e-3)
        zero = jax.tree.map(lambda a: jnp.zeros_like(a[0]), fresh)
        like = float(ff.log_marginal_change(PRIOR, type(fresh)(*zero), type(fresh)(*(jnp.sum(s, axis=0) for s in fresh))))
        assert abs(like - float(info.log_likelihood_after[i])) < 1e-3 * abs(like) + 1.0
    # the last L frames sit in the lag, the rest are frozen (the filter's layout)
    np.testing.assert_allclose(np.asarray(new.particles.lag_stats.n.sum(axis=1) + new.particles.frozen_stats.n),
                               np.asarray(total.n))
    with pytest.raises(ValueError):
        rejuvenate_map(jax.random.PRNGKey(4), config, state, jnp.asarray(frames[:3]), 10, num)
    with pytest.raises(ValueError):
        no_path = state._replace(particles=state.particles._replace(pose_path=None))
        rejuvenate_map(jax.random.PRNGKey(4), config, no_path, jnp.asarray(frames), 10, num)


def test_joint_pass_moves_the_path_towards_the_truth_with_exact_statistics():
    """The joint pass (pose sweeps on, ``kernels.path_moves``) from the true world along a path perturbed by
    ~0.1 px per frame: the returned paths come closer to the truth (all of them; three of four within half
    the start's error after 30 steps), the flight state's pose is the path's
    last frame, and each particle's statistics equal a fresh render of all frames along ITS returned path."""
    from kernels.path_refit import path_rms_error

    config = ff.FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=CAP, max_visible=16, lag=2)
    frames, poses, truth = _planted_flight(config)
    offsets = np.array([[0, 0, 0], [0.09, -0.07, 1e-3], [-0.1, 0.06, -1e-3], [0.08, 0.1, 0]], np.float32)
    num = 4
    worlds = jax.tree.map(lambda a: jnp.broadcast_to(a, (num,) + a.shape), truth)
    state = _state(config, worlds, poses + offsets, frames)
    new, info = rejuvenate_map(jax.random.PRNGKey(5), config, state, jnp.asarray(frames), 30, num,
                               frame_sweep_weight=0.6, block_sweep_weight=0.3)
    info = jax.device_get(info)
    paths = np.asarray(new.particles.pose_path)
    before = path_rms_error(poses + offsets, poses)
    after = [path_rms_error(paths[i], poses) for i in range(num)]
    assert np.all(np.asarray(after) < before) and np.sum(np.asarray(after) < before / 2) >= 3, (before, after)
    np.testing.assert_allclose(info.path_change, [path_rms_error(paths[i], poses + offsets) for i in range(num)],
                               rtol=1e-3, atol=1e-5)
    assert np.all(info.tried[-2:] > 0) and np.all(info.acceptance[-2:] > 0), info
    np.testing.assert_array_equal(np.asarray(new.particles.flight.pose.x), paths[:, -1, 0])
    padded = jax.vmap(lambda f: ff.pad_frame(config, f))(jnp.asarray(frames))
    total = ff.accumulated_statistics(new.particles)
    for i in range(num):
        one = jax.tree.map(lambda a: a[i], new.particles.world)
        fresh, _ = render_flight_statistics(config, one, jnp.asarray(paths[i]), padded)
        for a, b in zip(total, fresh):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(jnp.sum(b, axis=0)), rtol=1e-4, atol=1e-3)
