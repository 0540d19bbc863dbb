"""Flight: a static world of objects seen from a moving aircraft, frame by frame.

Frames and poses (DESIGN.md "Flight frames and poses")
------------------------------------------------------
World coordinates are frame 0's pixel coordinates. A pose ``(x, y, heading)`` places a ``W x H`` frame:
frame pixel point ``p`` (centre ``c = (W/2, H/2)``) sits at the world point

    w = (x, y) + R(heading) (p - c),        R(a) = [[cos a, -sin a], [sin a, cos a]],

so frame 0's pose is ``(W/2, H/2, 0)`` and the inverse map is ``p = c + R(-heading) (w - (x, y))``.
A frame is rendered by sending its pixel centres to world points and asking the world scene which
object covers each (``model.render.coverage`` / ``owner_from_coverage``: the same inside-tests and
occlusion order as a single image).

Motion model (constant velocity with noise)
-------------------------------------------
The aircraft state is the pose plus a world-frame velocity ``(vx, vy)`` (pixels per frame) and a turn
rate ``omega`` (radians per frame). One frame later

    v' = v + sigma_v eps_v,        omega' = omega + sigma_omega eps_omega,
    (x', y') = (x, y) + v' + sigma_p eps_p,      heading' = heading + omega' + sigma_h eps_h,

all ``eps`` independent ``N(0, 1)``: a discretised constant-velocity (and constant-turn-rate) model
whose velocity and turn rate drift as random walks. ``log_motion_density`` is this Gaussian's density.

Simulated flights
-----------------
``simulate_flight`` starts at ``(W/2, H/2, 0)`` with a speed ``U(speed_range)`` in a uniform direction
and a turn rate ``N(0, turn_sd^2)``, runs the motion model for ``T`` frames, draws a static world from the
scene prior (homogeneous Poisson, ``model.simulate.sample_scene``) over the box the frames sweep (with a
margin for objects overlapping its edge), gives every object a flat colour, and renders each frame with
``N(0, noise_sd^2)`` pixel noise (clipped to [0, 1]).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from model.prior import KnownGaussian, ScenePrior
from model.render import coverage, owner_from_coverage, pixel_centres
from model.scene import Scene
from model.simulate import Appearance, sample_appearance, sample_scene
from model.types import Array, Image, OwnerMap, PRNGKey


class Pose(NamedTuple):
    """Where a frame sits in the world: centre ``(x, y)`` in world pixels, ``heading`` in radians."""

    x: Array
    y: Array
    heading: Array


class FlightState(NamedTuple):
    """The aircraft's motion state.

    pose : the current ``Pose``.
    vx, vy : world-frame velocity in pixels per frame.
    omega : turn rate in radians per frame.
    """

    pose: Pose
    vx: Array
    vy: Array
    omega: Array


@dataclass(frozen=True)
class FlightDynamics:
    """Noise scales of the constant-velocity motion model (module docstring), per frame.

    position_sd : ``sigma_p``, pixels.      heading_sd : ``sigma_h``, radians.
    velocity_sd : ``sigma_v``, pixels/frame. turn_sd : ``sigma_omega``, radians/frame.
    """

    position_sd: float = 0.05
    heading_sd: float = 0.001
    velocity_sd: float = 0.05
    turn_sd: float = 0.0005

    def __post_init__(self) -> None:
        for name in ("position_sd", "heading_sd", "velocity_sd", "turn_sd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"FlightDynamics.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Flight:
    """A simulated flight (NumPy arrays; float64 poses).

    frames : (T, H, W) float32 images in [0, 1].
    poses : (T, 3) ``(x, y, heading)`` of every frame.
    velocities : (T, 3) ``(vx, vy, omega)`` after each frame's motion step.
    world : the static world ``Scene`` (world coordinates, active slots first).
    appearance : the objects' and background's flat colours.
    world_box : ``(x0, y0, x1, y1)``, the region the world's objects were drawn over.
    """

    frames: np.ndarray
    poses: np.ndarray
    velocities: np.ndarray
    world: Scene
    appearance: Appearance
    world_box: tuple[float, float, float, float]


def initial_pose(shape: tuple[int, int]) -> Pose:
    """Frame 0's pose ``(W/2, H/2, 0)`` for frames of ``shape = (H, W)``."""
    h, w = shape
    return Pose(jnp.float32(w / 2), jnp.float32(h / 2), jnp.float32(0.0))


