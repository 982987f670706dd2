"""Orbax checkpoints of a whole training state, and policies loaded from them.

A stage folder's `checkpoints/` holds `meta.json` (robot, network shape, number of
seeds: what a loader checks before building anything) and orbax step folders, each
with two items: `state` (every leaf of the training state: parameters, optimizer
state, normalizer statistics, environment state, step counters, PRNG key) and
`policy` (the state's `policy()`: PPO's actor and critic parameters with the
observation statistics, DQN's Q-network parameters; enough to evaluate or fine-tune
without the environment). A step saved before its rows were logged (their evaluations
still in flight) also holds `unlogged`, those rows, and `unlogged_policies`, the
policies their evaluations evaluate, which a resume runs again. Orbax writes a step to
a temporary folder and renames it when complete, so a kill mid-save leaves the
previous step.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from tcrl_jax.logging import write_json
from tcrl_jax.sharding import is_primary

META = "meta.json"
UNLOGGED = "unlogged"  # the orbax items of the rows a step was saved before logging
UNLOGGED_POLICIES = "unlogged_policies"


class CheckpointError(ValueError):
    """A checkpoint that is missing or does not fit what it is loaded into."""


@dataclasses.dataclass(frozen=True)
class CheckpointMeta:
    robot: str
    observation_size: int
    action_size: int
    hidden: tuple[int, ...]
    num_seeds: int
    algo: str

    def check_compatible(self, other: "CheckpointMeta", where: str) -> None:
        """Raise CheckpointError naming the first field where `other` differs."""
        for field in ("robot", "observation_size", "action_size", "hidden"):
            mine, theirs = getattr(self, field), getattr(other, field)
            if mine != theirs:
                raise CheckpointError(f"checkpoint {where} has {field}={theirs!r}, but this run "
                                      f"needs {field}={mine!r}")


def _is_key(leaf) -> bool:
    return jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _to_storable(tree) -> dict[str, Any]:
    """Leaves by position, PRNG keys as raw data; zero-size leaves (which orbax
    refuses) are left out and rebuilt from the template."""
    leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(tree)]
    return {f"{i:05d}": x for i, x in enumerate(leaves) if x.size}


def _storable_target(template) -> dict[str, jax.ShapeDtypeStruct]:
    """What orbax reads into: whole arrays on this process's first device, whatever
    devices (and processes) wrote them, so that a checkpoint of a run sharded over
    several devices loads on one (and every process of a job reads it whole)."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                        jax.eval_shape(_to_storable, template))


def _from_storable(stored: dict[str, Any], template):
    leaves, treedef = jax.tree.flatten(template)
    rebuilt = []
    for i, leaf in enumerate(leaves):
        name = f"{i:05d}"
        if name in stored:
            # Through the host: uncommitted like a fresh state's arrays, so that a resumed
            # or fine-tuned stage reuses the programs compiled for fresh ones (jit
            # compiles committed and uncommitted arguments separately).
            value = np.asarray(stored[name])
        else:  # zero-size or key data
            value = np.zeros(jax.eval_shape(jax.random.key_data, leaf).shape
                             if _is_key(leaf) else leaf.shape, leaf.dtype)
        rebuilt.append(jax.random.wrap_key_data(value) if _is_key(leaf) else jax.numpy.asarray(value))
    return jax.tree.unflatten(treedef, rebuilt)


def _shapes(tree) -> dict[str, list[int]]:
    return {name: list(x.shape) for name, x in _storable_target(tree).items()}


def _check_shapes(recorded: dict[str, list[int]], template, where: str) -> None:
    """CheckpointError naming the first leaf whose saved shape differs from `template`'s."""
    wanted = _shapes(template)
    paths = [jax.tree_util.keystr(path) for path, _ in jax.tree.leaves_with_path(template)]
    for name in sorted(set(wanted) | set(recorded)):
        if wanted.get(name) != recorded.get(name):
            leaf = paths[int(name)] if int(name) < len(paths) else f"leaf {name}"
            raise CheckpointError(f"checkpoint {where} does not fit this network: {leaf} was "
                                  f"saved with shape {recorded.get(name)}, expected "
                                  f"{wanted.get(name)}")


# How orbax names a step's folder while it writes it (renamed once complete).
TMP_SUFFIX = ".orbax-checkpoint-tmp"


