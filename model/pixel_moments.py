"""Pixel moments: a grid whose pixels each hold several observations, summarised by their moments.

A plain image observes one value ``y_i`` per pixel ``i``. A *moment grid* observes ``n_i >= 0`` values
``y_ij`` per pixel (a flight's frame pixels snapped to the world pixel that holds their centre,
``kernels.flight_mosaic.flight_moments``) and keeps only their sufficient statistics about a reference
``centre``:

    n_i,    a_i = sum_j (y_ij - centre),    b_i = sum_j (y_ij - centre)^2.

**Likelihood.** The scene model assigns every grid pixel to one component (its owner, ``model.render``);
let every observation of pixel ``i`` belong to pixel ``i``'s owner. The observations of a component ``c``
are then iid ``N(mu_c, s2_c)`` given its colour, and under the normal-inverse-gamma prior their marginal
depends on them only through

    N_c = sum_{i: owner(i) = c} n_i,   S_c = sum a_i,   Q_c = sum b_i,

so ``log p(y | scene) = sum_c log m(N_c, S_c, Q_c)`` (``model.appearance.log_marginal_nig``): exactly the
likelihood of all the observations, counted once each, under that assignment. The owner-map engines
(``model.render``'s full render, ``model.window``'s windows) sum ``(1, z, z^2)`` per pixel for an image;
for moments they sum ``(n, a, b)`` instead. An unseen pixel (``n = 0``) adds nothing to any component
(no fill value is needed: whoever owns it, the likelihood is the same). A moment grid of one observation
per pixel (``n = 1``, ``a = z``, ``b = z^2``) is the image itself, and its likelihood the image's.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from model.types import Array, Image


class PixelMoments(NamedTuple):
    """Per-pixel sufficient statistics of the observations of each pixel (module docstring).

    count : ``(H, W)`` float32 number of observations ``n_i``.
    s1 : ``(H, W, Ch)`` float32 ``sum (y - centre)``.
    s2 : ``(H, W, Ch)`` float32 ``sum (y - centre)^2``.
    """

    count: Array
    s1: Array
    s2: Array


Observation = Image | PixelMoments
"""What a scene likelihood reads: an image or a moment grid."""


def image_moments(image: Image, centre: float) -> PixelMoments:
    """The moments of a plain image (one observation per pixel) about ``centre``."""
    y = jnp.asarray(image, jnp.float32)
    z = (y[..., None] if y.ndim == 2 else y) - centre
    return PixelMoments(jnp.ones(z.shape[:2], jnp.float32), z, z * z)


def grid_shape(observation: Observation) -> tuple[int, int]:
    """``(H, W)`` of an image or a moment grid."""
    if isinstance(observation, PixelMoments):
        return tuple(int(s) for s in observation.count.shape)
    return tuple(int(s) for s in observation.shape[:2])
