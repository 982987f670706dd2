"""Domains: named physical parameters of one robot, their validation and sampling.

A `Domain` is what a user writes and what run folders store (JSON): scales of
per-body mass and inertia, per-geom sliding friction, per-joint damping, and
absolute radii of the robot's sized geoms. Anything not named keeps the source
value. `DomainParams` is the same information as arrays in model order, which is
what sampling produces under `jit`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tcrl_jax.envs import registry

# Kinds of parameter, as written in domain strings ("size.torso_geom=0.1").
KINDS = ("mass", "inertia", "friction", "damping", "size")
SCALE_KINDS = KINDS[:4]


@dataclasses.dataclass(frozen=True)
class Domain:
    """One robot's physical parameters; unnamed parts keep their source values.

    mass, inertia: body name -> multiplicative scale. friction: geom name -> scale
    of the sliding friction. damping: joint name -> scale of its dofs' damping.
    size: sized geom name -> radius in metres (MuJoCo `size[0]`).
    """

    robot: str
    mass: Mapping[str, float] = dataclasses.field(default_factory=dict)
    inertia: Mapping[str, float] = dataclasses.field(default_factory=dict)
    friction: Mapping[str, float] = dataclasses.field(default_factory=dict)
    damping: Mapping[str, float] = dataclasses.field(default_factory=dict)
    size: Mapping[str, float] = dataclasses.field(default_factory=dict)

    @staticmethod
    def parse(robot: str, text: str) -> "Domain":
        """A domain from `kind.name=value` items separated by commas or spaces,
        e.g. ``"size.torso_geom=0.10,mass.torso=1.2"``; "" is the source domain."""
        values: dict[str, dict[str, float]] = {kind: {} for kind in KINDS}
        for item in text.replace(",", " ").split():
            key, sep, value = item.partition("=")
            kind, dot, name = key.partition(".")
            if not sep or not dot or kind not in KINDS or not name:
                raise ValueError(
                    f"bad domain item {item!r}: expected KIND.NAME=VALUE with KIND in {list(KINDS)}")
            try:
                values[kind][name] = float(value)
            except ValueError:
                raise ValueError(f"bad domain item {item!r}: {value!r} is not a number") from None
        domain = Domain(robot, **values)
        domain.validate()
        return domain

    def to_json(self) -> dict:
        return {"robot": self.robot, **{kind: dict(getattr(self, kind)) for kind in KINDS}}

    @staticmethod
    def from_json(data: Mapping) -> "Domain":
        unknown = set(data) - {"robot", *KINDS}
        if unknown:
            raise ValueError(f"unknown domain fields {sorted(unknown)}; allowed: robot, {list(KINDS)}")
        domain = Domain(data["robot"], **{kind: dict(data.get(kind, {})) for kind in KINDS})
        domain.validate()
        return domain

    def validate(self) -> None:
        """Raise ValueError naming the first unknown name or non-positive value."""
        robot = registry.get_robot(self.robot)
        names = model_names(self.robot)
        allowed = {"mass": names.bodies, "inertia": names.bodies, "friction": names.geoms,
                   "damping": names.joints, "size": robot.sized_geoms}
        what = {"mass": "body", "inertia": "body", "friction": "geom", "damping": "joint",
                "size": "sized geom"}
        for kind in KINDS:
            for name, value in getattr(self, kind).items():
                if name not in allowed[kind]:
                    raise ValueError(f"{self.robot}: unknown {what[kind]} {name!r} in {kind}; "
                                     f"allowed: {list(allowed[kind])}")
                if not (math.isfinite(value) and value > 0):
                    raise ValueError(f"{self.robot}: {kind}.{name}={value} must be a positive "
                                     f"finite {'radius' if kind == 'size' else 'scale'}")


def check_robot(found: Sequence[Domain], robot: str) -> None:
    """A ValueError naming the first of `found` that is a domain of another robot than
    `robot` (a list read from a file: Domain.from_json has validated each)."""
    for index, domain in enumerate(found):
        if domain.robot != robot:
            raise ValueError(f"domain {index} is of robot {domain.robot!r}, but env={robot}")


@struct.dataclass
class DomainParams:
    """A domain (or a batch of them, leading axis) as arrays in model order."""

    mass: jax.Array  # [nbody] scales
    inertia: jax.Array  # [nbody] scales
    friction: jax.Array  # [ngeom] scales of sliding friction
    damping: jax.Array  # [nv] scales, one per dof
    size: jax.Array  # [len(robot.sized_geoms)] radii


def model_names(robot: str) -> registry.ModelNames:
    return registry.ModelNames.of(source_mj_model(robot))


def source_mj_model(robot: str):
    """The compiled MuJoCo model of the robot's brax environment."""
    return registry.make_brax_env(robot).sys.mj_model


