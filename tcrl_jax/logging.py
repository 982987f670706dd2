"""Metrics to CSV and TensorBoard, and a one-line progress display with an ETA."""

from __future__ import annotations

import csv
import math
import pathlib
import sys
import time


class MetricsLogger:
    """Appends one row per log step to metrics.csv and TensorBoard events."""

    def __init__(self, run_dir: pathlib.Path):
        from tensorboardX import SummaryWriter

        self._path = run_dir / "metrics.csv"
        self._fields: list[str] | None = None
        self._tb = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, step: int, metrics: dict[str, float]) -> None:
        row = {"env_steps": step, **metrics}
        new = self._fields is None
        if new:
            self._fields = list(row)
        with self._path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, self._fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)
        for name, value in metrics.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self._tb.add_scalar(name, value, step)
        self._tb.flush()

    def close(self) -> None:
        self._tb.close()


class Progress:
    """`stage  steps/total  return  steps/s  ETA`, rewritten in place on a terminal."""

    def __init__(self, stage: str, total: int, stream=sys.stderr):
        self.stage, self.total, self.stream = stage, total, stream
        self.start = time.perf_counter()
        self.first_step: int | None = None

    def update(self, step: int, episode_return: float) -> None:
        now = time.perf_counter() - self.start
        if self.first_step is None:  # the first call includes compilation
            self.first_step, self.start = step, time.perf_counter()
            rate, eta = float("nan"), "…"
        else:
            rate = (step - self.first_step) / max(now, 1e-9)
            eta = f"{(self.total - step) / rate:,.0f}s" if rate > 0 else "…"
        line = (f"[{self.stage}] {step:,}/{self.total:,} steps  return {episode_return:8.2f}  "
                f"{rate:,.0f} steps/s  ETA {eta}")
        end = "\r" if self.stream.isatty() else "\n"
        print(line, end=end, file=self.stream, flush=True)

    def close(self) -> None:
        if self.stream.isatty():
            print(file=self.stream)
