"""The interval study's trade-off: method 2's ESS against how well the posterior locates the interval.

    python -m experiments.interval_frontier [--seeds 16] [--particles 10000] [--means 0.9,0.8,0.75,0.7]
                                           [--sds 0.1,0.15,0.2] [--json]

Issue 2 asks for two things on the report's §4.1 example at once: importance sampling from the prior with
10,000 collapsed particles (method 2) keeping an ESS "in the hundreds", and the posterior (which the slice
sampler draws) locating centre and radius within one pixel. Both are properties of the exact posterior, so
this script measures them without sampling noise: for each interval colour ``(mean, sd)`` (background
``N(0.5, 0.25^2)``, the default prior, an interval centred at 50 with radius 5) and each data seed it
computes the collapsed posterior on a 0.1 px grid (``model.interval.grid_posterior``) and reports

* ``ess``: the large-``N`` ESS of method 2, ``N (E w)^2 / E w^2`` (median over seeds, and the fraction
  of seeds with ESS >= 100);
* ``within_1px``: the fraction of seeds whose posterior means of centre and radius are both within one
  pixel of the truth;
* ``both``: the fraction meeting both.

The ESS of a prior proposal is about ``N x`` (posterior area / prior area); the prior covers 900 px^2 of
``(centre, radius)`` and the likelihood is constant on cells of 0.5 px^2, so an ESS of 100 at ``N = 10^4``
needs a posterior spread over ~20 cells -- data too weak to fix the interval's ends within a pixel.
``--json`` prints one line ``{"rows": [{"mean", "sd", "ess_median", "ess_at_least_100", "within_1px",
"both"}, ...], "particles", "seeds"}``.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from experiments.cli_support import positive_int
from model.interval import IntervalPrior, IntervalTruth, grid_posterior, simulate_interval

GRID_SPACING = 0.1
"""Grid step in pixels: five points per likelihood cell side (the cells are 0.5 px wide in centre and radius)."""


def frontier_row(mean: float, sd: float, seeds: int, particles: int, prior: IntervalPrior) -> dict[str, float]:
    """ESS and localisation of the exact posterior over ``seeds`` simulated images of one interval colour."""
    truth = IntervalTruth(center=50.0, radius=5.0, mean=mean, sd=sd)
    ess, located = [], []
    for seed in range(seeds):
        grid = grid_posterior(simulate_interval(jax.random.PRNGKey(seed), prior, truth), prior, GRID_SPACING)
        ess.append(particles * grid.ess_fraction)
        located.append(abs(grid.mean["center"] - truth.center) < 1.0 and abs(grid.mean["radius"] - truth.radius) < 1.0)
    ess_a, located_a = np.asarray(ess), np.asarray(located)
    return {"mean": mean, "sd": sd, "ess_median": float(np.median(ess_a)),
            "ess_at_least_100": float(np.mean(ess_a >= 100)), "within_1px": float(np.mean(located_a)),
            "both": float(np.mean((ess_a >= 100) & located_a))}


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(0.0 < v < 10.0 for v in values):
        raise argparse.ArgumentTypeError(f"expected numbers in (0, 10), got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.interval_frontier",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=positive_int, default=16, help="simulated images per setting (default 16)")
    parser.add_argument("--particles", type=positive_int, default=10_000, help="method 2's N (default 10000)")
    parser.add_argument("--means", type=_floats, default=[0.9, 0.8, 0.75, 0.7],
                        help="interval colour means (default 0.9,0.8,0.75,0.7; 0.9 is the study's)")
    parser.add_argument("--sds", type=_floats, default=[0.1, 0.15, 0.2],
                        help="interval colour sds (default 0.1,0.15,0.2; 0.1 is the study's)")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    args = parser.parse_args(argv)
    prior = IntervalPrior()
    rows = [frontier_row(m, s, args.seeds, args.particles, prior) for m in args.means for s in args.sds]
    if args.json:
        print(json.dumps({"rows": rows, "particles": args.particles, "seeds": args.seeds}))
        return 0
    print(f"interval centre 50, radius 5; background N(0.5, 0.25^2); N = {args.particles}; {args.seeds} seeds each")
    print(f"{'mean':>5} {'sd':>5} | {'ESS median':>10} {'ESS>=100':>9} {'within 1 px':>11} {'both':>6}")
    for row in rows:
        print(f"{row['mean']:5.2f} {row['sd']:5.2f} | {row['ess_median']:10.0f} {row['ess_at_least_100']:9.2f} "
              f"{row['within_1px']:11.2f} {row['both']:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
