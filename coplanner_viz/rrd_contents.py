"""What a recording says, independent of when and how it was written: shows that one seed gives one recording.

``rerun rrd compare`` compares chunks, and the chunk batcher splits the same rows differently from run to
run (505 against 500 chunks), so it fails on two equal runs. Here a recording is the set of its rows per
entity (static rows apart), each row its timeline values and decoded columns. Left out, as wall-clock
values: the ``series/timing/*`` entities (planning-stage wall times), the ``log_time`` timeline, row ids
and the recording properties (id, start time).

    python -m coplanner_viz.rrd_contents A.rrd B.rrd     # exit 0 if the contents are equal
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

from . import entities as E

WALL_CLOCK_ENTITIES = ("/" + E.SERIES_TIMING, "/__properties")
WALL_CLOCK_COLUMNS = ("rerun.controls.RowId", "log_time")


def contents(path: str | Path) -> dict[str, list[str]]:
    """entity (suffixed " (static)" for static rows) -> its rows as sorted canonical JSON strings."""
    import pyarrow as pa  # lazy: pyarrow
    import rerun as rr  # lazy: rerun (reading a recording only)

    out: dict[str, list[str]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        entity = chunk.entity_path
        if entity.startswith(WALL_CLOCK_ENTITIES):
            continue
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n not in WALL_CLOCK_COLUMNS]
        cols = [rb.column(n) for n in names]
        cols = [c.cast(pa.int64()) if pa.types.is_temporal(c.type) else c for c in cols]  # sim_time
        rows = pa.RecordBatch.from_arrays(cols, names=names).to_pylist()
        key = entity + (" (static)" if chunk.is_static else "")
        out[key] += [json.dumps({k: v for k, v in r.items() if v is not None}, sort_keys=True) for r in rows]
    return {k: sorted(v) for k, v in out.items()}


def differences(a: dict[str, list[str]], b: dict[str, list[str]], limit: int = 5) -> list[str]:
    """Up to ``limit`` lines naming where two recordings' contents differ (empty: equal)."""
    out = [f"only in the first: {e}" for e in sorted(set(a) - set(b))]
    out += [f"only in the second: {e}" for e in sorted(set(b) - set(a))]
    for e in sorted(set(a) & set(b)):
        if a[e] != b[e]:
            extra, missing = set(a[e]) - set(b[e]), set(b[e]) - set(a[e])
            row = next(iter(extra or missing), "")
            out.append(f"{e}: {len(a[e])} vs {len(b[e])} rows, {len(extra)} differ, e.g. {row[:200]}")
    return out[:limit]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m coplanner_viz.rrd_contents A.rrd B.rrd", file=sys.stderr)
        return 2
    a, b = (contents(p) for p in args)
    diff = differences(a, b)
    rows = sum(len(v) for v in a.values())
    print("\n".join(diff) if diff else f"equal contents: {len(a)} entities, {rows} rows (wall-clock values left out)")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
