"""The simulator draws scenes from the prior; ``skyscene simulate scene`` writes its files."""

import json
import math

import jax
import numpy as np
import pytest

from experiments.cli import main
from model.prior import KnownGaussian, ScenePrior
from model.scene import num_objects
from model.shapes import circle, rectangle, square
from model.simulate import sample_scene, simulate_scene
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)  # compiling, not running, is these tests' cost


@pytest.mark.slow
def test_counts_follow_poisson_within_monte_carlo_error():
    prior = ScenePrior(types=(circle(3e-3, (2.0, 5.0)), square(2e-3, (2.0, 4.0))), capacity=64)
    shape = (40, 50)
    mu = prior.expected_count(shape)  # 10; P(K > 64) is negligible, so the truncation does not bind
    counts = np.asarray(jax.vmap(lambda k: num_objects(sample_scene(k, prior, shape)))(
        jax.random.split(jax.random.PRNGKey(0), 20000)), np.float64)
    n = len(counts)
    assert abs(counts.mean() - mu) < 4 * math.sqrt(mu / n)
    # Var of the sample variance of a Poisson: (mu + 2 mu^2 (n/(n-1))) / n  (fourth central moment mu + 3 mu^2).
    assert abs(counts.var(ddof=1) - mu) < 4 * math.sqrt((mu + 2 * mu * mu) / n)


def test_types_locations_and_sizes_follow_the_prior():
    prior = ScenePrior(types=(circle(2e-3, (2.0, 5.0)), rectangle(6e-3, (1.0, 3.0), (2.0, 4.0))), capacity=64)
    shape = (30, 60)
    scenes = jax.vmap(lambda k: sample_scene(k, prior, shape))(jax.random.split(jax.random.PRNGKey(1), 400))
    active = np.asarray(scenes.active)
    kind = np.asarray(scenes.kind)[active]
    p_rect = 0.75
    assert abs(np.mean(kind == 1) - p_rect) < 4 * math.sqrt(p_rect * (1 - p_rect) / kind.size)
    x, y = np.asarray(scenes.x)[active], np.asarray(scenes.y)[active]
    assert x.min() >= 0 and x.max() < 60 and y.min() >= 0 and y.max() < 30
    assert abs(x.mean() - 30) < 4 * 60 / math.sqrt(12 * x.size)
    size, size2 = np.asarray(scenes.size)[active], np.asarray(scenes.size2)[active]
    np.testing.assert_array_equal(size[kind == 0], size2[kind == 0])
    assert size2[kind == 1].min() >= 2.0 and size2[kind == 1].max() <= 4.0
    angle = np.asarray(scenes.angle)[active]
    assert np.all(angle[kind == 0] == 0) and angle[kind == 1].max() < math.pi


def test_intensity_map_puts_objects_where_it_is_positive():
    w = np.zeros((20, 30))
    w[5:10, 20:25] = 1.0
    prior = ScenePrior(types=(circle(5e-2, (2.0, 3.0)),), capacity=40, intensity=w)
    scenes = jax.vmap(lambda k: sample_scene(k, prior, (20, 30)))(jax.random.split(jax.random.PRNGKey(2), 50))
    active = np.asarray(scenes.active)
    x, y = np.asarray(scenes.x)[active], np.asarray(scenes.y)[active]
    assert active.sum() > 0
    assert x.min() >= 20 and x.max() < 25 and y.min() >= 5 and y.max() < 10


def test_simulate_scene_image_shapes_and_noise():
    prior = ScenePrior(types=(circle(2e-3, (3.0, 6.0)),), capacity=16, background=KnownGaussian(0.3, 0.05))
    image, scene = simulate_scene(jax.random.PRNGKey(3), prior, (32, 40), noise_sd=0.02, channels=3)
    assert image.shape == (32, 40, 3) and float(image.min()) >= 0 and float(image.max()) <= 1
    grey, _ = simulate_scene(jax.random.PRNGKey(3), prior, (32, 40))
    assert grey.shape == (32, 40)


def test_cli_writes_image_truth_and_outline(tmp_path):
    out = tmp_path / "scene"
    assert main(["simulate", "scene", "--seed", "0", "--size", "64", "--out", str(out)]) == 0
    for name in ("image.png", "image.npy", "truth.json", "truth.png"):
        assert (out / name).is_file()
    truth = json.loads((out / "truth.json").read_text())
    assert truth["width"] == truth["height"] == 64 and truth["num_objects"] == len(truth["objects"])
    for obj in truth["objects"]:
        assert {"type", "x", "y", "size", "angle"} <= set(obj) and obj["type"] in ("circle", "square")
        assert "size2" not in obj
    image = np.load(out / "image.npy")
    assert image.shape == (64, 64) and np.isfinite(image).all()


def test_cli_user_errors_leave_no_output(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("capacity = 0\n[[types]]\nkind = 'circle'\nrate = 1e-3\nradius = [2, 4]\n")
    out = tmp_path / "never"
    assert main(["simulate", "scene", "--prior", str(bad), "--out", str(out)]) == 2
    assert "capacity" in capsys.readouterr().err and not out.exists()
    assert main(["simulate", "scene", "--size", "8", "--out", str(out)]) == 2
    assert not out.exists()