def frame_to_world(pose: Pose, shape: tuple[int, int], px: Array, py: Array) -> tuple[Array, Array]:
    """World points ``(x, y) + R(heading)(p - c)`` of frame points ``p = (px, py)`` (broadcasting)."""
    h, w = shape
    ch, sh = jnp.cos(pose.heading), jnp.sin(pose.heading)
    dx, dy = px - w / 2, py - h / 2
    return pose.x + ch * dx - sh * dy, pose.y + sh * dx + ch * dy


def frame_outline(pose: tuple[float, float, float], shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The frame's border in world coordinates for plotting: its corners ``(0,0), (W,0), (W,H), (0,H)``
    mapped by ``frame_to_world``, closed (5 points), as NumPy arrays."""
    h, w = shape
    px = np.array([0.0, w, w, 0.0, 0.0])
    py = np.array([0.0, 0.0, h, h, 0.0])
    wx, wy = frame_to_world(Pose(*(float(v) for v in pose)), shape, px, py)
    return np.asarray(wx, np.float64), np.asarray(wy, np.float64)


def world_to_frame(pose: Pose, shape: tuple[int, int], wx: Array, wy: Array) -> tuple[Array, Array]:
    """Frame points ``c + R(-heading)(w - (x, y))`` of world points ``(wx, wy)`` (inverse of
    ``frame_to_world``)."""
    h, w = shape
    ch, sh = jnp.cos(pose.heading), jnp.sin(pose.heading)
    dx, dy = wx - pose.x, wy - pose.y
    return w / 2 + ch * dx + sh * dy, h / 2 - sh * dx + ch * dy


def frame_pixel_world_points(pose: Pose, shape: tuple[int, int]) -> tuple[Array, Array]:
    """``(H, W)`` world coordinates of the centres of every pixel of a frame at ``pose``."""
    px, py = pixel_centres(shape)
    px, py = jnp.broadcast_arrays(px, py)
    return frame_to_world(pose, shape, px, py)


def frame_owner_map(prior: ScenePrior, world: Scene, pose: Pose, shape: tuple[int, int]) -> OwnerMap:
    """``(H, W)`` owner of each frame pixel: the front-most world object covering the pixel centre's
    world point, or ``capacity`` (background)."""
    wx, wy = frame_pixel_world_points(pose, shape)
    return owner_from_coverage(coverage(prior, world, wx, wy), world.depth)


def in_frame(pose: Pose, shape: tuple[int, int], wx: Array, wy: Array) -> Array:
    """Whether world points ``(wx, wy)`` fall inside the frame at ``pose`` (``0 <= p < (W, H)``)."""
    h, w = shape
    fx, fy = world_to_frame(pose, shape, wx, wy)
    return (fx >= 0) & (fx < w) & (fy >= 0) & (fy < h)


def newly_visible_pixels(previous: Pose, pose: Pose, shape: tuple[int, int]) -> Array:
    """``(H, W)`` bool: frame pixels at ``pose`` whose centre's world point the previous frame did not see
    (the region a filter must explore afresh, report §3.2)."""
    wx, wy = frame_pixel_world_points(pose, shape)
    return ~in_frame(previous, shape, wx, wy)


def world_visibility(poses: Pose, shape: tuple[int, int], wx: Array, wy: Array) -> Array:
    """``(T, ...)`` bool: which of the ``T`` frames (``poses`` with leading axis T) see each world point."""
    return jax.vmap(lambda p: in_frame(p, shape, wx, wy))(poses)


def step_flight(key: PRNGKey, dynamics: FlightDynamics, state: FlightState) -> FlightState:
    """One frame of the motion model (module docstring). Works on batches (arrays of any shape)."""
    k = jax.random.split(key, 5)
    shape = jnp.shape(state.vx)
    vx = state.vx + dynamics.velocity_sd * jax.random.normal(k[0], shape)
    vy = state.vy + dynamics.velocity_sd * jax.random.normal(k[1], shape)
    omega = state.omega + dynamics.turn_sd * jax.random.normal(k[2], shape)
    noise = jax.random.normal(k[3], (2,) + shape)
    x = state.pose.x + vx + dynamics.position_sd * noise[0]
    y = state.pose.y + vy + dynamics.position_sd * noise[1]
    heading = state.pose.heading + omega + dynamics.heading_sd * jax.random.normal(k[4], shape)
    return FlightState(Pose(x, y, heading), vx, vy, omega)


def log_motion_density(dynamics: FlightDynamics, previous: FlightState, state: FlightState) -> Array:
    """``log p(state | previous)`` under the motion model: a product of six independent Gaussians."""

    def log_normal(z, sd):
        return -0.5 * (z / sd) ** 2 - math.log(sd * math.sqrt(2 * math.pi))

    return (log_normal(state.vx - previous.vx, dynamics.velocity_sd)
            + log_normal(state.vy - previous.vy, dynamics.velocity_sd)
            + log_normal(state.omega - previous.omega, dynamics.turn_sd)
            + log_normal(state.pose.x - previous.pose.x - state.vx, dynamics.position_sd)
            + log_normal(state.pose.y - previous.pose.y - state.vy, dynamics.position_sd)
            + log_normal(state.pose.heading - previous.pose.heading - state.omega, dynamics.heading_sd))


def paint_frame(key: PRNGKey, prior: ScenePrior, world: Scene, appearance: Appearance, pose: Pose,
                shape: tuple[int, int], noise_sd: float = 0.02) -> Image:
    """One frame: the owner's flat colour plus ``N(0, noise_sd^2)`` noise, clipped to [0, 1]
    (a ``KnownGaussian`` background prior paints background pixels as it says)."""
    owner = frame_owner_map(prior, world, pose, shape)
    colours = jnp.concatenate([appearance.colours, appearance.background[None]], axis=0)
    channels = colours.shape[-1]
    noise = jax.random.normal(key, tuple(shape) + (channels,))
    image = colours[owner] + noise_sd * noise
    if isinstance(prior.background, KnownGaussian):
        bg = prior.background
        image = jnp.where((owner == world.active.shape[0])[..., None], bg.mean + bg.sd * noise, image)
    image = jnp.clip(image, 0.0, 1.0)
    return image[..., 0] if channels == 1 else image


def simulate_trajectory(key: PRNGKey, dynamics: FlightDynamics, shape: tuple[int, int], num_frames: int,
                        speed_range: tuple[float, float] = (1.5, 2.5), turn_sd: float = 0.005
                        ) -> FlightState:
    """``T`` flight states (leading axis T) from frame 0's pose, a speed ``U(speed_range)`` in a uniform
    direction and a turn rate ``N(0, turn_sd^2)`` (radians per frame: a slow heading drift)."""
    k_speed, k_dir, k_turn, k_steps = jax.random.split(key, 4)
    speed = jax.random.uniform(k_speed, (), minval=speed_range[0], maxval=speed_range[1])
    direction = jax.random.uniform(k_dir, (), maxval=2 * math.pi)
    state0 = FlightState(initial_pose(shape), speed * jnp.cos(direction), speed * jnp.sin(direction),
                         turn_sd * jax.random.normal(k_turn, ()))

    def body(state, t):
        new = step_flight(jax.random.fold_in(k_steps, t), dynamics, state)
        return new, new

    _, rest = jax.lax.scan(body, state0, jnp.arange(1, num_frames))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, rest)


def swept_box(poses: np.ndarray, shape: tuple[int, int], margin: float) -> tuple[float, float, float, float]:
    """``(x0, y0, x1, y1)``: the axis-aligned box holding every frame's footprint, widened by ``margin``."""
    h, w = shape
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64) - [w / 2, h / 2]
    xs, ys = [], []
    for x, y, a in poses:
        c, s = math.cos(a), math.sin(a)
        xs.extend(x + c * corners[:, 0] - s * corners[:, 1])
        ys.extend(y + s * corners[:, 0] + c * corners[:, 1])
    return (math.floor(min(xs) - margin), math.floor(min(ys) - margin),
            math.ceil(max(xs) + margin), math.ceil(max(ys) + margin))


