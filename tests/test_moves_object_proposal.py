"""The fitted object proposal: its density is the density of its sampler, and fitting finds the objects."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.moves.object_proposal import (ObjectProposal, draw, fit_object_proposal, log_density,
                                           prior_only_proposal)
from model.prior import ScenePrior, log_object_density
from model.scene import empty_scene, scene_from_lists
from model.shapes import circle, rectangle, square
from model.simulate import paint, sample_appearance
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)  # compiling, not running, is these tests' cost

SHAPE = (24, 32)


def synthetic_proposal(prior: ScenePrior, shape: tuple[int, int], seed: int, rows: int = 12,
                       used: int = 8, p_prior: float = 0.3) -> ObjectProposal:
    """A peaked candidate table with random rows (the tests' stand-in for a fitted one)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    base = prior_only_proposal(rows)._asdict()
    kind = rng.integers(0, prior.num_types, rows).astype(np.int32)
    lo = np.array([t.size_range[0] for t in prior.types])[kind]
    hi = np.array([t.size_range[1] for t in prior.types])[kind]
    size = rng.uniform(lo, hi).astype(np.float32)
    period = np.array([t.angle_period for t in prior.types])[kind]
    weight = np.where(np.arange(rows) < used, rng.uniform(0.2, 1.0, rows), 0.0)
    with np.errstate(divide="ignore"):
        log_w = np.log(weight / weight.sum()).astype(np.float32)
    base.update(kind=kind, x=rng.uniform(0, w, rows).astype(np.float32), y=rng.uniform(0, h, rows).astype(np.float32),
                size=size, size2=size, angle=(rng.uniform(0, 1, rows) * period).astype(np.float32),
                sd_loc=np.full(rows, 1.0, np.float32), sd_size=np.full(rows, 0.4, np.float32), log_weight=log_w,
                log_p_prior=np.float32(np.log(p_prior)))
    return ObjectProposal(**base)


def _prior() -> ScenePrior:
    area = SHAPE[0] * SHAPE[1]
    return ScenePrior(types=(circle(rate=2.0 / area, radius=(2, 5)), square(rate=1.6 / area, half_side=(1.5, 4)),
                             rectangle(rate=1.0 / area, half_width=(1, 3), half_height=(2, 6))), capacity=4)


def test_density_is_the_samplers_density():
    # importance identity E_q[f / q] = 1 (f a normalised density, q > 0 where f > 0): a wrong normalisation
    # of any mixture part, wrapped angle or size2 term shifts it
    prior = _prior()
    prop = synthetic_proposal(prior, SHAPE, seed=0)
    blank = empty_scene(1)

    def ratio(key):
        obj = draw(key, prior, prop, SHAPE)
        scene = blank._replace(**{k: v[None] for k, v in obj.items()}, active=jnp.ones((1,), bool))
        return jnp.exp(log_object_density(prior, scene, SHAPE)[0] - log_density(prior, prop, scene, 0, SHAPE))

    r = np.asarray(jax.jit(jax.vmap(ratio))(jax.random.split(jax.random.PRNGKey(1), 200_000)))
    assert np.all(np.isfinite(r)) and np.all(r <= 1 / 0.3 * (1 + 1e-4))
    assert abs(r.mean() - 1.0) < 4 * r.std() / np.sqrt(len(r)), (r.mean(), r.std())


def test_fit_finds_the_objects_of_a_simulated_image():
    # three clear objects and a faint one (contrast 0.05 at noise sd 0.03: no edge the gradient test sees);
    # the refit puts candidates within a fraction of a pixel of the truth
    prior = ScenePrior(types=(circle(rate=1e-3, radius=(3, 8)), square(rate=1e-3, half_side=(3, 7))), capacity=8)
    truth = [(0, 12.0, 14.0, 6.0), (1, 40.0, 30.0, 5.0), (0, 48.0, 12.0, 4.0), (0, 16.0, 36.0, 5.5)]
    scene = scene_from_lists(8, kind=[t[0] for t in truth], x=[t[1] for t in truth], y=[t[2] for t in truth],
                             size=[t[3] for t in truth], angle=[0.0, 0.4, 0.0, 0.0])
    appearance = sample_appearance(jax.random.PRNGKey(2), 8)._replace(
        colours=jnp.asarray([[0.9], [0.2], [0.7], [0.5]] + [[0.5]] * 4), background=jnp.asarray([0.45]))
    image = np.asarray(paint(jax.random.PRNGKey(3), prior, scene, appearance, (48, 64), 0.03))
    prop = fit_object_proposal(image, prior)
    used = np.isfinite(prop.log_weight)
    np.testing.assert_allclose(np.exp(prop.log_weight[used]).sum(), 1.0, rtol=1e-5)
    for kind, x, y, size in truth:
        near = used & (prop.kind == kind) & (np.hypot(prop.x - x, prop.y - y) < 0.6) & (np.abs(prop.size - size) < 0.6)
        assert near.any(), (kind, x, y, size)
    square_rows = used & (prop.kind == 1) & (np.hypot(prop.x - 40.0, prop.y - 30.0) < 0.6)
    assert np.min(np.abs(prop.angle[square_rows] - 0.4)) < 0.1
    # no image: q = f
    assert float(prior_only_proposal(4).log_p_prior) == 0.0


def test_fit_skips_a_region_its_window_cannot_score():
    """Frame 0 of this simulated flight has a thin region (32 px spread across the frame's width) whose
    centroid's window holds none of it; the fit must pass over it (it took the median of no pixels and
    crashed on NaN scores)."""
    from experiments.simulate_flight import default_flight_prior
    from model.flight import simulate_flight

    prior = default_flight_prior()
    frame = np.asarray(simulate_flight(jax.random.PRNGKey(1002), prior, (96, 96), 30).frames[0])
    proposal = fit_object_proposal(frame, prior)
    used = np.isfinite(np.asarray(proposal.log_weight))
    assert used.sum() >= 3 and np.all(np.isfinite(np.asarray(proposal.x)[used]))


def test_refit_reaches_the_true_shapes_score():
    """``_refine`` on a noisy pixel score (+4.5 inside a true circle or square at a sub-pixel position,
    -4.5 outside, sd 0.3 noise), started up to 1 px and 0.7 px of size off: the refit's score ``S`` is at
    least the true shape's in at least 17 of 20 cases (the coordinate sweeps alone: 6 of 20; a refit short
    of the true plateau costs the sampler an object copy)."""
    from kernels.moves.object_proposal import _refine, _shape_mask, _shape_scores

    rng = np.random.default_rng(0)
    types = [circle(rate=1e-3, radius=(3, 12)), square(rate=1e-3, half_side=(3, 10))]
    gy, gx = np.mgrid[0:40, 0:40]
    px, py = gx + 0.5, gy + 0.5
    reached = 0
    for trial in range(20):
        t = types[trial % 2]
        cx, cy, size = rng.uniform(17, 23), rng.uniform(17, 23), rng.uniform(5, 9)
        angle = rng.uniform(0, np.pi / 2) if t.angle_period > 0 else 0.0
        score = np.where(_shape_mask(t, size, angle, px - cx, py - cy), 4.5, -4.5) + rng.normal(0, 0.3, px.shape)
        best = _shape_scores(t, score, px, py, np.array([[cx, cy, size, angle]]), 0.0, 100.0)[0]
        start = (cx + rng.uniform(-1, 1), cy + rng.uniform(-1, 1), size + rng.uniform(-0.7, 0.7), angle)
        refit = _refine(t, score, px, py, *start)
        reached += _shape_scores(t, score, px, py, np.array([refit]), 0.0, 100.0)[0] >= best - 1e-6
    assert reached >= 17, reached


def test_border_refit_recovers_the_angle_of_a_clipped_square():
    """``_refit`` of a square cut by the image border (pixels right of x = 36 off the image, score 0), started
    0.5 rad off in angle (as the clipped region's moments put it), 1 px in and 0.5 px small: its score ``S``
    reaches the true shape's in at least 8 of 10 cases with 3 angle starts (``_refine`` from that angle alone:
    5 of 10; the default is 1 start, ``BORDER_ANGLE_STARTS``)."""
    from kernels.moves.object_proposal import _refit, _shape_mask, _shape_scores

    rng = np.random.default_rng(1)
    t = square(rate=1e-3, half_side=(3, 10))
    gy, gx = np.mgrid[0:40, 0:40]
    px, py = gx + 0.5, gy + 0.5
    reached = 0
    for _ in range(10):
        cx, cy, size = rng.uniform(34, 37), rng.uniform(17, 23), rng.uniform(6, 9)
        angle = rng.uniform(0, np.pi / 2)
        inside = _shape_mask(t, size, angle, px - cx, py - cy)
        score = np.where(px < 36.0, np.where(inside, 4.5, -4.5) + rng.normal(0, 0.3, px.shape), 0.0)
        best = _shape_scores(t, score, px, py, np.array([[cx, cy, size, angle]]), 0.0, 100.0)[0]
        fit = _refit(t, score, px, py, cx - 1.0, cy, size - 0.5, float(np.mod(angle + 0.5, np.pi / 2)), True,
                     angle_starts=3)
        reached += _shape_scores(t, score, px, py, np.array([fit]), 0.0, 100.0)[0] >= best - 1e-6
    assert reached >= 8, reached


def test_occlusion_fits_place_occluded_and_crowded_objects(monkeypatch):
    """Scenes 7 and 8 of the accuracy study's seed 2 (``experiments.accuracy_rjmcmc``): a square beside a
    circle of a similar colour, and a circle behind another at the image border. The default score alone
    leaves their candidates 0.04 rad and 2.3 px off; with ``OCCLUSION_FITS`` a candidate lies within 0.7 px
    (centre and size) and 0.01 rad of the truth."""
    from experiments.accuracy_rjmcmc import simulate, study_prior, true_counts
    from kernels.moves import object_proposal

    prior = study_prior(128, 0.05)

    def has_candidate(scene_id: int, obj: int, occlusion_fits: bool | None) -> bool:
        image, truth = simulate(2000 + scene_id, prior, 128, 0.05, true_counts(10)[scene_id])
        prop = fit_object_proposal(np.asarray(image), prior, occlusion_fits=occlusion_fits)
        x, y, size, angle = (float(np.asarray(getattr(truth, n))[obj]) for n in ("x", "y", "size", "angle"))
        period = prior.types[int(truth.kind[obj])].angle_period
        d_angle = np.abs(np.asarray(prop.angle) - angle)
        d_angle = np.minimum(d_angle, period - d_angle) if period > 0 else d_angle
        return bool(np.any(np.isfinite(prop.log_weight) & (prop.kind == int(truth.kind[obj]))
                           & (np.abs(prop.x - x) < 0.7) & (np.abs(prop.y - y) < 0.7)
                           & (np.abs(prop.size - size) < 0.7) & (d_angle < 0.01)))

    assert not has_candidate(8, 0, None)  # the module default: off
    assert has_candidate(7, 6, True)
    monkeypatch.setattr(object_proposal, "OCCLUSION_FITS", True)  # None follows the module default
    assert has_candidate(8, 0, None)


def test_colour_splits_propose_an_object_beside_one_of_a_close_colour():
    """Scene 28 of the detection benchmark (noise sd 0.02): a disc (colour 0.94) in front of a square
    (0.91: 1.75 noise sds apart) and behind another square. Every segmentation joins disc and square into
    one region whose one colour fits neither, and the nearest circle candidate covers the pair (8 px off);
    with ``colour_splits`` the region's colour parts give one within 0.5 px. A single flat disc is not
    split."""
    from experiments.bench_detection import SHAPE, simulation_prior
    from experiments.default_prior import default_prior
    from kernels.moves.object_proposal import _colour_split_regions, _regions
    from model.simulate import simulate_scene

    image, _ = simulate_scene(jax.random.fold_in(jax.random.PRNGKey(0), 28), simulation_prior(), SHAPE, noise_sd=0.02)
    image = np.asarray(image, np.float64)
    prior = default_prior(SHAPE)  # the detector's
    disc = (24.38, 98.08, 8.47)

    def near_disc(colour_splits: bool) -> bool:
        prop = fit_object_proposal(image, prior, occlusion_fits=True, colour_splits=colour_splits)
        d = np.sqrt((prop.x - disc[0]) ** 2 + (prop.y - disc[1]) ** 2 + (prop.size - disc[2]) ** 2)
        return bool(np.any(np.isfinite(prop.log_weight) & (prop.kind == 0) & (d < 0.5)))

    assert not near_disc(False)
    assert near_disc(True)
    yy, xx = np.mgrid[:64, :64] + 0.5
    one = np.where((xx - 30.2) ** 2 + (yy - 33.7) ** 2 <= 9.0 ** 2, 0.94, 0.67)
    one = one + 0.02 * np.random.default_rng(3).standard_normal(one.shape)
    for scale in (1.0, 2.0):
        assert _colour_split_regions(one, _regions(one, 0.02, scale), 0.02, prior)[1] == []
