"""Pose-path Metropolis moves (``kernels.path_moves``): the block prior change against its definition, the
region term's probability, prior recovery of the constant-velocity path prior, a Geweke joint test of
``(path, world, frames)``, and the recovery of a perturbed path given the true world."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flight_cases import padded_frames, planted_flight
from kernels import flight_filter as ff
from kernels import path_moves as pm
from kernels.map_smoothing import render_flight_statistics, statistics_log_likelihood
from kernels.path_refit import path_rms_error
from model.appearance import NormalInverseGamma
from model.flight import FlightDynamics
from model.prior import ScenePrior, circumradius
from model.scene import scene_from_lists
from model.shapes import circle, square
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)
SMALL = (12, 14)
DYNAMICS = FlightDynamics(position_sd=0.05, heading_sd=0.002, velocity_sd=0.03, turn_sd=0.001)
STEP = (0.06, 0.06, 2e-3)


def _config(prior: ScenePrior, capacity: int = 6, max_visible: int = 6) -> ff.FlightFilterConfig:
    return ff.FlightFilterConfig(prior=prior, shape=SMALL, capacity=capacity, max_visible=max_visible, dynamics=DYNAMICS,
                                 initial_speed_sd=0.1, initial_turn_sd=0.003)


def _prior_paths(key, config: ff.FlightFilterConfig, num_frames: int, num: int) -> jnp.ndarray:
    """``num`` exact draws ``(num, T, 3)`` of the path prior (``x_0`` fixed): ``z ~ N(0, Q^-1)`` per axis."""
    d, n = config.dynamics, num_frames - 1
    q = [pm.path_precision(d.position_sd, d.velocity_sd, config.initial_speed_sd, n)] * 2 + [
        pm.path_precision(d.heading_sd, d.turn_sd, config.initial_turn_sd, n)]
    chol = jnp.asarray(np.stack([np.linalg.cholesky(np.linalg.inv(qa)) for qa in q]), jnp.float32)  # (3, n, n)
    z = jnp.einsum("ats,mas->mta", chol, jax.random.normal(key, (num, 3, num_frames - 1)))
    x0 = jnp.asarray([SMALL[1] / 2, SMALL[0] / 2, 0.0], jnp.float32)
    return jnp.concatenate([jnp.broadcast_to(x0, (num, 1, 3)), x0 + z], axis=1)


def test_block_prior_change_is_the_exact_difference_of_the_log_prior():
    q = pm.filter_path_precisions(_config(ScenePrior(types=(circle(rate=1e-3, radius=(1.0, 2.0)),))), 9)
    path = jnp.asarray(np.random.default_rng(0).normal(size=(9, 3)) * [1.0, 1.0, 0.01], jnp.float32)
    for start, size in ((1, 1), (3, 4), (4, 5), (8, 1)):
        delta = jnp.asarray([0.07, -0.03, 2e-3], jnp.float32)
        direct = pm.path_log_prior(q, path.at[start:start + size].add(delta)) - pm.path_log_prior(q, path)
        change = pm.block_prior_change(q, path, jnp.int32(start), size, delta)
        np.testing.assert_allclose(float(change), float(direct), rtol=2e-3, atol=0.05)


def test_region_event_has_the_poisson_probability_of_the_newly_relevant_measure():
    """``P(hit) = 1 - exp(-Lambda E_nu |D(x') \\ D(x)|)``: frame 1 of a 2-frame path moved 3 px (a large
    newly covered region), the measure integrated on a fine grid per circumradius, against the hit
    frequency over 4000 keys (4 binomial standard errors)."""
    prior = ScenePrior(types=(circle(rate=2e-3, radius=(1.0, 3.0)), square(rate=1e-3, half_side=(1.0, 2.0))))
    config = _config(prior)
    path = jnp.asarray([[7.0, 6.0, 0.0], [7.5, 6.0, 0.0]], jnp.float32)
    new_path = path.at[1].add(jnp.asarray([3.0, -1.0, 0.05], jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    hits = jax.vmap(lambda k: pm.newly_relevant_prior_object(k, config, path, new_path, jnp.int32(1), 1))(keys)
    # E_nu |D'_r \ D_r| by the midpoint rule over centres and the circumradius distribution of the marks
    g = 0.08
    xs, ys = np.meshgrid(np.arange(-8, 30, g) + g / 2, np.arange(-10, 24, g) + g / 2)
    measure = []
    for kind, (lo, hi) in ((0, (1.0, 3.0)), (1, (1.0, 2.0))):
        sizes = lo + (hi - lo) * (np.arange(8) + 0.5) / 8
        areas = []
        for s in sizes:
            r = float(circumradius(prior, jnp.int32(kind), jnp.float32(s), jnp.float32(s)))
            new = np.asarray(pm._relevant_to(config, new_path, jnp.asarray(xs), jnp.asarray(ys), jnp.float32(r)))
            old = np.asarray(pm._relevant_to(config, path, jnp.asarray(xs), jnp.asarray(ys), jnp.float32(r)))
            areas.append(np.sum(new & ~old) * g * g)
        measure.append(prior.rates[kind] * np.mean(areas))
    expected = 1.0 - math.exp(-sum(measure))
    freq = float(np.mean(np.asarray(hits)))
    se = math.sqrt(expected * (1 - expected) / keys.shape[0])
    assert 0.05 < expected < 0.95, expected
    assert abs(freq - expected) < 4 * se, (freq, expected, se)


def test_block_move_log_ratio_is_the_change_of_the_all_frames_log_joint():
    """The move's ``log r`` from the cached statistics (only the moved frames rendered) equals the direct
    difference of ``sum_c log m`` over all frames fully re-rendered plus ``path_log_prior``'s change."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    precisions = pm.filter_path_precisions(config, 5)
    path = jnp.asarray(poses, jnp.float32)
    stats, _ = render_flight_statistics(config, world, path, padded)

    @jax.jit
    def log_joint(p):
        return (statistics_log_likelihood(config.prior, render_flight_statistics(config, world, p, padded)[0])
                + pm.path_log_prior(precisions, p))

    for start, size, delta in ((1, 1, (0.3, -0.2, 0.004)), (2, 3, (-0.25, 0.4, -0.003)), (4, 1, (0.05, 0.0, 0.0))):
        delta = jnp.asarray(delta, jnp.float32)
        log_r, _, overflow = jax.jit(pm.block_move_log_ratio, static_argnums=(0, 7))(
            config, precisions, world, path, stats, padded, jnp.int32(start), size, delta)
        direct = log_joint(path.at[start:start + size].add(delta)) - log_joint(path)
        assert not bool(overflow)
        assert abs(float(direct)) > 1.0
        np.testing.assert_allclose(float(log_r), float(direct), rtol=1e-3, atol=0.05)


def _sweeps(config, precisions, world, path, stats, padded, key):
    k_f, k_b = jax.random.split(key)
    path, stats, a_f = pm.frame_sweep(k_f, config, precisions, world, path, stats, padded, STEP)
    path, stats, a_b = pm.block_sweep(k_b, config, precisions, world, path, stats, padded, 2, STEP)
    return path, stats, a_f, a_b


@pytest.mark.slow
def test_pose_moves_leave_the_path_prior_invariant_without_likelihood():
    """No objects and no prior objects (rate 0): every frame's statistics are the frame's totals whatever the
    pose, so the target is the path prior alone. 768 chains start at exact prior draws and run 40
    frame + block sweeps; each frame's ``(x, y, heading)`` keeps its prior mean and variance (4 standard
    errors of the 768 independent end points; the moves move: acceptance checked)."""
    prior = ScenePrior(types=(circle(rate=0.0, radius=(1.0, 2.0)),), capacity=2)
    config = _config(prior, capacity=2)
    num_frames, chains, sweeps = 4, 768, 40
    precisions = pm.filter_path_precisions(config, num_frames)
    paths = _prior_paths(jax.random.PRNGKey(1), config, num_frames, chains)
    frames = 0.5 + 0.1 * jax.random.normal(jax.random.PRNGKey(2), (num_frames,) + SMALL)
    padded = padded_frames(config, np.asarray(frames))
    world = scene_from_lists(2, [], [], [], [])

    @jax.jit
    def run(key, path):
        stats, _ = render_flight_statistics(config, world, path, padded)

        def body(carry, k):
            path, stats = carry
            path, stats, a_f, a_b = _sweeps(config, precisions, world, path, stats, padded, k)
            return (path, stats), (a_f, a_b)

        (path, _), (a_f, a_b) = jax.lax.scan(body, (path, stats), jax.random.split(key, sweeps))
        return path, jnp.mean(a_f), jnp.mean(a_b)

    ends, a_f, a_b = jax.vmap(run)(jax.random.split(jax.random.PRNGKey(3), chains), paths)
    assert float(jnp.mean(a_f)) > 0.2 and float(jnp.mean(a_b)) > 0.2, (a_f.mean(), a_b.mean())
    z = np.asarray(ends[:, 1:] - ends[:, :1], np.float64)  # (chains, n, 3)
    cov = np.stack([np.diag(np.linalg.inv(qa)) for qa in np.asarray(precisions, np.float64)], axis=-1)  # (n, 3)
    mean_se = np.sqrt(cov / chains)
    assert np.all(np.abs(z.mean(axis=0)) < 4 * mean_se), (z.mean(axis=0), mean_se)
    var_se = np.sqrt(np.var(z ** 2, axis=0) / chains)
    assert np.all(np.abs((z ** 2).mean(axis=0) - cov) < 4 * var_se), ((z ** 2).mean(axis=0), cov, var_se)
    # the chains moved (a kernel that stays put is trivially invariant): by a third of the prior's sd on average
    assert np.mean(np.abs(np.asarray(ends - paths)[:, 1:, 0])) > np.sqrt(cov[:, 0]).mean() / 3


GEWEKE_NIG = NormalInverseGamma(mean=0.5, kappa=0.05, alpha=3.0, beta=0.005)
GEWEKE_PRIOR = ScenePrior(types=(circle(rate=0.006, radius=(1.5, 3.0)), square(rate=0.004, half_side=(1.5, 2.5))),
                          appearance=GEWEKE_NIG, background=GEWEKE_NIG, capacity=24)


def _world_draw(key, config: ff.FlightFilterConfig, path):
    """``X ~ PP_Lambda(. ; D(path))``: a Poisson count over a box holding ``D`` (marks from the prior),
    thinned to the discs that meet some frame (a thinned Poisson process is the process on ``D``)."""
    from kernels.initial_scene import draw_objects

    h, w = SMALL
    m = config.dilation + 2.0
    box = (h + 2 * m, w + 2 * m)
    k_n, k_o = jax.random.split(key)
    count = jnp.minimum(jax.random.poisson(k_n, config.prior.total_rate * box[0] * box[1]), config.capacity)
    world = draw_objects(k_o, config.prior, box, count)
    world = world._replace(x=world.x - m, y=world.y - m)
    radius = circumradius(config.prior, world.kind, world.size, world.size2)
    return world._replace(active=world.active & pm._relevant_to(config, path, world.x, world.y, radius)), count


def _frames_draw(key, config: ff.FlightFilterConfig, world, path):
    """``y ~ p(y | path, X)``: every component's mean and variance from its NIG prior (shared by all frames),
    pixels Gaussian given their owner."""
    cap = world.active.shape[0]
    nig = GEWEKE_NIG
    k_var, k_mean, k_pix = jax.random.split(key, 3)
    var = nig.beta / jax.random.gamma(k_var, nig.alpha, (cap + 1,))
    mean = nig.mean + jnp.sqrt(var / nig.kappa) * jax.random.normal(k_mean, (cap + 1,))
    owner = jax.vmap(lambda p: ff.frame_owner_slots(config, world, ff._pose_of(p)))(path)
    return mean[owner] + jnp.sqrt(var[owner]) * jax.random.normal(k_pix, owner.shape)


@pytest.mark.slow
def test_geweke_pose_moves_with_the_world_and_frames():
    """Geweke (2004) on ``(path, X, y)`` over 3 frames of 12 x 14: marginal-conditional draws (path from its
    prior, ``X`` from the Poisson process on ``D(path)``, frames from the collapsed model) against
    successive-conditional chains (from an exact joint draw: frame and block sweeps of the path given
    ``X`` and ``y``, then fresh frames ``y ~ p(y | path, X)``; ``X`` held). Both leave the joint invariant
    when the moves are exact, the region term included (a pose move that loses an object from ``D`` or
    makes a prior object relevant is rejected). Test functions: every frame's pose coordinates and their
    squares, the mean pixel and ``sum_c log m`` of the frames at the path (which couples the path and the
    frames: a tempered likelihood fails on it); tolerance 4 standard errors (independent chains' end points)."""
    config = _config(GEWEKE_PRIOR, capacity=GEWEKE_PRIOR.capacity, max_visible=8)
    num_frames, chains, outer = 3, 384, 16
    precisions = pm.filter_path_precisions(config, num_frames)

    def joint(key):
        k_p, k_w, k_y = jax.random.split(key, 3)
        path = _prior_paths(k_p, config, num_frames, 1)[0]
        world, count = _world_draw(k_w, config, path)
        return path, world, _frames_draw(k_y, config, world, path), count

    def functions(path, world, frames):
        z = path[1:] - path[0]
        padded = jax.vmap(lambda f: ff.pad_frame(config, f))(frames)
        log_m = statistics_log_likelihood(config.prior, render_flight_statistics(config, world, path, padded)[0])
        return jnp.concatenate([z.reshape(-1), (z ** 2).reshape(-1) * jnp.asarray([1.0, 1.0, 1e4] * (num_frames - 1)),
                                jnp.stack([jnp.mean(frames), log_m])])

    @jax.jit
    def successive(key):
        k0, k_run = jax.random.split(key)
        path, world, frames, _ = joint(k0)

        def body(carry, k):
            path, frames, acc = carry
            k_m, k_y = jax.random.split(k)
            padded = jax.vmap(lambda f: ff.pad_frame(config, f))(frames)
            stats, _ = render_flight_statistics(config, world, path, padded)
            path, _, a_f, a_b = _sweeps(config, precisions, world, path, stats, padded, k_m)
            return (path, _frames_draw(k_y, config, world, path), acc + a_f + a_b), None

        (path, frames, acc), _ = jax.lax.scan(body, (path, frames, 0.0), jax.random.split(k_run, outer))
        return functions(path, world, frames), acc / (2 * outer)

    @jax.jit
    def marginal(key):
        path, world, frames, count = joint(key)
        return functions(path, world, frames), count

    sc, acc = jax.vmap(successive)(jax.random.split(jax.random.PRNGKey(10), chains))
    mc, count = jax.vmap(marginal)(jax.random.split(jax.random.PRNGKey(11), 4 * chains))
    # the Poisson count over the box has mean 5.8: 24 slots truncate it with probability ~1e-8
    assert float(jnp.max(count)) < GEWEKE_PRIOR.capacity
    assert float(jnp.mean(acc)) > 0.1, float(jnp.mean(acc))
    sc, mc = np.asarray(sc, np.float64), np.asarray(mc, np.float64)
    se = np.sqrt(sc.var(axis=0) / sc.shape[0] + mc.var(axis=0) / mc.shape[0])
    assert np.all(np.abs(sc.mean(axis=0) - mc.mean(axis=0)) < 4 * se), (sc.mean(axis=0), mc.mean(axis=0), se)


def test_pose_moves_bring_a_perturbed_path_close_to_the_truth_given_the_true_world():
    """Given the planted flight's true world, 60 frame + block sweeps (the product's steps) from the true path
    perturbed by ~0.1 px per frame end within 0.05 px RMS of the truth (a third of the start's error;
    ``kernels.path_refit``'s compass ascent is held to the same 0.05)."""
    config, frames, poses, world = planted_flight(5)
    padded = padded_frames(config, frames)
    precisions = pm.filter_path_precisions(config, 5)
    offsets = np.array([[0, 0, 0], [0.08, -0.06, 1e-3], [-0.1, 0.05, 0], [0.06, 0.09, -1e-3], [-0.07, -0.08, 0]])
    start = jnp.asarray(poses + offsets, jnp.float32)

    @jax.jit
    def run(key, path):
        stats, _ = render_flight_statistics(config, world, path, padded)

        def body(carry, k):
            path, stats = carry
            k_f, k_b = jax.random.split(k)
            path, stats, _ = pm.frame_sweep(k_f, config, precisions, world, path, stats, padded)
            path, stats, _ = pm.block_sweep(k_b, config, precisions, world, path, stats, padded, 2)
            return (path, stats), None

        (path, _), _ = jax.lax.scan(body, (path, stats), jax.random.split(key, 60))
        return path

    before = path_rms_error(np.asarray(start), poses)
    after = path_rms_error(np.asarray(run(jax.random.PRNGKey(0), start)), poses)
    assert before > 0.09 and after < 0.05 and after < before / 3, (before, after)
