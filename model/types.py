"""Shape aliases used in signatures across skyscene.

``C`` is the slot capacity of a scene, ``H``/``W`` the image height/width, ``Ch`` the number of colour
channels (1 for grey). These are documentation aliases: JAX arrays carry no static shape type.
"""

from __future__ import annotations

from typing import Any

import jax

Array = jax.Array
PRNGKey = jax.Array
Scalar = Any  # a 0-d array or Python number
Image = jax.Array  # (H, W) grey or (H, W, Ch) colour, values in [0, 1]
Slots = jax.Array  # (C,) per-slot values
OwnerMap = jax.Array  # (H, W) int32: slot index of the visible object, or C for background
