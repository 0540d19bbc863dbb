"""The window-local engine: its delta equals the difference of two full renders, and commits are exact.

Thousands of random states and edits of every kind (add, remove, near/far moves, resize, rotate, retype,
depth swap, two-slot changes, moves onto the border) on grey and RGB images, with a collapsed-NIG and a
known-Gaussian background, including empty scenes, full capacity, hidden objects and objects as large as
the prior allows (windows as tall as the image). The reference is a float64 NumPy evaluation of the
likelihood from full-render owner maps; the float32 full render is checked against it as well.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from model import render, window
from model.prior import KnownGaussian, ScenePrior
from model.shapes import circle, ellipse, rectangle, square
from model.simulate import paint, sample_appearance
from quick_compile import quick_compile
from scene_cases import (EDITS, assert_deltas_match, edit_trial, random_edit, random_state, reference_deltas,
                         reference_log_likelihood)

# compiling the engine (every window layout and size class) is ~95% of this module's time: grey_nig's
# 1,000 trials compile in ~43 s and run in 2 s at the default level, 25 s + 11 s with most optimisations
# off; the comparisons are with float64 references within float32 rounding tolerances, which XLA's
# optimisation level does not change (it reorders and fuses operations, each still in float32)
quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

SMALL_TYPES = (circle(2e-3, (2.0, 6.0)), square(1e-3, (2.0, 5.0)), rectangle(1e-3, (1.5, 4.0), (2.0, 5.0)),
               ellipse(1e-3, (2.0, 5.0), (1.5, 4.0)))

CASES = {
    # name: (prior, image shape, channels, states per edit kind)
    "grey_nig": (ScenePrior(types=SMALL_TYPES, capacity=12), (40, 52), 1, 100),
    "rgb_known": (ScenePrior(types=SMALL_TYPES, capacity=10, background=KnownGaussian(0.3, 0.05)), (33, 45), 3, 30),
    "largest": (ScenePrior(types=(circle(1e-3, (8.0, 14.0)), square(1e-3, (6.0, 10.0))), capacity=6), (24, 61), 1, 30),
    # background tiles of 7 x 7 (partial last row and column), smaller than a window: a window meets up
    # to 4 x 4 tiles
    "grey_tiles": (ScenePrior(types=SMALL_TYPES, capacity=12, background_tile=7), (40, 52), 1, 30),
}


def _image(key, prior, shape, channels):
    """A structured image: a painted random state plus noise (so components differ)."""
    k_s, k_c, k_n = jax.random.split(key, 3)
    scene = random_state(k_s, prior, shape)
    return paint(k_n, prior, scene, sample_appearance(k_c, prior.capacity, channels), shape, 0.05)


def _run_case(name):
    prior, shape, channels, per_edit = CASES[name]
    image = _image(jax.random.PRNGKey(1), prior, shape, channels)
    num = per_edit * len(EDITS)
    edits = jnp.arange(num) % len(EDITS)

    @jax.jit
    @jax.vmap
    def one(key, edit):
        t = edit_trial(key, edit, prior, shape, image)
        kept = window.commit(t.cache, t.update, False)
        full32 = render.log_likelihood(prior, t.new, image) - render.log_likelihood(prior, t.scene, image)
        return dict(delta=t.delta, full32=full32, log_lik=t.fresh.log_likelihood, exact=t.update.exact,
                    owner_old=t.cache.owner, owner_new=t.fresh.owner, fresh=t.fresh,
                    committed=window.commit(t.cache, t.update, True),
                    kept_same=jnp.all(kept.owner == t.cache.owner) & jnp.all(kept.stats.n == t.cache.stats.n)
                    & (kept.log_likelihood == t.cache.log_likelihood),
                    n_changed=jnp.sum(t.cache.owner != t.fresh.owner))

    out = jax.device_get(one(jax.random.split(jax.random.PRNGKey(7), num), edits))
    ref, ref_log_lik = reference_deltas(prior, out["owner_old"], out["owner_new"], image)
    return prior, out, (ref, ref_log_lik), np.asarray(edits)


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    return request.param, _run_case(request.param)


def test_every_edit_kind_changes_pixels(case):
    name, (_, out, _, edits) = case
    for e in range(len(EDITS)):
        # Each kind of edit must actually move owners in a good fraction of the states tested.
        # (A depth swap changes pixels only where the two objects overlap: rarer, but it must happen.)
        floor = 0.0 if EDITS[e] == "depth_swap" else 0.1
        assert np.mean(out["n_changed"][edits == e] > 0) > floor, (name, EDITS[e])


def test_window_delta_equals_difference_of_full_renders(case):
    name, (_, out, (ref, ref_log_lik), edits) = case
    assert out["exact"].all()
    assert_deltas_match(out["delta"], ref, ref_log_lik, [(name, EDITS[e]) for e in edits])
    # Each float32 full render carries rounding of a few 1e-7 |log lik| (large sums, lgamma of large
    # counts), so their difference is only that good.
    err32 = np.abs(out["full32"] - ref)
    assert np.all(err32 <= 1e-2 + 2e-5 * np.abs(ref_log_lik)), name


def test_committed_cache_equals_fresh_render(case):
    name, (_, out, _, _) = case
    com, fresh = out["committed"], out["fresh"]
    np.testing.assert_array_equal(com.owner, fresh.owner)
    np.testing.assert_array_equal(com.stats.n, fresh.stats.n)
    np.testing.assert_allclose(com.stats.s1, fresh.stats.s1, atol=2e-3)
    np.testing.assert_allclose(com.stats.s2, fresh.stats.s2, atol=2e-3)
    np.testing.assert_allclose(com.component_log_lik, fresh.component_log_lik, atol=5e-2, rtol=1e-5)
    assert out["kept_same"].all()


@functools.lru_cache(maxsize=None)
def _grey_programs():
    """The ``grey_nig`` case's image and its compiled engine pieces, shared by the tests below (the
    engine's program takes ~15-20 s to compile; op by op it took as long): ``edit(key, scene)``, a random
    edit of a random kind; ``evaluate(scene, new, cache, slots)``; ``commit(cache, update, accept)``;
    ``fresh(scene)``, the full render's cache."""
    prior, shape, channels, _ = CASES["grey_nig"]
    image = _image(jax.random.PRNGKey(2), prior, shape, channels)

    @jax.jit
    def edit(key, scene):
        k_e, k_kind = jax.random.split(key)
        return random_edit(k_e, prior, shape, scene, jax.random.randint(k_kind, (), 0, len(EDITS)))

    evaluate = jax.jit(lambda scene, new, cache, slots: window.evaluate_change(prior, image, scene, new, cache, slots))
    return (image, edit, evaluate, jax.jit(window.commit),
            jax.jit(lambda scene: window.init_cache(prior, scene, image)))


