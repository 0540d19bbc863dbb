"""A small planted flight shared by the path and object refit tests: two objects seen whole in every frame."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kernels import flight_filter as ff
from model.flight import Pose, paint_frame
from model.prior import ScenePrior
from model.scene import scene_from_lists
from model.shapes import circle, square
from model.simulate import Appearance

PRIOR = ScenePrior(types=(circle(rate=4e-4, radius=(3.0, 8.0)), square(rate=2.5e-4, half_side=(3.0, 6.0))), capacity=16)
SHAPE = (40, 48)
CAP = 16


def planted_flight(num_frames: int = 5, world=None):
    """``(config, frames (T, H, W), poses (T, 3), world)``: a square (half side 5) and a circle (radius 6)
    (or the two objects of ``world``, colours 0.85 and 0.2) moving 2 px per frame with a slow turn, noise sd
    0.02."""
    config = ff.FlightFilterConfig(prior=PRIOR, shape=SHAPE, capacity=CAP, max_visible=16)
    if world is None:
        world = scene_from_lists(CAP, [1, 0], [20.0, 30.0], [18.0, 22.0], [5.0, 6.0], angle=[0.3, 0.0],
                                 depth=[0.3, 0.6])
    colours = jnp.asarray([[0.85], [0.2]] + [[0.5]] * (CAP - 2), jnp.float32)
    appearance = Appearance(colours, jnp.asarray([0.5], jnp.float32))
    poses = np.array([[SHAPE[1] / 2 - 1.0 * t, SHAPE[0] / 2 + 0.5 * t, 0.01 * t] for t in range(num_frames)], np.float32)
    frames = np.stack([np.asarray(paint_frame(jax.random.PRNGKey(t), PRIOR, world, appearance, Pose(*p), SHAPE))
                       for t, p in enumerate(poses)])
    return config, frames, poses, world


def padded_frames(config: ff.FlightFilterConfig, frames: np.ndarray):
    """The frames padded as the filter and the final pass pad them."""
    return jax.vmap(lambda f: ff.pad_frame(config, f))(jnp.asarray(frames, jnp.float32))
