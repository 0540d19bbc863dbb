"""Slice-sampling moves of location, size and angle: prior recovery, Geweke, SBC, state consistency."""

import contextlib
import functools

import pytest

from kernels.moves.slice import build_slice_angle_move, build_slice_location_move, build_slice_size_move
from model.scene import scene_from_lists
from quick_compile import quick_compile
from within_model_checks import assert_pvalues, geweke, prior_recovery, rank_pvalue, sbc_ranks

# smaller loop caps: under vmap every chain waits for the slowest one's stepping out and shrinkage
BUILDERS = tuple((functools.partial(build, max_steps_out=6, max_shrink=16), 1.0)
                 for build in (build_slice_location_move, build_slice_size_move, build_slice_angle_move))
CHAINS = 200  # under vmap every chain runs all three slice loops: the costliest step here


@pytest.mark.slow
def test_slice_moves_recover_the_prior_from_a_fixed_scene():
    start = scene_from_lists(4, [0, 1], [1.0, 1.5], [1.0, 1.5], [2.0, 2.0])
    # its 60 steps cost less than compiling them (21.6 -> 11.9 s at load ~6); the Geweke and SBC tests below
    # run long enough that the default compilation is the cheaper one (34.8 -> 62.2 s with it off)
    with contextlib.contextmanager(quick_compile)():
        p, scenes, acc = prior_recovery(BUILDERS, start, fields=("x", "y", "size", "angle"), num_steps=60)
    assert_pvalues(p)
    assert acc == 1.0  # slice updates always move (no accept/reject step)


@pytest.mark.slow
def test_slice_moves_geweke():
    p, _ = geweke(BUILDERS, fields=("x", "y", "size", "angle"), num_chains=CHAINS)  # also checks the committed cache
    assert_pvalues(p)


@pytest.mark.slow
def test_slice_moves_sbc_one_object():
    ranks = sbc_ranks(BUILDERS, fields=("x", "y", "size"), num_chains=CHAINS)
    assert_pvalues({f: rank_pvalue(r) for f, r in ranks.items()})
