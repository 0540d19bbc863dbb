"""skyscene's inference: reversible-jump moves, the NumPyro kernel, slice sampling, importance
sampling, SMC with resampling and the exact Kalman reference, posterior summaries, ArviZ conversion."""

from kernels.chain_restart import restart_sources, restart_stuck_chains
from kernels.detection_summary import Detection, PosteriorSummary, detections_document, summarise_scene_posterior
from kernels.ess import ess_from_log_weights, normalise_log_weights
from kernels.importance_sampling import ImportanceResult, prior_importance_sampling
from kernels.kalman import kalman_filter, linear_gaussian_model
from kernels.landing import LandingChoice, LandingDecision, decide_landing, landing_decision, particle_pixel_classes
from kernels.occupancy import occupancy_map
from kernels.resampling import get_scheme, multinomial, residual, stratified, systematic
from kernels.rjmcmc import SceneRJMCMC
from kernels.sharding import (check_layout, device_mesh, host_copy, initialize_distributed, run_sharded_flight_filter,
                              shard_flight_state)
from kernels.slice_sampler import SliceSampler, slice_sample_1d
from kernels.smc import FeynmanKac, SMCResult, bootstrap, run_smc

__all__ = [
    "Detection", "FeynmanKac", "ImportanceResult", "LandingChoice", "LandingDecision", "PosteriorSummary",
    "SMCResult", "SceneRJMCMC", "SliceSampler", "bootstrap", "check_layout", "decide_landing",
    "detections_document", "device_mesh", "ess_from_log_weights", "get_scheme", "host_copy",
    "initialize_distributed", "kalman_filter", "landing_decision", "linear_gaussian_model", "move_acceptance",
    "multinomial", "normalise_log_weights", "occupancy_map", "particle_pixel_classes",
    "prior_importance_sampling", "residual", "restart_sources", "restart_stuck_chains", "run_sharded_flight_filter",
    "run_smc", "shard_flight_state", "slice_sample_1d", "stratified", "summarise_scene_posterior", "systematic",
    "to_inference_data",
]


# ArviZ takes seconds to import: load the conversion only when it is asked for (PEP 562).
_LAZY = {"move_acceptance": "kernels.arviz_conversion", "to_inference_data": "kernels.arviz_conversion"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kernels' has no attribute {name!r}")