def simulate_flight(key: PRNGKey, prior: ScenePrior, shape: tuple[int, int], num_frames: int,
                    dynamics: FlightDynamics = FlightDynamics(), noise_sd: float = 0.02,
                    speed_range: tuple[float, float] = (1.5, 2.5), turn_sd: float = 0.005) -> Flight:
    """A static world and ``T`` frames of a flight over it (module docstring).

    The prior must be homogeneous (no ``intensity`` map: the world is larger than a frame). The world's
    slot capacity is the prior's or, when larger, the Poisson count's mean + 6 sd over the swept box (so
    the truncation at capacity practically never binds); ``flight.world`` has that many slots.
    """
    if prior.intensity is not None:
        raise ValueError("simulate_flight: the prior must not have an intensity map (the world is larger than a frame)")
    if num_frames < 1:
        raise ValueError(f"simulate_flight: need at least one frame, got {num_frames}")
    k_path, k_world, k_colour, k_noise = jax.random.split(key, 4)
    trajectory = jax.jit(simulate_trajectory, static_argnums=(1, 2, 3, 4, 5))
    states = trajectory(k_path, dynamics, tuple(shape), num_frames, tuple(speed_range), float(turn_sd))
    poses = np.stack([np.asarray(states.pose.x), np.asarray(states.pose.y), np.asarray(states.pose.heading)],
                     axis=1).astype(np.float64)
    velocities = np.stack([np.asarray(states.vx), np.asarray(states.vy), np.asarray(states.omega)], axis=1)
    box = swept_box(poses, shape, margin=prior.max_circumradius())
    x0, y0, x1, y1 = box
    box_shape = (int(y1 - y0), int(x1 - x0))
    # A world is many frames large: give it slots for its Poisson count (mean + 6 sd) if the prior has fewer.
    mean = prior.expected_count(box_shape)
    world_prior = dataclasses.replace(prior, capacity=max(prior.capacity, math.ceil(mean + 6 * math.sqrt(mean) + 8)))
    world, appearance, frames = _draw_world_and_frames(k_world, k_colour, k_noise, world_prior, tuple(shape),
                                                       box_shape, float(x0), float(y0),
                                                       jnp.asarray(poses, jnp.float32), float(noise_sd))
    return Flight(frames=np.asarray(frames, np.float32), poses=poses, velocities=velocities, world=world,
                  appearance=appearance, world_box=box)


