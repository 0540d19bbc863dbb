"""The declarative prior: validation, TOML, the truncated count, and the log density."""

import math

import numpy as np
import pytest
from scipy.stats import poisson

from model.appearance import NormalInverseGamma
from model.prior import KnownGaussian, ScenePrior, log_prior, type_table
from model.scene import empty_scene, scene_from_lists
from model.shapes import circle, rectangle, square

PRIOR = ScenePrior(types=(circle(2e-4, (3, 15)), square(1e-4, (3, 12))), capacity=5)


def test_truncated_poisson_count():
    shape = (100, 120)
    logp = PRIOR.log_count_probabilities(shape)
    ref = poisson.pmf(np.arange(6), 0.0003 * 12000)
    np.testing.assert_allclose(np.exp(logp), ref / ref.sum(), rtol=1e-10)


def test_log_prior_of_a_scene():
    shape = (50, 60)
    scene = scene_from_lists(5, [0, 1], [10.0, 20.0], [5.0, 30.0], [4.0, 6.0], angle=[0.0, 0.5])
    logc = PRIOR.log_count_probabilities(shape)[2]
    per = [math.log(2 / 3) - math.log(12), math.log(1 / 3) - math.log(9) - math.log(math.pi / 2)]
    expected = logc + sum(per) - 2 * math.log(3000)
    assert float(log_prior(PRIOR, scene, shape)) == pytest.approx(expected, rel=1e-6)
    assert float(log_prior(PRIOR, empty_scene(5), shape)) == pytest.approx(PRIOR.log_count_probabilities(shape)[0])


@pytest.mark.parametrize("field, value", [("size", 20.0), ("angle", 2.0), ("angle", -0.1), ("x", 61.0), ("depth", 1.0)])
def test_outside_the_support_is_impossible(field, value):
    scene = scene_from_lists(5, [1], [10.0], [5.0], [4.0], angle=[0.5])
    scene = scene._replace(**{field: getattr(scene, field).at[0].set(value)})
    assert float(log_prior(PRIOR, scene, (50, 60))) == -np.inf


def test_type_table():
    tab = type_table(ScenePrior(types=(circle(1.0, (1, 2)), rectangle(3.0, (1, 2), (3, 4)))))
    np.testing.assert_allclose(np.exp(tab["log_type_prob"]), [0.25, 0.75])
    assert list(tab["has_size2"]) == [False, True] and tab["size2_hi"][0] == 2 and tab["size2_lo"][1] == 3


def test_toml_round_trip(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('capacity = 7\n[[types]]\nkind = "circle"\nrate = 2e-4\nradius = [3, 15]\n'
                    '[[types]]\nkind = "rectangle"\nrate = 1e-4\nhalf_width = [2, 5]\nhalf_height = [1, 3]\n'
                    '[appearance]\nkappa = 0.1\n[background]\nmodel = "known"\nmean = 0.2\nsd = 0.05\n')
    prior = ScenePrior.from_toml(path)
    assert prior.capacity == 7 and prior.types[1].size2_range == (1.0, 3.0)
    assert prior.appearance == NormalInverseGamma(kappa=0.1) and prior.background == KnownGaussian(0.2, 0.05)
    assert prior.background_tile == 0  # one background unless asked
    path.write_text('[[types]]\nkind = "circle"\nrate = 2e-4\nradius = [3, 15]\n[background]\ntile_size = 48\n'
                    'kappa = 0.1\n')
    tiled = ScenePrior.from_toml(path)
    assert tiled.background_tile == 48 and tiled.background == NormalInverseGamma(kappa=0.1)


@pytest.mark.parametrize("text, field", [
    ('capacity = 0\n[[types]]\nkind = "circle"\nrate = 1e-3\nradius = [1, 2]\n', "capacity"),
    ('[[types]]\nkind = "circle"\nrate = -1e-3\nradius = [1, 2]\n', "rate"),
    ('[[types]]\nkind = "circle"\nrate = 1e-3\nradius = [3, 2]\n', "min > max"),
    ('[[types]]\nkind = "blob"\nrate = 1e-3\n', "kind"),
    ('colour = 1\n[[types]]\nkind = "circle"\nrate = 1e-3\nradius = [1, 2]\n', "unknown"),
    ('[[types]\n', "TOML"),
    ('[[types]]\nkind = "circle"\nrate = 1e-3\nradius = [1, 2]\n[background]\ntile_size = -4\n', "tile_size"),
    ('[[types]]\nkind = "circle"\nrate = 1e-3\nradius = [1, 2]\n[background]\ntile_size = 4.5\n', "tile_size"),
])
def test_bad_toml_raises_naming_the_field(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=field):
        ScenePrior.from_toml(path)


def test_intensity_validation():
    with pytest.raises(ValueError, match="intensity"):
        ScenePrior(types=PRIOR.types, intensity=-np.ones((3, 3)))
    prior = ScenePrior(types=PRIOR.types, intensity=np.ones((3, 4)))
    with pytest.raises(ValueError, match="intensity"):
        prior.check_shape((4, 3))
    assert prior.area((3, 4)) == 12.0
