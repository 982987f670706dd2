"""Domains -> one batched model whose differing leaves carry a domain axis.

Each domain is built by MuJoCo itself: limb radii are edited in an `MjSpec` and
compiled (so masses, inertias and bounding volumes follow the geometry), scales
are applied to the compiled fields, and `mj_setConst` recomputes every constant
derived from them (subtree masses, inverse weights, `dof_M0`). Only the model
leaves that differ between domains are stacked; the rest stay shared with the
brax environment's own model, which also keeps any option the environment set.
"""

from __future__ import annotations

import functools
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from tcrl_jax import sharding
from tcrl_jax.envs import domains as domains_lib
from tcrl_jax.envs import registry
from tcrl_jax.envs.domains import Domain


@functools.lru_cache(maxsize=None)
def _source_xml(robot: str) -> str:
    """The XML brax compiles for this robot, with its bodies already fused."""
    from brax.io import mjcf
    from etils import epath

    path = epath.resource_path("brax") / "envs" / "assets" / _ASSET[robot]
    return mjcf.fuse_bodies(path.read_text())


_ASSET = {"hopper": "hopper.xml", "halfcheetah": "half_cheetah.xml", "ant": "ant.xml",
          "walker2d": "walker2d.xml", "humanoid": "humanoid.xml",
          "inverted_double_pendulum": "inverted_double_pendulum.xml"}


def _source_spec(robot: str) -> tuple[mujoco.MjSpec, float]:
    """A fresh spec of the robot with the compiler's `settotalmass` cleared, and the total
    mass it asked for (<= 0: none). Under the attribute a thicker limb would keep the total
    and lighten every other body (halfcheetah's legs would halve with a doubled torso), and
    MuJoCo deprecates it; `_density_scale` applies it once, at the source's geometry."""
    spec = mujoco.MjSpec.from_string(_source_xml(robot))
    total_mass = spec.compiler.settotalmass
    spec.compiler.settotalmass = -1.0
    return spec, total_mass


@functools.lru_cache(maxsize=None)
def _density_scale(robot: str) -> float:
    """The factor `settotalmass` gives the source's masses and inertias (1 without it),
    the same for every domain, so the densities are the source's."""
    spec, total_mass = _source_spec(robot)
    return total_mass / float(spec.compile().body_mass.sum()) if total_mass > 0 else 1.0


def compile_domain(domain: Domain) -> mujoco.MjModel:
    """MuJoCo's compiled model of `domain` (radii via MjSpec at the source's densities,
    then scales, then `mj_setConst`)."""
    spec, _ = _source_spec(domain.robot)
    for name, radius in domain.size.items():
        spec.geom(name).size[0] = radius
    model = spec.compile()
    params = domains_lib.to_params(domain)
    density = _density_scale(domain.robot)
    model.body_mass[:] *= density * params.mass
    model.body_inertia[:] *= density * params.inertia[:, None]
    model.geom_friction[:, 0] *= params.friction
    model.dof_damping[:] *= params.damping
    mujoco.mj_setConst(model, mujoco.MjData(model))
    # mj_setConst leaves the compiler's statistics at the unscaled masses, where MuJoCo's
    # compiler takes them after its scaling (settotalmass): they follow the domain's masses
    # as a compile would, so halfcheetah's source equals its environment's model. (MJX's
    # physics reads neither: its solver scales by the trace of the current mass matrix.)
    model.stat.meaninertia = model.dof_M0.mean()
    model.stat.meanmass = model.body_mass[1:].mean()
    return model


def _topology(model: mujoco.MjModel) -> tuple:
    return (model.nbody, model.njnt, model.ngeom, model.nv, model.nu,
            tuple(model.body_parentid), tuple(model.jnt_type), tuple(model.geom_type),
            tuple(model.geom_contype), tuple(model.geom_conaffinity))


