"""A world mosaic of a flight's frames along a pose path: one image of everything the flight saw.

Given frames ``y_t`` ``(H, W[, Ch])`` and poses ``x_t = (x, y, heading)`` (DESIGN.md: frame point ``p``
sits at world point ``(x, y) + R(heading)(p - c)``), the mosaic is a grid of world pixels of unit side
whose corner is the integer world point ``(x0, y0)`` (the floor of the frames' footprints' corners):
world pixel ``(r, k)`` has its centre at ``w = (x0 + k + 1/2, y0 + r + 1/2)``. Frame ``t`` sees it when
``q_t(w) = c + R(-heading_t)(w - (x_t, y_t))`` lies in ``[0, W) x [0, H)``, and then contributes the
value of the frame pixel containing ``q_t(w)`` (nearest-centre sampling: no interpolation, so a noise-free
frame's values are reproduced exactly where the path is right). With ``n(w)`` the number of frames that
see ``w``,

    mosaic(w) = (1 / n(w)) sum_{t sees w} y_t(q_t(w)),        count(w) = n(w).

**Equal noise** (``equalise_noise``). Frame pixels carry independent noise of sd ``sigma``, so the mean
of ``n`` has sd ``sigma / sqrt(n)``: the mosaic's noise varies with the count, from the flight's
edges (1 frame) to its middle (30). The scene likelihood's collapsed appearance gives each object its
own variance, so a single-image detector explains a strip of higher noise with objects (measured on
session 13's saved final state of ``bench_flight``'s flight 3, with the flight filter's frame-0 kernel
chains as the detector: 36 detections for 12 true objects, most along the mosaic's top and bottom
edges; with equal noise 16).
``equalise_noise`` adds independent ``N(0, sigma^2 (1 - 1/n))`` to every seen pixel, so each has
variance ``sigma^2`` -- one frame's, the detector's design point -- and draws the unseen pixels from
``N(b, sigma^2)`` with ``b`` the seen pixels' median (the background of a sparse scene): no object is
needed to explain them. ``frame_noise_sd`` estimates ``sigma`` from the frames (the median absolute
deviation of horizontal neighbour differences, ``/ sqrt(2)``).

**Moment mosaic** (``flight_moments``). Instead of averaging, every frame pixel ``j`` of every frame is
sent to the world pixel ``w(j)`` that holds its centre's world point (``frame_to_world``; the grid's box
is the frames' footprint, so each lands on exactly one), and each world pixel keeps the count and the
sums of the values it received (``model.pixel_moments``): ``n(w)``, ``a(w) = sum (y_j - centre)``,
``b(w) = sum (y_j - centre)^2``. Every frame pixel is counted once, so a scene's likelihood of these
moments is the likelihood of ALL the frames' pixels under the assignment "frame pixel ``j`` belongs to
the owner of world pixel ``w(j)``" -- the all-frames likelihood of ``kernels.map_smoothing`` with each
frame pixel's centre moved to the centre of its world pixel (at most half a pixel along each axis).
Unlike the average it needs no noise model of the mosaic: a pixel seen once weighs one frame pixel, one
seen 30 times weighs 30, and an unseen pixel (``n = 0``) weighs nothing, whoever owns it.

**Homogeneous pixels** (``homogeneous_moments``). A world pixel on an object's edge receives frame pixels
from both sides of it (their centres lie anywhere in the pixel), so under any scene its observations mix
two colours, and the sharp likelihood of 10-30 observations per pixel then prefers extra objects that
take such pixels (measured at the true paths of the nine saved flights, ``experiments.mosaic_remap``).
Where all ``n`` observations of a pixel share one mean, their scatter ``W = b - a^2 / n`` is
``sigma^2 chi2_{n - 1}``; pixels whose ``W`` exceeds that distribution's ``1 - level`` quantile are made
unseen (``n = 0``). What is left is the likelihood of the frame pixels in homogeneous world pixels: a
subset of the data chosen by a within-pixel statistic (pure-noise pixels are dropped at rate ``level``).

What the mosaic is for: a data-driven *initialisation* of the final map (``experiments.mosaic_remap``).
It is a function of the frames and a pose path only, not a density; nothing that uses it as a start
needs it to be exact.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from model.flight import Pose, frame_pixel_world_points, world_to_frame
from model.pixel_moments import PixelMoments
from model.scene import Scene
from model.types import Array, PRNGKey


HOMOGENEITY_LEVEL = 1e-3
"""``homogeneous_moments``' test level: the share of pure-noise world pixels it drops."""


