"""Does one device repeat an evaluation to the bit? Evaluate a run's transfer starts again.

    python experiments/repeat_evaluation.py --run table6_eta_5e-5 --repeats 3 \
        --tag halfcheetah_h100 [--study table6 --unpack-dir experiments/carry] [--out DIR]

The transfer stage's step-0 evaluation (every start's policy on its targets, before any
fine-tune: `transfer.prepare_attack`, `loop.evaluate_at` at step 0) has no training in
it: the same policies, targets and keys, one compiled program. The script runs it
`--repeats` times in this process and compares every environment's return with the
first repeat's, bit for bit, and each agent's mean with what the run recorded
(`transfer/start_returns.json`, from the process that ran the stage), and with
`--against`, every environment's return with another process's first repeat (this
script's JSON of the same run: another process, or another XLA setting, on the same
machine; NaN's payload does not survive JSON, so a NaN there compares as the one NaN
Python writes). Repeats that differ within one process point at the device's order of
floating-point sums (e.g. GPU atomics); repeats that agree with each other but not with
the record point at the process (its compiled program, its autotuning) or at another
device. Run it once more
with `XLA_FLAGS=--xla_gpu_deterministic_ops=true` to see what XLA's deterministic mode
changes. `--nudge R` measures how far a rounding-sized change carries instead: repeat i
evaluates every float parameter of the policies times 1 + i·R (R = 2e-7: 1 + R is two
float32 steps above 1), the first repeat unchanged. Writes repeat_evaluation_<tag>.json
after every repeat, so a call stopped early keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402
import pipeline_run  # noqa: E402
import studies  # noqa: E402

from tcrl_jax import loop, transfer  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402

COMPARED = ("eval_return_deterministic", "eval_return_stochastic")


def gaps(now: np.ndarray, then: np.ndarray, equal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|now - then| and the same over max(|then|, 1), in float64: zero where `equal`
    (NaN against NaN too), infinite for a NaN against a number."""
    difference = np.abs(now.astype(np.float64) - then.astype(np.float64))
    difference = np.where(equal, 0.0, np.where(np.isnan(difference), np.inf, difference))
    scale = np.maximum(np.nan_to_num(np.abs(then.astype(np.float64)), nan=1.0), 1.0)
    return difference, difference / scale


def against_first(first: np.ndarray, repeat: np.ndarray) -> dict:
    """How `repeat`'s per-environment returns (agents x envs) differ from `first`'s:
    environments bit-identical, agents whose every environment is, the largest
    difference (infinite for a NaN against a number) and the largest relative to the
    first's magnitude."""
    if first.shape != repeat.shape or first.dtype != repeat.dtype:
        raise ValueError(f"returns of shape {repeat.shape} ({repeat.dtype}) against "
                         f"{first.shape} ({first.dtype}): not the same evaluation")
    bits = np.dtype(f"u{first.itemsize}")
    same = first.view(bits) == repeat.view(bits)  # bit for bit: NaN and -0.0 included
    difference, relative = gaps(repeat, first, same)
    return {"envs_identical": int(same.sum()), "envs": int(same.size),
            "agents_identical": int(same.all(axis=-1).sum()),
            "max_abs_difference": float(difference.max()),
            "max_relative_difference": float(relative.max())}


def against_record(found: dict, recorded: dict) -> dict:
    """Per metric of COMPARED: how many agents' means equal the recorded ones exactly
    (both float32 values written as Python floats; NaN equals NaN), and the largest
    relative gap (infinite for a NaN against a number)."""
    result = {}
    for metric in COMPARED:
        now = np.asarray(found[metric], np.float64)
        then = np.asarray(recorded[metric], np.float64)
        if now.shape != then.shape:
            raise ValueError(f"{metric}: {now.shape[0]} agents here, {then.shape[0]} "
                             "recorded: not the run's transfer stage")
        equal = (now == then) | (np.isnan(now) & np.isnan(then))
        result[metric] = {"agents_equal": int(equal.sum()), "agents": int(now.size),
                          "max_relative_difference": float(gaps(now, then, equal)[1].max())}
    return result


def nudged(policies: dict, scale: float) -> dict:
    """`policies` with every floating-point leaf times `scale` in its own precision
    (unchanged at 1)."""
    if scale == 1.0:
        return policies
    return jax.tree.map(lambda leaf: leaf * np.asarray(scale, leaf.dtype)
                        if np.issubdtype(leaf.dtype, np.floating) else leaf, policies)


