"""skyscene's model: what the world is. Object types, priors, appearance, likelihood, rendering.

Nothing here knows about inference (``kernels`` imports ``model``, never the reverse).
"""

from model.appearance import NormalInverseGamma, log_marginal_nig
from model.prior import KnownGaussian, ScenePrior, log_prior
from model.render import log_likelihood, owner_map
from model.scene import Scene, empty_scene, num_objects, scene_from_lists
from model.shapes import ObjectType, circle, ellipse, rectangle, square

__all__ = [
    "KnownGaussian", "NormalInverseGamma", "ObjectType", "Scene", "ScenePrior", "circle", "ellipse",
    "empty_scene", "log_likelihood", "log_marginal_nig", "log_prior", "num_objects", "owner_map",
    "rectangle", "scene_from_lists", "square",
]
