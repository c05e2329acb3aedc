"""A wall-clock limit per benchmark episode: a hung episode is recorded as failed and the benchmark goes on.

The limit is ``--episode-timeout`` seconds, or by default 10x the median wall time of the same planner
column's finished episodes (a cold limit until ``MIN_SAMPLES`` have finished). The parent updates the limits
in a shared array as episodes finish; inside each worker a 0.5 s interval timer (SIGALRM) compares the
running episode's age with its column's current limit and raises ``EpisodeTimeout`` into it, which
``run_job`` records as the episode's error. The check runs between Python bytecodes, so it stops any
Python-level loop (the path extension that once went round a lane cycle forever); a single compiled call
that never returns is outside its reach.
"""

from __future__ import annotations

import importlib
import signal
import statistics
import threading
import time
from contextlib import contextmanager
from multiprocessing import get_context

FACTOR = 10.0  # default limit: this many times the median episode of the same planner column
MIN_SAMPLES = 3  # finished episodes of a column before its median sets the limit
COLD_LIMIT_S = 1800.0  # [s] limit until then (no fixed --episode-timeout)
CHECK_EVERY_S = 0.5  # [s] timer interval inside a worker
# imported by ``install`` before the first episode (see there)
EPISODE_MODULES = (
    "core.baselines",
    "core.metrics",
    "core.pdm_closed",
    "core.planners",
    "core.refine",
    "core.simulator",
)


class EpisodeTimeout(Exception):
    """An episode ran past its wall-clock limit."""


class EpisodeLimits:
    """Per-column episode limits [s] in shared memory (inherited by spawned workers through the pool's initargs)."""

    def __init__(self, labels: list[str], fixed_s: float | None = None):
        self.labels = list(labels)
        self.fixed_s = fixed_s
        start = fixed_s if fixed_s is not None else COLD_LIMIT_S
        self.values = get_context("spawn").RawArray("d", [start] * max(len(self.labels), 1))
        self._walls: dict[str, list[float]] = {label: [] for label in self.labels}

    def observe(self, result: dict) -> None:
        """A finished (or reused) episode: its wall time moves its column's median limit."""
        label = result.get("planner")
        if self.fixed_s is not None or "error" in result or label not in self._walls or "wall_s" not in result:
            return
        walls = self._walls[label]
        walls.append(float(result["wall_s"]))
        if len(walls) >= MIN_SAMPLES:
            self.values[self.labels.index(label)] = FACTOR * statistics.median(walls)

    def state(self) -> tuple:
        """What a worker needs (picklable into a spawned process)."""
        return (self.labels, self.values, self.fixed_s)


_WORKER: tuple | None = None  # (labels, values, fixed_s) in this process


def install(state: tuple | None) -> None:
    """Make this process enforce the limits (a pool initializer, or the parent when it runs the jobs itself).

    The episode modules are imported first: a timeout raised into a first-time import would leave a
    half-initialised module behind for the next episode.
    """
    global _WORKER
    if state is not None:
        for name in EPISODE_MODULES:
            importlib.import_module(name)
    _WORKER = state


@contextmanager
def episode_limit(label: str):
    """Raise EpisodeTimeout into the body once it runs longer than the current limit of column ``label``."""
    if _WORKER is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    labels, values, fixed_s = _WORKER
    slot = labels.index(label) if label in labels else 0
    start = time.perf_counter()

    def check(signum, frame):
        limit = values[slot]
        age = time.perf_counter() - start
        if age > limit:
            how = "--episode-timeout" if fixed_s is not None else f"{FACTOR:g}x the median of its planner's episodes"
            raise EpisodeTimeout(f"ran {age:.1f} s, past the episode limit of {limit:.3g} s ({how})")

    old = signal.signal(signal.SIGALRM, check)
    signal.setitimer(signal.ITIMER_REAL, CHECK_EVERY_S, CHECK_EVERY_S)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
