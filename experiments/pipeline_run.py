"""One robot's whole pipeline (Table 1, Fig. 6, Fig. 7), advanced within a time budget.

    python experiments/pipeline_run.py --name table1_hopper --env hopper [--budget-s 540]
        [--set key=value ...] [--tar OUT.tgz]

Starts `python -m tcrl_jax.train env=<env> <key=value...>` in experiments/runs/<name>/
(git-ignored), or resumes the run found there, and stops it after `--budget-s` seconds
(a killed stage resumes from its last checkpoint next time). So a 10-minute device call
advances the run, and the next call carries the folder back (`--tar` packs it for $OUT;
unpack it into experiments/runs/<name>/ and carry that path). Once the report exists its
numbers are copied to experiments/results/<name>/: report.md, report/, config.json,
provenance.json and every stage's summary.json and metrics.csv. The ablations and
sensitivity studies (Tables 3-7) are the same command with other `--set` overrides,
e.g. `--set tcrl.use_mmd=false`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess
import sys
import tarfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
RUNS = ROOT / "experiments" / "runs"
RESULTS = ROOT / "experiments" / "results"
KEPT = ("report.md", "config.json", "provenance.json")


def run_folder(name: str) -> pathlib.Path | None:
    """The run folder under experiments/runs/<name>/, if one was started."""
    found = sorted(p for p in (RUNS / name).glob("*") if (p / "config.json").exists())
    if len(found) > 1:
        raise SystemExit(f"{RUNS / name} holds several runs: {[p.name for p in found]}")
    return found[0] if found else None


def collect(run_dir: pathlib.Path, name: str) -> pathlib.Path:
    """Copy the report and every stage's numbers (not the checkpoints) to results/<name>/."""
    out = RESULTS / name
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for item in KEPT:
        shutil.copy2(run_dir / item, out / item)
    shutil.copytree(run_dir / "report", out / "report")
    for path in run_dir.rglob("*"):
        if path.name in ("summary.json", "metrics.csv", "domains.json", "targets.json",
                         "screening.png", "shared_stages.json") and "checkpoints" not in path.parts:
            target = out / path.relative_to(run_dir)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    return out


def advance(name: str, env: str, overrides: list[str], budget_s: float,
            tar: str = "") -> bool:
    """Start or resume run `name` for at most `budget_s` seconds; collect its report
    once written; pack its folder into `tar` if given. True once the report exists."""
    run_dir = run_folder(name)
    if run_dir is None:
        command = [f"env={env}", f"run_root={RUNS / name}", *overrides]
    else:
        saved = json.loads((run_dir / "config.json").read_text())
        if saved["env"]["name"] != env:
            raise SystemExit(f"{run_dir} is a run of env={saved['env']['name']}, not {env}")
        command = [f"resume={run_dir}"]  # its saved configuration holds the overrides
    print("# python -m tcrl_jax.train " + " ".join(command), flush=True)
    try:
        status = subprocess.run([sys.executable, "-m", "tcrl_jax.train", *command],
                                cwd=ROOT, timeout=budget_s).returncode
        print(f"# train exited with status {status}")
    except subprocess.TimeoutExpired:
        print(f"# stopped after the budget of {budget_s:.0f} s; run again to resume")
    run_dir = run_folder(name)
    finished = run_dir is not None and (run_dir / "report.md").exists()
    if finished:
        print(f"# report collected in {collect(run_dir, name)}")
    if tar and run_dir is not None:
        with tarfile.open(tar, "w:gz") as packed:
            packed.add(run_dir, arcname=run_dir.name)
        print(f"# run folder packed into {tar}")
    return finished


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--name", required=True)
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--budget-s", type=float, default=540)
    parser.add_argument("--tar", default="", help="pack the run folder into this .tgz")
    args = parser.parse_args()
    if args.set and run_folder(args.name) is not None:
        raise SystemExit(f"{run_folder(args.name)} exists: it resumes with its saved "
                         f"configuration, so --set {args.set} would be ignored")
    advance(args.name, args.env, args.set, args.budget_s, args.tar)


if __name__ == "__main__":
    main()
