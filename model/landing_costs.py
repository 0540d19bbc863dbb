"""What a crash landing costs: one number per kind of ground, declared beside the scene prior.

A controlled crash landing touches the ground over a disc; what it costs depends on what lies there
(report §1: "reason about which obstacles would be least costly to crash into"). The cost table is
declarative and lives in the same TOML file as the scene prior, as a ``[landing]`` table::

    [landing]
    background = 0.0      # open ground: the background component
    unknown = 4.0         # ground never observed (no frame has shown it)
    obstacle = 10.0       # any object type not named below
    [landing.types]       # per object type name (the prior's [[types]] kinds)
    circle = 3.0          # e.g. trees
    square = 10.0         # e.g. houses

Every value is a finite, non-negative number (a cost in arbitrary units; only differences and ratios
matter to the decision). A prior file without ``[landing]`` gets the defaults below.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from model.prior import ScenePrior


@dataclass(frozen=True)
class LandingCosts:
    """Cost of landing on each kind of ground (module docstring).

    Attributes
    ----------
    types : cost per object type name (``{"square": 10.0, "circle": 3.0}``, or ``(name, cost)`` pairs);
        types not named cost ``obstacle``. Stored as sorted ``(name, cost)`` pairs (hashable).
    obstacle : cost of an object of a type not named in ``types``.
    background : cost of observed open ground (the background component).
    unknown : cost of ground no frame has observed.
    """

    types: Mapping[str, float] | tuple[tuple[str, float], ...] = ()
    obstacle: float = 10.0
    background: float = 0.0
    unknown: float = 4.0

    def __post_init__(self) -> None:
        try:
            pairs = dict(self.types).items()
        except (TypeError, ValueError):
            raise ValueError("landing.types: expected a table of type name = cost") from None
        types = tuple(sorted((str(name), _cost(value, f"landing.types.{name}")) for name, value in pairs))
        object.__setattr__(self, "types", types)
        for name in ("obstacle", "background", "unknown"):
            object.__setattr__(self, name, _cost(getattr(self, name), f"landing.{name}"))

    def type_costs(self, prior: ScenePrior) -> np.ndarray:
        """``(M,)`` float32 cost of each of the prior's object types, in the prior's type order.

        Raises ``ValueError`` if ``types`` names a type the prior does not have (a typo would otherwise
        silently cost ``obstacle``)."""
        names = [t.name for t in prior.types]
        named = dict(self.types)
        unknown = sorted(set(named) - set(names))
        if unknown:
            raise ValueError(f"landing.types: {unknown} not among the prior's object types {names}")
        return np.array([named.get(n, self.obstacle) for n in names], np.float32)

    def level_table(self, prior: ScenePrior) -> np.ndarray:
        """``(M + 2,)`` float32: the type costs, then ``background``, then ``unknown`` (the order the
        landing decision indexes a pixel's class by)."""
        return np.concatenate([self.type_costs(prior), np.array([self.background, self.unknown], np.float32)])

    @classmethod
    def from_dict(cls, spec: Any) -> "LandingCosts":
        """Build from a parsed ``[landing]`` table (module docstring)."""
        if not isinstance(spec, dict):
            raise ValueError("landing: expected a table of settings")
        known = {"types", "obstacle", "background", "unknown"}
        extra = set(spec) - known
        if extra:
            raise ValueError(f"landing: unknown field(s) {sorted(extra)} (known: {sorted(known)})")
        return cls(**spec)

    @classmethod
    def from_toml(cls, path: str | Path) -> "LandingCosts":
        """The ``[landing]`` table of a prior TOML file (defaults when the file has none)."""
        path = Path(path)
        try:
            spec = tomllib.loads(path.read_text())
        except OSError as err:
            raise ValueError(f"prior file {str(path)!r}: {err.strerror or err}") from None
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"prior file {str(path)!r} is not valid TOML: {err}") from None
        return cls.from_dict(spec.get("landing", {}))


def _cost(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite cost >= 0, got {value!r}")
    return value
