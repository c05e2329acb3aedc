"""Progress of long commands: a tqdm bar on stderr when it is a terminal, nothing otherwise (pipes, --json)."""

from __future__ import annotations

import sys
import threading

from core.simulator import SimObserver


def interactive() -> bool:
    return sys.stderr.isatty()


class TickProgress(SimObserver):
    """A closed loop's ticks as a tqdm bar; ``with TickProgress(on, name) as p: simulate(..., p.observers())``."""

    def __init__(self, enabled: bool, desc: str = "ticks"):
        self.enabled = enabled and interactive()
        self.desc = desc
        self.bar = None

    def observers(self, *_) -> list[SimObserver]:
        return [self] if self.enabled else []

    def on_state(self, sim, tick: int) -> None:
        if self.bar is None:  # made on the first tick: an observer may join after the simulation started
            from tqdm import tqdm  # lazy: tqdm (0.1 s of every start-up otherwise)

            self.bar = tqdm(total=sim.num_ticks, desc=self.desc, unit="tick", leave=False, file=sys.stderr)
        self.bar.update(1)

    def __enter__(self) -> TickProgress:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class StageProgress:
    """Named stages of one long call that has no loop of its own to count (``import``: read the log, write the
    scenario) as a tqdm bar whose elapsed time keeps moving during a stage (a 0.5 s refresh thread), so a
    several-second import is visibly working. ``with StageProgress(on, name, stages) as p: p.stage("read") ...``."""

    def __init__(self, enabled: bool, desc: str, stages: tuple[str, ...]):
        self.enabled = enabled and interactive()
        self.desc, self.stages = desc, stages
        self.bar = self._stop = None

    def __enter__(self) -> StageProgress:
        if self.enabled:
            from tqdm import tqdm  # lazy: tqdm (0.1 s of every start-up otherwise)

            self.bar = tqdm(total=len(self.stages), desc=self.desc, unit="stage", leave=False, file=sys.stderr)
            self._stop = threading.Event()
            threading.Thread(target=self._tick, daemon=True).start()
        return self

    def _tick(self) -> None:
        while not self._stop.wait(0.5):
            self.bar.refresh()

    def stage(self, name: str) -> None:
        """Enter stage ``name``: the stages before it are done."""
        if self.bar is not None:
            self.bar.n = self.stages.index(name)
            self.bar.set_postfix_str(name)  # refreshes

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self._stop.set()
            self.bar.close()
            self.bar = None