class Mosaic(NamedTuple):
    """A world mosaic (module docstring).

    image : ``(Hm, Wm[, Ch])`` float32 mean of the frame pixels landing on each world pixel (0 where unseen).
    count : ``(Hm, Wm)`` int32 number of frames that see each world pixel.
    origin : ``(x0, y0)``, the world point of the mosaic's top-left corner (integers).
    """

    image: np.ndarray
    count: np.ndarray
    origin: tuple[int, int]


def footprint_box(poses: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: integer world box (floor / ceil) holding every frame's four corners at
    ``poses`` ``(T, 3)`` for frames of ``shape = (H, W)``."""
    h, w = shape
    poses = np.asarray(poses, np.float64)
    cx, cy = np.array([0.0, w, w, 0.0]) - w / 2, np.array([0.0, 0.0, h, h]) - h / 2
    cos, sin = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    xs = poses[:, 0:1] + cos * cx - sin * cy
    ys = poses[:, 1:2] + sin * cx + cos * cy
    return (int(math.floor(xs.min())), int(math.floor(ys.min())), int(math.ceil(xs.max())), int(math.ceil(ys.max())))


def _checked_grid(name: str, frames: Array, poses: Array) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """``frames`` and ``poses`` as float32 NumPy arrays (shapes checked) and the world grid's footprint box."""
    frames = np.asarray(frames, np.float32)
    poses = np.asarray(poses, np.float32)
    if frames.ndim not in (3, 4) or poses.shape != (frames.shape[0], 3):
        raise ValueError(f"{name}: frames (T, H, W[, Ch]) and poses (T, 3), got {frames.shape} and {poses.shape}")
    return frames, poses, footprint_box(poses, (int(frames.shape[1]), int(frames.shape[2])))


def flight_mosaic(frames: Array, poses: Array) -> Mosaic:
    """The mosaic of ``frames`` ``(T, H, W[, Ch])`` along ``poses`` ``(T, 3)`` (module docstring)."""
    frames, poses, (x0, y0, x1, y1) = _checked_grid("flight_mosaic", frames, poses)
    image, count = _accumulate(jnp.asarray(frames), jnp.asarray(poses), x0, y0, x1 - x0, y1 - y0)
    return Mosaic(np.asarray(image), np.asarray(count), (x0, y0))


def _accumulate(frames: Array, poses: Array, x0: int, y0: int, width: int, height: int) -> tuple[Array, Array]:
    h, w = int(frames.shape[1]), int(frames.shape[2])
    gx, gy = jnp.meshgrid(jnp.arange(width, dtype=jnp.float32) + (x0 + 0.5),
                          jnp.arange(height, dtype=jnp.float32) + (y0 + 0.5))

    def one(frame: Array, pose: Array) -> tuple[Array, Array]:
        fx, fy = world_to_frame(Pose(pose[0], pose[1], pose[2]), (h, w), gx, gy)
        col, row = jnp.floor(fx).astype(jnp.int32), jnp.floor(fy).astype(jnp.int32)
        seen = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        value = frame[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)]
        mask = seen if frame.ndim == 2 else seen[..., None]
        return jnp.where(mask, value, 0.0), seen.astype(jnp.int32)

    def add(carry, item):
        total, count = carry
        value, seen = one(*item)
        return (total + value, count + seen), None

    total0 = jnp.zeros((height, width) + tuple(frames.shape[3:]), jnp.float32)
    (total, count), _ = jax.lax.scan(add, (total0, jnp.zeros((height, width), jnp.int32)), (frames, poses))
    denominator = jnp.maximum(count, 1).astype(jnp.float32)
    return total / (denominator if frames.ndim == 3 else denominator[..., None]), count


def flight_moments(frames: Array, poses: Array, centre: float) -> tuple[PixelMoments, tuple[int, int]]:
    """The moment mosaic (module docstring) of ``frames`` ``(T, H, W[, Ch])`` along ``poses`` ``(T, 3)``, its
    sums about ``centre``: ``(moments, origin)``, ``origin`` as in ``Mosaic``."""
    frames, poses, (x0, y0, x1, y1) = _checked_grid("flight_moments", frames, poses)
    moments = _scatter_moments(jnp.asarray(frames), jnp.asarray(poses), x0, y0, x1 - x0, y1 - y0, float(centre))
    return PixelMoments(*(np.asarray(a) for a in moments)), (x0, y0)


