"""Robot name -> brax environment and the physical parameters a domain may change.

Domains are data, not code: each robot declares here, once, which limb sizes are
randomizable and what its default authorized domain is. Everything else (bodies,
geoms, joints) is read from the compiled MuJoCo model.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Mapping

import jax
import mujoco

from tcrl_jax import sharding


@dataclasses.dataclass(frozen=True)
class Robot:
    """One robot: its brax environment and its randomizable limb sizes."""

    name: str
    brax_name: str
    # Geoms whose radius (MuJoCo `size[0]`) a domain may set, in model order.
    sized_geoms: tuple[str, ...]
    # The default authorized domain: {geom name: radius}. Hopper's is the paper's
    # Section 3 example (torso radius 0.05 -> 0.10); the others double the torso's
    # radius the same way, except ant whose torso is a 0.25 sphere carrying the legs
    # (x1.5 keeps the hips outside it).
    authorized_sizes: Mapping[str, float]
    episode_length: int = 1000


ROBOTS: dict[str, Robot] = {
    robot.name: robot
    for robot in (
        Robot(
            "hopper",
            "hopper",
            ("torso_geom", "thigh_geom", "leg_geom", "foot_geom"),
            {"torso_geom": 0.10},
        ),
        Robot(
            "halfcheetah",
            "halfcheetah",
            ("torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"),
            {"torso": 0.092},
        ),
        Robot(
            "ant",
            "ant",
            ("torso_geom", "left_leg_geom", "right_leg_geom", "back_leg_geom",
             "rightback_leg_geom"),
            {"torso_geom": 0.375},
        ),
        Robot(
            "walker2d",
            "walker2d",
            ("torso_geom", "thigh_geom", "leg_geom", "foot_geom",
             "thigh_left_geom", "leg_left_geom", "foot_left_geom"),
            {"torso_geom": 0.10},
        ),
        Robot(
            "humanoid",
            "humanoid",
            ("torso1", "uwaist", "lwaist", "butt", "right_thigh1", "right_shin1",
             "left_thigh1", "left_shin1"),
            {"torso1": 0.14},
        ),
        Robot(
            "inverted_double_pendulum",
            "inverted_double_pendulum",
            ("cpole", "cpole2"),
            {"cpole": 0.09},
        ),
    )
}


def get_robot(name: str) -> Robot:
    """The registered robot `name`; a clear error lists the known ones."""
    if name not in ROBOTS:
        raise ValueError(f"unknown environment {name!r}; allowed: {sorted(ROBOTS)}")
    return ROBOTS[name]


@functools.lru_cache(maxsize=None)
def make_brax_env(name: str):
    """The brax environment of robot `name` on the MJX pipeline (cached: building it
    parses and compiles the XML)."""
    from brax import envs as brax_envs  # heavy import, only when an env is built

    with sharding.models_on_this_process():
        return brax_envs.get_environment(get_robot(name).brax_name, backend="mjx")


def check_line_search_iterations(iterations: int, name: str = "line_search_iterations") -> None:
    """Raise ValueError, naming the value as `name`, unless `iterations` is a cap (>= 1)
    or 0, the environment's own setting."""
    if iterations < 0:
        raise ValueError(f"{name}={iterations} must be >= 1, or 0 for the environment's own")


def with_line_search(model, iterations: int):
    """`model` (a brax System / MJX model) whose solver runs `iterations` line-search
    steps; 0: `model` as it is (EnvConfig.line_search_iterations)."""
    return model.tree_replace({"opt.ls_iterations": iterations}) if iterations else model


def brax_env_with_line_search(name: str, iterations: int):
    """Robot `name`'s brax environment whose solver runs `iterations` line-search steps,
    for brax's own trainers: the cached environment for 0, else a copy (the cached one,
    whose model every domain batch starts from, stays as brax built it)."""
    env = make_brax_env(name)
    if not iterations:
        return env
    env = copy.copy(env)
    env.sys = with_line_search(env.sys, iterations)
    return env


@functools.lru_cache(maxsize=None)
def env_sizes(name: str) -> tuple[int, int]:
    """(observation size, action size) of robot `name`. The observation's shape
    comes from tracing one reset, not running it: brax's `observation_size` resets
    eagerly, op by op, which compiled some 800 small programs (43 s on a 2-core CPU,
    2026-12-15) at every start of a run."""
    env = make_brax_env(name)
    with sharding.models_on_this_process():
        state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
        return int(state.obs.shape[-1]), env.action_size


@dataclasses.dataclass(frozen=True)
class ModelNames:
    """Names of the parts a domain may address, in model order.

    MuJoCo leaves some bodies unnamed (ant's legs); they are called `body<i>`.
    Damping is addressed per joint: a joint's scale applies to all its dofs.
    """

    bodies: tuple[str, ...]
    geoms: tuple[str, ...]
    joints: tuple[str, ...]
    dof_joint: tuple[int, ...]  # joint index of each dof

    @staticmethod
    def of(model: mujoco.MjModel) -> "ModelNames":
        bodies = tuple(model.body(i).name or f"body{i}" for i in range(model.nbody))
        geoms = tuple(model.geom(i).name or f"geom{i}" for i in range(model.ngeom))
        joints = tuple(model.joint(i).name or f"joint{i}" for i in range(model.njnt))
        return ModelNames(bodies, geoms, joints, tuple(int(j) for j in model.dof_jntid))
