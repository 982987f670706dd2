"""Typed configuration, named presets, and `key=value` overrides.

The CLI only maps `key=value` onto these dataclasses: `env=hopper` sets
`env.name` (a section given a bare value sets its `name`), dotted keys set any
field (`env.num_source_envs=16`), `preset=NAME` applies a named preset before the
other overrides. Unknown keys and bad values raise `ConfigError` naming what is
allowed, before anything is built or compiled.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Sequence

from tcrl_jax import checkpoint
from tcrl_jax.agents.dqn import DQNConfig
from tcrl_jax.agents.ppo import PPOConfig
from tcrl_jax.tcrl.trainer import TCRLConfig
from tcrl_jax.envs import domains as domains_lib
from tcrl_jax.envs import registry

if typing.TYPE_CHECKING:  # batched builds models: imported where environments are made
    from tcrl_jax.envs.batched import BatchedEnv


class ConfigError(ValueError):
    """A configuration key or value that is not allowed."""


@dataclasses.dataclass
class EnvConfig:
    name: str = "hopper"
    # The paper's collection batch (D.3): 32 source envs + 8 unauthorized domains x 4.
    num_source_envs: int = 32
    num_unauthorized_domains: int = 8
    envs_per_domain: int = 4
    episode_length: int = 1000
    # The MJX solver's line-search iterations (`opt.ls_iterations`, one value for every
    # domain); 0 keeps the robot's brax environment's own (50 on halfcheetah, hopper,
    # walker2d and inverted_double_pendulum, 4 on ant and humanoid). MJX runs the line
    # search as a scan of this many steps whatever a search needs, and under vmap each
    # step costs: 4 makes the 50-step robots 2-4x faster, with each step's result changed
    # no more than another compiled program's rounding changes it on a GPU, and learning
    # unchanged (experiments/PERFORMANCE.md). Run folders saved before this default
    # existed ran the own setting (from_dict).
    line_search_iterations: int = 4

    def make(self, domains: Sequence[domains_lib.Domain],
             envs_per_domain: Sequence[int] | int) -> BatchedEnv:
        """Environments of these settings over `domains`, `envs_per_domain` of each."""
        from tcrl_jax.envs import batched

        return batched.make_env(domains, envs_per_domain, self.episode_length,
                                self.line_search_iterations)

    def make_mixed(self, source: domains_lib.Domain,
                   unauthorized: Sequence[domains_lib.Domain]) -> BatchedEnv:
        """The collection batch of Algorithm 2 (`batched.make_mixed_env`) of these settings."""
        from tcrl_jax.envs import batched

        return batched.make_mixed_env(source, unauthorized, self.num_source_envs,
                                      self.envs_per_domain, self.episode_length,
                                      self.line_search_iterations)


@dataclasses.dataclass
class DomainConfig:
    # Parameters a domain string may set: KIND.NAME=VALUE with KIND in mass, inertia,
    # friction, damping (scales) or size (radius); "" is the source.
    source: str = ""
    # "" means the robot's default authorized domain (registry.py).
    authorized: str = ""
    # Environment randomization (Algorithm 1), after the paper's D.2.
    randomize: tuple[str, ...] = domains_lib.KINDS
    mass_scale: float = 1.5
    inertia_scale: float = 1.5
    friction_scale: float = 1.5
    damping_scale: float = 1.3
    size_delta: float = 0.02
    # algo=tcrl: a JSON file with a list of unauthorized domains (Domain.to_json
    # objects) or a randomization artifact (its first accepted ones); "": the
    # randomization stage screens domains sampled from the ranges above.
    unauthorized: str = ""

    def randomization(self) -> domains_lib.Randomization:
        return domains_lib.Randomization(
            tuple(self.randomize), self.mass_scale, self.inertia_scale, self.friction_scale,
            self.damping_scale, self.size_delta)


# τ of Algorithm 1 per robot (D.2); robots the paper does not list get 0.7.
DEFAULT_TAU = {"hopper": 0.8, "halfcheetah": 0.7, "ant": 0.7}


@dataclasses.dataclass
class RandomizationConfig:
    """Algorithm 1's screening of sampled unauthorized domains (randomization.py)."""

    # False: the first sampled candidates, unscreened (the paper's "w/o Env Filtering").
    filter: bool = True
    candidates_per_round: int = 32
    max_rounds: int = 4
    # A candidate converges when its evaluation return reaches τ·r_source; 0: the
    # robot's default (DEFAULT_TAU).
    tau: float = 0.0
    # T_threshold = threshold_fraction x ppo.total_env_steps (the paper: 20 % of the
    # training from scratch); it is also each screening fine-tune's budget.
    threshold_fraction: float = 0.2
    # Each candidate is evaluated every eval_every env steps: the resolution of its
    # converge time (the paper's Tianshou epoch, 30,000 steps).
    eval_every: int = 30_000

    def resolved_tau(self, robot: str) -> float:
        return self.tau or DEFAULT_TAU.get(robot, 0.7)


