"""Make the working tree fit a device call, and put it back after.

    python experiments/device_trim.py out NAME [NAME ...]   # before the calls
    python experiments/device_trim.py back                  # after them

A device call carries the tracked files, the untracked ones git does not ignore and its
`carry` paths, 64 MiB in all; with the run archives (`experiments/carry/`), the collected
results (`experiments/results/`) and the wheels (`experiments/runs/whl_min`) the tree is
larger. A study's call reads only its runs' archives and their results folders (a
finished run is known from `results/<name>/report/`), so `out` moves every other archive
and results folder into a git-ignored folder of the tree (`experiments/runs/trimmed/`,
which does not travel) and prints what will travel; `back` moves them back and checks
that git sees nothing missing. NAME: the study's runs and the runs they start from, e.g.
`table1_halfcheetah learning_halfcheetah_gpu_paper table6_eta_1e-5`.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parent.parent
CARRY = ROOT / "experiments" / "carry"
RESULTS = ROOT / "experiments" / "results"
ASIDE = ROOT / "experiments" / "runs" / "trimmed"
WHEELS = ROOT / "experiments" / "runs" / "whl_min"
LIMIT_BYTES = 64 * 2**20


def movable(keep: set[str]) -> list[pathlib.Path]:
    """The archives and results folders of runs not in `keep`."""
    archives = [p for p in sorted(CARRY.glob("*.tgz*")) if p.name.split(".tgz")[0] not in keep]
    folders = [p for p in sorted(RESULTS.iterdir()) if p.is_dir() and p.name not in keep]
    return archives + folders


def trim(keep: set[str]) -> list[pathlib.Path]:
    """Move `movable(keep)` under ASIDE, keeping their paths relative to the tree."""
    if ASIDE.exists() and any(ASIDE.iterdir()):
        raise SystemExit(f"{ASIDE} holds an earlier trim: run `back` first")
    moved = []
    for path in movable(keep):
        target = ASIDE / path.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        path.rename(target)
        moved.append(target)
    return moved


def restore() -> int:
    """Move everything under ASIDE back; how many paths moved."""
    if not ASIDE.exists():
        return 0
    count = 0
    for top in (ASIDE / CARRY.relative_to(ROOT), ASIDE / RESULTS.relative_to(ROOT)):
        for path in sorted(top.iterdir()) if top.exists() else []:
            target = ROOT / path.relative_to(ASIDE)
            if target.exists():
                raise SystemExit(f"{target} exists: {path} not moved back")
            path.rename(target)
            count += 1
    for folder in sorted(ASIDE.rglob("*"), reverse=True):
        folder.rmdir()
    ASIDE.rmdir()
    return count


def carried_bytes() -> int:
    """What a call would carry: the tracked and untracked-not-ignored files present, and
    the wheels."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                             "--exclude-standard"], cwd=ROOT, check=True,
                            capture_output=True).stdout.decode().split("\0")
    files = [ROOT / name for name in dict.fromkeys(listed) if name]
    wheels = list(WHEELS.glob("*")) if WHEELS.exists() else []
    return sum(p.stat().st_size for p in files + wheels if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=("out", "back"))
    parser.add_argument("names", nargs="*", metavar="NAME")
    args = parser.parse_args()
    if args.action == "out":
        if not args.names:
            parser.error("out needs the names of the runs the call reads")
        unknown = [n for n in args.names if not (CARRY / f"{n}.tgz").exists()
                   and not (RESULTS / n).is_dir()]
        if unknown:
            raise SystemExit(f"no archive or results folder named {unknown}")
        moved = trim(set(args.names))
        size = carried_bytes()
        print(f"# {len(moved)} archives and results folders moved to {ASIDE}; a call carries "
              f"{size / 2**20:.1f} MiB with the wheels (limit 64)")
        if size > LIMIT_BYTES:
            raise SystemExit("still over the limit: keep fewer runs")
    else:
        print(f"# {restore()} paths moved back")
        missing = subprocess.run(["git", "ls-files", "--deleted"], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout.split()
        if missing:
            raise SystemExit(f"git sees {len(missing)} tracked files missing, e.g. {missing[:3]}")


if __name__ == "__main__":
    main()