def _scatter_moments(frames: Array, poses: Array, x0: int, y0: int, width: int, height: int,
                     centre: float) -> tuple[Array, Array, Array]:
    h, w = int(frames.shape[1]), int(frames.shape[2])
    z = (frames[..., None] if frames.ndim == 3 else frames) - centre  # (T, H, W, Ch)
    cells = height * width

    def world_cell(pose: Array) -> Array:
        wx, wy = frame_pixel_world_points(Pose(pose[0], pose[1], pose[2]), (h, w))
        col = jnp.clip(jnp.floor(wx).astype(jnp.int32) - x0, 0, width - 1)
        row = jnp.clip(jnp.floor(wy).astype(jnp.int32) - y0, 0, height - 1)
        return (row * width + col).reshape(-1)

    cell = jax.vmap(world_cell)(poses).reshape(-1)
    flat = z.reshape(cell.shape[0], -1)
    count = jax.ops.segment_sum(jnp.ones_like(cell, jnp.float32), cell, num_segments=cells)
    s1 = jax.ops.segment_sum(flat, cell, num_segments=cells)
    s2 = jax.ops.segment_sum(flat * flat, cell, num_segments=cells)
    ch = flat.shape[-1]
    return count.reshape(height, width), s1.reshape(height, width, ch), s2.reshape(height, width, ch)


def homogeneous_moments(moments: PixelMoments, noise_sd: float, level: float = HOMOGENEITY_LEVEL) -> PixelMoments:
    """``moments`` with every world pixel whose observations fail the homogeneity test made unseen
    (module docstring): kept where ``n <= 1`` or ``W = sum_ch (b - a^2 / n) <= noise_sd^2 chi2_{Ch (n - 1)}(1 -
    level)``, the chi-square quantile of ``W / noise_sd^2`` when all ``n`` share one mean."""
    from scipy.stats import chi2

    count = np.asarray(moments.count, np.float64)
    s1, s2 = np.asarray(moments.s1, np.float64), np.asarray(moments.s2, np.float64)
    channels = s1.shape[-1]
    scatter = np.sum(s2 - s1 * s1 / np.maximum(count, 1.0)[..., None], axis=-1)
    dof = channels * np.maximum(count - 1.0, 1.0)
    keep = (count <= 1.0) | (scatter <= noise_sd ** 2 * chi2.ppf(1.0 - level, dof))
    return PixelMoments(np.where(keep, moments.count, 0.0).astype(np.float32),
                        np.where(keep[..., None], moments.s1, 0.0).astype(np.float32),
                        np.where(keep[..., None], moments.s2, 0.0).astype(np.float32))


def frame_noise_sd(frames: Array) -> float:
    """Robust estimate of the frames' pixel noise sd: ``1.4826 MAD(d) / sqrt(2)`` over all horizontal
    neighbour differences ``d`` (edges are few, so the median ignores them)."""
    d = np.diff(np.asarray(frames, np.float64), axis=2).reshape(-1)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def equalise_noise(key: PRNGKey, mosaic: Mosaic, noise_sd: float) -> np.ndarray:
    """The mosaic image with noise of variance ``noise_sd^2`` at every pixel (module docstring): seen pixels
    plus ``N(0, noise_sd^2 (1 - 1/n))``, unseen ones ``N(median of the seen, noise_sd^2)``."""
    image = np.asarray(mosaic.image, np.float32)
    count = np.asarray(mosaic.count)
    seen = count > 0
    if not seen.any():
        raise ValueError("equalise_noise: the mosaic has no seen pixel")
    z = np.asarray(jax.random.normal(key, image.shape), np.float32)
    background = np.median(image[seen], axis=0)
    extra = noise_sd * np.sqrt(1.0 - 1.0 / np.maximum(count, 1))
    if image.ndim == 3:
        seen, extra = seen[..., None], extra[..., None]
    return np.where(seen, image + extra * z, background + noise_sd * z).astype(np.float32)


def mosaic_scene_to_world(scene: Scene, origin: tuple[int, int]) -> Scene:
    """A scene in the mosaic's pixel coordinates moved into world coordinates: ``(x, y) + origin`` (a
    translation: sizes, angles, types and depths unchanged)."""
    return scene._replace(x=scene.x + jnp.float32(origin[0]), y=scene.y + jnp.float32(origin[1]))
