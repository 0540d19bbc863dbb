"""Location move (local box / uniform mixture, report §3.1.1): prior recovery, Geweke, SBC."""

import jax.numpy as jnp
import pytest

from kernels.moves.location import build_location_move
from model.scene import scene_from_lists
from within_model_checks import assert_pvalues, geweke, prior_recovery, rank_pvalue, sbc_ranks

BUILDERS = ((build_location_move, 1.0),)


def test_location_rejects_bad_options():
    from kernels.scene_state import MoveContext
    from within_model_checks import tiny_prior

    ctx = MoveContext(tiny_prior(), None, (16, 16))
    with pytest.raises(ValueError):
        build_location_move(ctx, local_width=0.0)
    with pytest.raises(ValueError):
        build_location_move(ctx, p_local=1.5)


@pytest.mark.slow
def test_location_recovers_uniform_centres_from_a_corner():
    start = scene_from_lists(4, [0, 1], [1.0, 1.5], [1.0, 1.5], [3.0, 3.0])
    p, scenes, acc = prior_recovery(BUILDERS, start, fields=("x", "y"), num_steps=120)
    assert_pvalues(p)
    assert 0.2 < acc < 0.95
    assert bool(jnp.all(scenes.size[:, :2] == 3.0))  # only the centre moves


@pytest.mark.slow
def test_location_geweke():
    p, acc = geweke(BUILDERS, fields=("x", "y"))
    assert_pvalues(p)
    assert acc > 0.01


@pytest.mark.slow
def test_location_sbc_one_object():
    ranks = sbc_ranks(BUILDERS, fields=("x", "y"))
    assert_pvalues({f: rank_pvalue(r) for f, r in ranks.items()})
