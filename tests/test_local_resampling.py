"""Local (block) resampling of the world map against plain resampling.

A 96 x 96 world holds one object in the middle of each of nine 32-px blocks. Each of 64 particles has
every true object with probability 1/2 and a spurious background-coloured-ish object with probability
1/4 per block; statistics come from rendering the world image (the filter's renderer), so the local
weights are the exact block likelihood ratios. Local resampling must (a) keep statistics consistent
with a re-render of the new maps, (b) beat plain resampling on map F1 and diversity (distinct ancestral
lines kept per block), and (c) have block ESS far above the global ESS.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.flight_filter import FlightFilterConfig, log_marginal_change, pad_frame, render_frame_statistics
from kernels.local_resampling import BlockGrid, block_index, local_resample, plain_resample
from model.flight import Pose
from model.prior import ScenePrior, log_object_density
from model.render import owner_map
from model.scene import Scene
from model.shapes import circle, square
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

CAP = 24
N = 32


@pytest.fixture(scope="module")
def setup():
    prior = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))),
                       capacity=CAP)
    rng = np.random.default_rng(0)
    cx = np.array([16.0, 48.0, 80.0] * 3) + rng.uniform(-3, 3, 9)
    cy = np.repeat([16.0, 48.0, 80.0], 3) + rng.uniform(-3, 3, 9)
    true_kind = rng.integers(0, 2, 9)
    true_size = rng.uniform(4.0, 5.5, 9)
    colours = rng.uniform(0.05, 0.6, 9)
    truth = Scene(kind=jnp.asarray(np.pad(true_kind, (0, CAP - 9)), jnp.int32),
                  x=jnp.asarray(np.pad(cx, (0, CAP - 9)), jnp.float32), y=jnp.asarray(np.pad(cy, (0, CAP - 9)), jnp.float32),
                  size=jnp.asarray(np.pad(true_size, (0, CAP - 9), constant_values=1.0), jnp.float32),
                  size2=jnp.asarray(np.pad(true_size, (0, CAP - 9), constant_values=1.0), jnp.float32),
                  angle=jnp.zeros(CAP), depth=jnp.asarray(np.linspace(0.1, 0.9, CAP), jnp.float32),
                  active=jnp.arange(CAP) < 9)
    owner = np.asarray(owner_map(prior, truth, (96, 96)))
    image = np.where(owner < 9, np.concatenate([colours, np.zeros(CAP + 1 - 9)])[np.minimum(owner, CAP)], 0.9)
    image = np.clip(image + 0.02 * rng.standard_normal(image.shape), 0, 1).astype(np.float32)
    # particles: each true object kept w.p. 1/2; a spurious small circle (offset centre) w.p. 1/4 per block
    keep = rng.random((N, 9)) < 0.5
    spur = rng.random((N, 9)) < 0.25
    fields = {name: np.zeros((N, CAP), np.float32) for name in ("x", "y", "size", "size2", "angle", "depth")}
    kind = np.zeros((N, CAP), np.int32)
    active = np.zeros((N, CAP), bool)
    for i in range(N):
        s = 0
        for b in range(9):
            if keep[i, b]:
                kind[i, s], fields["x"][i, s], fields["y"][i, s] = true_kind[b], cx[b], cy[b]
                fields["size"][i, s] = fields["size2"][i, s] = true_size[b]
                fields["depth"][i, s], active[i, s] = 0.5, True
                s += 1
            if spur[i, b]:
                kind[i, s], fields["x"][i, s], fields["y"][i, s] = 0, cx[b] + 7.0, cy[b] + 7.0
                fields["size"][i, s] = fields["size2"][i, s] = 3.0
                fields["depth"][i, s], active[i, s] = 0.2, True
                s += 1
    world = Scene(kind=jnp.asarray(kind), active=jnp.asarray(active), **{k: jnp.asarray(v) for k, v in fields.items()})
    config = FlightFilterConfig(prior=prior, shape=(96, 96), capacity=CAP, max_visible=CAP)
    padded = pad_frame(config, jnp.asarray(image))
    pose = Pose(jnp.float32(48.0), jnp.float32(48.0), jnp.float32(0.0))
    render = jax.jit(jax.vmap(lambda w: render_frame_statistics(config, w, pose, padded)[0]))
    stats = render(world)
    grid = BlockGrid((0.0, 0.0), 32.0, 3)
    return dict(prior=prior, world=world, stats=stats, render=render, grid=grid, cx=cx, cy=cy, keep=keep, spur=spur)


def _global_log_weights(prior, world, stats):
    zero = jax.tree.map(lambda a: jnp.zeros_like(a[0]), stats)
    lik = jax.vmap(lambda s: log_marginal_change(prior, zero, s))(stats)
    # the world is one 96 x 96 frame: the Poisson prior of the objects (rate per pixel^2, marks)
    marks = jax.vmap(lambda w: jnp.sum(log_object_density(prior, w._replace(x=jnp.full_like(w.x, 0.5),
                                                                          y=jnp.full_like(w.y, 0.5)), (1, 1))))(world)
    return lik + marks + jnp.sum(world.active, axis=1) * np.log(prior.total_rate)


def _map_f1(world, cx, cy):
    """Mean over particles of the F1 of its objects against the nine true centres (1 px match)."""
    x, y, a = (np.asarray(v) for v in (world.x, world.y, world.active))
    scores = []
    for i in range(x.shape[0]):
        px, py = x[i][a[i]], y[i][a[i]]
        d = np.hypot(px[:, None] - cx[None], py[:, None] - cy[None])
        tp = int(np.sum(np.any(d < 1.0, axis=0)))
        fp, fn = len(px) - tp, 9 - tp
        scores.append(2 * tp / (2 * tp + fp + fn))
    return float(np.mean(scores))


def _local_lineages(source, world, grid, prior):
    """Mean over blocks of the number of distinct particles the new population's objects came from."""
    blocks = np.asarray(block_index(grid, prior, world))
    src = np.asarray(source)[..., 0]
    counts = [len(set(src[blocks == b].tolist())) for b in range(grid.count ** 2) if np.any(blocks == b)]
    return float(np.mean(counts))


