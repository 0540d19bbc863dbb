"""The plain SIR (bootstrap) flight filter, report §1: the baseline the Rao-Blackwellised filter beats.

Same particles and the same Feynman-Kac model as ``kernels.flight_filter`` (pose, world map, NIG
statistics integrated out across frames), but the textbook algorithm of the report's §1:

1. propagate every particle with the motion prior ``p(x_t | x_{t-1})`` (frame 1 included: no
   data-driven shift proposal);
2. reweight once by the frame's collapsed likelihood increment ``G_t`` (no tempering);
3. resample when ``ESS < N/2``;

and no pose rejuvenation. Frame 0 is initialised as in the Rao-Blackwellised filter (its pose is
known, so there is nothing to track; ``initial_smc`` chooses the same sampler for both), so both
filters start from the same kind of map and the comparison is about tracking. The reversible-jump exploration of newly visible objects is kept (at
``b = 1``), since without it the map would stay empty and the comparison would say nothing; it moves
objects only, so pose diversity still comes from the prior alone. With a frame likelihood whose log
differs by hundreds of nats between poses 0.05 px apart, one reweighting leaves ESS ~ 1: that collapse
is what ``experiments.bench_flight`` measures beside the annealed resample-move filter.
"""

from __future__ import annotations

import dataclasses

from kernels.flight_filter import FlightFilterConfig


def bootstrap_config(config: FlightFilterConfig) -> FlightFilterConfig:
    """``config`` turned into the SIR baseline: one reweighting per frame, no pose moves, prior proposal."""
    return dataclasses.replace(config, temper=False, move_pose=False, first_shift_proposal=False)
