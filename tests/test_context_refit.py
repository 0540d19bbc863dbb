"""Context refits of the fitted object proposal (``experiments.context_refit``)."""

import jax
import jax.numpy as jnp
import numpy as np

from experiments.context_refit import CONTEXT_SHARE, context_proposal, log_joint_gap
from kernels.moves.object_proposal import CANDIDATE_WIDTHS, fit_object_proposal
from model.appearance import NormalInverseGamma
from model.prior import ScenePrior
from model.scene import empty_scene
from model.shapes import circle, square
from model.simulate import Appearance, paint


def _hidden_border_circle():
    """48 x 48: a circle cut by the right border, behind a brighter circle that hides its left part."""
    sd = 0.05
    nig = NormalInverseGamma(mean=0.5, kappa=sd ** 2 / 0.09, alpha=2.0, beta=sd ** 2)
    prior = ScenePrior(types=(circle(rate=2.2e-4, radius=(4.0, 12.0)), square(rate=1.8e-4, half_side=(4.0, 10.0))),
                       appearance=nig, background=nig, capacity=8)
    scene = empty_scene(8)
    values = dict(kind=[0, 0], x=[29.2, 47.2], y=[24.2, 25.3], size=[9.2, 6.1], size2=[9.2, 6.1], angle=[0.0, 0.0],
                  depth=[0.2, 0.6], active=[True, True])
    scene = scene._replace(**{k: getattr(scene, k).at[:2].set(jnp.asarray(v, getattr(scene, k).dtype))
                              for k, v in values.items()})
    colours = Appearance(jnp.asarray([[0.8], [0.5]] + [[0.5]] * 6, jnp.float32), jnp.asarray([0.2], jnp.float32))
    image = np.asarray(paint(jax.random.PRNGKey(0), prior, scene, colours, (48, 48), sd))
    return prior, scene, image


def test_context_refit_places_a_hidden_border_object():
    """The table's own refit leaves the hidden, border-cut circle > 5 nats off; the context refit holds it (its
    best candidate within 0.5 nats of the true scene), keeps the visible one, and the weights stay a
    distribution with ``CONTEXT_SHARE`` on the new rows."""
    prior, scene, image = _hidden_border_circle()
    plain = fit_object_proposal(image, prior, occlusion_fits=True)
    before = log_joint_gap(image, prior, scene, plain)
    assert before[0] > -0.5 and before[1] < -5.0, before
    refitted = context_proposal(image, prior, plain)
    after = log_joint_gap(image, prior, scene, refitted)
    assert after[0] > -0.5 and after[1] > -0.5, after

    old_rows = int(np.sum(np.isfinite(np.asarray(plain.log_weight))))
    log_w = np.asarray(refitted.log_weight, np.float64)
    used = np.isfinite(log_w)
    assert np.isclose(np.sum(np.exp(log_w[used])), 1.0, atol=1e-5)
    new = np.arange(len(log_w)) >= old_rows
    assert used[new].sum() % len(CANDIDATE_WIDTHS) == 0 and used[new].sum() > 0
    assert np.isclose(np.sum(np.exp(log_w[used & new])), CONTEXT_SHARE, atol=1e-5)
    # the plain rows keep their relative weights
    w_old = np.exp(np.asarray(plain.log_weight, np.float64)[:old_rows])
    np.testing.assert_allclose(np.exp(log_w[:old_rows]), (1.0 - CONTEXT_SHARE) * w_old / w_old.sum(), rtol=1e-4)
