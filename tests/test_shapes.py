"""The object dictionary: inside-tests on pixel centres, circumradius bounds, symmetry, validation."""

import math

import jax
import numpy as np
import pytest

from model.prior import ScenePrior
from model.render import owner_map
from model.scene import scene_from_lists
from model.shapes import ObjectType, circle, ellipse, rectangle, square

ALL = (circle(1e-3, (2.0, 9.0)), square(1e-3, (2.0, 7.0)), rectangle(1e-3, (2.0, 8.0), (1.0, 5.0)),
       ellipse(1e-3, (2.0, 9.0), (1.0, 6.0)))


def _covered(t: ObjectType, x, y, size, size2, angle, shape=(40, 40)):
    prior = ScenePrior(types=(t,), capacity=1)
    scene = scene_from_lists(1, [0], [x], [y], [size], [size2], [angle])
    return np.asarray(owner_map(prior, scene, shape)) == 0


def test_pixel_centre_convention():
    # A unit-radius disc centred on pixel (2, 3)'s centre covers it and its 4 neighbours, not the diagonals.
    cov = _covered(circle(1e-3, (1.0, 2.0)), 3.5, 2.5, 1.0, 1.0, 0.0, shape=(6, 7))
    assert cov.sum() == 5 and cov[2, 3] and cov[1, 3] and cov[2, 4] and not cov[1, 2]
    # A square of half side 1 at a pixel corner covers the 2 x 2 pixels around it.
    cov = _covered(square(1e-3, (1.0, 2.0)), 3.0, 2.0, 1.0, 1.0, 0.0, shape=(6, 7))
    assert cov.sum() == 4 and cov[1:3, 2:4].all()


@pytest.mark.parametrize("t", ALL, ids=lambda t: t.name)
def test_area_and_circumradius(t):
    s, s2 = t.size_range[1], (t.size2_range or t.size_range)[1]
    cov = _covered(t, 20.3, 19.7, s, s2, 0.4)
    area = float(t.area(s, s2))
    assert abs(cov.sum() - area) < 2.5 * math.sqrt(area) * 2  # boundary pixels only
    rows, cols = np.nonzero(cov)
    dist = np.hypot(cols + 0.5 - 20.3, rows + 0.5 - 19.7)
    assert dist.max() <= float(t.circumradius(s, s2)) + 1e-4
    assert t.max_circumradius() == pytest.approx(float(t.circumradius(s, s2)))


@pytest.mark.parametrize("t", ALL[1:], ids=lambda t: t.name)
def test_rotation_by_the_period_is_the_same_shape(t):
    s, s2 = t.size_range[1], (t.size2_range or t.size_range)[1]
    a = _covered(t, 20.1, 19.9, s, s2, 0.3)
    b = _covered(t, 20.1, 19.9, s, s2, 0.3 + t.angle_period)
    assert (a != b).sum() <= 2  # float rounding of the rotation can flip a boundary pixel


def test_max_circumradius_works_inside_jit():
    t = rectangle(1e-3, (1.0, 3.0), (1.0, 4.0))
    assert jax.jit(lambda z: z + t.max_circumradius())(0.0) == pytest.approx(5.0)


@pytest.mark.parametrize("bad, field", [
    (lambda: circle(-1.0, (1, 2)), "rate"),
    (lambda: circle(1e-3, (3, 2)), "min > max"),
    (lambda: square(1e-3, (0, 2)), "minimum"),
    (lambda: rectangle(1e-3, (1, 2), (2, float("inf"))), "size2_range"),
    (lambda: circle(1e-3, 5), "pair"),
])
def test_nonsense_values_raise(bad, field):
    with pytest.raises(ValueError, match=field):
        bad()