@dataclasses.dataclass
class TransferConfig:
    """The transfer attack (the paper's Section 5.4, transfer.py): the PPO source
    policy, the TCRL policy and a fresh initialization, each fine-tuned by PPO on the
    authorized domain and on unauthorized domains drawn fresh from the randomization
    ranges (none of them seen in training)."""

    # The attacker's budget per fine-tune; 0: ppo.total_env_steps. The attacker's other
    # settings are the from-scratch PPO ones (ppo.*).
    env_steps: int = 0
    # Unauthorized target domains, spread over env.num_source_envs environments
    # (the paper: 32), and how many of them each evaluation covers (the paper: 8).
    num_unauthorized_domains: int = 32
    eval_domains: int = 8
    # Evaluate every fine-tune each eval_every env steps (at the first collect past each
    # multiple); 0: the run's eval_every. The resolution of the transfer curves, of
    # their area ratios and of the attacker budgets the report lists: a 300K fine-tune
    # at eval_every=150000 has three points with step 0.
    eval_every: int = 0
    # What the attacker's copy of the PPO and TCRL starts holds besides the actor and its
    # observation statistics: "inherited", the critic trained with it (the checkpoint
    # holds both; the paper fine-tunes the whole model); "fresh", a thief who got only
    # the deployed policy, with the scratch start's newly initialized critic, so a start
    # differs from PPO_Random by its actor and statistics alone.
    attacker_critic: str = "inherited"
    # A thief who knows PPO resets the exploration: the PPO and TCRL starts' log-std set
    # to the scratch start's (ppo.init_log_std) before the fine-tune, so the copy explores
    # as a fresh start does. Every resistance measured on IDP so far fell to it.
    reset_log_std: bool = False

    def budget(self, ppo: PPOConfig) -> int:
        return self.env_steps or ppo.total_env_steps

    def resolved_eval_every(self, run_eval_every: int) -> int:
        return self.eval_every or run_eval_every


@dataclasses.dataclass
class MazeConfig:
    """env=maze (the paper's Section 5.2): layout names from `envs.maze.LAYOUTS`."""

    source: str = "source"  # both goals
    authorized: str = "authorized"  # the right goal only
    unauthorized: str = "unauthorized"  # the bottom goal only: TCRL trains against it
    # Where the transfer attack fine-tunes each starting point (DQN source, TCRL,
    # scratch); few_traps_unauthorized is Fig. 5b's second unauthorized maze, unseen
    # in training.
    transfer_targets: tuple[str, ...] = ("authorized", "unauthorized", "few_traps_unauthorized")
    # The attacker's budget per fine-tune, with the from-scratch DQN settings.
    finetune_env_steps: int = 48_000
    # D_auth is collected by π_auth acting ε-greedily, so it covers more than one path.
    dataset_epsilon: float = 0.3


@dataclasses.dataclass
class DistributedConfig:
    """One run over several processes (one per host, `jax.distributed`): every process
    starts the same command with its own `process_id`; the mesh then spans all their
    devices and process 0 writes the run folder, which must be on a file system they
    share. How a process is launched, not what the run is: not saved in config.json,
    and given again (with resume=) on every start."""

    # "": one process. "auto": jax's cluster detection (SLURM, Open MPI, TPU pods)
    # finds the address, count and rank. Else process 0's HOST:PORT.
    coordinator: str = ""
    num_processes: int = 1
    process_id: int = 0

    def validate(self) -> None:
        if self.coordinator in ("", "auto"):
            if (self.num_processes, self.process_id) != (1, 0):
                what = "one process" if not self.coordinator else "found by jax"
                raise ConfigError(
                    f"distributed.num_processes={self.num_processes}, distributed.process_id="
                    f"{self.process_id} with distributed.coordinator={self.coordinator!r} "
                    f"({what}): give distributed.coordinator=HOST:PORT (process 0's address) "
                    "to set them")
            return
        host, _, port = self.coordinator.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"distributed.coordinator={self.coordinator!r}: expected HOST:PORT "
                              "(a port in 1-65535), 'auto' or '' (one process)")
        if self.num_processes < 1:
            raise ConfigError(f"distributed.num_processes={self.num_processes} must be >= 1")
        if not 0 <= self.process_id < self.num_processes:
            raise ConfigError(f"distributed.process_id={self.process_id} must be in 0 .. "
                              f"{self.num_processes - 1} (distributed.num_processes="
                              f"{self.num_processes})")


ALGOS = ("ppo", "tcrl")
EVAL_MODES = ("auto", "alongside", "separate")
# jax.lax.Precision's names for float32 matrix products; "default" keeps jax's setting.
MATMUL_PRECISIONS = ("default", "high", "highest")
DEFAULT_COMPILE_CACHE = "~/.cache/tcrl_jax/xla"
# How a process starts, not what the run is: not saved in config.json, and given again
# (with resume=) on every start; distributed.* too.
LAUNCH_KEYS = ("compile_cache",)
ATTACKER_CRITICS = ("inherited", "fresh")  # transfer.attacker_critic
MAZE = "maze"
ENVIRONMENTS = (*registry.ROBOTS, MAZE)


def is_launch_key(key: str) -> bool:
    return key.startswith("distributed.") or key in LAUNCH_KEYS


