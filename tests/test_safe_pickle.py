"""The bounded restricted unpickler: bombs and hostile pickles end in one line, nothing runs or blows up.

Each hostile stream is written opcode by opcode (never loaded with the plain pickle module), so
the tests say exactly what the file declares.
"""

from __future__ import annotations

import os
import pickle
import struct
from collections import Counter, OrderedDict, defaultdict, deque

import numpy as np
import pytest

from core.importers import ImporterError
from core.importers.safe_pickle import ALLOC_FACTOR, BoundedUnpickler, safe_load, safe_loads

GIB = 1 << 30


def _refused(data: bytes, *words: str, **kw) -> str:
    with pytest.raises(ImporterError) as err:
        safe_loads(data, "bomb.pkl", **kw)
    text = str(err.value)
    assert "\n" not in text and text.startswith("bomb.pkl: "), text
    for w in words:
        assert w in text, text
    return text


def _long1(n: int) -> bytes:
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return pickle.LONG1 + bytes([len(raw)]) + raw


def _global(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


# ------------------------------------------------------------------- declared lengths


def test_a_binbytes8_longer_than_the_file_is_refused_before_allocating():
    data = pickle.PROTO + b"\x04" + pickle.BINBYTES8 + struct.pack("<Q", 16 * GIB) + pickle.STOP
    assert len(data) == 12  # 12 bytes asking for 16 GiB
    _refused(data, "declares a bytes of 17179869184 bytes")


def test_a_bytearray8_longer_than_the_file_is_refused():
    data = pickle.PROTO + b"\x05" + pickle.BYTEARRAY8 + struct.pack("<Q", 16 * GIB) + pickle.STOP
    _refused(data, "bytearray of 17179869184 bytes")


def test_a_frame_longer_than_the_file_is_refused():
    data = pickle.PROTO + b"\x04" + pickle.FRAME + struct.pack("<Q", 1 << 40) + pickle.NONE + pickle.STOP
    _refused(data, "declares a frame of 1099511627776 bytes")


def test_a_binunicode8_longer_than_the_file_is_refused():
    data = pickle.PROTO + b"\x04" + pickle.BINUNICODE8 + struct.pack("<Q", 1 << 36) + b"abc" + pickle.STOP
    _refused(data, "declares a string of 68719476736 bytes")


# ------------------------------------------------------------------- calls that allocate


def test_numpy_ndarray_can_be_named_but_never_called():
    shape = _long1(1 << 34) + pickle.TUPLE1  # (2**34,)
    data = pickle.PROTO + b"\x02" + _global("numpy", "ndarray") + shape + pickle.TUPLE1 + pickle.REDUCE + pickle.STOP
    _refused(data, "refused to call ndarray")
    newobj = pickle.PROTO + b"\x02" + _global("numpy", "ndarray") + shape + pickle.TUPLE1 + pickle.NEWOBJ + pickle.STOP
    _refused(newobj, "NEWOBJ")


def test_reconstruct_with_a_huge_shape_is_charged_against_the_cap():
    data = (
        pickle.PROTO
        + b"\x02"
        + _global("numpy._core.multiarray", "_reconstruct")
        + _global("numpy", "ndarray")
        + _long1(1 << 34)
        + pickle.TUPLE1
        + pickle.SHORT_BINBYTES
        + b"\x01b"
        + pickle.TUPLE3
        + pickle.REDUCE
        + pickle.STOP
    )
    _refused(data, "an array", f"cap of {ALLOC_FACTOR * len(data)} bytes")


def _array_state_bomb(dtype_code: str, payload: bytes) -> bytes:
    """An empty array from _reconstruct, then BUILD with shape (2**28,) and a tiny payload."""
    return (
        pickle.PROTO
        + b"\x02"
        + _global("numpy._core.multiarray", "_reconstruct")
        + _global("numpy", "ndarray")
        + pickle.BININT1
        + b"\x00"
        + pickle.TUPLE1
        + pickle.SHORT_BINBYTES
        + b"\x01b"
        + pickle.TUPLE3
        + pickle.REDUCE
        + pickle.MARK
        + pickle.BININT1
        + b"\x01"
        + _long1(1 << 28)
        + pickle.TUPLE1
        + _global("numpy", "dtype")
        + pickle.SHORT_BINUNICODE
        + bytes([len(dtype_code)])
        + dtype_code.encode()
        + pickle.NEWFALSE
        + pickle.NEWTRUE
        + pickle.TUPLE3
        + pickle.REDUCE
        + pickle.NEWFALSE
        + payload
        + pickle.TUPLE
        + pickle.BUILD
        + pickle.STOP
    )


def test_an_object_array_state_must_bring_one_element_per_slot():
    # numpy itself would allocate 2 GiB of slots for this 2-element list before failing
    _refused(_array_state_bomb("O8", pickle.EMPTY_LIST), "object array of 268435456 slots with 0 elements")
    _refused(_array_state_bomb("f8", pickle.SHORT_BINBYTES + b"\x03abc"), "array data of 3 bytes")


def test_quadratic_container_copies_hit_the_cap():
    # a list of n Nones, then n calls list(that list): n bytes of file, 8 n^2 bytes of copies
    n = 20_000
    base = pickle.EMPTY_LIST + pickle.MARK + pickle.NONE * n + pickle.APPENDS + pickle.BINPUT + b"\x00"
    copy = pickle.BINGET + b"\x01" + pickle.BINGET + b"\x00" + pickle.TUPLE1 + pickle.REDUCE
    head = pickle.PROTO + b"\x02" + _global("builtins", "list") + pickle.BINPUT + b"\x01" + pickle.POP
    data = head + base + pickle.POP + pickle.EMPTY_LIST + pickle.MARK + copy * n + pickle.APPENDS + pickle.STOP
    _refused(data, "list call", "past the cap")
    _refused(data, "cap of 1000000 bytes", max_memory=1_000_000)  # --max-memory below 64x the file


def test_memory_and_recursion_errors_are_one_line(monkeypatch):
    for exc, words in ((MemoryError, "out of memory"), (RecursionError, "nested too deeply")):

        def boom(self, exc=exc):
            raise exc()

        monkeypatch.setattr(BoundedUnpickler, "load", boom)
        _refused(pickle.dumps([1]), words)


# ------------------------------------------------------------------- code that must not run


class _Call:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


PAYLOADS = {
    "system": lambda m: _Call(os.system, f"touch {m}"),
    "eval": lambda m: _Call(eval, f"open('{m}', 'w')"),
    "exec": lambda m: _Call(exec, f"open('{m}', 'w')"),
    "getattr": lambda m: _Call(getattr, "x", "upper"),
    "call": lambda m: _Call(__import__("subprocess").call, ["touch", str(m)]),
}


@pytest.mark.parametrize("name", sorted(PAYLOADS))
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_code_is_refused_in_every_protocol(tmp_path, name, protocol):
    marker = tmp_path / "pwned"
    _refused(pickle.dumps({"metadata": PAYLOADS[name](marker)}, protocol=protocol), "refused", name)
    assert not marker.exists()


def test_a_defaultdict_with_a_callable_factory_is_refused():
    # a factory that is not a plain type could run on a missing key: refused by name
    bad = defaultdict(np.zeros)
    _refused(pickle.dumps(bad, protocol=2), "refused")
    odd = defaultdict(bytes.fromhex)  # a builtin, but not a plain container type
    _refused(pickle.dumps(odd, protocol=4), "refused")


def test_a_dtype_state_cannot_change_the_shared_float64():
    before = np.dtype("f8").byteorder
    data = (
        pickle.PROTO
        + b"\x02"
        + _global("numpy", "dtype")
        + pickle.SHORT_BINUNICODE
        + b"\x02f8"
        + pickle.NEWFALSE
        + pickle.NEWFALSE  # copy=False would hand back numpy's own float64 descriptor
        + pickle.TUPLE3
        + pickle.REDUCE
        + pickle.MARK
        + pickle.BININT1
        + b"\x03"
        + pickle.SHORT_BINUNICODE
        + b"\x01>"
        + pickle.NONE * 3
        + pickle.BININT
        + struct.pack("<i", -1)
        + pickle.BININT
        + struct.pack("<i", -1)
        + pickle.BININT1
        + b"\x00"
        + pickle.TUPLE
        + pickle.BUILD
        + pickle.STOP
    )
    out = safe_loads(data, "dtype.pkl")
    assert out.byteorder == ">" and np.dtype("f8").byteorder == before


# ------------------------------------------------------------------- what real files hold


def test_plain_standard_library_containers_load_as_their_values(tmp_path):
    tracks = defaultdict(dict)
    tracks["a"]["state"] = {"position": np.arange(6.0).reshape(3, 2)}
    data = {
        "tracks": tracks,
        "counts": defaultdict(int, {"VEHICLE": 3}),
        "lists": defaultdict(list, {"x": [1, 2]}),
        "meta": OrderedDict([("dataset", "waymo"), ("ts", np.arange(3) * 0.1)]),
        "c": Counter("aab"),
        "q": deque([1, 2], maxlen=5),
        "fs": frozenset({1}),
        "z": 1 + 2j,
        "s": np.float32(2.5),
    }
    for protocol in (2, 4, 5):
        path = tmp_path / f"c{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        out = safe_load(path)
        assert type(out["tracks"]) is dict and type(out["counts"]) is dict  # a missing key stays a KeyError
        np.testing.assert_array_equal(out["tracks"]["a"]["state"]["position"], np.arange(6.0).reshape(3, 2))
        assert out["counts"] == {"VEHICLE": 3} and out["lists"] == {"x": [1, 2]}
        assert list(out["meta"]) == ["dataset", "ts"] and out["meta"]["dataset"] == "waymo"
        assert out["c"] == Counter("aab") and list(out["q"]) == [1, 2] and out["q"].maxlen == 5
        assert out["fs"] == frozenset({1}) and out["z"] == 1 + 2j and out["s"] == np.float32(2.5)
        with pytest.raises(KeyError):
            out["tracks"]["missing"]
