"""Crafted pickles through `import scenarionet`: every file ends with exit 0 or 2, no traceback, no hang,
no code run, bounded memory (issue 39's pickle figure).

    python bench/fuzz_pickles.py [--cases 100] [--seed 0] [--source ../shared/data/scenarionet/X.pkl]

The cases: byte-level mutations of a real ScenarioNet file (flipped bytes, truncations, spliced opcodes),
and hand-written hostile streams (globals that run code, calls of numpy.ndarray, declared-length bombs,
deep nesting, quadratic copies) in protocols 0-5. A payload that ran would create a sentinel file.
Each case is a fresh process with a 10 s limit; the figure is the count of each ending and the peak RSS.
"""

from __future__ import annotations

import argparse
import pickle
import random
import resource
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SOURCE = ROOT.parent / "shared/data/scenarionet/sd_nuscenes_v1.0-mini_scene-1100.pkl"


def _global(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _call(module: str, name: str, arg: str, proto: int) -> bytes:
    head = pickle.PROTO + bytes([proto]) if proto >= 2 else b""
    return (
        head
        + _global(module, name)
        + pickle.MARK
        + pickle.STRING
        + repr(arg).encode()
        + b"\n"
        + pickle.TUPLE
        + pickle.REDUCE
        + pickle.STOP
    )


def hostile(sentinel: Path) -> list[bytes]:
    """Streams that would run code, allocate without bound or recurse without end if loaded naively."""
    cmd = f"touch {sentinel}"
    out = []
    for proto in range(6):
        out += [
            _call("os", "system", cmd, proto),
            _call("posix", "system", cmd, proto),
            _call("subprocess", "getoutput", cmd, proto),
            _call("builtins", "eval", f"__import__('os').system({cmd!r})", proto),
            _call("builtins", "exec", f"open({str(sentinel)!r}, 'w')", proto),
            _call("builtins", "open", str(sentinel), proto),
        ]
    out += [
        _call("numpy", "ndarray", "x", 2),  # ndarray may be named, never called
        _global("builtins", "getattr") + pickle.STOP,
        _global("collections", "defaultdict")
        + pickle.MARK
        + _global("os", "system")
        + pickle.TUPLE
        + pickle.REDUCE
        + pickle.STOP,
        pickle.PROTO + b"\x04" + pickle.BINBYTES8 + struct.pack("<Q", 1 << 34) + pickle.STOP,
        pickle.PROTO + b"\x05" + pickle.BYTEARRAY8 + struct.pack("<Q", 1 << 34) + pickle.STOP,
        pickle.PROTO + b"\x04" + pickle.BINUNICODE8 + struct.pack("<Q", 1 << 34) + pickle.STOP,
        pickle.PROTO + b"\x04" + pickle.FRAME + struct.pack("<Q", 1 << 40) + pickle.NONE + pickle.STOP,
        pickle.PROTO + b"\x02" + pickle.EMPTY_LIST * 200_000 + pickle.APPEND * 199_999 + pickle.STOP,  # deep nesting
        pickle.PROTO + b"\x02" + pickle.MARK * 100_000 + pickle.STOP,
        pickle.PROTO + b"\x02" + pickle.LONG1 + b"\xff" + b"\x7f" * 255 + pickle.STOP,
        b"",
        b"\x80\x05",
    ]
    return out


def mutations(data: bytes, n: int, rng: random.Random) -> list[bytes]:
    out = []
    for i in range(n):
        b = bytearray(data)
        kind = i % 4
        if kind == 0:  # flip a few bytes
            for _ in range(rng.randint(1, 8)):
                b[rng.randrange(len(b))] = rng.randrange(256)
        elif kind == 1:  # truncate
            b = b[: rng.randrange(1, len(b))]
        elif kind == 2:  # splice a random opcode
            pos = rng.randrange(2, len(b))
            b[pos:pos] = bytes(
                [rng.choice(b"()0123456789IJKLMNPQRSTUVXabcdeghijklmopqrstu\x80\x81\x82\x85\x8c\x8d\x8e\x94\x95\x96")]
            )
        else:  # overwrite a 4-byte length-like field with a huge value
            pos = rng.randrange(2, len(b) - 4)
            b[pos : pos + 4] = struct.pack("<I", rng.choice([0xFFFFFFFF, 0x7FFFFFFF, 1 << 30]))
        out.append(bytes(b))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--source", type=Path, default=DEFAULT_SOURCE)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sentinel = tmp / "PWNED"
        cases = hostile(sentinel)
        if args.source.is_file():
            cases += mutations(args.source.read_bytes(), max(0, args.cases - len(cases)), random.Random(args.seed))
        cases = cases[: args.cases]
        counts = {"exit 0": 0, "exit 2": 0, "traceback": 0, "other exit": 0, "hang": 0, "code ran": 0}
        for i, data in enumerate(cases):
            path = tmp / f"case{i:03d}.pkl"
            path.write_bytes(data)
            cmd = [
                sys.executable,
                "-m",
                "coplanner_viz",
                "import",
                "scenarionet",
                str(path),
                "-o",
                str(tmp / "out.json"),
            ]
            try:
                p = subprocess.run(cmd, capture_output=True, text=True, timeout=10, cwd=ROOT)
            except subprocess.TimeoutExpired:
                counts["hang"] += 1
                print(f"case {i}: HANG")
                continue
            if "Traceback" in p.stderr:
                counts["traceback"] += 1
                print(f"case {i}: TRACEBACK\n{p.stderr[-800:]}")
            elif p.returncode in (0, 2):
                counts[f"exit {p.returncode}"] += 1
            else:
                counts["other exit"] += 1
                print(f"case {i}: exit {p.returncode}: {p.stderr.strip()[-300:]}")
            if sentinel.exists():
                counts["code ran"] += 1
                print(f"case {i}: CODE RAN")
                sentinel.unlink()
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KiB -> GiB
        print(f"{len(cases)} crafted pickles: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        print(f"peak RSS of a case: {peak:.2f} GiB")
        bad = counts["traceback"] + counts["other exit"] + counts["hang"] + counts["code ran"]
        return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