def test_blocks_assign_objects_inside_their_block(setup):
    b = np.asarray(block_index(setup["grid"], setup["prior"], setup["world"]))
    a = np.asarray(setup["world"].active)
    assert np.all(b[~a] == -1)
    assert np.all(b[a] >= 0)  # every object of this world lies well inside its block


def test_local_resampling_keeps_statistics_consistent(setup):
    world, stats, _, info = local_resample(jax.random.PRNGKey(3), setup["grid"], setup["prior"], setup["world"],
                                           setup["stats"], jnp.ones(9, bool))
    assert not bool(info.overflow)
    fresh = setup["render"](world)
    act = np.asarray(world.active)
    np.testing.assert_allclose(np.asarray(stats.n)[:, :-1][act], np.asarray(fresh.n)[:, :-1][act])
    np.testing.assert_allclose(np.asarray(stats.n)[:, -1], np.asarray(fresh.n)[:, -1])
    np.testing.assert_allclose(np.asarray(stats.s2)[:, -1], np.asarray(fresh.s2)[:, -1], rtol=1e-4, atol=1e-2)


def test_local_beats_plain_resampling(setup):
    prior, world0, stats0 = setup["prior"], setup["world"], setup["stats"]
    logw = _global_log_weights(prior, world0, stats0)
    from kernels.ess import ess_from_log_weights

    global_ess = float(ess_from_log_weights(logw))
    pw, _ = plain_resample(jax.random.PRNGKey(1), world0, stats0, logw)
    lw, _, source, info = local_resample(jax.random.PRNGKey(1), setup["grid"], prior, world0, stats0,
                                         jnp.ones(9, bool))
    f1_before, f1_plain, f1_local = (_map_f1(w, setup["cx"], setup["cy"]) for w in (world0, pw, lw))
    from kernels.resampling import systematic

    div_plain = len(set(np.asarray(systematic(jax.random.PRNGKey(1), jax.nn.softmax(logw), N)).tolist()))
    div_local = _local_lineages(source, lw, setup["grid"], prior)
    block_ess = np.asarray(info.block_ess)
    print(f"global ESS {global_ess:.2f}, block ESS mean {block_ess.mean():.1f}; F1 before {f1_before:.3f}, "
          f"plain {f1_plain:.3f}, local {f1_local:.3f}; distinct ancestors plain {div_plain}, per block local {div_local:.1f}")
    assert global_ess < 2.0  # 9 blocks' worth of evidence: plain resampling keeps ~one particle
    assert block_ess.min() > 4.0  # about N P(true kept, no spurious) = N / 2.7 particles are right per block
    assert f1_local > 0.95 > f1_plain
    assert div_local > div_plain


