"""skyscene's model: what the world is. Object types, priors, appearance, likelihood, rendering,
flight dynamics, simulators, and the NumPyro models.

Nothing here knows about inference (``kernels`` imports ``model``, never the reverse).
"""

from model.appearance import NormalInverseGamma, log_marginal_nig
from model.flight import FlightDynamics, FlightState, Pose, frame_to_world, simulate_flight, world_to_frame
from model.landing_costs import LandingCosts
from model.interval import IntervalPrior, IntervalTruth, interval_model_collapsed, interval_model_full, simulate_interval
from model.prior import KnownGaussian, ScenePrior, log_prior
from model.render import log_likelihood, owner_map
from model.scene import Scene, empty_scene, num_objects, scene_from_lists, scene_to_sites, sites_to_scene
from model.scene_model import scene_model
from model.shapes import ObjectType, circle, ellipse, rectangle, square
from model.simulate import sample_scene, simulate_scene

__all__ = [
    "FlightDynamics", "FlightState", "IntervalPrior", "IntervalTruth", "KnownGaussian", "LandingCosts", "NormalInverseGamma",
    "ObjectType", "Pose", "Scene", "ScenePrior", "circle", "ellipse", "empty_scene", "frame_to_world",
    "interval_model_collapsed", "interval_model_full", "log_likelihood", "log_marginal_nig", "log_prior",
    "num_objects", "owner_map", "rectangle", "sample_scene", "scene_from_lists", "scene_model", "scene_to_sites",
    "simulate_flight", "simulate_interval", "simulate_scene", "sites_to_scene", "square", "world_to_frame",
]
