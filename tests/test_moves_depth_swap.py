"""Depth-swap move: overlap sets, prior recovery of the occlusion order, Geweke, SBC (two objects)."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from kernels.moves.depth_swap import build_depth_swap_move, overlapping
from kernels.moves.location import build_location_move
from kernels.scene_state import MoveContext
from model.scene import scene_from_lists
from within_model_checks import assert_pvalues, geweke, prior_recovery, rank_pvalue, sbc_ranks, tiny_prior

BUILDERS = ((build_depth_swap_move, 1.0), (build_location_move, 1.0))


def test_overlap_uses_bounding_discs():
    ctx = MoveContext(tiny_prior(), None, (16, 16))
    # circle r=2 at (2,2); square half 2 (circumradius 2.83) at (6,2): 4 < 4.83, overlap;
    # circle r=2 at (14,14): far away; slot 3 inactive
    scene = scene_from_lists(4, [0, 1, 0], [2.0, 6.0, 14.0], [2.0, 2.0, 14.0], [2.0, 2.0, 2.0])
    assert np.asarray(overlapping(ctx, scene, jnp.int32(0))).tolist() == [False, True, False, False]
    assert np.asarray(overlapping(ctx, scene, jnp.int32(2))).tolist() == [False, False, False, False]


@pytest.mark.slow
def test_depth_order_recovers_the_prior():
    """Start with object 0 in front of object 1 in every chain; the prior puts each in front w.p. 1/2."""
    start = scene_from_lists(4, [0, 1], [8.0, 8.5], [8.0, 8.5], [3.0, 3.0], depth=[0.2, 0.7])
    p, scenes, _ = prior_recovery(BUILDERS, start, fields=("x", "y"), num_steps=100)
    assert_pvalues(p)
    depth = np.asarray(scenes.depth)
    assert set(np.unique(depth[:, :2]).astype(float).round(4).tolist()) == {0.2, 0.7}  # only swapped, never changed
    front = int(np.sum(depth[:, 0] < depth[:, 1]))
    assert stats.binomtest(front, len(depth), 0.5).pvalue > 1e-3


@pytest.mark.slow
def test_depth_swap_geweke():
    p, _ = geweke(BUILDERS, fields=("x", "y", "depth"))  # includes the visible-pixel count of slot 0
    assert_pvalues(p)


@pytest.mark.slow
def test_depth_swap_sbc_two_objects():
    ranks = sbc_ranks(BUILDERS, fields=("depth", "x"), k=2)
    assert_pvalues({f: rank_pvalue(r) for f, r in ranks.items()})
