"""Metrics to CSV and TensorBoard, and a one-line progress display with an ETA.

In a multi-process job (sharding.initialize) only process 0 writes files and prints
progress; the others run the same code and read what it wrote.
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
import sys
import time

from tcrl_jax.sharding import is_primary

# metrics.csv's column of seconds of training so far, on the host clock (TensorBoard
# events carry their own wall time, so it is not also a scalar there).
WALL_KEY = "wall_s"


def write_text(path: pathlib.Path, text: str) -> None:
    """Write a text file atomically (process 0 only): a reader never sees half of it."""
    if not is_primary():
        return
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_json(path: pathlib.Path, payload) -> None:
    """Write JSON atomically: a reader never sees half a file."""
    write_text(path, json.dumps(payload, indent=2) + "\n")


def same_json(found, recorded, rtol: float = 1e-5) -> bool:
    """Whether two JSON values are equal, numbers to within `rtol`: draws from the same
    key differ in the last bit between backends (XLA fuses `low + u * span` differently
    on a CPU and a GPU; hopper's transfer targets by up to 1.7e-7 relative)."""
    if isinstance(found, dict) and isinstance(recorded, dict):
        return found.keys() == recorded.keys() and all(
            same_json(found[k], recorded[k], rtol) for k in found)
    if isinstance(found, list) and isinstance(recorded, list):
        return len(found) == len(recorded) and all(
            same_json(a, b, rtol) for a, b in zip(found, recorded))
    numbers = (int, float)
    if isinstance(found, numbers) and isinstance(recorded, numbers) \
            and not isinstance(found, bool) and not isinstance(recorded, bool):
        return math.isclose(found, recorded, rel_tol=rtol, abs_tol=rtol)
    return type(found) is type(recorded) and found == recorded


def record_or_reuse_json(path: pathlib.Path, payload, error: type[Exception], what: str):
    """Write `payload` (atomically) and return it, or, when `path` exists, return what
    it recorded: a resumed run goes on with what it started with (`what`), also on
    another backend. Raise `error` when the recorded value is not `payload` to within
    rounding (`same_json`): then a setting that draws it has changed."""
    if path.exists():
        recorded = json.loads(path.read_text())
        if not same_json(payload, recorded):
            raise error(f"{path}: the {what} drawn now differ from those this run trained on "
                        "(another seed or domains.* setting?)")
        return recorded
    if is_primary():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, payload)
    return payload


def write_npz(path: pathlib.Path, **arrays) -> None:
    """Write arrays to a .npz file atomically."""
    import numpy as np

    if not is_primary():
        return
    tmp = path.with_name("tmp-" + path.name)
    np.savez(tmp, **arrays)
    tmp.replace(path)


def read_npz(path: pathlib.Path, shapes: dict[str, tuple[int, ...]]) -> dict:
    """The arrays `shapes` names from a .npz file, each of its shape and finite; a
    ValueError naming the file and what it holds otherwise."""
    import numpy as np

    try:
        with np.load(path) as stored:
            arrays = {name: stored[name] for name in shapes}
    except (OSError, KeyError, ValueError) as error:
        raise ValueError(f"{path} cannot be read: {error}") from None
    for name, shape in shapes.items():
        finite = bool(np.isfinite(arrays[name]).all())
        if arrays[name].shape != shape or not finite:
            raise ValueError(f"{path} holds {name} of shape {arrays[name].shape}"
                             f"{'' if finite else ' with non-finite values'}; {shape} "
                             "needed, finite")
    return arrays


def _number(text: str):
    try:
        return int(text)
    except ValueError:
        return float(text)


def read_metrics(path: pathlib.Path) -> tuple[list[str] | None, list[dict]]:
    """(columns, rows) of a metrics.csv; a line cut short by a kill is skipped."""
    if not path.exists():
        return None, []
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        rows = []
        for row in reader:
            try:
                rows.append({k: _number(v) for k, v in row.items()})
            except (TypeError, ValueError):
                continue
        return reader.fieldnames, rows


class TensorBoardScalars:
    """TensorBoard scalar events written and flushed before `add` returns.
    tensorboardX's SummaryWriter hands events to a thread that writes them later, so
    that a kill after its flush() can still lose them; this writes the same events
    itself. It starts with a SessionLog.START at `purge_from`, which on a restart
    hides the directory's earlier events at steps from it on (SummaryWriter's
    purge_step). tensorboardX names an event file by
    the second and host it opens in, and a second file opened in that second would
    truncate the first: the suffix keeps names unique, in the order TensorBoard reads
    them."""

    def __init__(self, log_dir: pathlib.Path, purge_from: int = 0):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog

        log_dir.mkdir(parents=True, exist_ok=True)
        restart = any(log_dir.glob("*tfevents*"))
        self._file = EventsWriter(str(log_dir / "events"), f".{time.time_ns()}")
        # TensorBoard's server takes a run's first START for its session's start and
        # purges on later ones only; files written by SummaryWriter without a
        # purge_step (runs before this class) hold none, so a restart writes two.
        for _ in range(2 if restart else 1):
            self._write(Event(wall_time=time.time(), step=purge_from,
                              session_log=SessionLog(status=SessionLog.START)))

    def _write(self, event) -> None:
        self._file.write_event(event)
        self._file.flush()

    def add(self, step: int, scalars: dict[str, float]) -> None:
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.proto.summary_pb2 import Summary

        self._write(Event(wall_time=time.time(), step=step, summary=Summary(value=[
            Summary.Value(tag=name, simple_value=value) for name, value in scalars.items()])))

    def close(self) -> None:
        self._file.close()


