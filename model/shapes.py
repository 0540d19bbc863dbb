"""The object dictionary: circles, squares, rectangles and ellipses, and how to add more.

An object type is a name, a parameter prior and an inside-test -- nothing else in skyscene needs to
change to add one. Every object has a centre ``(x, y)`` (pixel coordinates: ``x`` the column, ``y`` the
row, pixel ``(r, c)`` centred at ``(c + 0.5, r + 0.5)``), a ``size``, an optional second size ``size2``
and an ``angle``. A pixel belongs to an object when its centre ``p`` satisfies the type's inside-test at

    (u, v) = R(-angle) (p - centre),     R(a) = [[cos a, -sin a], [sin a, cos a]].

Parameter prior (report §2): ``size ~ U(size_range)``, ``size2 ~ U(size2_range)`` (types with one size
use ``size2 = size``), ``angle ~ U[0, angle_period)`` (the type's rotational symmetry: 0 for none at all,
pi/2 for a square, pi for a rectangle or an ellipse).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp

from model.types import Array

InsideTest = Callable[[Array, Array, Array, Array], Array]
SizeFunction = Callable[[Array, Array], Array]


@dataclass(frozen=True)
class ObjectType:
    """One entry of the dictionary.

    Attributes
    ----------
    name : the type's name in outputs (``"circle"``).
    rate : Poisson intensity per unit area (objects per pixel^2), report eq. 4's ``lambda_m``.
    size_range : ``(lo, hi)`` of the uniform prior on ``size``.
    size2_range : ``(lo, hi)`` for a second size, or ``None`` for one-size types (``size2 = size``).
    angle_period : the prior on ``angle`` is ``U[0, angle_period)``; 0 means rotation-invariant.
    inside : ``inside(u, v, size, size2) -> bool`` in the object's frame.
    circumradius : ``circumradius(size, size2)``, the radius of a disc around the centre holding the
        object (bounds the object's bounding box and the likelihood window).
    area : ``area(size, size2)`` in pixel^2 (the morph move keeps it).
    size_names : names of ``size`` / ``size2`` in outputs.
    """

    name: str
    rate: float
    size_range: tuple[float, float]
    size2_range: tuple[float, float] | None
    angle_period: float
    inside: InsideTest
    circumradius: SizeFunction
    area: SizeFunction
    size_names: tuple[str, str] = ("size", "size2")

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("object type name must be non-empty")
        if not (math.isfinite(self.rate) and self.rate >= 0):
            raise ValueError(f"{self.name}.rate must be a non-negative number, got {self.rate!r}")
        for field, rng in (("size_range", self.size_range), ("size2_range", self.size2_range)):
            if rng is None:
                continue
            lo, hi = rng
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{self.name}.{field} must be finite, got {rng!r}")
            if lo <= 0:
                raise ValueError(f"{self.name}.{field} minimum must be positive, got {lo!r}")
            if lo > hi:
                raise ValueError(f"{self.name}.{field} has min > max: {rng!r}")
        if not (math.isfinite(self.angle_period) and self.angle_period >= 0):
            raise ValueError(f"{self.name}.angle_period must be >= 0, got {self.angle_period!r}")

    @property
    def has_size2(self) -> bool:
        """Whether the type has a second, independent size parameter."""
        return self.size2_range is not None

    def max_circumradius(self) -> float:
        """Largest circumradius the prior allows (sizes at the top of their ranges)."""
        hi2 = self.size2_range[1] if self.size2_range is not None else self.size_range[1]
        # Static geometry: evaluate eagerly even when called while a jit trace is running.
        with jax.ensure_compile_time_eval():
            return float(self.circumradius(jnp.float32(self.size_range[1]), jnp.float32(hi2)))


def _inside_circle(u: Array, v: Array, size: Array, size2: Array) -> Array:
    return u * u + v * v <= size * size


def _inside_square(u: Array, v: Array, size: Array, size2: Array) -> Array:
    return jnp.maximum(jnp.abs(u), jnp.abs(v)) <= size


def _inside_rectangle(u: Array, v: Array, size: Array, size2: Array) -> Array:
    return (jnp.abs(u) <= size) & (jnp.abs(v) <= size2)


def _inside_ellipse(u: Array, v: Array, size: Array, size2: Array) -> Array:
    return (u / size) ** 2 + (v / size2) ** 2 <= 1.0


def circle(rate: float, radius: tuple[float, float]) -> ObjectType:
    """A disc: ``u^2 + v^2 <= radius^2``; rotation-invariant."""
    return ObjectType(
        name="circle", rate=float(rate), size_range=_pair(radius), size2_range=None, angle_period=0.0,
        inside=_inside_circle, circumradius=lambda s, s2: s, area=lambda s, s2: math.pi * s * s,
        size_names=("radius", "radius"),
    )


def square(rate: float, half_side: tuple[float, float]) -> ObjectType:
    """A rotated square: ``max(|u|, |v|) <= half_side``; angle in ``[0, pi/2)`` (90-degree symmetry)."""
    return ObjectType(
        name="square", rate=float(rate), size_range=_pair(half_side), size2_range=None,
        angle_period=math.pi / 2, inside=_inside_square, circumradius=lambda s, s2: s * math.sqrt(2.0),
        area=lambda s, s2: 4.0 * s * s, size_names=("half_side", "half_side"),
    )


def rectangle(rate: float, half_width: tuple[float, float], half_height: tuple[float, float]) -> ObjectType:
    """A rotated rectangle: ``|u| <= half_width and |v| <= half_height``; angle in ``[0, pi)``."""
    return ObjectType(
        name="rectangle", rate=float(rate), size_range=_pair(half_width), size2_range=_pair(half_height),
        angle_period=math.pi, inside=_inside_rectangle,
        circumradius=lambda s, s2: jnp.sqrt(s * s + s2 * s2), area=lambda s, s2: 4.0 * s * s2,
        size_names=("half_width", "half_height"),
    )


def ellipse(rate: float, radius_u: tuple[float, float], radius_v: tuple[float, float]) -> ObjectType:
    """A rotated ellipse: ``(u/radius_u)^2 + (v/radius_v)^2 <= 1``; angle in ``[0, pi)``."""
    return ObjectType(
        name="ellipse", rate=float(rate), size_range=_pair(radius_u), size2_range=_pair(radius_v),
        angle_period=math.pi, inside=_inside_ellipse, circumradius=lambda s, s2: jnp.maximum(s, s2),
        area=lambda s, s2: math.pi * s * s2, size_names=("radius_u", "radius_v"),
    )


def _pair(value: tuple[float, float]) -> tuple[float, float]:
    try:
        lo, hi = value
        return float(lo), float(hi)
    except (TypeError, ValueError):
        raise ValueError(f"a size range must be a pair (min, max), got {value!r}") from None


BUILTIN_TYPES: dict[str, Callable[..., ObjectType]] = {
    "circle": circle,
    "square": square,
    "rectangle": rectangle,
    "ellipse": ellipse,
}