def source_radii(robot: str) -> np.ndarray:
    model = source_mj_model(robot)
    names = model_names(robot)
    sized = registry.get_robot(robot).sized_geoms
    return np.array([model.geom_size[names.geoms.index(g), 0] for g in sized])


def to_params(domain: Domain) -> DomainParams:
    """The arrays of `domain` (host-side; the domain must be valid)."""
    names = model_names(domain.robot)
    sized = registry.get_robot(domain.robot).sized_geoms

    def fill(values: Mapping[str, float], order: Sequence[str], default: np.ndarray):
        out = default.astype(np.float64).copy()
        for name, value in values.items():
            out[list(order).index(name)] = value
        return out

    joint_damping = fill(domain.damping, names.joints, np.ones(len(names.joints)))
    return DomainParams(
        mass=fill(domain.mass, names.bodies, np.ones(len(names.bodies))),
        inertia=fill(domain.inertia, names.bodies, np.ones(len(names.bodies))),
        friction=fill(domain.friction, names.geoms, np.ones(len(names.geoms))),
        damping=joint_damping[np.array(names.dof_joint, dtype=int)],
        size=fill(domain.size, sized, source_radii(domain.robot)),
    )


def same_physics(a: Domain, b: Domain) -> bool:
    """Whether two domains set every parameter to the same value."""
    return a.robot == b.robot and all(
        np.allclose(x, y) for x, y in zip(jax.tree.leaves(to_params(a)), jax.tree.leaves(to_params(b))))


def from_params(robot: str, params: DomainParams, tol: float = 1e-9) -> Domain:
    """The `Domain` of one row of arrays; entries equal to the source are omitted."""
    names = model_names(robot)
    params = jax.tree.map(np.asarray, params)
    dof_joint = np.array(names.dof_joint, dtype=int)
    # A joint's damping is read from its first dof (sampling draws one scale per joint).
    first_dof = [int(np.flatnonzero(dof_joint == j)[0]) for j in range(len(names.joints))]

    def named(values, order, default):
        return {n: float(v) for n, v, d in zip(order, values, default) if abs(v - d) > tol}

    sized = registry.get_robot(robot).sized_geoms
    return Domain(
        robot,
        mass=named(params.mass, names.bodies, np.ones(len(names.bodies))),
        inertia=named(params.inertia, names.bodies, np.ones(len(names.bodies))),
        friction=named(params.friction, names.geoms, np.ones(len(names.geoms))),
        damping=named(params.damping[first_dof], names.joints, np.ones(len(names.joints))),
        size=named(params.size, sized, source_radii(robot)),
    )


