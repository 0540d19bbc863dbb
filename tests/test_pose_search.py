"""The coarse-to-fine pose search (``kernels.pose_search``) and the frame-1 pose proposal it centres
(``kernels.flight_filter._first_shift_proposal``): the search finds a peaked maximum and never loses to
its fallback, finds frame 1's pose on a small rendered scene, and the proposal's importance weights
are exact whatever its centre (a Gaussian pose likelihood, whose evidence under the motion prior is
known in closed form)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.flight_filter import (FlightFilterConfig, FlightParticles, _first_shift_proposal, _log_normal,
                                   first_pose_registration, first_pose_search, pad_frame, render_frame_statistics)
from kernels.pose_search import GridSearch, first_pose_layout, grid_search
from model.flight import FlightState, Pose, frame_owner_map
from model.prior import ScenePrior
from model.render import ComponentStatistics
from model.scene import Scene
from model.shapes import circle, square



PRIOR = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))), capacity=8)
SHAPE = (40, 48)
POSE0 = np.array([24.0, 20.0, 0.0])
POSE1 = np.array([25.73, 19.12, 0.012])


def test_grid_search_brackets_a_peaked_maximum_and_keeps_a_better_fallback():
    peak = jnp.asarray([1.37, -2.21, 0.0113])
    scale = jnp.asarray([0.05, 0.05, 0.001])
    score = lambda x: -jnp.sum(((x - peak) / scale) ** 2, axis=-1)  # noqa: E731
    layout = first_pose_layout(0.03)
    search = jax.jit(lambda f: grid_search(score, jnp.zeros(3), layout, f))
    best, s = jax.jit(lambda: grid_search(score, jnp.zeros(3), layout))()
    spacing = 2 * layout.halves()[-1] / (np.asarray(layout.counts) - 1)
    assert np.all(np.abs(np.asarray(best - peak)) <= spacing / 2 + 1e-6)
    fallback = peak[None] + jnp.asarray([[1e-4, 0.0, 0.0]])
    best2, s2 = search(fallback)
    np.testing.assert_allclose(np.asarray(best2), np.asarray(fallback[0]))
    assert float(s2) >= float(s)
    with pytest.raises(ValueError):
        grid_search(score, jnp.zeros(3), GridSearch((1.0, 1.0, 0.01), (4, 3, 3), 2))


def _world() -> Scene:
    kind = np.array([1, 0, 1, 0, 0, 0, 0, 0])
    size = np.array([4.3, 5.0, 3.6, 3, 3, 3, 3, 3], np.float32)
    return Scene(kind=jnp.asarray(kind, jnp.int32), x=jnp.asarray([31.2, 12.5, 20.3, 0, 0, 0, 0, 0], jnp.float32),
                 y=jnp.asarray([27.0, 14.2, 31.5, 0, 0, 0, 0, 0], jnp.float32), size=jnp.asarray(size),
                 size2=jnp.asarray(size), angle=jnp.asarray([0.4, 0.0, 1.1, 0, 0, 0, 0, 0], jnp.float32),
                 depth=jnp.asarray(np.linspace(0.1, 0.9, 8), jnp.float32), active=jnp.asarray(np.arange(8) < 3))


def _frames(world: Scene) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    colours = np.array([0.7, 0.25, 0.55, 0, 0, 0, 0, 0, 0.4])  # the last: background
    out = []
    for pose in (POSE0, POSE1):
        owner = np.asarray(jax.jit(lambda w, p: frame_owner_map(PRIOR, w, Pose(*p), SHAPE))(world, jnp.asarray(pose, jnp.float32)))
        out.append((colours[owner] + rng.normal(0, 0.02, SHAPE)).astype(np.float32))
    return out


def _particles(config: FlightFilterConfig, world: Scene, frame0: jnp.ndarray, num: int) -> FlightParticles:
    """``num`` copies of one particle after frame 0 (its statistics frozen, the lag empty)."""
    stats, _ = jax.jit(lambda w, f: render_frame_statistics(config, w, Pose(*(jnp.float32(v) for v in POSE0)), f))(
        world, frame0)
    cap = config.capacity + 1
    lag = ComponentStatistics(jnp.zeros((config.lag, cap)), jnp.zeros((config.lag, cap, 1)), jnp.zeros((config.lag, cap, 1)))
    flight = FlightState(Pose(*(jnp.float32(v) for v in POSE0)), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(0.0))
    one = FlightParticles(flight, world, jnp.broadcast_to(jnp.asarray(POSE0, jnp.float32), (config.lag + 1, 3)), lag, stats)
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (num,) + jnp.shape(a)), one)


def test_first_pose_search_finds_frame_one_on_a_rendered_scene():
    """Three objects, frame 1 shifted by (1.73, -0.88) px and turned 12 mrad: the phase-correlation
    registration alone is 0.17 px and 13 mrad off, outside the tolerances the search must meet."""
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=8, max_visible=8)
    world = _world()
    frames = [pad_frame(config, jnp.asarray(f)) for f in _frames(world)]
    particles = _particles(config, world, frames[0], 1)
    x0 = jnp.asarray(POSE0, jnp.float32)
    found = np.asarray(jax.jit(lambda p, a, b: first_pose_search(config, p, b, x0, x0 + first_pose_registration(config, a, b)))(
        particles, frames[0], frames[1]))
    assert np.hypot(*(found[:2] - POSE1[:2])) < 0.1 and abs(found[2] - POSE1[2]) < 0.005


def test_first_pose_proposal_weights_are_exact_whatever_the_centre():
    """``E_q[exp(-c) G(x_1) h] = E_p[G(x_1) h]`` for the proposal ``q`` of ``_first_shift_proposal``
    (pose from the mixture around the search's centre, rates from the prior's conditionals) with ``c``
    its log ratio to the motion prior: for a Gaussian pose likelihood ``G`` (mean ``a``, sds ``g``) and
    ``h = 1`` the exact value is ``prod_axes N(a; x_0, M^2 + g^2)`` (``M`` the prior's marginal sd of
    ``x_1 - x_0``); for ``h = v_x`` (the velocity) the x factor becomes ``k N(a; x_0, M^2 + g^2) M^2 a' /
    (M^2 + g^2)`` with ``k = A / M^2`` the velocity's regression on the displacement ``a' = a - x_0``."""
    num = 20000
    # the identity holds for any centre: the registration's (no search) keeps the test cheap
    config = FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=8, max_visible=8, first_pose_search=False)
    world = _world()
    frames = [pad_frame(config, jnp.asarray(f)) for f in _frames(world)]
    particles = _particles(config, world, frames[0], num)
    lag_frames = jnp.zeros((config.lag,) + frames[0].shape, jnp.float32).at[-2].set(frames[0]).at[-1].set(frames[1])
    new, _, c, centre = jax.jit(lambda k, p: _first_shift_proposal(k, config, p.flight, p.flight, lag_frames, p))(
        jax.random.PRNGKey(3), particles)
    dyn = config.dynamics
    a_pos = config.initial_speed_sd ** 2 + dyn.velocity_sd ** 2
    marg = np.array([math.sqrt(a_pos + dyn.position_sd ** 2)] * 2
                    + [math.sqrt(config.initial_turn_sd ** 2 + dyn.turn_sd ** 2 + dyn.heading_sd ** 2)])
    g = np.array([0.4, 0.4, 0.008])
    a = np.asarray(centre, np.float64) + np.array([0.3, -0.2, 0.004])  # near the centre, not on it
    pose = np.stack([np.asarray(new.pose.x), np.asarray(new.pose.y), np.asarray(new.pose.heading)], -1).astype(np.float64)
    log_g = np.asarray(_log_normal(jnp.asarray(pose - a), jnp.asarray(g)), np.float64)
    terms = np.exp(log_g - np.asarray(c, np.float64))
    d = a - POSE0
    factors = np.exp(-0.5 * d ** 2 / (marg ** 2 + g ** 2)) / np.sqrt(2 * np.pi * (marg ** 2 + g ** 2))
    exact = np.prod(factors)
    gain = a_pos / marg[0] ** 2
    exact_v = exact * gain * marg[0] ** 2 * d[0] / (marg[0] ** 2 + g[0] ** 2)
    for got, want in ((terms, exact), (terms * np.asarray(new.vx, np.float64), exact_v)):
        mcse = np.std(got) / math.sqrt(num)
        assert abs(np.mean(got) - want) < 4 * mcse, (np.mean(got), want, mcse)
