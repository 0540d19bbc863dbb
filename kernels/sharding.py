"""Laying a particle (or chain) axis over a mesh of devices with ``jax.sharding``.

The idea
--------
Every leaf of a particle system has the particles on its leading axis, and the flight filter's frame
step is one ``jit``-compiled function. So no hand-written distribution is needed: put the state on a
one-dimensional ``jax.sharding.Mesh`` named ``"particles"`` with
``NamedSharding(mesh, PartitionSpec("particles"))`` on every particle leaf (replicated
``PartitionSpec()`` for the rest: the frame, the time index, the evidence) and let XLA's SPMD
partitioner compile the step for that layout. With ``K`` devices and ``N`` particles (``K | N``):

* per-particle work (propagation, rendering, the ``vmap``-ed MCMC moves) runs on the ``N / K``
  particles each device holds, without communication;
* weight normalisation, ESS and weighted moments are sums over particles: each device reduces its
  shard and an ``all-reduce`` combines the partial sums;
* resampling ``leaf[ancestors]`` is a global gather; the partitioner turns it into an ``all-gather``
  of the particles followed by a local gather, so offspring may come from any shard and resampling
  across shards is the same operation as on one device (correct by construction, not re-implemented);
* the output shardings given to ``jit`` (``out_shardings``) put the particles back on the mesh,
  ``N / K`` per device, after every frame.

Equality with one device
------------------------
Random draws do not depend on the layout (``jax.random`` with the partitionable Threefry that JAX uses
by default), so a sharded run makes the same draws as an unsharded one. Results are nevertheless equal
only up to float32 rounding: a sum over particles is computed as ``K`` partial sums plus an
``all-reduce``, a different order of additions than one device's. Most of the filter passes that on
smoothly, but a decision taken on such a sum is discontinuous: the tempering bisection's comparison
``ESS(mid) >= target`` flipped by an ulp moves the stage's temperature by ``room / 2^k`` (with
``|log G| ~ 1e4`` nats, log weights then move by ~0.1-1 nat), and a resampling point or a Metropolis
test sitting within rounding of its threshold changes an ancestor or an acceptance. From that frame on
the two runs follow different, equally valid paths of the same algorithm: the same distribution, not
the same draws. (Measured: 8 particles on 4 devices, 48 x 48 frames, frame 0 by the tempered SMC: frames 0-1
identical particles, frame 2 pose means 1e-3 px apart, frame 0 log evidence 0.015 nats of 3525.) Without the
bisection (one reweighting per frame after frame 0), the particles stay identical frame after frame;
``tests/test_sharding.py`` checks that, and N / K particles per device.

Multi-host
----------
The same code runs over several hosts: call ``initialize_distributed()`` (``jax.distributed.initialize``)
in every process before any other JAX call, then ``device_mesh()`` spans ``jax.devices()``, the
*global* device list, and every process runs the same program (single-program, multi-data). Inputs that
all processes share (keys, frames) are replicated; ``host_copy`` gathers a sharded result to every
host (``multihost_utils.process_allgather``) before it is written out, by process 0 only. On CPU,
cross-process collectives use Gloo over TCP (JAX's default ``jax_cpu_collectives_implementation``). Every
process builds the same mesh (over the global device count) and uses the same seed. The coordinator's
address, the process count and the process index come from the arguments, else from
``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``, else from a cluster manager
JAX detects (SLURM, Open MPI, Kubernetes, Cloud TPU).
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Any, Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from kernels.flight_filter import (FlightFilterConfig, FlightFilterState, FrameInfo, FrameZeroStart, flight_filter_init,
                                   flight_filter_step)
from model.types import Array, Image, PRNGKey

PARTICLE_AXIS = "particles"
"""Name of the mesh axis the particles (or chains) are laid over."""


def available_devices() -> int:
    """Number of devices JAX sees (global: all processes' devices after ``initialize_distributed``)."""
    return len(jax.devices())


def check_layout(num: int, num_devices: int, what: str = "particles") -> None:
    """Raise ``ValueError`` (one line) unless ``1 <= num_devices <= available_devices()`` and
    ``num_devices`` divides ``num``."""
    have = available_devices()
    if num_devices < 1:
        raise ValueError(f"the number of devices must be >= 1, got {num_devices}")
    if num_devices > have:
        hint = (" (on CPU, start with XLA_FLAGS=--xla_force_host_platform_device_count="
                f"{num_devices} to split the host into that many devices)" if jax.default_backend() == "cpu" else "")
        raise ValueError(f"{num_devices} devices requested but only {have} available{hint}")
    if num % num_devices:
        raise ValueError(f"{num} {what} cannot be split evenly over {num_devices} devices "
                         f"({num} is not a multiple of {num_devices})")


def device_mesh(num_devices: int | None = None, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A one-dimensional ``Mesh`` with axis ``"particles"`` over the first ``num_devices`` of ``devices``
    (default ``jax.devices()``, all of them when ``num_devices`` is None)."""
    devices = list(jax.devices() if devices is None else devices)
    k = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= k <= len(devices):
        raise ValueError(f"{k} devices requested but only {len(devices)} available")
    return Mesh(np.asarray(devices[:k]), (PARTICLE_AXIS,))


def particle_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh's ``"particles"`` axis, other axes whole."""
    return NamedSharding(mesh, PartitionSpec(PARTICLE_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def shard_leading_axis(tree: Any, mesh: Mesh) -> Any:
    """``device_put`` every leaf of ``tree`` with its leading axis over the mesh (each leaf's leading
    size must be a multiple of the mesh size)."""
    return jax.device_put(tree, particle_sharding(mesh))


def constrain_leading_axis(tree: Any, mesh: Mesh) -> Any:
    """Inside ``jit``: ask the partitioner to keep every leaf's leading axis over the mesh
    (``jax.lax.with_sharding_constraint``), e.g. after a resampling gather."""
    return jax.lax.with_sharding_constraint(tree, particle_sharding(mesh))


def flight_state_shardings(mesh: Mesh) -> FlightFilterState:
    """Shardings of a ``FlightFilterState`` (a pytree prefix): particles and log weights over the mesh,
    evidence, time index and lag frames replicated."""
    part, rep = particle_sharding(mesh), replicated(mesh)
    return FlightFilterState(particles=part, log_weights=part, log_evidence=rep, t=rep, lag_frames=rep)


def shard_flight_state(state: FlightFilterState, mesh: Mesh) -> FlightFilterState:
    """Place a filter state on the mesh (``flight_state_shardings``), e.g. one loaded from a checkpoint."""
    check_layout(state.log_weights.shape[0], mesh.size)
    return jax.device_put(state, flight_state_shardings(mesh))


@lru_cache(maxsize=None)
def _sharded_filter(mesh: Mesh) -> tuple[Callable, Callable]:
    """``(init, step)``: the flight filter's jitted functions with outputs laid over ``mesh`` (one pair
    per mesh, so each compiles once per configuration)."""
    out = (flight_state_shardings(mesh), replicated(mesh))
    init = jax.jit(flight_filter_init, static_argnums=(1, 2), static_argnames=("max_frames",), out_shardings=out)
    step = jax.jit(flight_filter_step, static_argnums=(1,), out_shardings=out)
    return init, step


def sharded_flight_filter_init(key: PRNGKey, config: FlightFilterConfig, num_particles: int, frame: Image,
                               mesh: Mesh, start: FrameZeroStart | None = None, max_frames: int = 0
                               ) -> tuple[FlightFilterState, FrameInfo]:
    """``kernels.flight_filter.flight_filter_init`` with the particles laid over ``mesh`` (``N / K``
    per device); frame 0's exploration runs on each device's own particles (``start``, from
    ``prepare_frame_zero`` on the host, is replicated)."""
    check_layout(num_particles, mesh.size)
    init, _ = _sharded_filter(mesh)
    if start is None:
        return init(replicate(key, mesh), config, num_particles, replicate(frame, mesh), max_frames=max_frames)
    return init(replicate(key, mesh), config, num_particles, replicate(frame, mesh), replicate(start, mesh),
                max_frames=max_frames)


def sharded_flight_filter_step(key: PRNGKey, config: FlightFilterConfig, state: FlightFilterState, frame: Image,
                               mesh: Mesh) -> tuple[FlightFilterState, FrameInfo]:
    """``kernels.flight_filter.flight_filter_step`` on a state laid over ``mesh``; the new state is laid
    over it again (resampling may draw ancestors from any device)."""
    _, step = _sharded_filter(mesh)
    return step(replicate(key, mesh), config, state, replicate(frame, mesh))


def run_sharded_flight_filter(key: PRNGKey, config: FlightFilterConfig, frames: Array, num_particles: int,
                              mesh: Mesh, progress: Callable | None = None) -> tuple[FlightFilterState, list[FrameInfo]]:
    """``kernels.flight_filter.run_flight_filter`` over ``mesh``: the same keys ``fold_in(key, t)``,
    so the same draws as the unsharded filter."""
    state, info = sharded_flight_filter_init(jax.random.fold_in(key, 0), config, num_particles, frames[0], mesh)
    infos = [jax.device_get(info)]
    if progress is not None:
        progress(0, infos[-1])
    for t in range(1, len(frames)):
        state, info = sharded_flight_filter_step(jax.random.fold_in(key, t), config, state, frames[t], mesh)
        infos.append(jax.device_get(info))
        if progress is not None:
            progress(t, infos[-1])
    return state, infos


def replicate(value: Any, mesh: Mesh) -> Any:
    """A host value (the same in every process: a frame, a raw ``uint32`` key) as a global array
    replicated over ``mesh``; works across processes, where ``jax.device_put`` of a NumPy array to
    non-local devices does not."""
    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, replicated(mesh), lambda index: x[index])

    return jax.tree.map(one, value)


def host_copy(tree: Any) -> Any:
    """NumPy copies of ``tree``'s leaves, whole on every host: ``jax.device_get`` in one process,
    ``multihost_utils.process_allgather`` (shards from all hosts) in several."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> tuple[int, int]:
    """``jax.distributed.initialize`` for a multi-host run (module docstring); must come before any
    other JAX call. Missing arguments come from ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
    ``JAX_PROCESS_ID``, else from cluster auto-detection. Returns ``(process_index, process_count)``."""
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id)
    return jax.process_index(), jax.process_count()