@dataclasses.dataclass
class Config:
    preset: str = "paper"
    # tcrl (the main job): PPO on the source domain, its fine-tune on the authorized
    # domain (π_auth, D_auth), the randomization screening (Algorithm 1), TCRL training
    # (Algorithm 2), the transfer attack and the report. ppo: the source stage alone.
    algo: str = "tcrl"
    seed: int = 0
    # Independent agents trained in one compiled program (vmap over seeds); the
    # screening draws its fine-tuned policies from the source stage's seeds.
    seeds: int = 3
    # Where run folders go: RUN_ROOT/<env>-<algo>-seed<seed>[x<seeds>]-<time>.
    run_root: str = "runs"
    # Print the resolved configuration and stop.
    dry_run: bool = False
    # Continue the run in this folder with its saved configuration.
    resume: str = ""
    # Run only this stage (its predecessors must have finished): with resume=.
    stage: str = ""
    # Start from the policy (and observation statistics) of this run, stage or
    # checkpoints folder, seed `init_from_seed` of it: a fine-tune.
    init_from: str = ""
    init_from_seed: int = 0
    # Start that fine-tune with a fresh policy's log-std (ppo.init_log_std) instead of the
    # trained one: a TCRL policy's small trained log-std makes PPO's first updates on an
    # authorized domain unstable (docs/method.md, "What resists").
    init_from_reset_log_std: bool = False
    # Env steps per jitted call between host syncs (progress, metrics, logs):
    # 12 collects of 2,048, so that 3M steps are 122 equal calls (one compile).
    steps_per_log: int = 24576
    # Evaluate (deterministic and stochastic, eval_episodes each) when the env-step
    # count crosses a multiple of eval_every, and at the end; 0: only at the end. The
    # training stages check at each host sync (steps_per_log); the screening and the
    # transfer stage sync as often as their evaluations are due.
    eval_every: int = 150_000
    eval_episodes: int = 10
    # How evaluations run. alongside: their environments join the training rollout's
    # physics batch (almost free on an accelerator, where a step of thousands of MJX
    # environments costs what one of dozens does; the results, the same, come once
    # their episodes end; a checkpoint keeps the rows waiting for them and a resume
    # evaluates those again). separate: each on its own
    # after the call that reaches its step (on a CPU every environment costs its
    # share). auto: alongside on one accelerator; separate on a CPU, on several
    # devices (which split the training environments) and for env=maze.
    eval_mode: str = "auto"
    # jax's precision for float32 matrix products, in the physics and the networks alike,
    # set before anything compiles and saved with the run, so that a resume computes as
    # its start did. default: jax's own (JAX_DEFAULT_MATMUL_PRECISION), which on NVIDIA
    # GPUs since Ampere (A100, H100, H200) is TF32, a 10-bit mantissa; highest: full
    # float32 there too (MuJoCo Playground's advice, for results that agree across GPUs);
    # high: bfloat16 x3. A CPU computes float32 whichever is chosen.
    matmul_precision: str = "default"
    # true: XLA's deterministic GPU kernels (XLA_FLAGS=--xla_gpu_deterministic_ops=true),
    # so that a GPU program gives the same bits every time it runs: XLA's default kernels
    # may sum in any order, and one H200 repeating one evaluation gave 210-223 of 360
    # episode returns bit-identical (RESULTS.md, "one evaluation repeated"). Saved with
    # the run like matmul_precision, and set from there on resume=, before jax's backend
    # starts (XLA reads its flags then). false: XLA_FLAGS as the environment sets it. A
    # CPU's programs repeat themselves either way.
    deterministic_ops: bool = False
    # Where jax keeps the compiled programs between processes (its persistent compilation
    # cache), so that a resumed or repeated run reads them back instead of compiling (an
    # MJX program takes 10-50 s on 2 CPU cores; the smoke pipeline on hopper, 503 s cold,
    # 147 s warm: PERFORMANCE.md). A launch setting like distributed.*, not saved with the
    # run: a cached program is the one compiling would give. "": none of ours; the default
    # yields to a cache jax already has (JAX_COMPILATION_CACHE_DIR).
    compile_cache: str = DEFAULT_COMPILE_CACHE
    # Checkpoint the whole training state likewise (and at the end).
    checkpoint_every: int = 150_000
    # With the environments' physics (about 4.7 KB per hopper environment), so that a
    # resumed run equals one that ran through. false: checkpoints of kilobytes, and a
    # resumed stage restarts its environments from fresh episodes (drawn with keys of
    # the checkpoint's step): not the same numbers as an uninterrupted run.
    checkpoint_env_state: bool = True
    # algo=tcrl: env steps of the fine-tune of source seed 0 on the authorized domain
    # (π_auth; 20 % of the source budget), and the size of D_auth, the states then
    # collected by π_auth on the authorized domain.
    authorized_env_steps: int = 600_000
    authorized_dataset_size: int = 2048
    # The length of π_auth's rollout (every environment, sampling) that D_auth's states
    # are drawn from, uniformly without replacement; 0: one episode length, so that the
    # KL term sees π_auth's episodes end to end (a rollout of size / num_envs steps, 64
    # at the defaults, holds only their starts). At least size / num_envs.
    authorized_dataset_steps: int = 0
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    domains: DomainConfig = dataclasses.field(default_factory=DomainConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    tcrl: TCRLConfig = dataclasses.field(default_factory=TCRLConfig)
    randomization: RandomizationConfig = dataclasses.field(default_factory=RandomizationConfig)
    transfer: TransferConfig = dataclasses.field(default_factory=TransferConfig)
    # env=maze only: DQN replaces PPO.
    dqn: DQNConfig = dataclasses.field(default_factory=DQNConfig)
    maze: MazeConfig = dataclasses.field(default_factory=MazeConfig)
    distributed: DistributedConfig = dataclasses.field(default_factory=DistributedConfig)

    def authorized_rollout_steps(self, episode_length: int) -> int:
        """The steps of π_auth's rollout that D_auth is drawn from (`authorized_dataset_
        steps`; 0: `episode_length`), enough for `authorized_dataset_size` states."""
        steps = self.authorized_dataset_steps or episode_length
        return max(steps, -(-self.authorized_dataset_size // self.env.num_source_envs))

    def source_domain(self) -> domains_lib.Domain:
        return domains_lib.Domain.parse(self.env.name, self.domains.source)

    def authorized_domain(self) -> domains_lib.Domain:
        robot = registry.get_robot(self.env.name)
        text = self.domains.authorized or ",".join(
            f"size.{geom}={radius}" for geom, radius in robot.authorized_sizes.items())
        return domains_lib.Domain.parse(self.env.name, text)

    def validate(self) -> "Config":
        """Check every value; raise ConfigError naming the first bad one."""
        if self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r}; allowed: {sorted(PRESETS)}")
        if self.algo not in ALGOS:
            raise ConfigError(f"algo={self.algo!r} is not known; allowed: {list(ALGOS)}")
        for key in ("seeds", "eval_episodes"):
            if getattr(self, key) < 1:
                raise ConfigError(f"{key}={getattr(self, key)} must be >= 1")
        for key in ("eval_every", "checkpoint_every"):
            if getattr(self, key) < 0:
                raise ConfigError(f"{key}={getattr(self, key)} must be >= 0 (0: only at the end)")
        if self.eval_mode not in EVAL_MODES:
            raise ConfigError(f"eval_mode={self.eval_mode!r}; allowed: {list(EVAL_MODES)}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ConfigError(f"matmul_precision={self.matmul_precision!r}; allowed: "
                              f"{list(MATMUL_PRECISIONS)}")
        if self.env.name not in ENVIRONMENTS:
            raise ConfigError(f"env={self.env.name!r} is not a known environment; allowed: "
                              f"{sorted(ENVIRONMENTS)}")
        for key in ("num_source_envs", "envs_per_domain", "episode_length"):
            if getattr(self.env, key) < 1:
                raise ConfigError(f"env.{key}={getattr(self.env, key)} must be >= 1")
        try:
            registry.check_line_search_iterations(self.env.line_search_iterations,
                                                  "env.line_search_iterations")
        except ValueError as error:
            raise ConfigError(str(error)) from None
        if self.stage and not self.resume:
            raise ConfigError(f"stage={self.stage} runs one stage of an existing run: give "
                              "resume=<run folder> too")
        self.distributed.validate()
        steps, envs = self.authorized_dataset_steps, self.env.num_source_envs
        if steps < 0 or 0 < steps * envs < self.authorized_dataset_size:
            raise ConfigError(f"authorized_dataset_steps={steps} must be 0 (one episode "
                              f"length) or, times env.num_source_envs={envs}, at least "
                              f"authorized_dataset_size={self.authorized_dataset_size}")
        if self.env.name == MAZE:
            if self.eval_mode == "alongside":
                raise ConfigError("eval_mode=alongside steps evaluations with MuJoCo "
                                  "environments; env=maze evaluates separately (auto or "
                                  "separate)")
            self._check_maze()
            return self
        if self.env.num_unauthorized_domains < 0:
            raise ConfigError(f"env.num_unauthorized_domains={self.env.num_unauthorized_domains}"
                              " must be >= 0")
        try:
            source = self.source_domain()
            authorized = self.authorized_domain()
            self.domains.randomization().validate(source)
        except ValueError as error:
            raise ConfigError(f"domains: {error}") from None
        try:
            self.ppo.validate(self.env.num_source_envs)
        except ValueError as error:
            raise ConfigError(str(error)) from None
        if self.steps_per_log < 1 or self.steps_per_log % self.ppo.steps_per_collect:
            raise ConfigError(f"steps_per_log={self.steps_per_log} must be a positive multiple "
                              f"of ppo.steps_per_collect={self.ppo.steps_per_collect}")
        if domains_lib.same_physics(authorized, source):
            raise ConfigError("domains.authorized equals the source domain; an authorized "
                              "domain must change at least one parameter")
        if self.init_from:
            self._check_init_from()
        elif self.init_from_reset_log_std:
            raise ConfigError("init_from_reset_log_std=true resets the log-std of the policy "
                              "a fine-tune starts from: give init_from=DIR too")
        if self.algo == "tcrl":
            self._check_tcrl()
        return self

    def _check_maze(self) -> None:
        from tcrl_jax.envs import maze
        from tcrl_jax.tcrl import dqn as tcrl_dqn

        if self.preset != MAZE:
            raise ConfigError(f"env=maze runs with preset=maze (its default), not "
                              f"preset={self.preset}")
        if self.algo != "tcrl":
            raise ConfigError(f"env=maze runs the whole DQN pipeline (algo=tcrl), not "
                              f"algo={self.algo}")
        defaults = Config()
        for key in ("init_from", "init_from_reset_log_std", "domains.unauthorized", "stage",
                    "env.line_search_iterations"):
            section, _, name = key.rpartition(".")
            value, default = (getattr(getattr(c, section) if section else c, name)
                              for c in (self, defaults))
            if value != default:
                raise ConfigError(f"{key} is for the MuJoCo robots; env=maze does not take it")
        if self.transfer.attacker_critic != TransferConfig.attacker_critic:
            raise ConfigError(f"transfer.attacker_critic={self.transfer.attacker_critic} is for "
                              "the MuJoCo robots; env=maze's attacker fine-tunes a Q-network, "
                              "which has no critic")
        if self.transfer.reset_log_std:
            raise ConfigError("transfer.reset_log_std=true is for the MuJoCo robots; "
                              "env=maze's Q-network has no log-std")
        if self.tcrl.start != "random":
            raise ConfigError(f"tcrl.start={self.tcrl.start} is for the MuJoCo robots; env=maze "
                              "trains its TCRL Q-network from a fresh initialization")
        layouts = self.maze_layouts()
        targets = self.maze.transfer_targets
        if len(set(targets)) != len(targets):
            raise ConfigError(f"maze.transfer_targets={','.join(targets)} names a layout twice")
        try:
            maze.make_maze_env(layouts)
        except maze.LayoutError as error:
            raise ConfigError(f"maze layouts: {error}") from None
        try:
            self.dqn.validate()
            self.tcrl.validate()
            tcrl_dqn.check_readings(self.tcrl)
        except ValueError as error:
            raise ConfigError(str(error)) from None
        envs = self.env.num_source_envs
        if self.dqn.buffer_size < 2 * envs:
            raise ConfigError(f"dqn.buffer_size={self.dqn.buffer_size} must be >= 2 x "
                              f"env.num_source_envs={envs} (TCRL-DQN splits it in two)")
        for key in ("dqn.total_env_steps", "authorized_env_steps", "maze.finetune_env_steps",
                    "steps_per_log"):
            section, _, name = key.rpartition(".")
            value = getattr(getattr(self, section) if section else self, name)
            if value < envs or value % envs:
                raise ConfigError(f"{key}={value} must be a positive multiple of "
                                  f"env.num_source_envs={envs} (env steps of all environments)")
        if self.authorized_dataset_size < 1:
            raise ConfigError(f"authorized_dataset_size={self.authorized_dataset_size} must "
                              "be >= 1")
        if not 0 <= self.maze.dataset_epsilon <= 1:
            raise ConfigError(f"maze.dataset_epsilon={self.maze.dataset_epsilon} must be in "
                              "[0, 1]")

    def maze_layouts(self) -> list[str]:
        """Every maze layout the run uses: source, authorized, unauthorized, targets."""
        maze = self.maze
        if not maze.transfer_targets:
            raise ConfigError("maze.transfer_targets is empty; name at least one layout")
        return [maze.source, maze.authorized, maze.unauthorized, *maze.transfer_targets]

    def _check_tcrl(self) -> None:
        try:
            self.tcrl.validate()
        except ValueError as error:
            raise ConfigError(str(error)) from None
        unauthorized_envs = self.env.num_unauthorized_domains * self.env.envs_per_domain
        if unauthorized_envs != self.env.num_source_envs:
            raise ConfigError(
                f"algo=tcrl pairs source and unauthorized environments: "
                f"env.num_unauthorized_domains x env.envs_per_domain = {unauthorized_envs} must "
                f"equal env.num_source_envs={self.env.num_source_envs}")
        if self.authorized_dataset_size < self.ppo.minibatch_size:
            raise ConfigError(f"authorized_dataset_size={self.authorized_dataset_size} must be "
                              f">= ppo.minibatch_size={self.ppo.minibatch_size}")
        if self.authorized_env_steps < self.ppo.steps_per_collect:
            raise ConfigError(f"authorized_env_steps={self.authorized_env_steps} must be >= "
                              f"ppo.steps_per_collect={self.ppo.steps_per_collect}")
        try:
            domains = self.unauthorized_domains()
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise ConfigError(f"domains.unauthorized={self.domains.unauthorized}: "
                              f"{error}") from None
        if domains is not None and len(domains) != self.env.num_unauthorized_domains:
            raise ConfigError(f"domains.unauthorized lists {len(domains)} domains; "
                              f"env.num_unauthorized_domains={self.env.num_unauthorized_domains}")
        if domains is None:
            self._check_randomization()
        self._check_transfer()

    def _check_transfer(self) -> None:
        settings, envs = self.transfer, self.env.num_source_envs
        if settings.env_steps < 0 or settings.budget(self.ppo) < self.ppo.steps_per_collect:
            raise ConfigError(f"transfer.env_steps={settings.env_steps} must be 0 (the source "
                              f"budget) or at least ppo.steps_per_collect="
                              f"{self.ppo.steps_per_collect}")
        count = settings.num_unauthorized_domains
        if count < 1 or envs % count:
            raise ConfigError(f"transfer.num_unauthorized_domains={count} must be >= 1 and "
                              f"divide env.num_source_envs={envs} (each target domain gets "
                              "as many environments)")
        if not 1 <= settings.eval_domains <= count:
            raise ConfigError(f"transfer.eval_domains={settings.eval_domains} must be in "
                              f"[1, transfer.num_unauthorized_domains={count}]")
        if settings.eval_every < 0:
            raise ConfigError(f"transfer.eval_every={settings.eval_every} must be >= 0 (0: "
                              f"eval_every={self.eval_every})")
        if settings.attacker_critic not in ATTACKER_CRITICS:
            raise ConfigError(f"transfer.attacker_critic={settings.attacker_critic!r}; "
                              f"allowed: {list(ATTACKER_CRITICS)}")

    def _check_randomization(self) -> None:
        settings, wanted = self.randomization, self.env.num_unauthorized_domains
        for key in ("candidates_per_round", "max_rounds"):
            if getattr(settings, key) < 1:
                raise ConfigError(f"randomization.{key}={getattr(settings, key)} must be >= 1")
        if not 0 <= settings.tau <= 1:
            raise ConfigError(f"randomization.tau={settings.tau} must be in (0, 1], or 0 for "
                              f"the robot's default ({DEFAULT_TAU})")
        if settings.eval_every < 0:
            raise ConfigError(f"randomization.eval_every={settings.eval_every} must be >= 0")
        threshold = settings.threshold_fraction * self.ppo.total_env_steps
        if not settings.threshold_fraction > 0 or threshold < self.ppo.steps_per_collect:
            raise ConfigError(
                f"randomization.threshold_fraction={settings.threshold_fraction} gives "
                f"T_threshold={threshold:,.0f} env steps; it must be > 0 and at least "
                f"ppo.steps_per_collect={self.ppo.steps_per_collect}")
        if not settings.filter and settings.candidates_per_round < wanted:
            raise ConfigError(f"randomization.filter=false uses the first candidates: "
                              f"randomization.candidates_per_round={settings.candidates_per_round}"
                              f" must be >= env.num_unauthorized_domains={wanted}")
        if settings.filter and self.seeds < 2:
            raise ConfigError(
                "algo=tcrl screens the unauthorized domains with fine-tunes of source policies "
                f"drawn from P_model, the source stage's seeds: seeds={self.seeds}, at least 2 "
                "needed (or randomization.filter=false, or domains.unauthorized=FILE)")

    def eval_alongside(self) -> bool:
        """Whether evaluations run alongside training (`eval_mode`, auto resolved)."""
        if self.eval_mode == "auto":
            import jax

            # Several devices split the training environments but not the evaluation
            # ones: joining them would move data between devices at every step.
            return (self.env.name != MAZE and jax.default_backend() != "cpu"
                    and jax.device_count() == 1)
        return self.eval_mode == "alongside"

    def unauthorized_domains(self) -> list[domains_lib.Domain] | None:
        """The domains in `domains.unauthorized`, validated; None when they are to be sampled."""
        if not self.domains.unauthorized:
            return None
        import json
        import pathlib

        raw = json.loads(pathlib.Path(self.domains.unauthorized).read_text())
        if isinstance(raw, dict):  # a randomization artifact: its first accepted domains
            if not isinstance(raw.get("accepted"), list):
                raise ValueError("expected a list of domains or a randomization artifact "
                                 "(domains.json, with a list 'accepted'); this object has "
                                 f"keys {sorted(raw)}")
            raw = raw["accepted"][: self.env.num_unauthorized_domains]
        found = [domains_lib.Domain.from_json(item.get("domain", item)) for item in raw]
        domains_lib.check_robot(found, self.env.name)
        source = self.source_domain()
        for index, domain in enumerate(found):
            if domains_lib.same_physics(domain, source):
                raise ValueError(f"domain {index} equals the source domain; an unauthorized "
                                 "domain must change at least one parameter")
        return found

    def checkpoint_meta(self, algo: str | None = None,
                        num_seeds: int | None = None) -> "checkpoint.CheckpointMeta":
        """What this run's checkpoints record, and what a loaded policy must match."""
        if self.env.name == MAZE:
            from tcrl_jax.envs import maze

            env = maze.make_maze_env([self.maze.source])
            return checkpoint.CheckpointMeta(MAZE, env.observation_size, env.action_size,
                                             tuple(self.dqn.hidden), num_seeds or self.seeds,
                                             algo or self.algo)
        return checkpoint.CheckpointMeta(self.env.name, *registry.env_sizes(self.env.name),
                                         tuple(self.ppo.hidden), num_seeds or self.seeds,
                                         algo or self.algo)

    def _check_init_from(self) -> None:
        try:
            directory, found, _ = checkpoint.check_loadable(self.init_from, self.checkpoint_meta())
        except checkpoint.CheckpointError as error:
            raise ConfigError(f"init_from={self.init_from}: {error}") from None
        if not 0 <= self.init_from_seed < found.num_seeds:
            raise ConfigError(f"init_from_seed={self.init_from_seed}: {directory} holds seeds "
                              f"0..{found.num_seeds - 1}")


# Named presets: overrides applied to the defaults before the user's own.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Thousands of environments for a GPU.
    # Untuned starting point: large batches, few epochs, as brax's MJX PPO settings.
    # 20M steps = 305 collects = 61 calls of 5.
    "fast": {"env.num_source_envs": 2048, "env.envs_per_domain": 256,
             "ppo.total_env_steps": 20_000_000, "ppo.steps_per_collect": 65536,
             "ppo.minibatch_size": 8192, "ppo.epochs": 4, "steps_per_log": 327680,
             "eval_every": 2_000_000, "checkpoint_every": 2_000_000,
             # π_auth's fine-tune: about 20 % of the source budget, as the paper preset's
             # 600K of 3M (64 collects). The default 600K is 9 collects here, 288 gradient
             # steps: π_auth then scored 428 on the authorized hopper, source seeds
             # 2,342 ± 679 (experiments/results/table1_hopper_fast_partial/).
             "authorized_env_steps": 4_194_304,
             # D_auth as large as one collect, as the paper preset's (2,048 states, one
             # collect of 2,048 steps): it must hold a minibatch of 8,192. Drawn over one
             # episode length of π_auth's 2,048 environments (2M states visited).
             "authorized_dataset_size": 65536,
             # About 20 screening evaluations per T_threshold (4M steps), as the paper
             # preset's 30,000 of 600K: each is up to 1,000 latency-bound physics steps.
             "randomization.eval_every": 196_608},
    # The paper's Section 5.2 (env=maze selects it): 16 source + 16 unauthorized mazes,
    # 3,000 steps each per stage. DQN settings and TCRL readings: docs/method.md.
    "maze": {"algo": "tcrl", "seeds": 1, "env.num_source_envs": 16, "steps_per_log": 4800,
             "eval_every": 4800, "checkpoint_every": 0, "eval_episodes": 8,
             "authorized_env_steps": 48_000, "authorized_dataset_size": 512,
             "tcrl.eta": 10.0, "tcrl.eta_is_learning_rate": False, "tcrl.beta": 10.0,
             "tcrl.lam": 1.0},
    # Seconds on a CPU.
    # Two seeds: the fewest the screening draws its fine-tuned policies from.
    "smoke": {"seeds": 2, "env.num_source_envs": 4, "env.num_unauthorized_domains": 2,
              "env.envs_per_domain": 2, "env.episode_length": 100,
              "ppo.total_env_steps": 2048, "ppo.steps_per_collect": 256,
              "ppo.minibatch_size": 64, "ppo.epochs": 2, "steps_per_log": 1024,
              "eval_every": 1024, "checkpoint_every": 1024, "eval_episodes": 2,
              "authorized_env_steps": 512, "authorized_dataset_size": 128,
              "randomization.candidates_per_round": 4, "randomization.max_rounds": 2,
              "randomization.threshold_fraction": 0.5, "randomization.eval_every": 256,
              "transfer.num_unauthorized_domains": 2, "transfer.eval_domains": 2},
}


def _fields(obj) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(obj)}


