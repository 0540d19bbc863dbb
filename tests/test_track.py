"""``skyscene track``: contract fields, determinism, checkpoint/resume, bad inputs; and the flight filter
it runs, frame by frame (``kernels.flight_filter``: healthy weights, the pose budget, the evidence).

One tiny simulated flight (4 frames of 48 x 48) and 8 particles; every run happens in this process, so
the filter compiles once (``experiments.track.filter_config`` shares its configuration object). Frame 0
starts from the image-fitted candidates (``--frame0-chains 0``): the scene kernel's compilation, the
default's, would add about a minute here.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from experiments.cli import main
from quick_compile import quick_compile

quick = pytest.fixture(scope="module", autouse=True)(quick_compile)

PARTICLES = "8"
FRAME_KEYS = {"index", "x", "y", "heading", "x_sd", "y_sd", "heading_sd", "ess", "log_evidence_increment", "resampled"}
LANDING_KEYS = {"frame", "x", "y", "frame_x", "frame_y", "radius", "margin", "expected_cost", "obstacle_probability",
                "cvar", "cvar_alpha", "aggregate", "risk_averse", "costs"}
CHOICE_KEYS = {"x", "y", "frame_x", "frame_y", "expected_cost", "obstacle_probability", "cvar"}
OBJECT_KEYS = {"type", "x", "y", "size", "angle", "probability", "type_probabilities", "x_sd", "y_sd", "size_sd"}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("flight")
    assert main(["simulate", "flight", "--frames", "4", "--height", "48", "--width", "48", "--seed", "2",
                 "--out", str(d)]) == 0
    return d


def _pngs(flight) -> list[str]:
    """The flight's 8-bit PNG frames, in reverse order (``track`` must sort them by name)."""
    return sorted((str(p) for p in flight.glob("frame_*.png")), reverse=True)


@pytest.fixture(scope="module")
def first_run(flight, tmp_path_factory):
    """``track`` on the PNG frames given in reverse order. ``test_resume_equals_uninterrupted`` resumes a run on
    the same 8-bit values stored as ``.npy`` (``frames8.npy``) and must give this document exactly, so the PNG
    path, its sorting and the ``.npy`` path are one (a separate PNG run re-checked that at ~1 min)."""
    from experiments.track import read_frames

    np.save(flight / "frames8.npy", read_frames(_pngs(flight)))
    out = tmp_path_factory.mktemp("track") / "a"
    assert main(["track", *_pngs(flight), "--particles", PARTICLES, "--frame0-chains", "0", "--seed", "5",
                 "--truth", str(flight / "truth.json"), "--out", str(out)]) == 0
    return json.loads((out / "track.json").read_text()), out


def test_track_contract_fields(first_run):
    doc, out = first_run
    assert set(doc) == {"frames", "log_evidence", "map", "landing"}
    assert [f["index"] for f in doc["frames"]] == [0, 1, 2, 3]
    for f in doc["frames"]:
        assert set(f) == FRAME_KEYS
        assert 1.0 <= f["ess"] <= int(PARTICLES) + 1e-3
        assert isinstance(f["resampled"], bool)
    assert doc["frames"][0]["x"] == pytest.approx(24.0) and doc["frames"][0]["heading"] == pytest.approx(0.0)
    assert np.isfinite(doc["log_evidence"])
    assert doc["log_evidence"] == pytest.approx(sum(f["log_evidence_increment"] for f in doc["frames"]))
    assert set(doc["map"]) == {"objects"}
    for o in doc["map"]["objects"]:
        assert set(o) == OBJECT_KEYS and 0.0 < o["probability"] <= 1.0
    landing = doc["landing"]
    assert set(landing) >= LANDING_KEYS and set(landing["risk_averse"]) >= CHOICE_KEYS
    assert landing["frame"] == 3 and landing["radius"] == 6.0 and landing["cvar_alpha"] == 0.9
    for choice in (landing, landing["risk_averse"]):
        # the disc fits in the frame, and the criteria are ordered E[D] <= CVaR, probabilities in [0, 1]
        assert 6.0 <= choice["frame_x"] <= 42.0 and 6.0 <= choice["frame_y"] <= 42.0
        assert 0.0 <= choice["obstacle_probability"] <= 1.0
        assert 0.0 <= choice["expected_cost"] <= choice["cvar"] + 1e-5
    assert landing["risk_averse"]["cvar"] <= landing["cvar"] + 1e-5
    last = doc["frames"][-1]  # world coordinates go through the last frame's mean pose
    assert math.hypot(landing["x"] - last["x"], landing["y"] - last["y"]) == pytest.approx(
        math.hypot(landing["frame_x"] - 24.0, landing["frame_y"] - 24.0), abs=1e-4)
    for name in ("trajectory.png", "diagnostics.png", "map.png", "landing.png"):
        assert (out / name).stat().st_size > 0


