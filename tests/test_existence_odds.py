"""Bridge-sampling existence probabilities (``kernels.existence_odds``) against exact answers.

1. Likelihood off: i.i.d. prior scenes; the exact odds of one object in a region against none follow from
   the truncated Poisson count and the region's prior mass.
2. A tiny image with capacity 1 (so the scene is empty or one object): the exact odds are
   ``T(1)/T(0) E_f[L(o) 1_R(o)] / L(empty)``, estimated from many prior objects; the draws are deliberately
   "stuck" (three chains all empty, one all with the object: frequency 0.25) and the bridge estimate must
   still find the exact probability.
Tolerances are 4 standard errors, from independent replicates of the estimator (and the exact value's own
Monte Carlo error in case 2).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.existence_odds import bridge_log_odds, existence_odds
from model import ScenePrior, circle, square
from model.appearance import NormalInverseGamma
from model.render import log_likelihood
from model.scene import SLOT_FIELDS, Scene, scene_from_lists


def test_bridge_recovers_known_ratio_from_either_side():
    """Gaussian toy: q_0 = N(0, 1) (mass 1), q_1 = 3 N(0.5, 1); lambda = log q_1 - log q_0 on the pairs."""
    rng = np.random.default_rng(0)
    lam = lambda z: math.log(3.0) + 0.5 * z - 0.125  # noqa: E731
    absent, present = lam(rng.normal(0, 1, 4000)), lam(rng.normal(0.5, 1, 4000))
    for a, p in ((absent, present), (absent, present[:10]), (absent[:10], present), (absent, present[:0]),
                 (absent[:0], present)):
        log_r, _ = bridge_log_odds(a, p)
        assert abs(log_r - math.log(3.0)) < 0.1


def _prior_scenes(prior, shape, rng, num):
    """i.i.d. prior scenes as compacted slot arrays ``(num, C)``."""
    log_t = prior.log_count_probabilities(shape)
    counts = rng.choice(len(log_t), size=num, p=np.exp(log_t) / np.exp(log_t).sum())
    cap = prior.capacity
    kind = rng.choice(prior.num_types, size=(num, cap), p=prior.type_probabilities)
    lo = np.array([t.size_range[0] for t in prior.types])[kind]
    hi = np.array([t.size_range[1] for t in prior.types])[kind]
    period = np.array([t.angle_period for t in prior.types])[kind]
    size = rng.uniform(lo, hi)
    return {"num_objects": counts, "kind": kind, "x": rng.uniform(0, shape[1], (num, cap)),
            "y": rng.uniform(0, shape[0], (num, cap)), "size": size, "size2": size,
            "angle": rng.uniform(0, 1, (num, cap)) * period, "depth": rng.uniform(0, 1, (num, cap))}


@pytest.mark.slow
def test_prior_existence_odds_are_exact():
    shape = (32, 32)
    prior = ScenePrior(types=(circle(rate=2e-3, radius=(1, 9)), square(rate=1e-3, half_side=(1, 9))), capacity=8)
    centre, gate = np.array([16.0, 16.0, 5.0]), 0.8
    # the region is a ball of radius 4 in (x, y, size), inside the image and the size range of both types
    r = (4 / 3 * math.pi * 4.0 ** 3) / (shape[0] * shape[1] * 8.0)
    t = np.exp(prior.log_count_probabilities(shape))
    k = np.arange(t.size)
    exact = float(np.sum(t * k * r * (1 - r) ** np.maximum(k - 1, 0)) / np.sum(t * (1 - r) ** k))
    rng = np.random.default_rng(1)
    estimates = []
    for rep in range(12):
        s = _prior_scenes(prior, shape, rng, 3000)
        inside = (np.arange(prior.capacity)[None] < s["num_objects"][:, None]) & (
            ((s["x"] - 16) ** 2 + (s["y"] - 16) ** 2 + (s["size"] - 5) ** 2) <= 16.0)
        keep = inside.sum(axis=1) <= 1  # two objects in the region: neither side
        s = {name: v[keep] for name, v in s.items()}
        members = np.where(inside[keep].any(axis=1), np.argmax(inside[keep], axis=1), -1)[None]
        odds = existence_odds(jax.random.PRNGKey(rep), prior, None, s, members, centre[None], gate=gate,
                              shape=shape, pool=members.shape[1])
        estimates.append(odds.log_odds[0])
    estimates = np.array(estimates)
    se = estimates.std(ddof=1) / math.sqrt(estimates.size)
    assert abs(estimates.mean() - math.log(exact)) < 4 * se, (estimates.mean(), math.log(exact), se)


def _faint_disc(shape, contrast, noise, rng):
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
    disc = (cols - 8.0) ** 2 + (rows - 8.0) ** 2 <= 3.0 ** 2
    return (0.4 + contrast * disc + rng.normal(0, noise, shape)).astype(np.float32)


@pytest.mark.slow
def test_stuck_chains_get_the_exact_probability():
    shape = (16, 16)
    prior = ScenePrior(types=(circle(rate=4e-3, radius=(2, 4)),), capacity=1,
                       appearance=NormalInverseGamma(), background=NormalInverseGamma())
    rng = np.random.default_rng(2)
    image = _faint_disc(shape, 0.028, 0.05, rng)
    centre, gate = np.array([8.0, 8.0, 3.0]), 1.0
    # exact: many prior objects, their likelihood ratios to the empty scene
    n = 200000
    x, y = rng.uniform(0, 16, n), rng.uniform(0, 16, n)
    size = rng.uniform(2, 4, n)
    in_region = ((x - 8) ** 2 + (y - 8) ** 2 + (size - 3) ** 2) <= 9.0

    def scenes(xs, ys, ss, active):
        m = xs.size
        return Scene(kind=jnp.zeros((m, 1), jnp.int32), x=jnp.asarray(xs[:, None], jnp.float32),
                     y=jnp.asarray(ys[:, None], jnp.float32), size=jnp.asarray(ss[:, None], jnp.float32),
                     size2=jnp.asarray(ss[:, None], jnp.float32), angle=jnp.zeros((m, 1), jnp.float32),
                     depth=jnp.full((m, 1), 0.5, jnp.float32), active=jnp.full((m, 1), active))

    log_l = np.asarray(jax.jit(jax.vmap(lambda sc: log_likelihood(prior, sc, jnp.asarray(image))))(
        scenes(x, y, size, True)), np.float64)
    log_l0 = float(log_likelihood(prior, scene_from_lists(1, [], [], [], []), jnp.asarray(image)))
    w = np.exp(log_l - log_l0) * in_region
    log_t = prior.log_count_probabilities(shape)
    exact_odds = math.exp(log_t[1] - log_t[0]) * w.mean()
    exact_se = math.exp(log_t[1] - log_t[0]) * w.std() / math.sqrt(n)
    exact_p = exact_odds / (1 + exact_odds)
    assert 0.3 < exact_p < 0.95, exact_p  # an intermediate posterior, so that stuck chains matter
    estimates = []
    for rep in range(6):
        pick = rng.choice(n, size=400, p=w / w.sum())  # draws of pi restricted to "present"
        # 3 chains of 400 empty draws, 1 chain of 400 present draws: the frequency says 0.25
        s = {"num_objects": np.concatenate([np.zeros(1200, int), np.ones(400, int)]),
             "kind": np.zeros((1600, 1), int), "x": np.concatenate([np.zeros(1200), x[pick]])[:, None],
             "y": np.concatenate([np.zeros(1200), y[pick]])[:, None],
             "size": np.concatenate([np.full(1200, 3.0), size[pick]])[:, None],
             "angle": np.zeros((1600, 1)), "depth": np.full((1600, 1), 0.5)}
        s["size2"] = s["size"]
        members = np.where(s["num_objects"] > 0, 0, -1)[None]
        odds = existence_odds(jax.random.PRNGKey(rep), prior, image, s, members, centre[None], gate=gate, pool=400)
        assert odds.frequency[0] == pytest.approx(0.25)
        estimates.append(odds.probability[0])
    estimates = np.array(estimates)
    se = math.hypot(estimates.std(ddof=1) / math.sqrt(estimates.size), exact_se / (1 + exact_odds) ** 2)
    assert abs(estimates.mean() - exact_p) < 4 * se, (estimates.mean(), exact_p, se)
    assert abs(exact_p - 0.25) > 8 * se  # the frequency is wrong by far more than the tolerance