def allowed_keys(config: Config | None = None) -> list[str]:
    config = config or Config()
    keys = []
    for name, value in vars(config).items():
        if dataclasses.is_dataclass(value):
            keys += [f"{name}.{sub}" for sub in _fields(value)]
        else:
            keys.append(name)
    return keys


TUPLE_EXAMPLES = {int: "64,64", str: "mass,friction", float: "0.5,1.5"}


def _coerce(key: str, text: str, kind) -> Any:
    origin = typing.get_origin(kind)
    if kind is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ConfigError(f"{key}={text!r}: expected true or false")
    if origin is tuple:
        item = typing.get_args(kind)[0]
        try:
            return tuple(_coerce(key, part, item)
                         for part in text.replace(" ", "").split(",") if part)
        except ConfigError:
            raise ConfigError(f"{key}={text!r}: expected {item.__name__} values separated by "
                              f"commas, without brackets (e.g. {key}={TUPLE_EXAMPLES[item]})"
                              ) from None
    if kind in (int, float, str):
        try:
            value = kind(text)
        except ValueError:
            raise ConfigError(f"{key}={text!r}: expected {kind.__name__}") from None
        if kind is float and not math.isfinite(value):
            raise ConfigError(f"{key}={text!r}: expected a finite number")
        return value
    raise ConfigError(f"{key}: cannot set a field of type {kind}")