@dataclasses.dataclass(frozen=True)
class Randomization:
    """How candidate domains are drawn around a source domain ρ.

    Scales are log-uniform in [1/c, c] times the source scale; radii are uniform in
    [r − δ, r + δ]. Kinds not in `kinds` keep the source value. The world body
    carries no mass; it is left alone.
    """

    kinds: tuple[str, ...] = KINDS
    mass_scale: float = 1.5
    inertia_scale: float = 1.5
    friction_scale: float = 1.5
    damping_scale: float = 1.3
    size_delta: float = 0.02

    def validate(self, source: Domain) -> None:
        for kind in self.kinds:
            if kind not in KINDS:
                raise ValueError(f"unknown randomized kind {kind!r}; allowed: {list(KINDS)}")
        for kind in SCALE_KINDS:
            c = getattr(self, f"{kind}_scale")
            if not (math.isfinite(c) and c >= 1.0):
                raise ValueError(f"{kind}_scale={c} must be >= 1 (scales are drawn in [1/c, c])")
        if not (math.isfinite(self.size_delta) and self.size_delta >= 0):
            raise ValueError(f"size_delta={self.size_delta} must be >= 0")
        varied = [k for k in self.kinds
                  if (self.size_delta > 0 if k == "size" else getattr(self, f"{k}_scale") > 1)]
        if not varied:  # every candidate would be the source domain
            raise ValueError(f"randomize={','.join(self.kinds) or '(empty)'} varies nothing: "
                             f"name at least one of {list(KINDS)} whose range is not a point "
                             "(its *_scale > 1, or size_delta > 0)")
        if "size" in self.kinds:
            radii = to_params(source).size
            sized = registry.get_robot(source.robot).sized_geoms
            for name, radius in zip(sized, radii):
                if radius - self.size_delta <= 0:
                    raise ValueError(
                        f"size_delta={self.size_delta} makes {name} (radius {radius:g}) "
                        f"non-positive; allowed: size_delta < {min(radii):g}")

    def upper_corner(self, source: Domain) -> Domain:
        """The domain at the ranges' upper corner: every randomized scale at c, every
        randomized radius at r + δ (the heaviest, thickest domain a draw can come near)."""
        params = to_params(source)
        scale = {kind: getattr(self, f"{kind}_scale") if kind in self.kinds else 1.0
                 for kind in SCALE_KINDS}
        not_world = np.arange(len(params.mass)) > 0  # the world body is left alone
        corner = DomainParams(
            mass=params.mass * np.where(not_world, scale["mass"], 1.0),
            inertia=params.inertia * np.where(not_world, scale["inertia"], 1.0),
            friction=params.friction * scale["friction"],
            damping=params.damping * scale["damping"],
            size=params.size + (self.size_delta if "size" in self.kinds else 0.0))
        return from_params(source.robot, corner)


def sample(key: jax.Array, robot: str, source: DomainParams, randomization: Randomization,
           num: int) -> DomainParams:
    """`num` domains of `robot` around `source` (pure; usable under `jit`)."""
    dof_joint = np.array(model_names(robot).dof_joint, dtype=int)
    keys = dict(zip(KINDS, jax.random.split(key, len(KINDS))))

    def log_uniform(kind, base):
        c = getattr(randomization, f"{kind}_scale")
        if kind not in randomization.kinds or c == 1.0:
            return jnp.broadcast_to(base, (num, *base.shape))
        u = jax.random.uniform(keys[kind], (num, *base.shape), minval=-1.0, maxval=1.0)
        return base * jnp.exp(u * math.log(c))

    def body_scale(kind, base):
        scaled = log_uniform(kind, base)
        return scaled.at[:, 0].set(base[0])  # the world body

    def joint_scale(kind, base):
        # One draw per joint, shared by its dofs (a free joint has six).
        first_dof = np.array([np.flatnonzero(dof_joint == j)[0] for j in range(dof_joint.max() + 1)])
        return log_uniform(kind, base[first_dof])[:, dof_joint]

    size = jnp.broadcast_to(source.size, (num, *source.size.shape))
    if "size" in randomization.kinds and randomization.size_delta > 0:
        size = size + jax.random.uniform(keys["size"], size.shape, minval=-1.0, maxval=1.0) \
            * randomization.size_delta
    return DomainParams(
        mass=body_scale("mass", jnp.asarray(source.mass)),
        inertia=body_scale("inertia", jnp.asarray(source.inertia)),
        friction=log_uniform("friction", jnp.asarray(source.friction)),
        damping=joint_scale("damping", jnp.asarray(source.damping)),
        size=size,
    )
