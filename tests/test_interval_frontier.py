"""experiments.interval_frontier: the exact ESS-versus-localisation table of the interval study."""

from __future__ import annotations

import json

import jax
import pytest

from experiments.interval_frontier import GRID_SPACING, frontier_row, main
from model.interval import IntervalPrior, IntervalTruth, grid_posterior, simulate_interval


def test_row_is_the_grid_posterior_summarised():
    prior = IntervalPrior()
    row = frontier_row(0.9, 0.1, seeds=2, particles=10_000, prior=prior)
    grids = [grid_posterior(simulate_interval(jax.random.PRNGKey(s), prior, IntervalTruth(50.0, 5.0, 0.9, 0.1)),
                            prior, GRID_SPACING) for s in range(2)]
    ess = sorted(10_000 * g.ess_fraction for g in grids)
    assert row["ess_median"] == pytest.approx(sum(ess) / 2, rel=1e-9)
    located = [abs(g.mean["center"] - 50) < 1 and abs(g.mean["radius"] - 5) < 1 for g in grids]
    assert row["within_1px"] == sum(located) / 2
    assert 0.0 <= row["both"] <= min(row["within_1px"], row["ess_at_least_100"])


def test_json_line_and_bad_option(capsys):
    assert main(["--seeds", "1", "--means", "0.8", "--sds", "0.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [(r["mean"], r["sd"]) for r in out["rows"]] == [(0.8, 0.2)]
    with pytest.raises(SystemExit) as exit_info:
        main(["--means", "a,b"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--means" in err[-1] and "Traceback" not in "".join(err)
