"""Data parallelism: a training state's environments split over the devices of a mesh.

One device is the one-device mesh, not a separate path. The per-environment part of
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
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "devices"


def make_mesh(num_devices: int = 0) -> Mesh:
    """A one-axis mesh over the first `num_devices` local devices (0: all of them)."""
    devices = jax.local_devices()
    if not 0 <= num_devices <= len(devices):
        raise ValueError(f"devices={num_devices}: this host has {len(devices)} "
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


def place_state(state, mesh: Mesh):
    """`state` on `mesh`: per-environment fields split, everything else replicated.
    On a one-device mesh the state is returned as it is: it already lives on that
    device, and re-placing it would only make code that calls the jitted functions
    directly (tests, benchmarks) compile a second variant of each program."""
    n = mesh.devices.size
    if n == 1 and set(mesh.devices.flat) >= _devices(state):
        return state

    def split(x):
        return jax.device_put(x, NamedSharding(mesh, _spec(split_axis(x.shape, n))))

    placed = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))
    fields = {"env_state": jax.tree.map(split, state.env_state)}
    if hasattr(state, "reward_scaler"):
        fields["reward_scaler"] = placed.reward_scaler.replace(
            returns=split(state.reward_scaler.returns))
    return placed.replace(**fields)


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
