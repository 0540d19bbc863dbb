"""skyscene's inference: reversible-jump moves, the NumPyro kernel, slice sampling, importance
sampling, SMC with resampling and the exact Kalman reference, posterior summaries, ArviZ conversion."""

from kernels.arviz_conversion import move_acceptance, to_inference_data
from kernels.detection_summary import Detection, PosteriorSummary, detections_document, summarise_scene_posterior
from kernels.ess import ess_from_log_weights, normalise_log_weights
from kernels.importance_sampling import ImportanceResult, prior_importance_sampling
from kernels.kalman import kalman_filter, linear_gaussian_model
from kernels.landing import LandingChoice, LandingDecision, decide_landing, landing_decision, particle_pixel_classes
from kernels.occupancy import occupancy_map
from kernels.resampling import get_scheme, multinomial, residual, stratified, systematic
from kernels.rjmcmc import SceneRJMCMC
from kernels.slice_sampler import SliceSampler, slice_sample_1d
from kernels.smc import FeynmanKac, SMCResult, bootstrap, run_smc

__all__ = [
    "Detection", "FeynmanKac", "ImportanceResult", "LandingChoice", "LandingDecision", "PosteriorSummary", "SMCResult", "SceneRJMCMC", "SliceSampler",
    "bootstrap", "decide_landing", "detections_document", "ess_from_log_weights", "get_scheme", "kalman_filter", "landing_decision",
    "linear_gaussian_model", "move_acceptance", "multinomial", "normalise_log_weights", "occupancy_map", "particle_pixel_classes",
    "prior_importance_sampling", "residual", "run_smc", "slice_sample_1d", "stratified", "summarise_scene_posterior",
    "systematic", "to_inference_data",
]
