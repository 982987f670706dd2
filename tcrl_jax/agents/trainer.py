"""What every trainer (PPO, DQN and their TCRL versions) shares as a jit static argument."""

from __future__ import annotations

import jax


class Trainer:
    """Trainers are static arguments of jitted functions: equal settings (`_key()`)
    compare and hash equal, so they share one compiled program."""

    def _key(self):
        raise NotImplementedError

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other._key() == self._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def init_policy(self, key: jax.Array) -> dict:
        raise NotImplementedError

    def policy_template(self) -> dict:
        """The shapes of `init_policy`'s result, without computing it."""
        return jax.eval_shape(self.init_policy, jax.random.key(0))