class MetricsLogger:
    """metrics.csv (one row per seed per log step) and TensorBoard events (the mean
    over seeds). Resuming after step S keeps the rows up to S and drops the rest;
    with `rows_per_step`, also a last step with fewer rows (a kill mid-write), which
    the resume logs again. A step goes to TensorBoard before metrics.csv, and a resume
    purges TensorBoard's events from the first step it logs again (the one after the
    last kept row; 0 for a stage started again), so that a kill between the two writes
    loses no TensorBoard point and no step shows twice."""

    def __init__(self, stage_dir: pathlib.Path, resume_after: int | None = None,
                 rows_per_step: int | None = None):
        self._path = stage_dir / "metrics.csv"
        self._fields: list[str] | None = None
        self._rows: list[dict] = []
        self._writes = is_primary()
        if self._path.exists():
            self._fields, rows = read_metrics(self._path)
            self._rows = [row for row in rows
                          if resume_after is not None and row["env_steps"] <= resume_after]
            if rows_per_step and self._rows:
                last = self._rows[-1]["env_steps"]
                if sum(row["env_steps"] == last for row in self._rows) < rows_per_step:
                    self._rows = [row for row in self._rows if row["env_steps"] != last]
            self._rewrite()
        # Events of a killed attempt past the kept rows (all of them, when a stage starts
        # again from no checkpoint) are hidden: every step is logged again.
        purge_from = self._rows[-1]["env_steps"] + 1 if self._rows else 0
        self._tb = TensorBoardScalars(stage_dir / "tensorboard", purge_from
                                      ) if self._writes else None

    def _rewrite(self) -> None:
        if not self._writes:
            return
        tmp = self._path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as handle:
            if self._fields:
                writer = csv.DictWriter(handle, self._fields)
                writer.writeheader()
                writer.writerows(self._rows)
        tmp.replace(self._path)

    def previous_rows(self) -> list[dict]:
        """Rows kept from before a resume."""
        return list(self._rows)

    def log(self, step: int, rows: list[dict[str, float]]) -> None:
        rows = [{"env_steps": step, **row} for row in rows]
        new = self._fields is None
        if new:
            self._fields = list(rows[0])
        self._rows += rows
        if not self._writes:
            return
        means = {}
        for name in rows[0]:
            if name in ("env_steps", "seed", WALL_KEY):
                continue
            values = [row[name] for row in rows if isinstance(row[name], (int, float))]
            if finite := [v for v in values if math.isfinite(v)]:
                means[name] = sum(finite) / len(finite)
        self._tb.add(step, means)
        with self._path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, self._fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerows(rows)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def duration(seconds: float) -> str:
    """`seconds` as a person reads a wait: "45 s", "12 min 05 s", "3 h 20 min"."""
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours:,} h {minutes:02d} min"
    return f"{minutes} min {secs:02d} s" if minutes else f"{secs} s"


class Progress:
    """`stage  steps/total  return  steps/s  ETA`, rewritten in place on a terminal.

    Steps count one agent's env steps; with `agents` > 1 (seeds or screening candidates
    trained side by side) the line says so: `× 3`, `steps/s each`."""

    def __init__(self, stage: str, total: int, stream=sys.stderr, agents: int = 1):
        self.stage, self.total, self.stream = stage, total, stream
        self.each = f" × {agents}" if agents > 1 else ""
        self.silent = not is_primary()
        self.start = time.perf_counter()
        self.first_step: int | None = None

    def update(self, step: int, episode_return: float) -> None:
        if self.silent:
            return
        now = time.perf_counter() - self.start
        if self.first_step is None:  # the first call includes compilation: no rate yet
            self.first_step, self.start = step, time.perf_counter()
            speed, eta = "…", "…"
        else:
            rate = (step - self.first_step) / max(now, 1e-9)
            speed = f"{rate:,.0f}"
            eta = duration((self.total - step) / rate) if rate > 0 else "…"
        line = (f"[{self.stage}] {step:,}/{self.total:,} steps{self.each}  return "
                f"{episode_return:8.2f}  {speed} steps/s{' each' if self.each else ''}  "
                f"ETA {eta}")
        end = "\r" if self.stream.isatty() else "\n"
        print(line, end=end, file=self.stream, flush=True)

    def close(self) -> None:
        if not self.silent and self.stream.isatty():
            print(file=self.stream)
