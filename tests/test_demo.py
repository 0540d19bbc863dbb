"""``skyscene demo`` (the README's first command): flies, tracks, decides and animates, end to end.

The run is shrunk (frames, particles, frame size: the same code path) so the test costs little more than
the compilation of the demo's own programs (its configuration is not ``track``'s: one chunk of all
particles), made cheaper by ``quick_compile``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from experiments import demo
from experiments.cli import main
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)


@pytest.fixture
def small_demo(monkeypatch):
    monkeypatch.setattr(demo, "SHAPE", (48, 48))
    monkeypatch.setattr(demo, "NUM_FRAMES", 4)
    monkeypatch.setattr(demo, "NUM_PARTICLES", 8)
    monkeypatch.setattr(demo, "LANDING_MARGIN", 4)


def test_demo_flies_maps_lands_and_animates(small_demo, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--seed", "3"]) == 0
    out = tmp_path / "skyscene-demo"
    for name in ("summary.txt", "track.json", "trajectory.png", "diagnostics.png", "map.png", "landing.png",
                 "flight.gif", "flight/frames.npy", "flight/truth.json", "flight/world.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not [p for p in out.rglob(".*")], "temporary files left behind"
    assert not (out / "interval").exists()

    doc = json.loads((out / "track.json").read_text())
    assert len(doc["frames"]) == 4
    landing = doc["landing"]
    assert landing["frame"] == 3 and landing["radius"] == demo.LANDING_RADIUS and landing["margin"] == 4
    for choice in (landing, landing["risk_averse"]):
        assert 0.0 <= choice["obstacle_probability"] <= 1.0 and choice["expected_cost"] <= choice["cvar"] + 1e-5
        # the disc lies in the last frame widened by the margin
        assert -4 + 6 <= choice["frame_x"] <= 48 + 4 - 6 and -4 + 6 <= choice["frame_y"] <= 48 + 4 - 6

    gif = Image.open(out / "flight.gif")
    assert gif.format == "GIF" and gif.n_frames == 4
    first = np.asarray(gif.convert("RGB"), np.float32)
    gif.seek(3)
    assert np.abs(np.asarray(gif.convert("RGB"), np.float32) - first).mean() > 0.5, "the animation does not move"

    summary = (out / "summary.txt").read_text()
    printed = capsys.readouterr().out
    assert summary in printed
    assert len(summary.splitlines()) <= 24 and max(len(line) for line in summary.splitlines()) <= 110
    assert "4-frame flight" in summary and "8 particles" in summary
    assert f"({landing['x']:.1f}, {landing['y']:.1f})" in summary
    assert f"E[cost] {landing['expected_cost']:.2f}" in summary and "CVaR90" in summary
    assert summary.count("on the true world:") == 2 and "JAX compilation included" in summary


def test_demo_refuses_a_file_as_out(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "f")]) == 2
    assert "not a directory" in capsys.readouterr().err
