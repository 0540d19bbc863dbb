"""The declarative scene prior (report §2, eq. 4) and its log density.

A user describes what a scene may hold with small immutable dataclasses::

    ScenePrior(types=(circle(rate=2e-4, radius=(3, 15)), square(rate=1e-4, half_side=(3, 12))),
               appearance=NormalInverseGamma(), capacity=64)

or the same in a TOML file (``ScenePrior.from_toml``). Objects of type ``m`` form a Poisson process with
intensity ``lambda_m w(x, y)`` over the image ``B`` (``w = 1`` unless an ``intensity`` map is given), so

    K = sum_m N_m ~ Poisson(Lambda |B|_w)  truncated at ``capacity``,   Lambda = sum_m lambda_m,
    each object independently: type m w.p. lambda_m / Lambda, centre with density w(x, y) / |B|_w,
    size, size2, angle uniform on the type's ranges, depth ~ U(0, 1),

with ``|B|_w = sum over pixels of w``. The log density of a scene (as the ordered tuple of its active
objects; exchangeable, so the slot order does not matter) is

    log p = log TruncPoisson(K; Lambda |B|_w, capacity)
            + sum_j [log(lambda_{d_j} / Lambda) + log w(x_j, y_j) - log |B|_w + log p_{d_j}(size, size2, angle)].

This is exactly what ``scene_model``'s sample sites give to ``numpyro.infer.util.log_density``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from model.appearance import NormalInverseGamma
from model.scene import Scene, num_objects
from model.shapes import BUILTIN_TYPES, ObjectType
from model.types import Array


@dataclass(frozen=True)
class KnownGaussian:
    """A background whose pixels are iid ``N(mean, sd^2)`` with known parameters (report §4.1)."""

    mean: float = 0.5
    sd: float = 0.1

    def __post_init__(self) -> None:
        if not math.isfinite(self.mean):
            raise ValueError(f"KnownGaussian.mean must be finite, got {self.mean!r}")
        if not (math.isfinite(self.sd) and self.sd > 0):
            raise ValueError(f"KnownGaussian.sd must be positive, got {self.sd!r}")


BackgroundModel = NormalInverseGamma | KnownGaussian


# A prior is static structure (no leaves): it may travel through traced arguments, e.g. numpyro's
# MCMC(jit_model_args=True), and is hashed by identity (eq=False).
@jax.tree_util.register_static
@dataclass(frozen=True, eq=False)
class ScenePrior:
    """Everything the model assumes about a scene before seeing it.

    Attributes
    ----------
    types : the object dictionary (``circle(...)``, ``square(...)``, ...), at least one type.
    appearance : NIG prior of each object's pixel mean and variance (one independent NIG per channel
        for colour images: the channels of an object's colour are a priori independent, and a per-channel
        NIG keeps the marginal closed-form and cheap where a normal-inverse-Wishart would need a
        determinant per object per move for little gain on 3 channels).
    background : ``NormalInverseGamma`` (collapsed, like an object) or ``KnownGaussian``.
    capacity : number of object slots; the count prior is truncated there.
    intensity : optional relative intensity map ``w`` of shape ``(H, W)``, non-negative, not all zero.
    centre : reference value for the float32 sufficient statistics.
    likelihood_power : ``beta`` in (0, 1], the power of the pixel likelihood (``model.render``): the
        posterior is ``p(scene) p(y | scene)^beta`` (a coarsened / power posterior, Miller & Dunson 2019),
        for images whose residuals are spatially correlated, where the iid pixel likelihood counts each
        patch of ``1 / beta`` correlated pixels as that many independent ones. 1: the exact likelihood.
    background_tile : side ``s`` (pixels) of the background tiles; 0 (the default): one background for
        the whole image. With ``s > 0`` the image is cut into a fixed grid of ``s x s`` tiles (tile
        ``(r // s, c // s)`` holds pixel ``(r, c)``; the last row and column of tiles may be smaller) and
        the background pixels of each tile are their own component with the ``background`` prior, so
        a slowly varying background is fitted by a piecewise-constant mean and variance
        (``model.render.background_tiles``). TOML: ``tile_size`` in the ``[background]`` table.
    """

    types: tuple[ObjectType, ...]
    appearance: NormalInverseGamma = field(default_factory=NormalInverseGamma)
    background: BackgroundModel = field(default_factory=NormalInverseGamma)
    capacity: int = 64
    intensity: np.ndarray | None = None
    centre: float = 0.5
    likelihood_power: float = 1.0
    background_tile: int = 0

    def __post_init__(self) -> None:
        types = tuple(self.types)
        object.__setattr__(self, "types", types)
        if not types:
            raise ValueError("types: the prior needs at least one object type")
        if not all(isinstance(t, ObjectType) for t in types):
            raise ValueError("types: every entry must be an ObjectType (use circle(...), square(...), ...)")
        names = [t.name for t in types]
        if len(set(names)) != len(names):
            raise ValueError(f"types: duplicate type names {names}")
        if not isinstance(self.capacity, (int, np.integer)) or isinstance(self.capacity, bool) or self.capacity < 1:
            raise ValueError(f"capacity must be an integer >= 1, got {self.capacity!r}")
        if not isinstance(self.appearance, NormalInverseGamma):
            raise ValueError("appearance must be a NormalInverseGamma")
        if not isinstance(self.background, (NormalInverseGamma, KnownGaussian)):
            raise ValueError("background must be a NormalInverseGamma or a KnownGaussian")
        power = self.likelihood_power
        if not (isinstance(power, (int, float, np.floating)) and not isinstance(power, bool)
                and math.isfinite(power) and 0.0 < power <= 1.0):
            raise ValueError(f"likelihood_power must be a number in (0, 1], got {power!r}")
        object.__setattr__(self, "likelihood_power", float(power))
        tile = self.background_tile
        if not isinstance(tile, (int, np.integer)) or isinstance(tile, bool) or tile < 0:
            raise ValueError(f"background tile_size must be an integer >= 0 (0: one background), got {tile!r}")
        object.__setattr__(self, "background_tile", int(tile))
        if self.intensity is not None:
            w = np.asarray(self.intensity, dtype=np.float64)
            if w.ndim != 2 or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
                raise ValueError("intensity must be a finite, non-negative 2-D map that is not all zero")
            object.__setattr__(self, "intensity", w)

    # -- derived quantities ------------------------------------------------------------------------
    @property
    def num_types(self) -> int:
        """``M``, the number of object types."""
        return len(self.types)

    @property
    def rates(self) -> np.ndarray:
        """``lambda_m`` per type, objects per pixel^2."""
        return np.array([t.rate for t in self.types], dtype=np.float64)

    @property
    def total_rate(self) -> float:
        """``Lambda = sum_m lambda_m``."""
        return float(self.rates.sum())

    @property
    def type_probabilities(self) -> np.ndarray:
        """``lambda_m / Lambda`` (uniform when every rate is 0)."""
        r = self.rates
        return r / r.sum() if r.sum() > 0 else np.full(len(r), 1.0 / len(r))

    def max_circumradius(self) -> float:
        """The largest circumradius any object the prior allows can have."""
        return max(t.max_circumradius() for t in self.types)

    def check_shape(self, shape: tuple[int, int]) -> None:
        """Raise ``ValueError`` if the prior cannot describe an image of ``shape = (H, W)``."""
        if len(shape) != 2 or shape[0] < 1 or shape[1] < 1:
            raise ValueError(f"image shape must be (H, W) with H, W >= 1, got {shape!r}")
        if self.intensity is not None and self.intensity.shape != tuple(shape):
            raise ValueError(f"intensity has shape {self.intensity.shape}, but the image is {tuple(shape)}")

    def area(self, shape: tuple[int, int]) -> float:
        """``|B|_w``: the (intensity-weighted) area of the image in pixel^2."""
        self.check_shape(shape)
        return float(self.intensity.sum()) if self.intensity is not None else float(shape[0] * shape[1])

    def expected_count(self, shape: tuple[int, int]) -> float:
        """``Lambda |B|_w``, the untruncated Poisson mean of the number of objects."""
        return self.total_rate * self.area(shape)

    def log_count_probabilities(self, shape: tuple[int, int]) -> np.ndarray:
        """``log P(K = k)``, ``k = 0..capacity``, of the Poisson count truncated at ``capacity``."""
        mean = self.expected_count(shape)
        k = np.arange(self.capacity + 1)
        if mean == 0:
            logp = np.where(k == 0, 0.0, -np.inf)
        else:
            from scipy.special import gammaln as np_gammaln, logsumexp

            logp = k * math.log(mean) - mean - np_gammaln(k + 1)
            logp = logp - logsumexp(logp)
        return logp

    # -- alternative constructors ------------------------------------------------------------------
    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> "ScenePrior":
        """Build from a parsed TOML/JSON mapping (see ``from_toml`` for the format)."""
        if not isinstance(spec, dict):
            raise ValueError("prior: expected a table of settings")
        known = {"types", "appearance", "background", "capacity", "intensity", "centre", "likelihood_power",
                 "costs", "landing"}
        unknown = set(spec) - known
        if unknown:
            raise ValueError(f"prior: unknown field(s) {sorted(unknown)}")
        raw_types = spec.get("types")
        if not isinstance(raw_types, list) or not raw_types:
            raise ValueError("types: the prior needs a non-empty [[types]] list")
        types = []
        for i, entry in enumerate(raw_types):
            if not isinstance(entry, dict) or "kind" not in entry:
                raise ValueError(f"types[{i}]: each type needs a 'kind' (one of {sorted(BUILTIN_TYPES)})")
            entry = dict(entry)
            kind = entry.pop("kind")
            if kind not in BUILTIN_TYPES:
                raise ValueError(f"types[{i}].kind: unknown type {kind!r} (known: {sorted(BUILTIN_TYPES)})")
            try:
                types.append(BUILTIN_TYPES[kind](**entry))
            except TypeError as err:
                raise ValueError(f"types[{i}] ({kind}): {err}") from None
        kwargs: dict[str, Any] = {"types": tuple(types)}
        if "appearance" in spec:
            kwargs["appearance"] = _build(NormalInverseGamma, spec["appearance"], "appearance")
        if "background" in spec:
            if not isinstance(spec["background"], dict):
                raise ValueError("background: expected a table of settings")
            bg = dict(spec["background"])
            model = bg.pop("model", "nig")
            if "tile_size" in bg:
                kwargs["background_tile"] = bg.pop("tile_size")
            if model == "nig":
                kwargs["background"] = _build(NormalInverseGamma, bg, "background")
            elif model == "known":
                kwargs["background"] = _build(KnownGaussian, bg, "background")
            else:
                raise ValueError(f"background.model must be 'nig' or 'known', got {model!r}")
        if "capacity" in spec:
            kwargs["capacity"] = spec["capacity"]
        if "centre" in spec:
            kwargs["centre"] = float(spec["centre"])
        if "likelihood_power" in spec:
            kwargs["likelihood_power"] = spec["likelihood_power"]
        if "intensity" in spec:
            kwargs["intensity"] = np.asarray(spec["intensity"], dtype=np.float64)
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path: str | Path) -> "ScenePrior":
        """Load a prior from a TOML file::

            capacity = 64
            likelihood_power = 1.0   # optional, in (0, 1]: a power (coarsened) likelihood
            [[types]]
            kind = "circle"
            rate = 2e-4
            radius = [3, 15]
            [[types]]
            kind = "square"
            rate = 1e-4
            half_side = [3, 12]
            [appearance]            # NormalInverseGamma fields
            mean = 0.5
            kappa = 0.05
            [background]
            model = "known"          # or "nig" (then NormalInverseGamma fields)
            mean = 0.2
            sd = 0.05
            tile_size = 48           # optional: background tiles of 48 x 48 pixels (0: one background)

        A ``[landing]`` table (crash-landing costs) may sit in the same file; it is read by
        ``model.landing_costs.LandingCosts.from_toml``, not here.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise ValueError(f"prior file {str(path)!r}: {err.strerror or err}") from None
        try:
            spec = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"prior file {str(path)!r} is not valid TOML: {err}") from None
        return cls.from_dict(spec)


def _build(cls, spec: Any, name: str):
    if not isinstance(spec, dict):
        raise ValueError(f"{name}: expected a table of settings")
    try:
        return cls(**{k: float(v) for k, v in spec.items()})
    except TypeError as err:
        raise ValueError(f"{name}: {err}") from None
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None


# -- per-type parameter tables (static NumPy, safe to close over under jit) ---------------------------
def type_table(prior: ScenePrior) -> dict[str, np.ndarray]:
    """Per-type arrays: size ranges, second-size ranges (equal to the first for one-size types),
    whether the type has a second size, angle periods, and log type probabilities."""
    types = prior.types
    s2 = [t.size2_range if t.size2_range is not None else t.size_range for t in types]
    with np.errstate(divide="ignore"):
        log_type = np.log(prior.type_probabilities)
    return {
        "size_lo": np.array([t.size_range[0] for t in types], np.float32),
        "size_hi": np.array([t.size_range[1] for t in types], np.float32),
        "size2_lo": np.array([r[0] for r in s2], np.float32),
        "size2_hi": np.array([r[1] for r in s2], np.float32),
        "has_size2": np.array([t.has_size2 for t in types], bool),
        "angle_period": np.array([t.angle_period for t in types], np.float32),
        "log_type_prob": log_type.astype(np.float32),
    }


def inside(prior: ScenePrior, kind: Array, u: Array, v: Array, size: Array, size2: Array) -> Array:
    """The inside-test of type ``kind`` at object-frame points ``(u, v)`` (broadcasting)."""
    # A chain of elementwise selects (not a gather over stacked tests) so XLA fuses it with the tests.
    hit = prior.types[0].inside(u, v, size, size2)
    for m, t in enumerate(prior.types[1:], start=1):
        hit = jnp.where(kind == m, t.inside(u, v, size, size2), hit)
    return hit


def circumradius(prior: ScenePrior, kind: Array, size: Array, size2: Array) -> Array:
    """Per-object circumradius (the bounding disc of the object)."""
    radii = jnp.stack(jnp.broadcast_arrays(*[jnp.asarray(t.circumradius(size, size2), jnp.float32)
                                              for t in prior.types]))
    return jnp.take_along_axis(radii, jnp.broadcast_to(kind, radii.shape[1:])[None], axis=0)[0]


def object_area(prior: ScenePrior, kind: Array, size: Array, size2: Array) -> Array:
    """Per-object area in pixel^2."""
    areas = jnp.stack(jnp.broadcast_arrays(*[jnp.asarray(t.area(size, size2), jnp.float32) for t in prior.types]))
    return jnp.take_along_axis(areas, jnp.broadcast_to(kind, areas.shape[1:])[None], axis=0)[0]


def log_object_density(prior: ScenePrior, scene: Scene, shape: tuple[int, int]) -> Array:
    """Per-slot ``log f(nu_j)``: type probability, location, size/size2/angle, depth (0 for free slots)."""
    tab = type_table(prior)
    k = scene.kind
    lp = jnp.asarray(tab["log_type_prob"])[k]
    lp = lp + _log_uniform_ranges(scene.size, jnp.asarray(tab["size_lo"])[k], jnp.asarray(tab["size_hi"])[k])
    lp = lp + jnp.where(jnp.asarray(tab["has_size2"])[k],
                        _log_uniform_ranges(scene.size2, jnp.asarray(tab["size2_lo"])[k], jnp.asarray(tab["size2_hi"])[k]),
                        0.0)
    period = jnp.asarray(tab["angle_period"])[k]
    angle_ok = (scene.angle >= 0) & (scene.angle < period)
    lp = lp + jnp.where(period > 0, jnp.where(angle_ok, -jnp.log(jnp.where(period > 0, period, 1.0)), -jnp.inf), 0.0)
    lp = lp + jnp.where((scene.depth >= 0) & (scene.depth < 1), 0.0, -jnp.inf)
    lp = lp + log_location_density(prior, scene.x, scene.y, shape)
    return jnp.where(scene.active, lp, 0.0)


def log_location_density(prior: ScenePrior, x: Array, y: Array, shape: tuple[int, int]) -> Array:
    """``log w(x, y) - log |B|_w`` for centres in the image, ``-inf`` outside."""
    h, w = shape
    in_image = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    if prior.intensity is None:
        return jnp.where(in_image, -math.log(h * w), -jnp.inf)
    with np.errstate(divide="ignore"):
        log_w = jnp.asarray(np.log(prior.intensity / prior.intensity.sum()), jnp.float32)
    col = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, w - 1)
    row = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, h - 1)
    return jnp.where(in_image, log_w[row, col], -jnp.inf)


def _log_uniform_ranges(value: Array, lo: Array, hi: Array) -> Array:
    width = hi - lo
    ok = (value >= lo) & (value <= hi)
    return jnp.where(ok, -jnp.log(jnp.where(width > 0, width, 1.0)), -jnp.inf)


def log_prior(prior: ScenePrior, scene: Scene, shape: tuple[int, int]) -> Array:
    """``log p(scene)``: the truncated Poisson count plus each active object's density (module docstring)."""
    log_count = jnp.asarray(prior.log_count_probabilities(shape), jnp.float32)
    return log_count[num_objects(scene)] + jnp.sum(log_object_density(prior, scene, shape))