@partial(jax.jit, static_argnums=(3, 4, 5))
def _draw_world_and_frames(k_world: PRNGKey, k_colour: PRNGKey, k_noise: PRNGKey, prior: ScenePrior,
                           shape: tuple[int, int], box_shape: tuple[int, int], x0: Array, y0: Array,
                           poses: Array, noise_sd: Array) -> tuple[Scene, Appearance, Array]:
    """The world over the box with top-left ``(x0, y0)``, its colours, and every frame (one at a time:
    a frame's coverage is ``capacity x H x W``)."""
    local = sample_scene(k_world, prior, box_shape)
    world = local._replace(x=local.x + x0, y=local.y + y0)
    appearance = sample_appearance(k_colour, prior.capacity)
    keys = jax.random.split(k_noise, poses.shape[0])

    def frame(inputs):
        k, p = inputs
        return paint_frame(k, prior, world, appearance, Pose(p[0], p[1], p[2]), shape, noise_sd)

    return world, appearance, jax.lax.map(frame, (keys, poses))


@partial(jax.jit, static_argnums=(0, 3))
def paint_world(prior: ScenePrior, world: Scene, appearance: Appearance,
                box: tuple[int, int, int, int]) -> Image:
    """Noise-free picture of the world over ``box = (x0, y0, x1, y1)`` at one pixel per world pixel
    (``(y1 - y0, x1 - x0, Ch)``), for figures."""
    x0, y0, x1, y1 = box
    wx = (jnp.arange(x1 - x0, dtype=jnp.float32) + 0.5 + x0)[None, :]
    wy = (jnp.arange(y1 - y0, dtype=jnp.float32) + 0.5 + y0)[:, None]
    wx, wy = jnp.broadcast_arrays(wx, wy)
    owner = owner_from_coverage(coverage(prior, world, wx, wy), world.depth)
    colours = jnp.concatenate([appearance.colours, appearance.background[None]], axis=0)
    return colours[owner]
