"""Grid-search location move (report §3.1.1): cells, prior recovery, Geweke, SBC."""

import pytest

from kernels.moves.grid_search import build_grid_search_move, grid_dimensions
from kernels.scene_state import MoveContext
from model.scene import scene_from_lists
from within_model_checks import assert_pvalues, geweke, prior_recovery, rank_pvalue, sbc_ranks, tiny_prior

BUILDERS = ((build_grid_search_move, 1.0),)
CHAINS = 1000  # every grid move scores all 16 cells (fewer chains than the default: each costs 16 renders)


def test_grid_covers_the_image_with_the_smallest_cells():
    ctx = MoveContext(tiny_prior(), None, (16, 16))
    c_min, nx, ny = grid_dimensions(ctx, 32)
    assert c_min == pytest.approx(4.0)  # circles of radius >= 2: 4-pixel cells
    assert (nx, ny) == (4, 4)
    assert grid_dimensions(MoveContext(tiny_prior(), None, (16, 64)), 8) == (8.0, 8, 2)


@pytest.mark.slow
def test_grid_recovers_uniform_centres_from_a_corner():
    start = scene_from_lists(4, [0, 1], [1.0, 1.5], [1.0, 1.5], [3.0, 2.0])
    p, _, acc = prior_recovery(BUILDERS, start, fields=("x", "y"), num_steps=40)
    assert_pvalues(p)
    assert acc > 0.5


@pytest.mark.slow
def test_grid_geweke():
    p, acc = geweke(BUILDERS, fields=("x", "y"), num_chains=CHAINS)
    assert_pvalues(p)
    assert acc > 0.005  # low on tiny sharp images: the jitter inside a 4-pixel cell costs likelihood


@pytest.mark.slow
def test_grid_sbc_one_object():
    ranks = sbc_ranks(BUILDERS, fields=("x", "y"), num_chains=CHAINS)
    assert_pvalues({f: rank_pvalue(r) for f, r in ranks.items()})
