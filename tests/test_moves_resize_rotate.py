"""Resize and rotate moves: prior recovery (each alone), Geweke and SBC (together), the angle wrap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kernels.moves.resize import build_resize_move
from kernels.moves.rotate import build_rotate_move
from kernels.scene_state import MoveContext, init_state
from model.scene import scene_from_lists
from within_model_checks import assert_pvalues, geweke, prior_recovery, rank_pvalue, sbc_ranks, tiny_prior

BUILDERS = ((build_resize_move, 1.0), (build_rotate_move, 1.0))
START = scene_from_lists(4, [0, 1], [4.0, 11.0], [4.0, 11.0], [2.0, 2.0])


def test_rotate_wraps_modulo_the_square_period_and_skips_circles():
    ctx = MoveContext(tiny_prior(), None, (16, 16))
    scene = scene_from_lists(4, [0, 1], [4.0, 11.0], [4.0, 11.0], [2.0, 2.0], angle=[0.0, 1.55])
    state = init_state(ctx, scene)
    move = jax.jit(jax.vmap(build_rotate_move(ctx), in_axes=(0, None, None)))
    new, info = move(jax.random.split(jax.random.PRNGKey(0), 200), state, jnp.float32(2.0))
    angles = np.asarray(new.scene.angle)
    assert np.all(angles[:, 0] == 0.0)  # the circle never rotates
    assert np.all((angles[:, 1] >= 0) & (angles[:, 1] < np.pi / 2))
    assert np.any(angles[:, 1] < 0.5)  # some proposals wrapped past pi/2 to small angles
    assert bool(jnp.all(info.accepted))  # no image: rotations are always accepted


@pytest.mark.slow
def test_resize_recovers_uniform_sizes():
    p, scenes, acc = prior_recovery(((build_resize_move, 1.0),), START, fields=("size",), num_steps=150,
                                    scales=(3.0,))
    assert_pvalues(p)
    assert 0.2 < acc < 0.9
    assert bool(jnp.all(scenes.x[:, 0] == 4.0))


@pytest.mark.slow
def test_rotate_recovers_uniform_angles():
    p, _, acc = prior_recovery(((build_rotate_move, 1.0),), START, fields=("angle",), num_steps=60, scales=(3.0,))
    assert_pvalues(p)
    assert acc == 1.0


@pytest.mark.slow
def test_resize_rotate_geweke():
    p, acc = geweke(BUILDERS, fields=("size", "angle"))
    assert_pvalues(p)
    assert acc > 0.02


@pytest.mark.slow
def test_resize_rotate_sbc_one_object():
    ranks = sbc_ranks(BUILDERS, fields=("size", "angle"))
    assert_pvalues({f: rank_pvalue(r) for f, r in ranks.items()})
