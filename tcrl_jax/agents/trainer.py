"""What every trainer (PPO, DQN and their TCRL versions) shares as a jit static argument."""

from __future__ import annotations

import jax

from tcrl_jax import evaluation


class StaticByKey:
    """A static argument of jitted functions: objects of one type with equal `_key()`
    compare and hash equal, so they share one compiled program."""

    def _key(self):
        raise NotImplementedError

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other._key() == self._key()

    def __hash__(self) -> int:
        return hash(self._key())


class Trainer(StaticByKey):
    """Trainers with equal settings (`_key()`) share one compiled program."""

    def evaluation_key(self):
        """What `evaluation_policies` depends on; see `Evaluation`."""
        return self._key()

    def init_policy(self, key: jax.Array) -> dict:
        raise NotImplementedError

    def evaluation_policies(self, policy: dict):
        """(deterministic, stochastic) `(obs, key) -> action` of `policy`."""
        raise NotImplementedError

    def evaluate(self, env, policy: dict, key: jax.Array) -> dict[str, jax.Array]:
        """`evaluation.evaluate` of `policy` (a state's `policy()`)."""
        return evaluation.evaluate(env, *self.evaluation_policies(policy), key)

    def acting(self, num_envs: int) -> evaluation.Acting:
        """What an evaluation on `num_envs` environments does with a policy snapshot."""
        return lambda policy: evaluation.mixed_policy(*self.evaluation_policies(policy),
                                                      num_envs)

    def policy_template(self) -> dict:
        """The shapes of `init_policy`'s result, without computing it."""
        return jax.eval_shape(self.init_policy, jax.random.key(0))


class Evaluation(StaticByKey):
    """A trainer's `evaluate` as a jit static argument. Trainers whose evaluation is
    the same program (equal `evaluation_key()`, the same `evaluate`) compare equal here
    though their training differs, so the source PPO, the authorized fine-tune and TCRL
    share one compiled evaluation on environments of one shape."""

    def __init__(self, trainer: Trainer):
        self.trainer = trainer

    def _key(self):
        return type(self.trainer).evaluation_policies, self.trainer.evaluation_key()
