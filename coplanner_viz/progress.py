"""Progress of long commands: a tqdm bar on stderr when it is a terminal, nothing otherwise (pipes, --json)."""

from __future__ import annotations

import sys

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
            from tqdm import tqdm

            self.bar = tqdm(total=sim.num_ticks, desc=self.desc, unit="tick", leave=False, file=sys.stderr)
        self.bar.update(1)

    def __enter__(self) -> TickProgress:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
