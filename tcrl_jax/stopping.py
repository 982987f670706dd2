"""Stopping a run cleanly on SIGTERM or SIGINT (Ctrl-C).

Within `requests()`, either signal only marks a stop as asked for: the stage's loop
finishes the compiled chunk in flight, logs its rows, writes a checkpoint of that step
and raises `Stopped`, so that a stop loses no training instead of everything since the
last periodic checkpoint (at `preset=fast`, up to 2M env steps per agent). A second
signal of the same kind acts at once (its default: terminate, or KeyboardInterrupt),
unless it comes within `REPEAT_S` of the first: that is the same request delivered twice,
once to the process group (Ctrl-C, `timeout`) and once forwarded by a parent that runs
this one (experiments/pipeline_run.run_within), and is ignored.
A signal that came where no loop looks (the last chunk, collecting D_auth, writing the
report) stops the run once that stage has finished (tcrl_jax.train.run_stages).

In a multi-process job every process follows process 0's signal, which it learns at
the end of each chunk, so that all of them stop at the same step.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time

from tcrl_jax import sharding

SIGNALS = (signal.SIGTERM, signal.SIGINT)
REPEAT_S = 1.0  # a repeat sooner than this is the first signal delivered twice
# The signals received within `requests()`, in order, each with when it first came
# (time.monotonic).
_asked: dict[int, float] = {}


class Stopped(Exception):
    """A stage stopped by a signal after writing a checkpoint at `env_steps`; or, with
    `env_steps=None`, a run stopped once `stage` finished (the signal came where no loop
    looks for it: the last chunk, D_auth's collection, the report)."""

    def __init__(self, stage: str, env_steps: int | None, signum: int):
        name = signal.Signals(signum).name
        super().__init__(
            f"stopped by {name} after the {stage} stage finished" if env_steps is None else
            f"the {stage} stage stopped by {name} at {env_steps:,} env steps, after writing "
            "a checkpoint there")
        self.stage, self.env_steps, self.signum = stage, env_steps, signum


def _ask(signum: int, frame) -> None:
    now = time.monotonic()
    if signum in _asked:
        if now - _asked[signum] >= REPEAT_S:  # a second request: act at once
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
        return
    _asked[signum] = now
    print(f"\n# {signal.Signals(signum).name}: stopping after the chunk in flight, with a "
          f"checkpoint; the same signal again (after {REPEAT_S:g} s) stops at once",
          file=sys.stderr, flush=True)


@contextlib.contextmanager
def requests():
    """Signals within it ask for a stop. Outside the main thread, where Python cannot
    handle signals, it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    _asked.clear()
    for s in SIGNALS:
        signal.signal(s, _ask)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _asked.clear()


def asked() -> int:
    """The signal that asked for a stop (0: none); process 0's in a multi-process job
    (a collective: every process must call it at the same point)."""
    return sharding.agree(next(iter(_asked), 0))