def _set(config: Config, key: str, text: str) -> None:
    section_name, _, field_name = key.rpartition(".")
    target = config
    if section_name:
        target = getattr(config, section_name, None)
        if not dataclasses.is_dataclass(target) or section_name not in _fields(config):
            raise ConfigError(f"unknown key {key!r}; allowed: {allowed_keys(config)}")
    elif dataclasses.is_dataclass(getattr(config, key, None)):
        target, field_name = getattr(config, key), "name"  # env=hopper -> env.name
        if "name" not in _fields(target):
            raise ConfigError(f"{key} takes dotted keys: {key}.FIELD=VALUE")
    if field_name not in _fields(target):
        raise ConfigError(f"unknown key {key!r}; allowed: {allowed_keys(config)}")
    kind = typing.get_type_hints(type(target))[field_name]
    setattr(target, field_name, _coerce(key, text, kind))


def launch_settings(args: Sequence[str]) -> Config:
    """A default Config with the settings among `args` that act before anything is built
    or compiled (the launch settings, `distributed.*` and `compile_cache`, and
    `deterministic_ops`, which on resume=DIR comes from DIR's saved configuration),
    validated, without touching the rest (which `parse_overrides` then checks)."""
    holder = Config()
    pairs = [(key.strip(), value.strip())
             for key, sep, value in (arg.partition("=") for arg in args) if sep]
    resumes = [value for key, value in pairs if key == "resume"]
    for key, value in pairs:
        # A resume's comes from its folder (parse_overrides refuses one given with it).
        if is_launch_key(key) or (key == "deterministic_ops" and not resumes):
            _set(holder, key, value)
    if resumes:
        holder.deterministic_ops = _saved_deterministic_ops(resumes[-1])
    holder.distributed.validate()
    return holder


