"""Particles and chains laid over a device mesh (``kernels.sharding``).

Two fresh interpreters (``tests/sharding_worker.py flight``, run side by side) filter the same frames with
the same seed: one unsharded on one device, one with the particles over 4 forced host devices -- the
host's device count is fixed by ``XLA_FLAGS`` when JAX's CPU backend starts, and a pytest worker has
already started it. Exact equality is not expected: sums over particles are reduced in a different
order (per-device partial sums, then an all-reduce), so values differ by float32 rounding. Decisions
taken on such sums -- the tempering bisection's comparisons, resampling points, Metropolis tests -- see
that rounding, and once one flips the two runs follow different (equally valid) paths: the same
distribution, not the same draws (``kernels.sharding`` docstring). The worker therefore tempers only
frame 0 and reweights later frames in one step; the test asks for the same particles -- the same
ancestors and moves -- up to rounding over the four frames.
The detector's chains have no cross-chain sums, so there the sharded draws are equal exactly.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from kernels.sharding import available_devices, check_layout, device_mesh

HERE = Path(__file__).resolve().parent
NUM_PARTICLES = 8


def _start(mode: str, devices: int, out: Path, **env_extra: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", **env_extra)
    return subprocess.Popen([sys.executable, str(HERE / "sharding_worker.py"), mode, "--devices", str(devices),
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=HERE.parent)


def _finish(proc: subprocess.Popen, out: Path) -> dict:
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    return dict(np.load(out))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[int, dict]:
    folder = tmp_path_factory.mktemp("sharded")
    procs = {k: _start("flight", k, folder / f"flight{k}.npz") for k in (1, 4)}
    return {k: _finish(proc, folder / f"flight{k}.npz") for k, proc in procs.items()}


def test_sharded_filter_matches_unsharded(runs):
    a, b = runs[1], runs[4]
    assert int(a["devices"]) == 1 and int(b["devices"]) == 4
    # frame 0 (initial_smc) tempers in stages, resampling at each (ESS ~ N/2: ancestors drawn across shards);
    # later frames resample every frame (the worker's configuration)
    assert int(a["num_stages"][0]) > 2 and a["resampled"].all()
    np.testing.assert_array_equal(a["num_stages"], b["num_stages"])
    np.testing.assert_array_equal(a["resampled"], b["resampled"])
    np.testing.assert_allclose(a["pose_mean"][:, :2], b["pose_mean"][:, :2], atol=1e-4)
    np.testing.assert_allclose(a["pose_mean"][:, 2], b["pose_mean"][:, 2], atol=1e-6)
    np.testing.assert_allclose(a["ess"], b["ess"], rtol=1e-2)
    # frame 0's evidence is a sum over 20-odd tempering stages of increments ~1e4 nats: two compilations
    # (one device, four; vmap or chunks) round it differently by ~1e-5 relative (measured 0.02-0.045
    # nats of 3525), with the particles themselves identical (below)
    np.testing.assert_allclose(a["log_evidence"], b["log_evidence"], rtol=5e-5)
    # the same particles in the same slots (a different ancestor or move would differ by ~0.1 px or more),
    # and still distinct particles at the end
    np.testing.assert_allclose(a["lag_poses"], b["lag_poses"], atol=1e-4)
    np.testing.assert_array_equal(a["active"], b["active"])
    np.testing.assert_allclose(np.where(a["active"], a["x"] - b["x"], 0.0), 0.0, atol=1e-4)
    np.testing.assert_allclose(a["log_weights"], b["log_weights"], atol=1e-2)
    assert len(np.unique(a["lag_poses"][-1, :, -1, 0])) > NUM_PARTICLES // 2


def test_each_device_holds_a_quarter_of_the_particles(runs):
    b = runs[4]
    leaves = int(b["num_leaves"])
    shards = b["shards"]
    assert shards.shape == (4 * leaves, 2)
    assert (shards[:, 0] == NUM_PARTICLES // 4).all()
    assert sorted(shards[:, 1].tolist()) == sorted(list(range(4)) * leaves)
    assert bool(b["lag_frames_replicated"])


def test_layout_errors_are_one_clear_line(runs):
    assert str(runs[4]["indivisible_error"]) == ("10 particles cannot be split evenly over 4 devices "
                                                 "(10 is not a multiple of 4)")
    too_many = available_devices() + 1
    with pytest.raises(ValueError, match=f"{too_many} devices requested but only {too_many - 1} available"):
        check_layout(8 * too_many, too_many)
    with pytest.raises(ValueError, match="must be >= 1"):
        check_layout(8, 0)
    check_layout(6, 1)


def test_device_mesh_is_one_axis_over_local_devices():
    mesh = device_mesh(1)
    assert mesh.axis_names == ("particles",) and mesh.size == 1
    assert device_mesh().size == len(jax.devices())


def test_detect_chains_over_devices_give_the_same_draws(tmp_path):
    run = _finish(_start("detect", 4, tmp_path / "detect.npz"), tmp_path / "detect.npz")
    assert int(run["devices"]) == 4
    assert float(run["max_sample_diff"]) == 0.0 and bool(run["extra_equal"])
    for name in ("scene_x", "owner", "rng_key"):  # one chain's state on each device
        np.testing.assert_array_equal(run[f"rows_{name}"], [[1, d] for d in range(4)], err_msg=name)
    # collected draws are (chains, draws, ...): the chain axis stays split over the devices
    np.testing.assert_array_equal(run["rows_samples_x"], [[1, d] for d in range(4)])


def test_two_processes_share_one_global_mesh(tmp_path):
    """Multi-host on one machine: two processes with 2 CPU devices each join through a coordinator on
    localhost (``initialize_distributed``); the mesh spans the 4 global devices, and a jitted sum over the
    sharded axis combines both processes' shards (Gloo collectives)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    outs = [tmp_path / f"process{i}.npz" for i in range(2)]
    procs = [_start("distributed", 2, out, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                    JAX_PROCESS_ID=str(i)) for i, out in enumerate(outs)]
    for i, (proc, out) in enumerate(zip(procs, outs)):
        run = _finish(proc, out)
        assert (int(run["index"]), int(run["count"]), int(run["mesh_size"])) == (i, 2, 4)
        assert bool(run["frame_replicated"])
        np.testing.assert_array_equal(run["x_rows"], [1, 1])  # 2 of the 4 rows live in this process
        # row sums of arange(16).reshape(4, 4) times the replicated frame's sum 15, whole on every host
        np.testing.assert_array_equal(run["total"], [90.0, 330.0, 570.0, 810.0])


@pytest.mark.parametrize("command", ["track", "detect"])
def test_cli_devices_errors_are_one_line_and_write_nothing(tmp_path, capsys, command):
    from experiments.cli import main

    if command == "track":
        data = tmp_path / "frames.npy"
        np.save(data, np.full((3, 48, 48), 0.5, np.float32))
        argv = ["track", str(data), "--particles", "8"]
    else:
        data = tmp_path / "image.npy"
        np.save(data, np.full((32, 32), 0.5, np.float32))
        argv = ["detect", str(data), "--chains", "4"]
    too_many = available_devices() + 1
    out = tmp_path / "out"
    assert main(argv + ["--devices", str(too_many), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--devices: {too_many} devices requested but only" in err[0], err
    assert not out.exists()