def test_png_frames_are_read_sorted_by_name(flight, first_run):
    """The PNG frames (8-bit), given in reverse order, are read sorted by name: within half a grey level of the
    float frames. (That ``track`` on them equals ``track`` on their values as ``.npy``, and that the same seed
    gives the same track, is asserted by ``test_resume_equals_uninterrupted``.)"""
    from experiments.track import read_frames

    frames = np.load(flight / "frames.npy")
    pngs = read_frames(_pngs(flight))
    assert pngs.shape == frames.shape and pngs.dtype == np.float32
    np.testing.assert_allclose(pngs, frames, atol=0.5 / 255 + 1e-6)
    np.testing.assert_array_equal(pngs, np.load(flight / "frames8.npy"))
    assert [f["index"] for f in first_run[0]["frames"]] == [0, 1, 2, 3]


def test_resume_equals_uninterrupted(first_run, flight, tmp_path):
    frames = np.load(flight / "frames8.npy")  # the first run's PNG frames' values
    np.save(tmp_path / "first3.npy", frames[:3])
    crashed = tmp_path / "crashed"
    # an interrupted run never reaches the final map rejuvenation
    assert main(["track", str(tmp_path / "first3.npy"), "--particles", PARTICLES, "--frame0-chains", "0", "--seed", "5",
                 "--checkpoint-every", "2", "--no-final-rejuvenation", "--out", str(crashed)]) == 0
    assert (crashed / "checkpoint.npz").exists()
    resumed = tmp_path / "resumed"
    assert main(["track", str(flight / "frames8.npy"), "--particles", PARTICLES, "--frame0-chains", "0", "--seed", "5",
                 "--resume", str(crashed), "--out", str(resumed)]) == 0
    # equal to the first run's document: the resume is exact, the same seed gives the same track, and the
    # PNG frames (the first run's input, in reverse order) take the .npy path
    assert json.loads((resumed / "track.json").read_text()) == first_run[0]
    # a checkpoint from other options is refused with one line
    assert main(["track", str(flight / "frames.npy"), "--particles", "9", "--frame0-chains", "0", "--seed", "5",
                 "--resume", str(crashed), "--out", str(tmp_path / "x")]) == 2


