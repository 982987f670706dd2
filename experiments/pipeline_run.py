"""One robot's whole pipeline (Table 1, Fig. 6, Fig. 7), advanced within a time budget.

    python experiments/pipeline_run.py --name table1_hopper --env hopper [--budget-s 540]
        [--set key=value ...] [--tar OUT.tgz] [--unpack CARRIED.tgz]

Starts `python -m tcrl_jax.train env=<env> <key=value...>` in experiments/runs/<name>/
(git-ignored), or resumes the run found there, and stops it within `--budget-s` seconds
(asked to stop 30 s before the end, it checkpoints the step it reached; killed at the
end, it resumes from its last checkpoint next time). So a 10-minute device call
advances the run, and the next call carries the folder back: `--tar` packs it for $OUT
(`pack`: the latest checkpoint of each stage, of a finished stage only its policy, in
parts of at most 15 MiB, the most a device call returns per file); the next call
carries those files and `--unpack` restores the folder from them before resuming (a
warm machine that kept the folder keeps it; a folder that is an earlier state of the
archived run is replaced, and one advanced apart from it is refused). An unfinished stage's checkpoint holds every
environment's physics unless the run was started with `--set checkpoint_env_state=false`
(then a few MB; its resumed stage restarts its episodes), which a run spread over calls
on machines that may be taken back needs. A resumed run keeps its saved configuration:
the first call's `--set` may be given again, other settings are refused. Once the report
exists its
numbers are copied to experiments/results/<name>/: report.md, report/, config.json,
provenance.json and every stage's summary.json and metrics.csv. The ablations and
sensitivity studies (Tables 3-7) are the same command with other `--set` overrides,
e.g. `--set tcrl.use_mmd=false`.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tarfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# This process (and learning.py, which imports it) parses configurations on a GPU too,
# and XLA gives each process's client 75 % of the GPU at its first use: the training
# child then got what was left (under a third of an H200, 2026-12-16). So this process
# allocates as it goes, and the child starts with the environment it was given.
CHILD_ENV = dict(os.environ)
os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"

from tcrl_jax import checkpoint, loop, pipeline, report  # noqa: E402
from tcrl_jax import config as config_lib  # noqa: E402

RUNS = ROOT / "experiments" / "runs"
RESULTS = ROOT / "experiments" / "results"
KEPT = ("report.md", "config.json", "provenance.json")
PART_BYTES = 15 * 2**20
SHARED = report.SHARED_STAGES  # the stages a run copied from another (studies.py)


def run_folder(name: str) -> pathlib.Path | None:
    """The run folder under experiments/runs/<name>/, if one was started."""
    found = sorted(p for p in (RUNS / name).glob("*") if (p / "config.json").exists())
    if len(found) > 1:
        raise SystemExit(f"{RUNS / name} holds several runs: {[p.name for p in found]}")
    return found[0] if found else None


def collect(run_dir: pathlib.Path, name: str) -> pathlib.Path:
    """Copy the report (once written) and the numbers of every stage it did not copy
    from another run (`shared_from`), without checkpoints, to results/<name>/."""
    out = RESULTS / name
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for item in KEPT:
        if (run_dir / item).exists():
            shutil.copy2(run_dir / item, out / item)
    if (run_dir / "report").exists():
        shutil.copytree(run_dir / "report", out / "report")
    shared = [run_dir / stage for stage in shared_from(run_dir)[1]]
    for path in run_dir.rglob("*"):
        if any(path.is_relative_to(stage) for stage in shared):
            continue
        if path.name in ("summary.json", "metrics.csv", "domains.json", "targets.json",
                         "start_returns.json", "unauthorized_domains.json", "screening.png",
                         SHARED) and "checkpoints" not in path.parts:
            target = out / path.relative_to(run_dir)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    return out


def copy_stages(reference: pathlib.Path, run_dir: pathlib.Path, stages) -> None:
    """Copy `stages` of the run folder `reference` into `run_dir`, each whole or not at
    all (a kill mid-copy leaves no half stage)."""
    for stage in stages:
        partial = run_dir / f"{stage}.copying"
        shutil.rmtree(partial, ignore_errors=True)
        shutil.copytree(reference / stage, partial)
        partial.rename(run_dir / stage)


def complete_shared(run_dir: pathlib.Path) -> None:
    """Copy in the stages `run_dir` shares (`shared_from`) that it does not hold, from
    the folder of the run it copied them from (an unpacked archive leaves them out; a
    kill may have stopped the first copy); SystemExit if that run has not finished them
    here."""
    reference, shared = shared_from(run_dir)
    missing = [stage for stage in shared if not (run_dir / stage).exists()]
    unfinished = [stage for stage in missing if not pipeline.is_finished(reference, stage)]
    if unfinished:
        raise SystemExit(f"{run_dir} shares stages {unfinished} with {reference}, which has "
                         "not finished them here: unpack that run first")
    copy_stages(reference, run_dir, missing)


def shared_from(run_dir: pathlib.Path) -> tuple[pathlib.Path, list[str]]:
    """The run folder whose stages `run_dir` copied (studies.py's variants) and which
    stages; (run_dir, []) when it shares none. Found by its name under RUNS, as the
    machine that copied them may keep runs elsewhere."""
    reference, stages = report.copied_stages(run_dir)
    if reference is None:
        return run_dir, []
    return RUNS / reference.parent.name / reference.name, stages


def _left_out(run_dir: pathlib.Path) -> set[pathlib.Path]:
    """What `pack` leaves out: the stages copied from another run (`shared_from`: the
    reference run is carried on its own, and `unpack` copies them back); of each
    stage's checkpoints, every step but the latest, saves a kill left unfinished
    (orbax's temporary folders) and, of a finished stage (its summary.json written),
    the training state and the rows its last checkpoint kept unlogged (logged since).
    A finished stage never resumes and later stages read its policy alone; its training
    state holds every environment's physics (about 4.7 KB per hopper environment), which
    would make the archive hundreds of MB."""
    left_out = {run_dir / stage for stage in shared_from(run_dir)[1]}
    left_out |= set(run_dir.glob("*.copying"))  # a copy a kill stopped: redone on unpacking
    for checkpoints in run_dir.rglob("checkpoints"):
        steps = [p for p in checkpoints.iterdir() if p.name.isdigit()]
        latest = max(steps, key=lambda p: int(p.name), default=None)
        finished = (checkpoints.parent / loop.SUMMARY).exists()
        for item in checkpoints.iterdir():
            if item == latest and finished:
                left_out |= {item / name for name in ("state", checkpoint.UNLOGGED,
                                                      checkpoint.UNLOGGED_POLICIES)}
            elif item != latest and item.name != checkpoint.META:
                left_out.add(item)
    return left_out


def pack(run_dir: pathlib.Path, tar: pathlib.Path) -> list[pathlib.Path]:
    """Pack `run_dir` (less `_left_out`) into `tar`, split into `tar`.partNN
    files of at most PART_BYTES when larger (an earlier call's files there are removed
    first, so none of them is taken for this one; its folder is made if missing);
    returns the files written."""
    tar.parent.mkdir(parents=True, exist_ok=True)
    for old in {tar, *archive_files(tar), *tar.parent.glob(f"{tar.name}*.tmp")}:
        old.unlink(missing_ok=True)
    left_out = _left_out(run_dir)
    # Written under temporary names and renamed at the end, so that a kill mid-pack
    # leaves no archive that the next call would take for whole.
    whole = tar.with_name(f"{tar.name}.tmp")
    with tarfile.open(whole, "w:gz") as packed:  # a folder filtered out takes its contents
        packed.add(run_dir, arcname=run_dir.name,
                   filter=lambda info: None if run_dir.parent / info.name in left_out else info)
    if whole.stat().st_size <= PART_BYTES:
        whole.rename(tar)
        return [tar]
    data, written = whole.read_bytes(), []
    for index, start in enumerate(range(0, len(data), PART_BYTES)):
        part = tar.with_name(f"{tar.name}.part{index:02d}.tmp")
        part.write_bytes(data[start:start + PART_BYTES])
        written.append(part)
    whole.unlink()
    return [part.rename(part.with_suffix("")) for part in written]


def archive_files(carried: pathlib.Path) -> list[pathlib.Path]:
    """The files of a `pack` archive: its parts `carried`.partNN in order, or `carried`
    itself; none if neither exists."""
    parts = sorted(carried.parent.glob(f"{carried.name}.part[0-9][0-9]"))
    return parts or ([carried] if carried.exists() else [])


def _invocations(run_dir: pathlib.Path) -> list[dict]:
    """The run's starts and resumes, oldest first (provenance.json)."""
    path = run_dir / pipeline.PROVENANCE
    return json.loads(path.read_text()) if path.exists() else []


def _packed_invocations(packed: tarfile.TarFile) -> list[dict]:
    """`_invocations` of the run folder a `pack` archive holds."""
    for member in packed.getmembers():
        if member.name.count("/") == 1 and member.name.endswith(f"/{pipeline.PROVENANCE}"):
            return json.load(packed.extractfile(member))
    return []


def unpack(name: str, carried: pathlib.Path) -> None:
    """Restore experiments/runs/<name>/ from `carried` (a `pack` archive, or its parts
    `carried`.partNN); the stages it shares with another run are copied from that run's
    folder, which must be here (unpacked first). A run folder already here is kept when
    the archive holds no invocation it lacks (a warm machine's, or one advanced here
    since), replaced when it is an earlier state of the archived run (its invocations
    the archive's first ones: a folder left from an earlier session), and otherwise
    (the two advanced apart) refused, naming both."""
    parts = archive_files(carried)
    if not parts:
        raise SystemExit(f"--unpack {carried}: neither it nor {carried}.partNN exists")
    data = b"".join(part.read_bytes() for part in parts)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as packed:
        archived = _packed_invocations(packed)
        local = run_folder(name)
        if local is not None:
            here = _invocations(local)
            if archived[:len(here)] != here and here[:len(archived)] != archived:
                last = [entries[-1].get("date") if entries else None for entries in (here, archived)]
                raise SystemExit(
                    f"{local} and {carried} were advanced apart (last invoked {last[0]} here, "
                    f"{last[1]} in the archive): remove the one not wanted")
            if len(archived) <= len(here):
                print(f"# {local} is already here: {carried} not unpacked")
                return
        # Into a sibling folder first: a kill while extracting leaves no half-restored
        # run that the next call would resume.
        unpacking = RUNS / f".{name}.unpacking"
        shutil.rmtree(unpacking, ignore_errors=True)
        unpacking.mkdir(parents=True)
        packed.extractall(unpacking, filter="data")
    for run_dir in unpacking.iterdir():
        try:
            complete_shared(run_dir)
        except SystemExit:
            shutil.rmtree(unpacking)
            raise
    # The folder replaced is moved aside (out of RUNS/<name>, where it would count as a
    # second run) before the new one moves in and removed after: a kill leaves either
    # folder whole, or none and the archive.
    replaced = RUNS / f".{name}.replaced"
    shutil.rmtree(replaced, ignore_errors=True)
    if local is not None:
        print(f"# {local} holds {len(here)} of the archive's {len(archived)} invocations: "
              f"replaced by {carried}")
        local.rename(replaced)
    (RUNS / name).mkdir(parents=True, exist_ok=True)
    for item in unpacking.iterdir():
        item.rename(RUNS / name / item.name)
    unpacking.rmdir()
    shutil.rmtree(replaced, ignore_errors=True)
    print(f"# {run_folder(name)} unpacked from {len(parts)} file(s)")


# Seconds before the budget's end at which the run is asked to stop (SIGTERM): it
# finishes the compiled chunk in flight and checkpoints that step (tcrl_jax/stopping.py).
# Past the budget it is killed, and resumes from its last checkpoint. A GPU's chunk takes
# seconds; a 2-core CPU's, with an evaluation in flight, can take minutes
# (--stop-notice-s).
STOP_NOTICE_S = 30


def run_within(argv: list[str], budget_s: float,
               notice_s: float = STOP_NOTICE_S) -> tuple[str, int]:
    """Run `argv` for at most `budget_s` seconds: SIGTERM `notice_s` before the end
    (at most half the budget), SIGKILL at the end. Returns how it ended ("finished",
    "asked to stop" or "killed") and its exit status.

    A SIGTERM or SIGINT sent to this process is passed on to the child, which stops
    with a checkpoint; then this process exits with 128 + the signal's number instead
    of going on to another run. (Sent to the process group as well, the child gets it
    twice at once and counts it once: tcrl_jax/stopping.py.)"""
    child = subprocess.Popen(argv, cwd=ROOT, env=CHILD_ENV)
    forwarded: list[int] = []

    def forward(signum: int, frame) -> None:
        forwarded.append(signum)
        child.send_signal(signum)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        how, status = _wait_within(child, budget_s, notice_s)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if forwarded:
        name = signal.Signals(forwarded[0]).name
        print(f"# {name}: passed on to the run, which ended with status {status}; resume "
              "it by running this command again", flush=True)
        raise SystemExit(128 + forwarded[0])
    return how, status


def _wait_within(child: subprocess.Popen, budget_s: float,
                 notice_s: float) -> tuple[str, int]:
    notice = min(notice_s, budget_s / 2)
    try:
        return "finished", child.wait(timeout=max(budget_s - notice, 1))
    except subprocess.TimeoutExpired:
        child.terminate()
    try:
        return "asked to stop", child.wait(timeout=max(notice, 1))
    except subprocess.TimeoutExpired:
        child.kill()
        return "killed", child.wait()


def add_stop_notice(parser: argparse.ArgumentParser) -> None:
    """The --stop-notice-s option of the scripts that advance runs within a budget."""
    def seconds(text: str) -> float:
        value = float(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{text!r}: seconds > 0 wanted")
        return value
    parser.add_argument("--stop-notice-s", type=seconds, default=STOP_NOTICE_S,
                        help="seconds before the budget's end at which a run is asked to "
                        "stop and checkpoint (default %(default)s; at most half the budget; "
                        "more on a CPU, whose chunk in flight can take minutes)")


def _train(command: list[str], budget_s: float, notice_s: float = STOP_NOTICE_S) -> bool:
    """`python -m tcrl_jax.train <command>` for at most `budget_s` seconds, asked to stop
    `notice_s` before the end; True if it finished with status 0."""
    print("# python -m tcrl_jax.train " + " ".join(command), flush=True)
    how, status = run_within([sys.executable, "-m", "tcrl_jax.train", *command], budget_s,
                             notice_s)
    if how == "finished":
        print(f"# train exited with status {status}")
        return status == 0
    if how == "asked to stop" and status == 0:
        # Asked during its last stage's end, which stops no stage: nothing is left to resume.
        print(f"# train finished its stages (status 0) after the stop request of the "
              f"{budget_s:.0f} s budget")
        return True
    print(f"# {how} within the budget of {budget_s:.0f} s (status {status}); run again to "
          "resume from its last checkpoint")
    return False


def pending_stages(run_dir: pathlib.Path, until: str = "") -> list[str]:
    """The unfinished stages of the run in `run_dir` up to and including `until` (all of
    its configuration's stages without it: algo=ppo's are the source stage alone)."""
    names = [name for name, _ in pipeline.stages_of(config_lib.load_run_config(str(run_dir)))]
    until = until or names[-1]
    if until not in names:
        raise SystemExit(f"{until!r} is not a stage of {run_dir}; its stages: {names}")
    return [stage for stage in names[:names.index(until) + 1]
            if not pipeline.is_finished(run_dir, stage)]


def advance(name: str, env: str, overrides: list[str], budget_s: float,
            tar: str = "", until: str = "", notice_s: float = STOP_NOTICE_S) -> bool:
    """Start or resume run `name` for at most `budget_s` seconds (asked to stop `notice_s`
    before the end): all its stages, or,
    with `until`, the unfinished ones up to that stage, one `stage=` call each (a
    started run: a study variant, whose first stages were copied from another run).
    Collects its report and numbers once it (or `until`) has finished; packs its folder
    into `tar` if given. True once its last stage (or `until`) is finished."""
    deadline = time.monotonic() + budget_s
    run_dir = run_folder(name)
    if run_dir is None and until:
        raise SystemExit(f"{RUNS / name} holds no run: --until {until} advances a started "
                         "run (run without it first)")
    if run_dir is None:
        _train([f"env={env}", f"run_root={RUNS / name}", *overrides], budget_s, notice_s)
    else:
        saved = json.loads((run_dir / "config.json").read_text())
        if saved["env"]["name"] != env:
            raise SystemExit(f"{run_dir} is a run of env={saved['env']['name']}, not {env}")
        # Its saved configuration holds the overrides.
        if not until:
            _train([f"resume={run_dir}"], budget_s, notice_s)
        while until and (pending := pending_stages(run_dir, until)):
            left = deadline - time.monotonic()
            # A stage started with seconds left would only be killed.
            if left < 30 or not _train([f"resume={run_dir}", f"stage={pending[0]}"], left,
                                       notice_s):
                break
    run_dir = run_folder(name)
    finished = run_dir is not None and not pending_stages(run_dir, until)
    if finished:
        print(f"# numbers collected in {collect(run_dir, name)}")
    if tar and run_dir is not None:
        parts = pack(run_dir, pathlib.Path(tar))
        print(f"# run folder packed into {', '.join(str(p) for p in parts)}")
        if len(parts) > 4:  # a device call returns at most 8 files, 64 MiB in all
            print(f"# warning: {len(parts)} parts of up to 15 MiB may not all come back from "
                  "a device call; a run started with checkpoint_env_state=false packs small")
    return finished


def check_saved_overrides(run_dir: pathlib.Path, env: str, overrides: list[str]) -> None:
    """A run resumes with its saved configuration: `overrides` given again must be what
    it was started with (so the first call's command can be repeated), not new ones."""

    def lines(config: config_lib.Config) -> dict[str, str]:
        return dict(line.split("=", 1) for line in config_lib.format_config(config).splitlines())

    try:
        wanted = lines(config_lib.parse_overrides([f"env={env}", *overrides]))
    except config_lib.ConfigError as error:
        raise SystemExit(f"error: {error}")
    saved = lines(config_lib.from_dict(json.loads((run_dir / config_lib.RUN_CONFIG).read_text())))
    differ = [item for item in overrides
              if wanted[item.partition("=")[0]] != saved[item.partition("=")[0]]]
    if differ:
        raise SystemExit(f"{run_dir} exists and resumes with its saved configuration, which "
                         f"differs in --set {differ}: start another --name for other settings")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--name", required=True, help="the run folder experiments/runs/NAME")
    parser.add_argument("--env", default="hopper", help="the robot (default: %(default)s)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides, as `python -m tcrl_jax.train` takes them")
    parser.add_argument("--budget-s", type=float, default=540,
                        help="seconds this call may take; a stopped run resumes next time")
    add_stop_notice(parser)
    parser.add_argument("--tar", default="", help="pack the run folder into this .tgz")
    parser.add_argument("--unpack", default="",
                        help="first restore the run folder from this --tar archive (or its parts)")
    args = parser.parse_args()
    if args.unpack:
        unpack(args.name, pathlib.Path(args.unpack))
    if args.set and run_folder(args.name) is not None:
        check_saved_overrides(run_folder(args.name), args.env, args.set)
    advance(args.name, args.env, args.set, args.budget_s, args.tar,
            notice_s=args.stop_notice_s)


if __name__ == "__main__":
    main()
