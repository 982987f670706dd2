"""Time of one gradient of the PPO loss and of the TCRL loss (and of the TCRL gradient
pair of `tcrl.reverse_optimizer`), at several minibatch sizes.

    python experiments/bench_loss.py [--sizes 64,256,1024] [--repeats 20] [--tag cpu]

PPO's minibatch holds 2·n transitions, TCRL's n source + n unauthorized transitions
and n D_auth states (the same samples per gradient step, as in bench_ppo). Hopper's
sizes (11 observations, 3 actions), random inputs. Only the trainers' public `loss` is
used (and `gradients` where the pair exists), so the script runs on older commits too
(for before/after comparisons); a size that fails (out of memory, say) is recorded with
its error.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common  # noqa: E402
from tcrl_jax.agents.ppo import PPO, PPOConfig  # noqa: E402
from tcrl_jax.tcrl.trainer import TCRL, TCRLConfig  # noqa: E402

OBSERVATIONS, ACTIONS = 11, 3


def group(n: int, key: jax.Array) -> dict:
    obs_key, action_key = jax.random.split(key)
    return {"obs": jax.random.normal(obs_key, (n, OBSERVATIONS)),
            "action": jax.random.normal(action_key, (n, ACTIONS)),
            "log_prob": jnp.zeros(n), "advantage": jnp.ones(n), "return": jnp.ones(n)}


def milliseconds(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats * 1e3


def measure(n: int, repeats: int) -> dict:
    config = PPOConfig(steps_per_collect=n * 8, minibatch_size=n)
    ppo = PPO(config, OBSERVATIONS, ACTIONS, 8)
    tcrl = TCRL(config, TCRLConfig(), OBSERVATIONS, ACTIONS, 4, 4, authorized_size=n)
    params = ppo.init_policy(jax.random.key(0))["params"]
    source = group(n, jax.random.key(1))
    tcrl_batch = {"source": source, "unauthorized": group(n, jax.random.key(2)),
                  "authorized": {"obs": source["obs"], "mean": jnp.zeros((n, ACTIONS)),
                                 "log_std": jnp.zeros((n, ACTIONS))}}
    row = {"minibatch": n}

    def loss_gradient(trainer):
        return jax.jit(jax.grad(lambda p, b: trainer.loss(p, b)[0]))

    timed = [("ppo", loss_gradient(ppo), group(2 * n, jax.random.key(3))),
             ("tcrl", loss_gradient(tcrl), tcrl_batch)]
    if hasattr(TCRLConfig, "reverse_optimizer"):  # the gradient pair, from commit e1330aa on
        paired = TCRL(config, TCRLConfig(reverse_optimizer=True), OBSERVATIONS, ACTIONS, 4, 4,
                      authorized_size=n)
        timed.append(("tcrl_reverse_optimizer",
                      jax.jit(lambda p, b: paired.gradients(p, b)[0]), tcrl_batch))
    for name, grad, batch in timed:
        try:
            row[f"{name}_grad_ms"] = milliseconds(grad, params, batch, repeats=repeats)
        except Exception as error:  # noqa: BLE001 (an out-of-memory size is a result)
            row[f"{name}_error"] = str(error).splitlines()[0][:200]
    for name in ("tcrl", "tcrl_reverse_optimizer"):
        if "ppo_grad_ms" in row and f"{name}_grad_ms" in row:
            row[f"{name}_over_ppo"] = row[f"{name}_grad_ms"] / row["ppo_grad_ms"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="64,256,1024")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", default=str(common.RESULTS))
    parser.add_argument("--tag", default=jax.default_backend())
    args = parser.parse_args()
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        rows.append(measure(n, args.repeats))
        print(rows[-1], flush=True)
    path = common.write(f"bench_loss_{args.tag}", {"provenance": common.provenance(),
                                                   "rows": rows}, pathlib.Path(args.out))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
