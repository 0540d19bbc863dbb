"""The window engine's layouts: one union window, one window per slot, one per box, and every size class.

With the benchmark's object sizes (circles of radius 3-15, squares of half side 3-12) on an image large
enough that no size class is clipped, random edits of every kind are evaluated and committed; the
delta must equal the float64 difference of two full renders and the committed owner map the fresh
render, and each layout and most size classes must actually have been used.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from model import window
from model.prior import ScenePrior
from model.shapes import circle, square
from model.simulate import paint, sample_appearance
from quick_compile import quick_compile
from scene_cases import EDITS, assert_deltas_match, edit_trial, random_state, reference_deltas

# compiling the engine is most of this test (as in tests/test_window.py): most XLA optimisations off;
# the deltas are compared with float64 references within float32 rounding tolerances, which the
# optimisation level does not change
quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

PRIOR = ScenePrior(types=(circle(3e-4, (3.0, 15.0)), square(2e-4, (3.0, 12.0))), capacity=12)
SHAPE = (84, 100)
PER_EDIT = 40


def _layout(scene, new, slots):
    """Number of windows used and the size index of the first (as ``evaluate_change`` picks them)."""
    classes, _ = window.window_classes(PRIOR, SHAPE)
    boxes = window._normalised(window.changed_boxes(PRIOR, scene, window.bounding_boxes(PRIOR, new, SHAPE), slots,
                                                    SHAPE))
    rects = window._window_rectangles(boxes, classes[-1])
    used = jnp.sum(rects[:, 0] <= rects[:, 1])
    return used, window._class_index(rects[0], classes)


def test_every_layout_and_size_matches_full_renders():
    k_img, k_col, k_noise = jax.random.split(jax.random.PRNGKey(11), 3)
    image = paint(k_noise, PRIOR, random_state(k_img, PRIOR, SHAPE), sample_appearance(k_col, PRIOR.capacity), SHAPE,
                  0.05)
    num = PER_EDIT * len(EDITS)
    edits = jnp.arange(num) % len(EDITS)

    @jax.jit
    @jax.vmap
    def one(key, edit):
        t = edit_trial(key, edit, PRIOR, SHAPE, image)
        used, size = _layout(t.scene, t.new, t.slots)
        return dict(delta=t.delta, exact=t.update.exact, old=t.cache.owner, new=t.fresh.owner,
                    committed=window.commit(t.cache, t.update, True).owner, used=used, size=size)

    out = jax.device_get(one(jax.random.split(jax.random.PRNGKey(12), num), edits))
    assert out["exact"].all()
    ref, log_lik = reference_deltas(PRIOR, out["old"], out["new"], image)
    assert_deltas_match(out["delta"], ref, log_lik, [EDITS[e] for e in np.asarray(edits)])
    np.testing.assert_array_equal(out["committed"], out["new"])
    # Layouts: one union window (near moves), two (far moves, one slot), three or four (two slots apart).
    used = out["used"]
    assert np.sum(used == 1) > 50 and np.sum(used == 2) > 20 and np.sum(used >= 3) > 5, np.bincount(used)
    sizes = np.unique(out["size"][used >= 1])
    assert len(sizes) >= 4, sizes
