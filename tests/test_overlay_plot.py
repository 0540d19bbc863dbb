"""overlay.png: outlines follow the model's shape convention; the figure is written atomically."""

import math

import numpy as np
import pytest
from PIL import Image

from experiments.overlay_plot import outline, plot_overlay


def test_outlines_lie_on_the_shape_boundaries():
    sq = {"type": "square", "x": 20.0, "y": 10.0, "size": 4.0, "angle": 0.3}
    pts = outline(sq) - [20.0, 10.0]
    a = 0.3
    # (u, v) = R(-angle) (p - centre): the corners are at max(|u|, |v|) = size, exactly
    u = math.cos(a) * pts[:, 0] + math.sin(a) * pts[:, 1]
    v = -math.sin(a) * pts[:, 0] + math.cos(a) * pts[:, 1]
    np.testing.assert_allclose(np.maximum(np.abs(u), np.abs(v)), 4.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(u), 4.0, atol=1e-9)
    circ = outline({"type": "circle", "x": 5.0, "y": 6.0, "size": 3.0})
    np.testing.assert_allclose(np.hypot(circ[:, 0] - 5, circ[:, 1] - 6), 3.0, atol=1e-9)
    ell = outline({"type": "ellipse", "x": 0.0, "y": 0.0, "size": 3.0, "size2": 1.0, "angle": math.pi / 2})
    assert np.ptp(ell[:, 1]) == pytest.approx(6.0) and np.ptp(ell[:, 0]) == pytest.approx(2.0, rel=1e-3)


@pytest.mark.parametrize("colour", [False, True])
def test_plot_overlay_writes_a_png(tmp_path, colour):
    rng = np.random.default_rng(0)
    image = rng.uniform(size=(40, 60, 3) if colour else (40, 60))
    detections = [
        {"type": "circle", "x": 15.0, "y": 20.0, "size": 6.0, "angle": 0.0, "probability": 0.97},
        {"type": "square", "x": 40.0, "y": 20.0, "size": 5.0, "angle": 0.4, "probability": 0.3},
    ]
    occupancy = rng.uniform(size=(40, 60))
    path = tmp_path / "overlay.png"
    plot_overlay(image, detections, occupancy, path, title="test")
    with Image.open(path) as png:
        assert png.format == "PNG" and png.size[0] > png.size[1] > 100
    assert [p.name for p in tmp_path.iterdir()] == ["overlay.png"]


def test_plot_overlay_rejects_a_mismatched_occupancy(tmp_path):
    with pytest.raises(ValueError, match="occupancy"):
        plot_overlay(np.zeros((10, 10)), [], np.zeros((5, 5)), tmp_path / "x.png")
    assert list(tmp_path.iterdir()) == []
