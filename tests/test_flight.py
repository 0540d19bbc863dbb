"""Flight model: frame geometry per DESIGN.md, rendering through world coverage, motion model, simulator, CLI."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from experiments.cli import main
from model.flight import (FlightDynamics, FlightState, Pose, frame_owner_map, frame_to_world, in_frame,
                          initial_pose, log_motion_density, newly_visible_pixels, simulate_flight, step_flight,
                          world_to_frame)
from model.prior import ScenePrior
from model.render import owner_map, pixel_centres
from model.scene import scene_from_lists
from model.shapes import circle, square
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

PRIOR = ScenePrior(types=(circle(rate=1e-3, radius=(3.0, 6.0)), square(rate=1e-3, half_side=(3.0, 5.0))), capacity=8)
SHAPE = (40, 48)


def world_scene():
    return scene_from_lists(8, kind=[0, 1, 1], x=[10.3, 30.0, 70.0], y=[12.0, 25.5, 20.0], size=[5.0, 4.5, 4.0],
                            angle=[0.0, 0.4, 0.0])


def test_frame_zero_is_world_coordinates():
    pose = initial_pose(SHAPE)
    assert (float(pose.x), float(pose.y), float(pose.heading)) == (24.0, 20.0, 0.0)
    px, py = pixel_centres(SHAPE)
    wx, wy = frame_to_world(pose, SHAPE, *jnp.broadcast_arrays(px, py))
    np.testing.assert_allclose(wx, jnp.broadcast_to(px, SHAPE))
    np.testing.assert_allclose(wy, jnp.broadcast_to(py, SHAPE))
    world = world_scene()
    assert np.array_equal(frame_owner_map(PRIOR, world, pose, SHAPE), owner_map(PRIOR, world, SHAPE))


def test_pose_formula_and_inverse():
    pose = Pose(jnp.float32(31.0), jnp.float32(-7.0), jnp.float32(0.9))
    p = np.array([3.5, 17.25])
    c = np.array([SHAPE[1] / 2, SHAPE[0] / 2])
    R = np.array([[math.cos(0.9), -math.sin(0.9)], [math.sin(0.9), math.cos(0.9)]])
    expected = np.array([31.0, -7.0]) + R @ (p - c)
    wx, wy = frame_to_world(pose, SHAPE, jnp.float32(p[0]), jnp.float32(p[1]))
    np.testing.assert_allclose([wx, wy], expected, atol=1e-5)
    fx, fy = world_to_frame(pose, SHAPE, wx, wy)
    np.testing.assert_allclose([fx, fy], p, atol=1e-4)


def test_integer_translation_shifts_the_owner_map():
    world = world_scene()
    big = owner_map(PRIOR, world, (80, 96))
    pose = Pose(jnp.float32(24.0 + 13), jnp.float32(20.0 + 5), jnp.float32(0.0))
    frame = frame_owner_map(PRIOR, world, pose, SHAPE)
    assert np.array_equal(frame, big[5:5 + SHAPE[0], 13:13 + SHAPE[1]])


def test_heading_turns_the_view():
    # A world square at angle a, seen from heading a, is axis-aligned in the frame (R(-a) R(a) = I).
    a = 0.5
    world = scene_from_lists(8, kind=[1], x=[40.0], y=[30.0], size=[6.0], angle=[a])
    pose = Pose(jnp.float32(40.0), jnp.float32(30.0), jnp.float32(a))
    frame = np.asarray(frame_owner_map(PRIOR, world, pose, SHAPE))
    # the square sits at the frame centre (24, 20), half side 6, axis-aligned
    aligned = scene_from_lists(8, kind=[1], x=[24.0], y=[20.0], size=[6.0], angle=[0.0])
    expected = np.asarray(owner_map(PRIOR, aligned, SHAPE))
    assert (frame != expected).sum() <= 4  # float rounding at the boundary only
    assert (frame == 0).sum() == 144


def test_newly_visible_pixels():
    p0 = initial_pose(SHAPE)
    assert not np.asarray(newly_visible_pixels(p0, p0, SHAPE)).any()
    moved = p0._replace(x=p0.x + 5.0)
    new = np.asarray(newly_visible_pixels(p0, moved, SHAPE))
    assert new[:, -5:].all() and not new[:, :-5].any()
    assert bool(in_frame(p0, SHAPE, jnp.float32(0.1), jnp.float32(39.9)))
    assert not bool(in_frame(p0, SHAPE, jnp.float32(48.0), jnp.float32(1.0)))


def test_motion_density_is_the_product_of_gaussians():
    dyn = FlightDynamics(position_sd=0.1, heading_sd=0.01, velocity_sd=0.2, turn_sd=0.003)
    prev = FlightState(Pose(jnp.float32(1.0), jnp.float32(2.0), jnp.float32(0.1)), jnp.float32(1.5),
                       jnp.float32(-0.5), jnp.float32(0.002))
    new = step_flight(jax.random.PRNGKey(0), dyn, prev)
    got = float(log_motion_density(dyn, prev, new))
    n = stats.norm.logpdf
    expected = (n(float(new.vx), 1.5, 0.2) + n(float(new.vy), -0.5, 0.2) + n(float(new.omega), 0.002, 0.003)
                + n(float(new.pose.x), 1.0 + float(new.vx), 0.1) + n(float(new.pose.y), 2.0 + float(new.vy), 0.1)
                + n(float(new.pose.heading), 0.1 + float(new.omega), 0.01))
    assert np.isclose(got, expected, rtol=1e-4)


@pytest.mark.slow
def test_motion_model_moments():
    dyn = FlightDynamics()
    n = 20_000
    prev = FlightState(Pose(jnp.zeros(n), jnp.zeros(n), jnp.zeros(n)), jnp.full(n, 2.0), jnp.full(n, -1.0),
                       jnp.full(n, 0.01))
    new = jax.jit(step_flight, static_argnums=1)(jax.random.PRNGKey(1), dyn, prev)
    dx = np.asarray(new.pose.x, np.float64)
    sd = math.hypot(dyn.velocity_sd, dyn.position_sd)
    assert abs(dx.mean() - 2.0) < 4 * sd / math.sqrt(n)
    assert abs(dx.std() / sd - 1) < 4 / math.sqrt(2 * n)
    heading = np.asarray(new.pose.heading, np.float64)
    assert abs(heading.mean() - 0.01) < 4 * math.hypot(dyn.turn_sd, dyn.heading_sd) / math.sqrt(n)


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(jax.random.PRNGKey(3), PRIOR, SHAPE, 8, noise_sd=0.02)


def test_simulated_flight(flight):
    assert flight.frames.shape == (8, *SHAPE) and flight.frames.dtype == np.float32
    assert flight.frames.min() >= 0 and flight.frames.max() <= 1
    np.testing.assert_allclose(flight.poses[0], [24.0, 20.0, 0.0])
    steps = np.hypot(*np.diff(flight.poses[:, :2], axis=0).T)
    assert np.all((steps >= 1) & (steps <= 3)), steps
    assert np.all(np.abs(np.diff(flight.poses[:, 2])) < math.radians(2))
    # every frame is its truth render plus pixel noise
    colours = np.concatenate([np.asarray(flight.appearance.colours), np.asarray(flight.appearance.background)[None]])
    for t in (0, 7):
        pose = Pose(*(jnp.float32(v) for v in flight.poses[t]))
        owner = np.asarray(frame_owner_map(PRIOR, flight.world, pose, SHAPE))
        resid = flight.frames[t] - colours[owner][..., 0]
        inner = (colours[owner][..., 0] > 0.1) & (colours[owner][..., 0] < 0.9)  # away from the clip
        assert abs(resid[inner].std() - 0.02) < 0.004 and abs(resid[inner].mean()) < 0.004
    x0, y0, x1, y1 = flight.world_box
    world = flight.world
    act = np.asarray(world.active)
    assert act.sum() > 0
    assert np.all((np.asarray(world.x)[act] >= x0) & (np.asarray(world.x)[act] < x1))
    assert np.all((np.asarray(world.y)[act] >= y0) & (np.asarray(world.y)[act] < y1))


def test_simulate_flight_rejects_an_intensity_prior():
    prior = ScenePrior(types=(circle(rate=1e-3, radius=(3.0, 6.0)),), intensity=np.ones(SHAPE))
    with pytest.raises(ValueError, match="intensity"):
        simulate_flight(jax.random.PRNGKey(0), prior, SHAPE, 3)


@pytest.mark.slow
def test_cli_writes_frames_and_truth(tmp_path, capsys):
    out = tmp_path / "flight"
    assert main(["simulate", "flight", "--seed", "4", "--frames", "3", "--height", "32", "--width", "40",
                 "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["frame_000.png", "frame_001.png", "frame_002.png", "frames.npy", "truth.json", "world.png"]
    frames = np.load(out / "frames.npy")
    assert frames.shape == (3, 32, 40)
    from PIL import Image

    png = np.asarray(Image.open(out / "frame_001.png"), np.float32) / 255
    assert np.abs(png - frames[1]).max() <= 0.5 / 255 + 1e-6
    truth = json.loads((out / "truth.json").read_text())
    assert truth["width"] == 40 and truth["height"] == 32 and len(truth["poses"]) == 3
    assert truth["poses"][0]["x"] == 20.0 and truth["poses"][0]["y"] == 16.0 and truth["poses"][0]["heading"] == 0.0
    for obj in truth["objects"]:
        assert {"type", "x", "y", "size", "angle"} <= set(obj)
        assert obj["type"] in ("circle", "square") and "size2" not in obj
    # same seed, same flight
    again = tmp_path / "again"
    assert main(["simulate", "flight", "--seed", "4", "--frames", "3", "--height", "32", "--width", "40",
                 "--out", str(again)]) == 0
    assert np.array_equal(np.load(again / "frames.npy"), frames)


@pytest.mark.parametrize("args, message", [
    (["--height", "8"], "at least 16"),
    (["--prior", "/nonexistent/prior.toml"], "prior"),
])
def test_cli_bad_input_is_one_line(tmp_path, capsys, args, message):
    out = tmp_path / "x"
    assert main(["simulate", "flight", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()


def test_cli_rejects_zero_frames(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "flight", "--frames", "0", "--out", str(tmp_path / "x")])
    assert info.value.code == 2


def test_cli_out_must_be_a_directory(tmp_path, capsys):
    out = tmp_path / "file.txt"
    out.write_text("keep me")
    assert main(["simulate", "flight", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a directory" in err[0]
    assert out.read_text() == "keep me"
