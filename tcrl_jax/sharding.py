"""Data parallelism: a training state's environments split over the devices of a mesh.

The mesh spans every device of the job: this host's, or, after `initialize` has
joined several processes (`jax.distributed`, one per host), every host's. One device
is the one-device mesh, not a separate path. The per-environment part of
a state (its `env_state`, and the reward scaler's per-environment returns) is split
over the mesh's single axis; parameters, optimizer and normalizer state are
replicated. Under `jit`, XLA's partitioner then steps each device's environments on
that device and inserts the all-reduces that the means over the batch need (the
gradients, the normalizer statistics), so the training code itself has no device
logic.

States carry a leading seed axis (`loop.map_seeds`): a leaf is split along its
environment axis (1) when the device count divides it, else along its seed axis (0)
(screening sweeps and transfer targets: many runs of few environments), else kept
whole on every device.

With several processes each runs the same program on its own devices; `to_host`
gathers what the host loop reads, `is_primary` says which process writes the run
folder, and `barrier` makes the others wait for what it wrote.
"""

from __future__ import annotations

import contextlib

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "devices"


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join this process to a multi-process job (before any other JAX call).
    `coordinator` "" is a one-process job (nothing to do); "auto" leaves the address,
    count and rank to jax's cluster detection (SLURM, Open MPI, TPU pods); else it is
    process 0's "host:port"."""
    if not coordinator:
        return
    if coordinator == "auto":
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator, num_processes=num_processes,
                                   process_id=process_id)


@contextlib.contextmanager
def models_on_this_process():
    """Within it, MJX models are built on this process's first device. brax builds
    them with `mjx.put_model`'s default device, `jax.devices()[0]`: in a
    multi-process job process 0's, whose arrays the other processes cannot read."""
    if jax.process_count() == 1:
        yield
        return
    every_device = jax.devices
    jax.devices = lambda backend=None: jax.local_devices(backend=backend)
    try:
        yield
    finally:
        jax.devices = every_device


def is_primary() -> bool:
    """Whether this process writes the run folder (process 0; the only one alone)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process got here (no-op for one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def agree(value: int) -> int:
    """Process 0's `value`, on every process (a run folder's time stamp, say)."""
    if jax.process_count() == 1:
        return value
    return int(multihost_utils.broadcast_one_to_all(np.asarray(value, np.int64)))


def make_mesh(num_devices: int = 0) -> Mesh:
    """A one-axis mesh over the first `num_devices` devices of the job (0: all)."""
    devices = jax.devices()
    if not 0 <= num_devices <= len(devices):
        raise ValueError(f"devices={num_devices}: this job has {len(devices)} "
                         f"{jax.default_backend()} device(s); allowed 0 (all) to {len(devices)}")
    return Mesh(np.asarray(devices[:num_devices or len(devices)]), (AXIS,))


def split_axis(shape: tuple[int, ...], num_devices: int) -> int | None:
    """The axis of a [seeds, envs, ...] leaf to split over `num_devices`, or None."""
    for axis in (1, 0):
        if len(shape) > axis and shape[axis] % num_devices == 0:
            return axis
    return None


def _spec(axis: int | None) -> PartitionSpec:
    return PartitionSpec() if axis is None else PartitionSpec(*([None] * axis), AXIS)


def _put(x, sharding: NamedSharding):
    """`device_put` of this process's copy of `x`, also onto other processes' devices:
    PRNG keys travel as their raw data (jax refuses key arrays there), and an array
    already on a device of this process through the host (jax would otherwise take
    it for a transfer between hosts)."""
    if not hasattr(x, "dtype"):  # a Python number: a constant of the program
        return x
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = _put(jax.random.key_data(x), sharding)
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    if jax.process_count() > 1:
        x = np.asarray(x)
    return jax.device_put(x, sharding)


def _already_on(tree, mesh: Mesh) -> bool:
    """A one-device mesh and `tree` already on that device: placing it again would
    only make code that calls the jitted functions directly (tests, benchmarks)
    compile a second variant of each program."""
    return mesh.devices.size == 1 and set(mesh.devices.flat) >= _devices(tree)


def replicate(tree, mesh: Mesh):
    """Every leaf of `tree` whole on every device of `mesh` (an environment's model,
    an evaluation key: what each device's share of the batch reads)."""
    if _already_on(tree, mesh):
        return tree
    return jax.tree.map(lambda x: _put(x, NamedSharding(mesh, PartitionSpec())), tree)


def place_state(state, mesh: Mesh):
    """`state` on `mesh`: per-environment fields split, everything else replicated."""
    if _already_on(state, mesh):
        return state
    n = mesh.devices.size

    def split(x):
        return _put(x, NamedSharding(mesh, _spec(split_axis(x.shape, n))))

    placed = replicate(state, mesh)
    fields = {"env_state": jax.tree.map(split, state.env_state)}
    if hasattr(state, "reward_scaler"):
        fields["reward_scaler"] = placed.reward_scaler.replace(
            returns=split(state.reward_scaler.returns))
    return placed.replace(**fields)


def to_host(tree):
    """`tree` as NumPy arrays on this host, gathered from the other processes' devices
    where a leaf is split across them (a collective: every process must call it)."""
    def fetch(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable or x.is_fully_replicated:
            return np.asarray(x)
        return multihost_utils.process_allgather(x, tiled=True)

    return jax.tree.map(fetch, tree)


def _devices(tree) -> set:
    return set().union(*(x.devices() for x in jax.tree.leaves(tree) if hasattr(x, "devices")))


def describe(state, mesh: Mesh) -> str:
    """How `state`'s environments are laid out, for the run's log."""
    n = mesh.devices.size
    if n == 1:
        return f"1 {mesh.devices.flat[0].platform} device"
    shape = jax.tree.leaves(state.env_state)[0].shape
    axis = split_axis(shape, n)
    if axis is None:
        return f"{n} devices, state replicated ({shape[0]} seeds x {shape[1]} envs divide by neither)"
    what = "environments" if axis == 1 else "seeds"
    return f"{n} devices, {what} split {shape[axis] // n} per device"
