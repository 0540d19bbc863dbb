"""The compass search: it climbs a concave score to its maximum, never lowers the score, keeps the
auxiliary output of the point it returns and leaves masked directions alone."""

import jax.numpy as jnp
import numpy as np

from kernels.compass_search import compass_ascent, without_aux


def quadratic(x):
    return -jnp.sum((x - jnp.asarray([0.3, -1.7, 2.2])) ** 2)


def test_compass_ascent_finds_the_maximum_and_never_lowers_the_score():
    start = jnp.zeros(3)
    found = compass_ascent(without_aux(quadratic), start, (1.0, 1.0, 1.0), 40, 1e-9)
    np.testing.assert_allclose(np.asarray(found.x), [0.3, -1.7, 2.2], atol=1e-4)
    assert float(found.value) >= float(found.start_value) == float(quadratic(start))
    assert float(found.value) == float(quadratic(found.x))


def test_compass_ascent_keeps_the_aux_of_its_point_and_respects_the_mask():
    def score(x):
        return quadratic(x), 2.0 * x

    usable = jnp.asarray([True, False, True, True, False, True])  # coordinate 1 never moves
    found = compass_ascent(score, jnp.zeros(3), (1.0, 1.0, 1.0), 40, 1e-9, usable)
    assert float(found.x[1]) == 0.0
    np.testing.assert_allclose(np.asarray(found.aux), 2.0 * np.asarray(found.x))
    # float32 resolves the score only to ~1e-7 of its value (-2.89 here, coordinate 1 held at 0)
    np.testing.assert_allclose(np.asarray(found.x)[[0, 2]], [0.3, 2.2], atol=1e-3)
