"""A command's start-up with the cyclic garbage collector paused.

The imports (torch, numba, shapely), the checkpoint and numba's first dispatch create ~4 x 10^5 tracked objects that
live as long as the process. Collected as they come, they cost ~570 collections of ever larger generations: 0.5-0.6 s
of a ~4 s ``simulate --ticks 1`` (issue 38), almost all of it before the first tick. ``paused_gc`` runs a start-up
without collections; at its end the survivors are frozen (``gc.freeze``: the later collections never scan them again)
and collection resumes, so the run's own garbage is collected as before. The start-up's few cyclic leftovers (~10^5
objects, no change in peak memory) then stay: a fixed amount, once; only the first span of a process freezes, so
a later one (a test suite calling main() again) pauses collection and keeps nothing.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

_frozen = False  # gc.freeze done in this process


@contextmanager
def paused_gc() -> Iterator[None]:
    """No garbage collection inside; then the surviving objects frozen and collection on again. Inside a paused
    span, or where the caller has turned collection off, it changes nothing."""
    global _frozen
    if not gc.isenabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        if not _frozen:  # once per process: a later span (a test suite calling main() again) would freeze the
            gc.freeze()  # garbage of everything run in between, which then is never collected
            _frozen = True
        gc.enable()
