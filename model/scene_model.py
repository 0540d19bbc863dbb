"""The NumPyro model of a scene (report eqs. 3-4): the single source of truth for the density.

Sites (all values in the compacted slot order of ``model.scene.scene_to_sites``: slot ``i`` holds an
object iff ``i < num_objects``)::

    num_objects ~ Categorical(TruncPoisson(Lambda |B|_w) on 0..capacity)          report eq. 4
    plate "slots" (capacity), masked by i < num_objects:
        kind  ~ Categorical(lambda_m / Lambda)
        x ~ U(0, W),  y ~ U(0, H)
        size  ~ U(size_range[kind])
        size2 ~ U(size2_range[kind])      masked off for one-size types (their size2 is size)
        angle ~ U(0, angle_period[kind])  masked off for rotation-invariant types
        depth ~ U(0, 1)                   the occlusion key
    factor "intensity" = sum_j [log w(x_j, y_j) - log |B|_w + log(H W)]   (inhomogeneous prior only)
    factor "pixels"    = log p(image | scene)                               report eq. 3, collapsed
                         (raised to ``prior.likelihood_power``, 1 unless coarsened: model.render)

so ``numpyro.infer.util.log_density`` equals ``model.prior.log_prior + model.render.log_likelihood``
(the uniform location sites give ``-log(H W)``; the intensity factor turns that into the
inhomogeneous density). With ``image=None`` and ``shape=(H, W)`` the model is the prior alone, so
``numpyro.infer.Predictive`` draws prior scenes. Masked-off ``size2``/``angle`` values are ignored by
the density and by rendering (the model renders one-size types with ``size2 = size``); in prior
predictive draws they are arbitrary.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from numpyro import handlers

from model.prior import ScenePrior, log_location_density, type_table
from model.render import log_likelihood
from model.scene import Scene
from model.types import Image


def scene_model(image: Image | None, prior: ScenePrior, shape: tuple[int, int] | None = None) -> Scene:
    """Sample a scene from the prior and, given an image, weight it by the collapsed likelihood.

    Parameters
    ----------
    image : ``(H, W)`` grey or ``(H, W, Ch)`` colour image in [0, 1], or ``None`` for the prior alone.
    prior : the scene prior.
    shape : ``(H, W)``; required when ``image`` is ``None``, else must match the image if given.

    Returns the ``Scene`` (slots in site order). Raises ``ValueError`` naming the problem for a missing
    or inconsistent shape or an intensity map of the wrong shape.
    """
    if image is not None:
        if jnp.ndim(image) not in (2, 3):
            raise ValueError(f"image must be (H, W) or (H, W, Ch), got shape {jnp.shape(image)}")
        image_shape = tuple(int(s) for s in jnp.shape(image)[:2])
        if shape is not None and tuple(shape) != image_shape:
            raise ValueError(f"shape {tuple(shape)} does not match the image's {image_shape}")
        shape = image_shape
    elif shape is None:
        raise ValueError("shape: give the image shape (H, W) when image is None")
    shape = tuple(int(s) for s in shape)
    prior.check_shape(shape)
    h, w = shape
    capacity = prior.capacity
    tab = {name: jnp.asarray(value) for name, value in type_table(prior).items()}

    log_count = jnp.asarray(prior.log_count_probabilities(shape), jnp.float32)
    count = numpyro.sample("num_objects", dist.Categorical(logits=log_count))
    active = jnp.arange(capacity) < count
    with numpyro.plate("slots", capacity), handlers.mask(mask=active):
        kind = numpyro.sample("kind", dist.Categorical(probs=jnp.asarray(prior.type_probabilities, jnp.float32)))
        x = numpyro.sample("x", dist.Uniform(0.0, float(w)))
        y = numpyro.sample("y", dist.Uniform(0.0, float(h)))
        size = numpyro.sample("size", dist.Uniform(tab["size_lo"][kind], tab["size_hi"][kind]))
        has_size2 = tab["has_size2"][kind]
        with handlers.mask(mask=has_size2):
            size2 = numpyro.sample("size2", dist.Uniform(tab["size2_lo"][kind], tab["size2_hi"][kind]))
        period = tab["angle_period"][kind]
        with handlers.mask(mask=period > 0):
            # A rotation-invariant type's angle is irrelevant; any proper range keeps the site valid.
            angle = numpyro.sample("angle", dist.Uniform(0.0, jnp.where(period > 0, period, 2.0 * math.pi)))
        depth = numpyro.sample("depth", dist.Uniform(0.0, 1.0))
    scene = Scene(kind=kind, x=x, y=y, size=size, size2=jnp.where(has_size2, size2, size), angle=angle,
                  depth=depth, active=active)
    if prior.intensity is not None:
        log_w = log_location_density(prior, x, y, shape) + math.log(h * w)
        numpyro.factor("intensity", jnp.sum(jnp.where(active, log_w, 0.0)))
    if image is not None:
        numpyro.factor("pixels", log_likelihood(prior, scene, image))
    return scene
