"""Plain NumPy references shared by several test modules."""

import numpy as np


def running_discounted_returns(rewards: np.ndarray, dones: np.ndarray,
                               gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """What a reward scaler sees, by a Python loop over time: each step's running
    discounted return per environment, (T, envs), and the returns carried past the
    last step (reset to 0 after a done)."""
    seen, running = [], np.zeros(rewards.shape[1])
    for t in range(len(rewards)):
        running = running * gamma + rewards[t]
        seen.append(running.copy())
        running[dones[t]] = 0.0
    return np.array(seen), running
