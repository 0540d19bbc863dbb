"""Particles laid over a device mesh (``kernels.sharding``).

Two fresh interpreters (``tests/sharded_flight_run.py``, run side by side) filter the same frames with
the same seed: one unsharded on one device, one with the particles over 4 forced host devices -- the
host's device count is fixed by ``XLA_FLAGS`` when JAX's CPU backend starts, and a pytest worker has
already started it. Exact equality is not expected: sums over particles are reduced in a different
order (per-device partial sums, then an all-reduce), so values differ by float32 rounding, which the
tempering bisection turns into ~1e-3-nat differences of the log weights (``kernels.sharding``
docstring). So the test asks for the same particles -- the same ancestors and moves -- up to rounding.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from kernels.sharding import available_devices, check_layout, device_mesh

HERE = Path(__file__).resolve().parent
NUM_PARTICLES = 8


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[int, dict]:
    folder = tmp_path_factory.mktemp("sharded")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    procs = {k: subprocess.Popen([sys.executable, str(HERE / "sharded_flight_run.py"), "--devices", str(k),
                                  str(folder / f"run{k}.npz")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=env, cwd=HERE.parent) for k in (1, 4)}
    for proc in procs.values():
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
    return {k: dict(np.load(folder / f"run{k}.npz")) for k in procs}


def test_sharded_filter_matches_unsharded(runs):
    a, b = runs[1], runs[4]
    assert int(a["devices"]) == 1 and int(b["devices"]) == 4
    assert a["resampled"][1:].any(), "the run must resample (across shards)"
    np.testing.assert_array_equal(a["num_stages"], b["num_stages"])
    np.testing.assert_array_equal(a["resampled"], b["resampled"])
    np.testing.assert_allclose(a["pose_mean"][:, :2], b["pose_mean"][:, :2], atol=1e-4)
    np.testing.assert_allclose(a["pose_mean"][:, 2], b["pose_mean"][:, 2], atol=1e-6)
    np.testing.assert_allclose(a["ess"], b["ess"], atol=1e-3)
    np.testing.assert_allclose(a["log_evidence"], b["log_evidence"], rtol=1e-5, atol=1e-3)
    # the same particles in the same slots: a different ancestor would move a pose by a pixel or more
    np.testing.assert_allclose(a["lag_poses"], b["lag_poses"], atol=1e-4)
    np.testing.assert_array_equal(a["active"], b["active"])
    np.testing.assert_allclose(np.where(a["active"], a["x"] - b["x"], 0.0), 0.0, atol=1e-4)
    np.testing.assert_allclose(a["log_weights"], b["log_weights"], atol=1e-2)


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