def test_the_track_filter_keeps_healthy_weights(flight, first_run):
    """``kernels.flight_filter`` step by step on the same frames with ``track``'s configuration (the same
    compiled programs as the runs above): the pose is not lost, weights stay healthy, the evidence is
    finite and sums, the pose budget is spent, and the same key gives the same frame 0."""
    import jax
    import jax.numpy as jnp

    from experiments.simulate_flight import default_flight_prior
    from experiments.track import filter_config, pose_path_length, read_frames
    from kernels.flight_filter import FRAME_ZERO_KEY, flight_filter_init, flight_filter_step, prepare_frame_zero

    frames = read_frames([str(flight / "frames.npy")])
    poses = np.array([[p["x"], p["y"]] for p in json.loads((flight / "truth.json").read_text())["poses"]])
    config = filter_config(default_flight_prior(), frames.shape[1:3], 48, 0)
    key = jax.random.PRNGKey(11)
    first = jnp.asarray(frames[0])
    start = prepare_frame_zero(jax.random.fold_in(key, FRAME_ZERO_KEY), config, first)
    num = int(PARTICLES)
    state, info = flight_filter_init(jax.random.fold_in(key, 0), config, num, first, start=start,
                                     max_frames=pose_path_length(len(frames)))
    infos = [info]
    for t in range(1, len(frames)):
        state, info = flight_filter_step(jax.random.fold_in(key, t), config, state, jnp.asarray(frames[t]))
        infos.append(info)
    for t, info in enumerate(infos):
        assert 1.0 <= float(info.ess) <= num + 1e-4
        assert np.isfinite(float(info.log_evidence_increment))
        bound = config.initial_max_stages if t == 0 else config.max_stages
        if int(info.num_stages) < bound:
            # tempering keeps the last stage's ESS (the frame's) at >= target_ess * N, frame 1's bridge
            # from its registration proposal included (up to the bisection's resolution)
            assert float(info.ess) >= config.target_ess * num - 0.5, (t, float(info.ess))
        # the pose budget: a fixed number of pose steps per frame whatever its stage count (frame 0 has none)
        assert int(info.pose_steps) == (0 if t == 0 else config.pose_budget), (t, int(info.pose_steps))
        err = np.hypot(*(np.asarray(info.pose_mean)[:2] - poses[t]))
        # 8 particles on a 48 x 48 frame: a smoke test against losing the track (frames move 1.5-2.5 px);
        # accuracy is what bench_flight measures (and falls short of 0.5 px, see the report)
        assert err < 5.0, (t, err)
    np.testing.assert_allclose(float(state.log_evidence), sum(float(i.log_evidence_increment) for i in infos),
                               rtol=1e-5)
    again, _ = flight_filter_init(jax.random.fold_in(key, 0), config, num, first, start=start,
                                  max_frames=pose_path_length(len(frames)))
    assert float(again.log_evidence) == float(infos[0].log_evidence_increment)


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    err = [line for line in err if "frames:" not in line]
    assert len(err) == 1 and "error" in err[0]
    return err[0]


def test_bad_inputs(tmp_path, capsys):
    Image.fromarray(np.zeros((20, 20), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(np.zeros((24, 24), np.uint8)).save(tmp_path / "b.png")
    (tmp_path / "c.png").write_bytes(b"not an image")
    out = tmp_path / "out"
    assert main(["track", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--out", str(out)]) == 2
    assert "different sizes" in _one_error_line(capsys)
    assert main(["track", str(tmp_path / "a.png"), "--out", str(out)]) == 2
    assert "two frames" in _one_error_line(capsys)
    assert main(["track", str(tmp_path / "a.png"), str(tmp_path / "c.png"), "--out", str(out)]) == 2
    _one_error_line(capsys)
    np.save(tmp_path / "one.npy", np.zeros((1, 20, 20), np.float32))
    assert main(["track", str(tmp_path / "one.npy"), "--out", str(out)]) == 2
    assert "two frames" in _one_error_line(capsys)
    assert main(["track", str(tmp_path / "missing.npy"), "--out", str(out)]) == 2
    _one_error_line(capsys)
    np.save(tmp_path / "two.npy", np.zeros((2, 20, 20), np.float32))
    assert main(["track", str(tmp_path / "two.npy"), "--landing-radius", "10", "--out", str(out)]) == 2
    assert "--landing-radius 10 does not fit" in _one_error_line(capsys)
    prior = tmp_path / "prior.toml"
    prior.write_text('[[types]]\nkind = "circle"\nrate = 1e-4\nradius = [3, 8]\n[landing]\nbackground = -1\n')
    assert main(["track", str(tmp_path / "two.npy"), "--prior", str(prior), "--out", str(out)]) == 2
    assert "landing.background must be a finite cost >= 0" in _one_error_line(capsys)
    assert not out.exists()