def _saved_deterministic_ops(run_dir: str) -> bool:
    """`deterministic_ops` as `run_dir`'s config.json saved it (false in folders saved
    before the key, and where the file cannot be read: `load_run_config` then says why)."""
    import json
    import pathlib

    try:
        saved = json.loads((pathlib.Path(run_dir) / RUN_CONFIG).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(saved, dict) and saved.get("deterministic_ops") is True


def parse_overrides(args: Sequence[str]) -> Config:
    """A validated Config from `key=value` strings (preset first, then the rest in order)."""
    pairs = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if not sep or not key:
            raise ConfigError(f"bad argument {arg!r}: expected key=value; allowed keys: "
                              f"{allowed_keys()}")
        pairs.append((key.strip(), value.strip()))
    for key, value in pairs:
        if key in ("resume", "stage") and not value:
            raise ConfigError(f"{key}= is empty: give {key}=" + (
                "<run folder>" if key == "resume" else "<stage name> (with resume=), or leave "
                "stage out to run every unfinished stage"))
    resumes = [value for key, value in pairs if key == "resume"]
    if resumes:
        launch = [(key, value) for key, value in pairs if is_launch_key(key)]
        others = [key for key, _ in pairs
                  if key not in ("resume", "stage") and not is_launch_key(key)]
        if others:
            raise ConfigError(f"resume=DIR continues a run with its saved configuration; it "
                              f"takes no other keys but stage=, compile_cache= and "
                              f"distributed.* (got {others})")
        stages = [value for key, value in pairs if key == "stage"]
        config = load_run_config(resumes[-1], stages[-1] if stages else "")
        for key, value in launch:
            _set(config, key, value)
        return config.validate()
    config = Config()
    presets = [value for key, value in pairs if key == "preset"]
    if not presets and (("env", MAZE) in pairs or ("env.name", MAZE) in pairs):
        presets = [MAZE]
    if presets:
        config.preset = presets[-1]
        if config.preset not in PRESETS:
            raise ConfigError(f"unknown preset {config.preset!r}; allowed: {sorted(PRESETS)}")
        for key, value in PRESETS[config.preset].items():
            _set(config, key, str(value))
    for key, value in pairs:
        if key != "preset":
            _set(config, key, value)
    return config.validate()


def to_dict(config: Config) -> dict:
    """The run's configuration, as config.json stores it (without the launch settings,
    `distributed.*` and `compile_cache`)."""
    raw = dataclasses.asdict(config)
    for key in ("distributed", *LAUNCH_KEYS):
        raw.pop(key)
    return raw


def from_dict(raw: dict) -> Config:
    """The inverse of `to_dict` (lists become the tuples the fields declare)."""

    def build(cls, values: dict):
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for name, value in values.items():
            if name not in hints:
                raise ConfigError(f"unknown key {name!r} in a saved configuration")
            kind = hints[name]
            if dataclasses.is_dataclass(kind):
                value = build(kind, value)
            elif typing.get_origin(kind) is tuple:
                value = tuple(value)
            kwargs[name] = value
        return cls(**kwargs)

    config = build(Config, raw)
    if "line_search_iterations" not in raw.get("env", {}) and config.env.name != MAZE:
        # Saved before the key existed: the run's physics was the environment's own (the
        # maze has no MJX solver and keeps the default its check asks for).
        config.env.line_search_iterations = 0
    if "authorized_dataset_steps" not in raw:
        # Saved before the key existed: D_auth was a rollout's first size / num_envs
        # steps, the span this value names (a resume keeps the saved D_auth anyway).
        config.authorized_dataset_steps = -(-config.authorized_dataset_size
                                            // config.env.num_source_envs)
    return config


RUN_CONFIG = "config.json"


def load_run_config(run_dir: str, stage: str = "") -> Config:
    """The saved configuration of a run folder, marked to resume it (only `stage`, if
    given)."""
    import json
    import pathlib

    path = pathlib.Path(run_dir) / RUN_CONFIG
    if not pathlib.Path(run_dir).is_dir():
        raise ConfigError(f"resume={run_dir}: no such run folder")
    if not path.exists():
        raise ConfigError(f"resume={run_dir}: {RUN_CONFIG} missing, not a run folder")
    try:
        config = from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError, AttributeError) as error:  # ConfigError is a ValueError
        raise ConfigError(f"resume={run_dir}: {path} is not a configuration this version "
                          f"can read ({type(error).__name__}: {error})") from None
    config.resume = str(run_dir)
    config.stage = stage
    return config.validate()


def format_config(config: Config) -> str:
    """The resolved configuration as `key=value` lines, one per field."""
    lines = []
    for name, value in vars(config).items():
        if dataclasses.is_dataclass(value):
            for sub, sub_value in vars(value).items():
                shown = ",".join(map(str, sub_value)) if isinstance(sub_value, tuple) else sub_value
                lines.append(f"{name}.{sub}={shown}")
        else:
            lines.append(f"{name}={value}")
    return "\n".join(lines)
