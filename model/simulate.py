"""Synthetic scenes like the report's Figure 4: objects drawn from a ``ScenePrior``, painted and noised.

A scene is a draw from the prior (report eq. 4), so simulated scenes as a population follow it:

    K ~ TruncPoisson(Lambda |B|_w, capacity);  per object: type m w.p. lambda_m / Lambda,
    centre with density w(x, y) / |B|_w (uniform within its pixel), size, size2, angle uniform on the
    type's ranges (size2 = size for one-size types), depth ~ U(0, 1).

Each object gets a flat colour ``c_j ~ U(colour_range)^Ch`` and the background one more; every pixel
shows its owner's colour (``model.render.owner_map``: the front-most covering object) plus
``N(0, noise_sd^2)`` noise, clipped to [0, 1]. With a ``KnownGaussian`` background prior the background
pixels are ``N(mean, sd^2)`` instead, as that prior says.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from model.prior import KnownGaussian, ScenePrior, type_table
from model.render import owner_map
from model.scene import Scene
from model.types import Array, Image, PRNGKey


class Appearance(NamedTuple):
    """Flat colours of a simulated scene.

    colours : (C, Ch) colour of each slot's object.
    background : (Ch,) background colour.
    """

    colours: Array
    background: Array


def sample_scene(key: PRNGKey, prior: ScenePrior, shape: tuple[int, int]) -> Scene:
    """Draw a scene from the prior (module docstring); active slots first."""
    prior.check_shape(shape)
    h, w = shape
    capacity = prior.capacity
    tab = {name: jnp.asarray(value) for name, value in type_table(prior).items()}
    k_count, k_kind, k_loc, k_jit, k_size, k_size2, k_angle, k_depth = jax.random.split(key, 8)
    log_count = jnp.asarray(prior.log_count_probabilities(shape), jnp.float32)
    count = jax.random.categorical(k_count, log_count)
    kind = jax.random.categorical(k_kind, jnp.log(jnp.asarray(prior.type_probabilities, jnp.float32)),
                                  shape=(capacity,)).astype(jnp.int32)
    if prior.intensity is None:
        x, y = (jax.random.uniform(k, (capacity,), maxval=float(n)) for k, n in zip(jax.random.split(k_loc), (w, h)))
    else:
        with np.errstate(divide="ignore"):
            log_w = jnp.asarray(np.log(prior.intensity.reshape(-1)), jnp.float32)
        cell = jax.random.categorical(k_loc, log_w, shape=(capacity,))
        offset = jax.random.uniform(k_jit, (capacity, 2))
        x = (cell % w).astype(jnp.float32) + offset[:, 0]
        y = (cell // w).astype(jnp.float32) + offset[:, 1]
        # Rounding must not put a point on the far edge of its pixel (outside the image at the border).
        x, y = jnp.minimum(x, jnp.nextafter(jnp.float32(w), 0)), jnp.minimum(y, jnp.nextafter(jnp.float32(h), 0))

    def uniform(k, lo, hi):
        return lo + (hi - lo) * jax.random.uniform(k, (capacity,))

    size = uniform(k_size, tab["size_lo"][kind], tab["size_hi"][kind])
    size2 = jnp.where(tab["has_size2"][kind], uniform(k_size2, tab["size2_lo"][kind], tab["size2_hi"][kind]), size)
    angle = uniform(k_angle, 0.0, tab["angle_period"][kind])
    angle = jnp.where(angle >= tab["angle_period"][kind], 0.0, angle)
    depth = jax.random.uniform(k_depth, (capacity,))
    return Scene(kind=kind, x=x, y=y, size=size, size2=size2, angle=angle, depth=depth,
                 active=jnp.arange(capacity) < count)


def sample_appearance(key: PRNGKey, capacity: int, channels: int = 1,
                      colour_range: tuple[float, float] = (0.05, 0.95)) -> Appearance:
    """Flat colours ``U(colour_range)`` per slot and channel, and one for the background."""
    k_obj, k_bg = jax.random.split(key)
    lo, hi = colour_range
    return Appearance(jax.random.uniform(k_obj, (capacity, channels), minval=lo, maxval=hi),
                      jax.random.uniform(k_bg, (channels,), minval=lo, maxval=hi))


def paint(key: PRNGKey, prior: ScenePrior, scene: Scene, appearance: Appearance, shape: tuple[int, int],
          noise_sd: float = 0.02) -> Image:
    """The image of ``scene``: owner colour plus Gaussian noise, clipped to [0, 1].

    Returns ``(H, W)`` for one channel, else ``(H, W, Ch)``.
    """
    owner = owner_map(prior, scene, shape)
    colours = jnp.concatenate([appearance.colours, appearance.background[None]], axis=0)
    channels = colours.shape[-1]
    noise = jax.random.normal(key, tuple(shape) + (channels,))
    is_background = (owner == scene.active.shape[0])[..., None]
    if isinstance(prior.background, KnownGaussian):
        bg = prior.background
        image = jnp.where(is_background, bg.mean + bg.sd * noise, colours[owner] + noise_sd * noise)
    else:
        image = colours[owner] + noise_sd * noise
    image = jnp.clip(image, 0.0, 1.0)
    return image[..., 0] if channels == 1 else image


def simulate_scene(key: PRNGKey, prior: ScenePrior, shape: tuple[int, int], noise_sd: float = 0.02,
                   channels: int = 1) -> tuple[Image, Scene]:
    """A prior scene and its noisy image: ``(image, scene)`` (see ``sample_scene``, ``paint``)."""
    k_scene, k_colour, k_noise = jax.random.split(key, 3)
    scene = sample_scene(k_scene, prior, shape)
    appearance = sample_appearance(k_colour, prior.capacity, channels)
    return paint(k_noise, prior, scene, appearance, shape, noise_sd), scene