def _particles(setup, lag_x: float):
    """The fixture's population as flight-filter particles whose lag frames sit at ``x = lag_x``."""
    from kernels.flight_filter import FlightParticles
    from model.flight import FlightState
    from model.render import ComponentStatistics

    stats = setup["stats"]
    zero = jnp.zeros((N,), jnp.float32)
    flight = FlightState(Pose(zero + lag_x, zero + 48.0, zero), zero, zero, zero)
    lag_poses = jnp.broadcast_to(jnp.array([lag_x, 48.0, 0.0], jnp.float32), (N, 4, 3))
    # lag statistics: zero for every object (none is seen by a lag frame), a per-particle background
    rng = np.random.default_rng(5)
    lag = ComponentStatistics(jnp.zeros((N, 3, CAP + 1)).at[:, :, -1].set(jnp.asarray(rng.uniform(1, 9, (N, 3)))),
                              jnp.zeros((N, 3, CAP + 1, 1)).at[:, :, -1].set(1.5), jnp.zeros((N, 3, CAP + 1, 1)))
    return FlightParticles(flight, setup["world"], lag_poses, lag, stats)


def test_filter_exchanges_only_retired_blocks(setup):
    """``flight_filter.exchange_retired_blocks``: with every lag frame far away all nine blocks are
    retired and the exchange is ``local_resample``'s, lag statistics following their slots (each particle
    keeping its own background's); with the lag frames over the world no block is retired and nothing
    moves."""
    from kernels.flight_filter import FlightFilterConfig, block_grid, exchange_retired_blocks, retired_blocks

    config = FlightFilterConfig(prior=setup["prior"], shape=(96, 96), capacity=CAP, max_visible=CAP, lag=3,
                                block_side=32.0, block_count=3)  # lag 3: the shapes of ``_particles``
    assert block_grid(config) == setup["grid"]
    t = jnp.int32(10)
    far = _particles(setup, 400.0)
    assert bool(jnp.all(retired_blocks(config, block_grid(config), far.lag_poses, t)))
    key = jax.random.PRNGKey(3)
    moved, count = exchange_retired_blocks(key, config, far, t)
    world, stats, _, _ = local_resample(key, setup["grid"], setup["prior"], setup["world"], setup["stats"],
                                        jnp.ones(9, bool))
    assert int(count) == 9
    for a, b in zip(jax.tree.leaves((moved.world, moved.frozen_stats)), jax.tree.leaves((world, stats))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(moved.lag_stats.n[:, :, -1]), np.asarray(far.lag_stats.n[:, :, -1]))
    assert float(jnp.abs(moved.lag_stats.n[:, :, :-1]).sum()) == 0.0
    near = _particles(setup, 60.0)  # lag frames over the middle of the world: every block meets one
    assert not bool(jnp.any(retired_blocks(config, block_grid(config), near.lag_poses, t)))
    same, count = exchange_retired_blocks(key, config, near, t)
    assert int(count) == 0
    act = np.asarray(near.world.active)
    np.testing.assert_array_equal(np.asarray(same.world.active), act)
    np.testing.assert_array_equal(np.asarray(same.world.x)[act], np.asarray(near.world.x)[act])