class Checkpoints:
    """The checkpoints of one stage folder: save, find the latest, restore.

    `meta.json` is written with the first save and records every leaf's shape, so a
    mismatch is reported by name before orbax reads anything."""

    def __init__(self, stage_dir: pathlib.Path, meta: CheckpointMeta, max_to_keep: int = 2):
        self.directory = pathlib.Path(stage_dir).resolve() / "checkpoints"
        self.meta = meta
        self._recorded = None
        if (self.directory / META).exists():
            meta.check_compatible(read_meta(self.directory), str(self.directory))
            self._recorded = json.loads((self.directory / META).read_text())["shapes"]
        if is_primary():  # a save cut short by a kill left orbax's temporary folder
            for leftover in self.directory.glob(f"*{TMP_SUFFIX}*"):
                shutil.rmtree(leftover)
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep,
                                                                 create=True))

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def steps(self) -> list[int]:
        """The steps of the checkpoints kept, oldest first."""
        return sorted(self._manager.all_steps())

    def save(self, step: int, state, unlogged: dict | None = None,
             unlogged_policies=None) -> None:
        """Save `state` and its `policy()` at `step`, blocking until written; with the
        JSON `unlogged` and the pytree `unlogged_policies` when given."""
        if self._recorded is None:
            self._recorded = {"state": _shapes(state), "policy": _shapes(state.policy())}
            write_json(self.directory / META, {**dataclasses.asdict(self.meta),
                                               "shapes": self._recorded})
        items = {"state": ocp.args.StandardSave(_to_storable(state)),
                 "policy": ocp.args.StandardSave(_to_storable(state.policy()))}
        if unlogged is not None:
            items[UNLOGGED] = ocp.args.JsonSave(unlogged)
        if unlogged_policies is not None:
            items[UNLOGGED_POLICIES] = ocp.args.StandardSave(_to_storable(unlogged_policies))
        self._manager.save(step, args=ocp.args.Composite(**items))
        self._manager.wait_until_finished()

    def restore(self, template, step: int | None = None):
        """The state saved at `step` (default: the latest), in `template`'s structure."""
        step = self.latest_step() if step is None else step
        if step is None or self._recorded is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        _check_shapes(self._recorded["state"], template, str(self.directory))
        stored = self._manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_storable_target(template))))["state"]
        return _from_storable(stored, template)

    def restore_unlogged(self, step: int) -> dict | None:
        """The `unlogged` JSON that `save` kept beside `step`; None if it kept none."""
        if not (self.directory / str(step) / UNLOGGED).exists():
            return None
        return self._manager.restore(step, args=ocp.args.Composite(
            **{UNLOGGED: ocp.args.JsonRestore()}))[UNLOGGED]

    def restore_unlogged_policies(self, step: int, template):
        """The `unlogged_policies` that `save` kept beside `step`, in `template`'s structure."""
        stored = self._manager.restore(step, args=ocp.args.Composite(
            **{UNLOGGED_POLICIES: ocp.args.StandardRestore(_storable_target(template))}))
        return _from_storable(stored[UNLOGGED_POLICIES], template)

    def close(self) -> None:
        self._manager.close()


def read_meta(directory: pathlib.Path) -> CheckpointMeta:
    path = pathlib.Path(directory) / META
    if not path.exists():
        raise CheckpointError(f"{directory} holds no checkpoint ({META} missing)")
    raw = json.loads(path.read_text())
    raw.pop("shapes")
    raw["hidden"] = tuple(raw["hidden"])
    return CheckpointMeta(**raw)


def find_checkpoints(path: str | pathlib.Path) -> pathlib.Path:
    """The `checkpoints/` folder for a run folder (its `source` stage), a stage
    folder, or the checkpoints folder itself."""
    path = pathlib.Path(path).resolve()
    for candidate in (path, path / "checkpoints", path / "source" / "checkpoints"):
        if (candidate / META).exists():
            return candidate
    raise CheckpointError(f"no checkpoint found at {path} (looked for {META} in it, in "
                          "checkpoints/ and in source/checkpoints/)")


def check_loadable(path: str | pathlib.Path, expected: CheckpointMeta | None = None,
                   num_seeds: int | None = None) -> tuple[pathlib.Path, CheckpointMeta, int]:
    """The checkpoints folder under `path`, its metadata and latest completed step, once
    the metadata fits `expected` (and holds `num_seeds` seeds, when given): a
    CheckpointError names the first mismatch. Reads no arrays."""
    directory = find_checkpoints(path)
    meta = read_meta(directory)
    if expected is not None:
        expected.check_compatible(meta, str(directory))
    if num_seeds is not None and meta.num_seeds != num_seeds:
        raise CheckpointError(f"checkpoint {directory} holds {meta.num_seeds} seed(s), but this "
                              f"run needs {num_seeds}")
    manager = ocp.CheckpointManager(directory)
    try:
        step = manager.latest_step()
    finally:
        manager.close()
    if step is None:
        raise CheckpointError(f"{directory} has metadata but no completed checkpoint step")
    return directory, meta, step


def load_policy(path: str | pathlib.Path, policy_template: dict,
                expected: CheckpointMeta | None = None, step: int | None = None) -> dict:
    """The saved `policy()` (PPO: `{"params", "obs_stats"}`; DQN: `{"params"}`) with a
    leading seed axis, from the latest (or given) step under `path`. `policy_template`
    is one seed's structure (the trainer's `policy_template()`); `expected`, when given,
    is checked against the checkpoint's metadata before anything is read."""
    directory, meta, latest = check_loadable(path, expected)
    step = latest if step is None else step
    manager = ocp.CheckpointManager(directory)
    seeded = jax.tree.map(lambda x: jax.ShapeDtypeStruct((meta.num_seeds, *x.shape), x.dtype),
                          policy_template)
    try:
        recorded = json.loads((directory / META).read_text())["shapes"]["policy"]
        _check_shapes(recorded, seeded, str(directory))
        stored = manager.restore(step, args=ocp.args.Composite(
            policy=ocp.args.StandardRestore(_storable_target(seeded))))["policy"]
    finally:
        manager.close()
    return _from_storable(stored, seeded)
