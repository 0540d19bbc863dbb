"""Crash-landing decision (``kernels.landing``): brute-force criteria, exact obstacle probability, a clear
open patch among obstacles, and the move away from an uncertain patch (CVaR before the mean)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from kernels.landing import decide_landing, disc_chords, disc_sums, landing_decision, weighted_cvar
from model.flight import Pose
from model.landing_costs import LandingCosts
from model.prior import ScenePrior
from model.scene import Scene, scene_from_lists
from model.shapes import circle, square

PRIOR = ScenePrior(types=(circle(rate=1e-4, radius=(1.0, 12.0)), square(rate=1e-4, half_side=(1.0, 12.0))),
                   capacity=40)
CIRCLE, SQUARE = 0, 1
COSTS = LandingCosts(types={"circle": 3.0, "square": 10.0}, background=0.0, unknown=4.0)
SHAPE = (32, 64)  # a 4 x 8 tiling by squares of half side 4
RADIUS = 3.0


def brute_force(classes, weights, levels, radius, alpha):
    """Per-candidate expected disc cost (max and mean), obstacle probability and CVaR, float64 loops."""
    n, h, w = classes.shape
    reach = int(np.floor(radius))
    num_types = len(levels) - 2
    out = {k: np.zeros((h - 2 * reach, w - 2 * reach)) for k in ("max", "mean", "obstacle", "cvar_max")}
    span = range(-reach, reach + 1)
    offsets = [(a, b) for a in span for b in span if a * a + b * b <= radius ** 2]
    for i in range(reach, h - reach):
        for j in range(reach, w - reach):
            disc = np.array([[classes[p, i + a, j + b] for a, b in offsets] for p in range(n)])  # (N, |B|)
            cost = levels[disc]
            d_max, d_mean = cost.max(axis=1), cost.mean(axis=1)
            out["max"][i - reach, j - reach] = weights @ d_max
            out["mean"][i - reach, j - reach] = weights @ d_mean
            out["obstacle"][i - reach, j - reach] = weights @ (disc < num_types).any(axis=1)
            # CVaR by replication: weights are multiples of 1/20, so the worst 10 % is the worst 2 copies.
            copies = np.repeat(d_max, np.round(weights * 20).astype(int))
            out["cvar_max"][i - reach, j - reach] = np.sort(copies)[-int(round(20 * (1 - alpha))):].mean()
    return out


@pytest.mark.parametrize("radius", [2.5, 3.0])
def test_criteria_match_brute_force(radius):
    rng = np.random.default_rng(1)
    counts = np.array([3, 1, 4, 2, 5, 3, 2])
    weights = counts / counts.sum()
    # Blocky classes (so discs are neither all-one-class nor all-mixed); 2 object types + bg + unknown.
    classes = np.kron(rng.integers(0, 4, (len(counts), 6, 7)), np.ones((3, 3), int))[:, :17, :20]
    levels = np.array([3.0, 10.0, 0.5, 4.0])
    ref = brute_force(classes, weights, levels, radius, 0.9)
    args = (jnp.log(jnp.asarray(weights, jnp.float32)) + 7.0, jnp.asarray(classes), jnp.asarray(levels, jnp.float32))
    dec = landing_decision(*args, radius=radius)
    np.testing.assert_allclose(dec.expected_cost, ref["max"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dec.obstacle_probability, ref["obstacle"], atol=1e-6)
    np.testing.assert_allclose(dec.cvar, ref["cvar_max"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dec.cost_map, np.einsum("n,nhw->hw", weights, levels[classes]), rtol=1e-5)
    mean = landing_decision(*args, radius=radius, aggregate="mean")
    np.testing.assert_allclose(mean.expected_cost, ref["mean"], rtol=1e-5, atol=1e-5)
    # the choices are minimisers of their criteria and report the criteria at the chosen disc
    for choice, score in ((dec.best, ref["max"]), (dec.risk_averse, ref["cvar_max"])):
        row, col = np.asarray(choice.index)
        assert score[row, col] == pytest.approx(score.min(), abs=1e-4)
        assert (float(choice.x), float(choice.y)) == (col + int(radius) + 0.5, row + int(radius) + 0.5)
        assert float(choice.expected_cost) == pytest.approx(ref["max"][row, col], abs=1e-5)


def test_disc_chords_are_the_pixel_disc():
    for radius in (1.0, 2.2, 5.0, 6.7):
        dy, half = disc_chords(radius)
        reach = int(radius)
        rows, cols = range(-reach, reach + 1), range(-reach - 1, reach + 2)
        pixels = {(a, b) for a in rows for b in cols if a * a + b * b <= radius ** 2}
        assert pixels == {(a, b) for a, h in zip(dy, half) for b in range(-h, h + 1)}
    with pytest.raises(ValueError, match="does not fit"):
        disc_sums(jnp.zeros((6, 20)), 3.0)


def test_weighted_cvar_against_sorted_tail():
    values = jnp.array([5.0, 1.0, 9.0, 3.0])
    # equal weights, alpha 0.5: the mean of the worst half
    assert float(weighted_cvar(values, jnp.full(4, 0.25), 0.5)) == pytest.approx(7.0)
    # a particle straddling the quantile contributes only its weight above it
    w = jnp.array([0.1, 0.2, 0.05, 0.65])  # sorted: 1 (0.2), 3 (0.65), 5 (0.1), 9 (0.05)
    expected = (0.05 * 9 + 0.05 * 5) / 0.1
    assert float(weighted_cvar(values, w, 0.9)) == pytest.approx(expected, rel=1e-5)


# ------------------------------------------------------------------------------------------------
# Scenes: squares of half side 4 tile the frame; removed tiles are open patches
# ------------------------------------------------------------------------------------------------
def tiled_world(removed: set[tuple[int, int]], extra: list[tuple[int, float, float, float]] = ()) -> Scene:
    """Tiles (row a, col b) centred at (8b + 4, 8a + 4), minus ``removed``, plus ``extra`` objects
    ``(kind, x, y, size)`` in front."""
    kind, xs, ys, sizes, depth = [], [], [], [], []
    for a in range(SHAPE[0] // 8):
        for b in range(SHAPE[1] // 8):
            if (a, b) not in removed:
                for column, value in zip((kind, xs, ys, sizes, depth), (SQUARE, 8 * b + 4.0, 8 * a + 4.0, 4.0, 0.9)):
                    column.append(value)
    for k, x, y, s in extra:
        for column, value in zip((kind, xs, ys, sizes, depth), (k, x, y, s, 0.1)):
            column.append(value)
    return scene_from_lists(PRIOR.capacity, kind, xs, ys, sizes, depth=depth)


def decide(worlds: list[Scene], log_weights=None, margin: int = 0, history=None):
    n = len(worlds)
    stacked = Scene(*(jnp.stack(f) for f in zip(*worlds)))
    h, w = SHAPE
    poses = Pose(jnp.full(n, w / 2), jnp.full(n, h / 2), jnp.zeros(n))  # frame coordinates = world
    lw = jnp.zeros(n) if log_weights is None else jnp.asarray(log_weights, jnp.float32)
    return decide_landing(PRIOR, jnp.asarray(COSTS.level_table(PRIOR)), stacked, poses, lw, SHAPE, RADIUS,
                          margin=margin, history=history)


def test_clear_open_patch_is_chosen_at_its_centre():
    # tiles (1, 3), (1, 4), (2, 3), (2, 4) removed: open ground x in [24, 40), y in [8, 24), centre (32, 16)
    world = tiled_world({(1, 3), (1, 4), (2, 3), (2, 4)})
    dec = decide([world] * 4)
    for choice in (dec.best, dec.risk_averse):
        assert abs(float(choice.x) - 32.0) <= 1.0 and abs(float(choice.y) - 16.0) <= 1.0
        assert float(choice.expected_cost) == 0.0 and float(choice.obstacle_probability) == 0.0
    # everywhere else a disc touches a tile
    cost = np.asarray(dec.expected_cost)
    assert (cost == 0).sum() == 10 * 10 and set(np.unique(cost)) == {0.0, 10.0}
    assert np.asarray(dec.cost_map)[16, 32] == 0.0 and np.asarray(dec.cost_map)[4, 4] == 10.0


def test_obstacle_probability_is_the_weighted_fraction_of_particles():
    base = tiled_world({(1, 3), (1, 4), (2, 3), (2, 4)})
    bush = tiled_world({(1, 3), (1, 4), (2, 3), (2, 4)}, extra=[(CIRCLE, 30.0, 14.0, 1.5)])
    worlds = [bush, base, bush, base, base]
    weights = np.array([0.1, 0.3, 0.25, 0.2, 0.15])
    dec = decide(worlds, np.log(weights) - 3.0)
    reach = int(RADIUS)
    # a disc centred on the bush sees it in particles 0 and 2; one at (36.5, 20.5) misses it in all
    at = lambda x, y: (int(y - 0.5) - reach, int(x - 0.5) - reach)  # noqa: E731
    assert float(dec.obstacle_probability[at(30.5, 14.5)]) == pytest.approx(0.35, abs=1e-6)
    assert float(dec.expected_cost[at(30.5, 14.5)]) == pytest.approx(0.35 * 3.0, abs=1e-5)
    assert float(dec.obstacle_probability[at(36.5, 20.5)]) == pytest.approx(0.0, abs=1e-7)
    assert float(dec.best.obstacle_probability) == pytest.approx(0.0, abs=1e-7)


def two_patch_worlds(num_blocked: int, num: int = 10) -> list[Scene]:
    """Patch A (x 8-24, y 8-24, centre (16, 16)) open in all but ``num_blocked`` particles, where a
    square (cost 10) fills it; patch B (centre (48, 16)) under a tree (circle, cost 3) in all."""
    removed = {(1, 1), (1, 2), (2, 1), (2, 2), (1, 5), (1, 6), (2, 5), (2, 6)}
    tree = (CIRCLE, 48.0, 16.0, 11.0)
    blocked = tiled_world(removed, extra=[tree, (SQUARE, 16.0, 16.0, 8.0)])
    open_a = tiled_world(removed, extra=[tree])
    return [blocked] * num_blocked + [open_a] * (num - num_blocked)


def patch_of(choice) -> str:
    x, y = float(choice.x), float(choice.y)
    assert abs(y - 16.0) <= 4.5
    return "A" if abs(x - 16.0) <= 4.5 else "B" if abs(x - 48.0) <= 4.5 else "?"


def test_choice_moves_away_from_an_uncertain_patch_cvar_first():
    chosen = {}
    for blocked in (0, 2, 5):
        dec = decide(two_patch_worlds(blocked))
        chosen[blocked] = (patch_of(dec.best), patch_of(dec.risk_averse))
        q = blocked / 10
        # the A choice's criteria are exactly those of a Bernoulli(q) x 10 cost
        if chosen[blocked][0] == "A":
            assert float(dec.best.expected_cost) == pytest.approx(10 * q, abs=1e-5)
            assert float(dec.best.obstacle_probability) == pytest.approx(q, abs=1e-6)
            assert float(dec.best.cvar) == pytest.approx(10 * min(q, 0.1) / 0.1, abs=1e-4)
    # certain: both take the open patch A; 2 of 10 particles see a house there: the mean still takes A
    # (E = 2 < 3) but CVaR_90 (= 10) flees to the certain tree patch B; 5 of 10: both flee.
    assert chosen == {0: ("A", "A"), 2: ("A", "B"), 5: ("B", "B")}


def test_unobserved_margin_costs_unknown():
    world = tiled_world(set())
    h, w = SHAPE
    history = jnp.array([[w / 2, h / 2, 0.0], [w / 2 + 4.0, h / 2, 0.0]])  # the second frame saw 4 px more on the right
    dec = decide([world] * 2, margin=6, history=history)
    cost = np.asarray(dec.cost_map)  # region = frame widened by 6 px
    assert cost.shape == (h + 12, w + 12)
    assert cost[20, 2] == COSTS.unknown  # left of frame 0: never seen
    assert cost[20, w + 6 + 2] == COSTS.background  # seen by the second frame: background (beyond the tiles)
    assert cost[20, w + 6 + 5] == COSTS.unknown
    assert cost[20, 20] == 10.0
