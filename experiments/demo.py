"""``skyscene demo``: the main job on embedded defaults, no arguments needed.

Until the flight demo (fly, map, pick a crash-landing site) lands, the demo runs the report's 1-D
interval study (§4.1) and a simulated 2-D scene, and writes a one-screen text summary to
``./skyscene-demo/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments import interval_1d, simulate_scene
from experiments.cli_support import add_common_options, atomic_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Only ``--seed`` and ``--out``; everything else is embedded."""
    add_common_options(parser, default_out="skyscene-demo")


def run(args: argparse.Namespace) -> int:
    """Interval study and a simulated scene into ``args.out``; print and save the summary."""
    out = Path(args.out)
    interval_args = argparse.Namespace(particles=10000, draws=500, warmup=200, chains=4, seed=args.seed,
                                       out=str(out / "interval"))
    interval_1d.run(interval_args)
    scene_parser = argparse.ArgumentParser()
    simulate_scene.add_arguments(scene_parser)
    scene_args = scene_parser.parse_args(["--seed", str(args.seed), "--out", str(out / "scene")])
    simulate_scene.run(scene_args)
    result = json.loads((out / "interval" / "interval.json").read_text())
    methods = result["methods"]
    lines = [
        "skyscene demo: the report's 1-D interval study (truth: centre 50, radius 5)",
        f"  method 1, 4-D particles:        ESS {methods['pf_full']['ess']:8.1f} of {interval_args.particles}"
        f"  centre {methods['pf_full']['center_mean']:.2f}  radius {methods['pf_full']['radius_mean']:.2f}",
        f"  method 2, collapsed particles:  ESS {methods['pf_collapsed']['ess']:8.1f} of {interval_args.particles}"
        f"  centre {methods['pf_collapsed']['center_mean']:.2f}  radius {methods['pf_collapsed']['radius_mean']:.2f}",
        f"  method 3, slice sampler:        R-hat {methods['mcmc_slice']['rhat']:.3f}"
        f"  centre {methods['mcmc_slice']['center_mean']:.2f} +- {methods['mcmc_slice']['center_sd']:.2f}"
        f"  radius {methods['mcmc_slice']['radius_mean']:.2f} +- {methods['mcmc_slice']['radius_sd']:.2f}",
        f"figures: {out / 'interval' / 'figure2.png'}, {out / 'interval' / 'figure3.png'}",
        f"a simulated scene with its truth: {out / 'scene' / 'truth.png'}",
    ]
    summary = "\n".join(lines) + "\n"
    with atomic_path(out / "summary.txt") as tmp:
        tmp.write_text(summary)
    print(summary, end="")
    return 0
