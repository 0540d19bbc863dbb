"""Simulation-based calibration (Talts et al. 2018) of one-object posteriors with the transdimensional moves.

Prior: at most ONE object (capacity 1, ``P(K = 1) ~ 0.7``) on a 16x16 image. For each replication draw
``theta* ~ p(theta)``, ``y ~ p(y | theta*)`` (``test_geweke.simulate_image``: the collapsed model's own
likelihood), run the move mixture from the empty scene on ``y``, keep ``L`` thinned draws and record the
rank of ``g(theta*)`` among ``g(theta_1..L)``. If the sampler targets ``p(theta | y)`` the ranks are
uniform on ``0..L``. Statistics: the count ``K``, and the object's ``x`` and ``size`` (``-1`` when
``K = 0``); ties (every ``K``, and the ``-1``s) are broken uniformly at random, which keeps the ranks
uniform. Birth/death (both variants) and morph carry the chain between ``K = 0``, ``K = 1`` and the
types; the location and resize moves tune the object within a model.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from model.appearance import NormalInverseGamma
from model.prior import ScenePrior
from model.shapes import circle, square
from quick_compile import quick_compile
from rjmcmc_checks import assert_sbc_ranks_uniform, use_full_render_engine
from test_geweke import simulate_image
from test_moves_object_proposal import synthetic_proposal

SHAPE = (16, 16)
NUM_REPS, NUM_DRAWS, THIN, BURN = 400, 9, 100, 500
MOVES = ("birth_death", "birth_death_data", "birth_death_fit", "replace", "morph", "location", "resize")
WEIGHTS = (2.0, 2.0, 1.0, 1.0, 1.0, 2.0, 2.0)
# A pixelated object's likelihood is flat while its coverage pattern stays the same and drops at the
# pattern's edges, so its posterior in x/size is a plateau well under a pixel wide: small local steps mix
# it (the default 2-pixel box rarely lands on it, and SBC would flag the stuck chains, not a wrong ratio).
OPTIONS = {"location": {"local_width": 0.3}, "resize": {"step": 0.15}}

# compiling the seven-move program dominates the test: most XLA optimisations off while this module runs
quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


def _prior() -> ScenePrior:
    area = SHAPE[0] * SHAPE[1]
    nig = NormalInverseGamma(mean=0.5, kappa=1.0, alpha=3.0, beta=0.08)
    return ScenePrior(types=(circle(rate=0.7 / area, radius=(2, 4)), square(rate=0.5 / area, half_side=(1.5, 3.5))),
                      appearance=nig, background=nig, capacity=1)


PROPOSAL = synthetic_proposal(_prior(), SHAPE, seed=12, rows=6, used=4)
"""A fixed peaked table for the fitted-proposal moves (NumPy fitting cannot run on the traced image)."""


def _statistics(scene) -> jnp.ndarray:
    active = scene.active[0]
    return jnp.stack([active.astype(jnp.float32), jnp.where(active, scene.x[0], -1.0),
                      jnp.where(active, scene.size[0], -1.0)])


@pytest.mark.slow
def test_one_object_posteriors_are_calibrated(monkeypatch):
    use_full_render_engine(monkeypatch)  # the moves are under test; 16x16 full renders are cheap
    assert_sbc_ranks_uniform(jax.random.PRNGKey(3), _prior(), SHAPE, PROPOSAL, MOVES, WEIGHTS, OPTIONS, simulate_image,
                             _statistics, ("count", "x", "size"), reps=NUM_REPS, num_draws=NUM_DRAWS, thin=THIN,
                             burn=BURN)