def read_against(path: pathlib.Path, recorded: dict) -> dict:
    """Another process's JSON of this script, checked before anything compiles: of the
    same run (the same recorded step-0 returns) and with its first repeat's returns."""
    try:
        other = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise SystemExit(f"--against {path}: not readable as JSON ({error})") from None
    missing = [k for k in ("recorded_start_returns", "first_repeat_returns", "xla_flags",
                           "provenance") if k not in other]
    if missing:
        raise SystemExit(f"--against {path}: lacks {missing}: not a repeat_evaluation "
                         "JSON of this version")
    if other["recorded_start_returns"] != recorded:
        raise SystemExit(f"--against {path}: another run's (its recorded step-0 returns "
                         f"differ from this run's transfer/{loop.START_RETURNS})")
    return other


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a run under experiments/runs/, or a "
                        "run folder, whose transfer stage has recorded its step-0 returns")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--study", default="", choices=["", *sorted(studies.STUDIES)],
                        help="with --unpack-dir: the study whose carried runs to restore "
                        "first")
    parser.add_argument("--unpack-dir", default="")
    parser.add_argument("--against", default="", metavar="JSON", help="another process's "
                        "repeat_evaluation_<tag>.json of the same run, to compare with")
    parser.add_argument("--nudge", type=float, default=0.0, metavar="R",
                        help="repeat i scales the policies' float parameters by 1 + i*R "
                        "(default 0: the same policies every repeat)")
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(common.RESULTS))
    args = parser.parse_args()
    if args.repeats < 1:
        raise SystemExit(f"--repeats {args.repeats}: at least 1")
    if not (args.nudge == 0 or (0 < args.nudge < 1e-3
                                and np.float32(1.0 + args.nudge) != np.float32(1.0))):
        raise SystemExit(f"--nudge {args.nudge}: 0, or from 6e-8 (the least that changes "
                         "1 + R in float32) to below 1e-3, e.g. 2e-7")
    if bool(args.study) != bool(args.unpack_dir):
        raise SystemExit("--study and --unpack-dir go together (restore a study's carried "
                         f"runs); got --study {args.study!r}, --unpack-dir {args.unpack_dir!r}")
    if args.study:
        studies.unpack_carried(studies.STUDIES[args.study], pathlib.Path(args.unpack_dir))
    given = pathlib.Path(args.run)
    run_dir = given if (given / config_lib.RUN_CONFIG).exists() else \
        pipeline_run.run_folder(args.run)
    recorded_path = run_dir / "transfer" / loop.START_RETURNS if run_dir else None
    if recorded_path is None or not recorded_path.exists():
        raise SystemExit(f"--run {args.run!r}: neither a run folder nor a run under "
                         f"{pipeline_run.RUNS} with transfer/{loop.START_RETURNS}")
    recorded = json.loads(recorded_path.read_text())
    other = read_against(pathlib.Path(args.against), recorded) if args.against else None
    config = config_lib.load_run_config(str(run_dir), "transfer")
    attack = transfer.prepare_attack(config, run_dir)
    record = {"run": args.run, "run_folder": str(run_dir),
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "nudge": args.nudge,
              "repeats_requested": args.repeats, "recorded_start_returns": recorded,
              # The first repeat's seconds include compiling the evaluation.
              "repeats": [],
              "command": "python experiments/repeat_evaluation.py " + " ".join(sys.argv[1:]),
              "provenance": common.provenance()}
    first = None
    for index in range(args.repeats):
        start = time.perf_counter()
        scale = float(np.float32(1.0 + index * args.nudge))  # as applied to float32
        found = loop.evaluate_at(attack.ppo, attack.eval_env,
                                 nudged(attack.policies, scale), attack.eval_key, 0)
        returns = np.asarray(found["eval_returns"])
        if first is None:
            first = returns
            # Every float32 return written exactly, for another process's --against.
            record["first_repeat_returns"] = returns.tolist()
            if other is not None:
                record["against"] = {
                    "json": args.against, "xla_flags": other["xla_flags"],
                    "device": other["provenance"].get("device"),
                    **against_first(np.asarray(other["first_repeat_returns"], returns.dtype),
                                    returns)}
        record["repeats"].append({
            "seconds": round(time.perf_counter() - start, 2), "scale": scale,
            **{metric: [float(v) for v in found[metric]] for metric in COMPARED},
            "against_first_repeat": against_first(first, returns),
            "against_record": against_record(found, recorded)})
        path = common.write(f"repeat_evaluation_{args.tag}", record, pathlib.Path(args.out))
        done = record["repeats"][-1]
        print(f"# repeat {index + 1}: {done['seconds']} s; environments identical to the "
              f"first repeat: {done['against_first_repeat']['envs_identical']} of "
              f"{done['against_first_repeat']['envs']}; agents equal to the record "
              f"(deterministic): {done['against_record'][COMPARED[0]]['agents_equal']} of "
              f"{done['against_record'][COMPARED[0]]['agents']}", flush=True)
    if other is not None:
        print(f"# against {args.against}: environments identical "
              f"{record['against']['envs_identical']} of {record['against']['envs']}")
    print(f"# -> {path}")


if __name__ == "__main__":
    main()