def test_long_chain_of_commits_stays_exact():
    """300 random edits accepted at random: the cache never drifts from a fresh render."""
    prior, shape, _, _ = CASES["grey_nig"]
    image, edit, evaluate, commit, fresh_cache = _grey_programs()
    scene = random_state(jax.random.PRNGKey(5), prior, shape)
    cache = fresh_cache(scene)
    for k in jax.random.split(jax.random.PRNGKey(3), 300):
        k_e, k_acc = jax.random.split(k)
        new, slots = edit(k_e, scene)
        _, update = evaluate(scene, new, cache, slots)
        accept = jax.random.uniform(k_acc) < 0.5
        scene = new if bool(accept) else scene
        cache = commit(cache, update, accept)
    fresh = jax.device_get(fresh_cache(scene))
    np.testing.assert_array_equal(cache.owner, fresh.owner)
    ref = reference_log_likelihood(prior, fresh.owner, np.asarray(image))
    assert abs(float(cache.log_likelihood) - ref) < 5e-2


def test_object_larger_than_prior_is_flagged_not_wrong():
    prior, shape, _, _ = CASES["grey_nig"]
    image, _, evaluate, commit, fresh_cache = _grey_programs()
    scene = random_state(jax.random.PRNGKey(4), prior, shape)
    slot = int(np.argmax(np.asarray(scene.active))) if bool(np.any(scene.active)) else 0
    new = scene._replace(size=scene.size.at[slot].set(30.0), size2=scene.size2.at[slot].set(30.0),
                         active=scene.active.at[slot].set(True))
    cache = fresh_cache(scene)
    delta, update = evaluate(scene, new, cache, jnp.array([slot, slot], jnp.int32))
    assert np.isnan(delta) and not bool(update.exact)
    after = commit(cache, update, jnp.bool_(True))
    np.testing.assert_array_equal(after.owner, cache.owner)


@pytest.mark.parametrize("background", [None, KnownGaussian(0.3, 0.05)])
def test_change_under_a_likelihood_power_is_the_difference_of_powered_marginals(background):
    """The engine's per-component change (``component_log_likelihood_change``, all its windows use it) under
    ``likelihood_power = 0.1`` equals the difference of the powered full marginals
    (``render.component_log_likelihood``) of the statistics before and after: every pixel moved counts 0.1."""
    kwargs = {} if background is None else {"background": background}
    prior = ScenePrior(types=SMALL_TYPES, capacity=3, likelihood_power=0.1, **kwargs)
    rng = np.random.default_rng(0)
    n = np.array([40.0, 12.0, 0.0, 900.0])
    z = [rng.normal(0.1 * c, 0.05, int(k)) for c, k in enumerate(n)]
    stats = render.ComponentStatistics(jnp.asarray(n), jnp.asarray([[v.sum()] for v in z]),
                                       jnp.asarray([[(v * v).sum()] for v in z]))
    moved = rng.normal(0.0, 0.05, 7)  # 7 pixels move from the background to component 2
    dn = jnp.asarray([0.0, 0.0, 7.0, -7.0])
    ds1 = jnp.asarray([[0.0], [0.0], [moved.sum()], [-moved.sum()]])
    ds2 = jnp.asarray([[0.0], [0.0], [(moved * moved).sum()], [-(moved * moved).sum()]])
    after = render.ComponentStatistics(stats.n + dn, stats.s1 + ds1, stats.s2 + ds2)
    change = np.asarray(window.component_log_likelihood_change(prior, stats, dn, ds1, ds2), np.float64)
    expected = (np.asarray(render.component_log_likelihood(prior, after), np.float64)
                - np.asarray(render.component_log_likelihood(prior, stats), np.float64))
    np.testing.assert_allclose(change, expected, atol=2e-3)
    exact = ScenePrior(types=SMALL_TYPES, capacity=3, **kwargs)
    assert abs(float(np.sum(window.component_log_likelihood_change(exact, stats, dn, ds1, ds2)))
               - float(np.sum(change))) > 0.5  # the power matters