def _leaves(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The brax System leaves of a compiled model, by path."""
    from brax.io import mjcf

    with warnings.catch_warnings(), sharding.models_on_this_process():
        warnings.simplefilter("ignore")  # brax warns on every load that it is unmaintained
        system = mjcf.load_model(model)
    flat, _ = jax.tree_util.tree_flatten_with_path(system)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


@functools.lru_cache(maxsize=None)
def _reference_leaves(robot: str) -> dict[str, np.ndarray]:
    return _leaves(compile_domain(Domain(robot)))


@functools.lru_cache(maxsize=None)
def _env_system(robot: str):
    """The brax environment's model, flattened: (paths, leaves, treedef)."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(registry.make_brax_env(robot).sys)
    return tuple(jax.tree_util.keystr(p) for p, _ in flat), tuple(l for _, l in flat), treedef


@struct.dataclass
class DomainBatch:
    """The model of several domains of one robot.

    `leaves` holds, by leaf path, the model leaves that differ between domains,
    each with a leading axis of `num_domains`; every other leaf is the brax
    environment's own.
    """

    leaves: dict[str, jax.Array]
    robot: str = struct.field(pytree_node=False)
    num_domains: int = struct.field(pytree_node=False)

    def model(self, leaves: dict[str, jax.Array] | None = None):
        """The brax System with `leaves` (default: this batch's, stacked) in place."""
        leaves = self.leaves if leaves is None else leaves
        paths, base, treedef = _env_system(self.robot)
        return treedef.unflatten([leaves.get(p, b) for p, b in zip(paths, base)])

    def domain_model(self, index):
        """The model of domain `index` (an int or a traced scalar)."""
        return self.model({p: v[index] for p, v in self.leaves.items()})

    def batched_model(self):
        """(model, in_axes) for `jax.vmap` over the domain axis."""
        paths, _, treedef = _env_system(self.robot)
        in_axes = treedef.unflatten([0 if p in self.leaves else None for p in paths])
        return self.model(), in_axes


def concat_batches(first: DomainBatch, second: DomainBatch) -> DomainBatch:
    """`first`'s domains, then `second`'s, in one batch; a leaf that only one of them
    varies is the environment's own in the other's domains."""
    if first.robot != second.robot:
        raise ValueError(f"domains of {first.robot} and {second.robot} cannot share a batch")
    paths, env_leaves, _ = _env_system(first.robot)
    own = dict(zip(paths, env_leaves))

    def per_domain(batch: DomainBatch, path: str) -> jax.Array:
        if path in batch.leaves:
            return batch.leaves[path]
        return jnp.broadcast_to(own[path], (batch.num_domains, *np.shape(own[path])))

    leaves = {path: jnp.concatenate([per_domain(first, path), per_domain(second, path)])
              for path in sorted({*first.leaves, *second.leaves})}
    return DomainBatch(leaves, first.robot, first.num_domains + second.num_domains)


def build_batch(domains: Sequence[Domain]) -> DomainBatch:
    """One `DomainBatch` from domains of one robot (host-side; before any jit)."""
    if not domains:
        raise ValueError("build_batch needs at least one domain")
    robots = sorted({d.robot for d in domains})
    if len(robots) > 1:
        raise ValueError(f"domains of different robots cannot share a batch: {robots}; "
                         "a batch needs one topology")
    robot = robots[0]
    for domain in domains:
        domain.validate()
    models = [compile_domain(d) for d in domains]
    reference_topology = _topology(compile_domain(Domain(robot)))
    for domain, model in zip(domains, models):
        if _topology(model) != reference_topology:
            raise ValueError(f"domain {domain} has another topology than {robot}'s source model")
    per_domain = [_leaves(m) for m in models]
    reference = _reference_leaves(robot)
    paths, env_leaves, _ = _env_system(robot)
    stacked = {}
    for path, env_leaf in zip(paths, env_leaves):
        values = [leaves[path] for leaves in per_domain]
        if all(np.array_equal(v, reference[path]) for v in values):
            continue  # unchanged by every domain: the environment's own leaf stays
        if not np.array_equal(np.asarray(env_leaf), reference[path]):
            raise ValueError(f"{robot}: the environment sets {path} itself, so a domain cannot "
                             "change it")
        stacked[path] = jnp.asarray(np.stack(values), dtype=env_leaf.dtype)
    return DomainBatch(stacked, robot, len(domains))
