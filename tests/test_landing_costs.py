"""The landing cost table (``model.landing_costs``): TOML ``[landing]`` beside the prior, validation."""

from __future__ import annotations

import numpy as np
import pytest

from model.landing_costs import LandingCosts
from model.prior import ScenePrior

PRIOR_TOML = """
capacity = 16
[[types]]
kind = "circle"
rate = 1e-4
radius = [3, 8]
[[types]]
kind = "square"
rate = 1e-4
half_side = [3, 6]
"""


def test_landing_table_sits_beside_the_prior(tmp_path):
    path = tmp_path / "prior.toml"
    path.write_text(PRIOR_TOML + "[landing]\nbackground = 0.5\nunknown = 6\n[landing.types]\nsquare = 20\n")
    prior = ScenePrior.from_toml(path)  # the scene prior ignores the [landing] table
    costs = LandingCosts.from_toml(path)
    assert costs == LandingCosts(types={"square": 20.0}, background=0.5, unknown=6.0)
    # circle is not named: it costs the default obstacle cost
    np.testing.assert_array_equal(costs.level_table(prior), [10.0, 20.0, 0.5, 6.0])
    hash(costs)  # usable as a static jit argument


def test_defaults_without_a_landing_table(tmp_path):
    path = tmp_path / "prior.toml"
    path.write_text(PRIOR_TOML)
    assert LandingCosts.from_toml(path) == LandingCosts()


@pytest.mark.parametrize("table, message", [
    ("background = -1", "landing.background must be a finite cost >= 0"),
    ("unknown = nan", "landing.unknown must be a finite cost >= 0"),
    ("obstacle = 'high'", "landing.obstacle must be a number"),
    ("colour = 2", "unknown field"),
    ("[landing.types]\nsquare = -3", "landing.types.square must be a finite cost >= 0"),
])
def test_bad_costs_get_one_clear_message(tmp_path, table, message):
    path = tmp_path / "prior.toml"
    path.write_text(PRIOR_TOML + "[landing]\n" + table + "\n")
    with pytest.raises(ValueError, match=message):
        LandingCosts.from_toml(path)


def test_type_names_must_be_the_priors(tmp_path):
    path = tmp_path / "prior.toml"
    path.write_text(PRIOR_TOML)
    with pytest.raises(ValueError, match=r"\['house'\] not among the prior's object types"):
        LandingCosts(types={"house": 5.0}).type_costs(ScenePrior.from_toml(path))
