"""A bounded, restricted unpickler for scenario pickles (ScenarioNet and our own exports).

Unpickling runs whatever callables a file names, so a hostile file can run code or ask for
unbounded memory (a 33-byte file can declare a 15 GiB ``BINBYTES8`` or call ``numpy.ndarray``
with a huge shape). This reader is the pure-Python ``pickle._Unpickler`` with its dangerous
opcodes replaced:

* globals: only plain containers, numpy arrays / scalars / dtypes (``ALLOWED``); anything else is
  refused by name, so nothing can run code;
* calls (REDUCE, INST, OBJ): only ``CALLABLE``; ``numpy.ndarray`` may be named (as the class that
  ``_reconstruct`` builds) but never called, and NEWOBJ is refused (it calls ``cls.__new__``);
* ``collections.defaultdict`` is admitted with a plain factory (list, dict, set, int, ...) and
  loaded as a plain ``dict``, so a missing key stays a KeyError and never calls the factory;
* sizes: every declared length (bytes, strings, frames, longs) must fit in the file; arrays, dtypes and
  container copies are charged to a budget of ``min(64 x file size, max_memory)``; object arrays
  must bring exactly one element per slot. MemoryError and RecursionError become one-line errors.

What opcodes build without a call is linear in the file size, so the budget bounds the rest.
"""

from __future__ import annotations

import codecs
import io
import pickle
import struct
from collections import Counter, OrderedDict, deque
from pathlib import Path

import numpy as np

try:
    from numpy._core import multiarray, numeric  # numpy >= 2
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray, numeric

from .common import ImporterError

ALLOC_FACTOR = 64  # budget per byte of file
DEFAULT_MAX_MEMORY = 2 << 30  # [bytes] 2 GiB: the budget never exceeds this, however large the file
_POINTER = 8  # [bytes] charged per element a container call copies


class PickleRefused(Exception):
    """Raised inside the unpickler; turned into an ImporterError naming the file."""


def _latin1(text, encoding="latin1", errors="strict"):
    """Protocol-2 pickles build bytes as ``_codecs.encode(str, 'latin1')``; no other codec is allowed."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise PickleRefused(f"_codecs.encode with {encoding!r} (only latin1 text is admitted)")
    return codecs.encode(text, "latin1", errors)


SAFE_FACTORIES = (list, dict, set, frozenset, tuple, int, float, str, bool, OrderedDict, None)


def _defaultdict(factory=None, *items):
    """``collections.defaultdict(factory)`` loaded as a plain dict (the items follow as SETITEMS)."""
    if factory not in SAFE_FACTORIES:
        raise PickleRefused(f"collections.defaultdict with factory {factory!r} (only plain types are admitted)")
    return dict(*items)


def _build_tables() -> tuple[dict, set]:
    """(module, name) -> object the file may name; the objects among them it may call."""
    allowed: dict[tuple[str, str], object] = {}
    for pkg in ("numpy.core", "numpy._core"):
        allowed[(f"{pkg}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{pkg}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{pkg}.numeric", "_frombuffer")] = numeric._frombuffer  # protocol-5 arrays
    allowed[("numpy", "ndarray")] = np.ndarray  # as _reconstruct's argument only: never called
    allowed[("numpy", "dtype")] = np.dtype
    for name in ("bool_", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"):
        allowed[("numpy", name)] = getattr(np, name)
    for name in ("float16", "float32", "float64", "str_", "bytes_"):
        allowed[("numpy", name)] = getattr(np, name)
    for name in ("Float64DType", "Float32DType", "Int64DType", "Int32DType", "BoolDType", "StrDType", "UInt8DType"):
        if hasattr(np, "dtypes") and hasattr(np.dtypes, name):  # numpy 2 pickles dtypes by class
            allowed[("numpy.dtypes", name)] = getattr(np.dtypes, name)
    for mod in ("builtins", "__builtin__"):  # protocol 2 writes py2 names
        for obj in (set, frozenset, complex, list, dict, tuple, int, float, str, bool):
            allowed[(mod, obj.__name__)] = obj
    allowed[("__builtin__", "long")], allowed[("__builtin__", "unicode")] = int, str
    allowed[("_codecs", "encode")] = _latin1
    allowed[("collections", "OrderedDict")] = OrderedDict
    allowed[("collections", "defaultdict")] = _defaultdict
    allowed[("collections", "Counter")] = Counter
    allowed[("collections", "deque")] = deque
    # the ndarray class and the numpy-2 DType classes may be named but not called: ndarray(shape)
    # allocates without data, and a DType class call returns the shared descriptor BUILD would mutate
    callable_ids = {id(v) for k, v in allowed.items() if v is not np.ndarray and k[0] != "numpy.dtypes"}
    return allowed, callable_ids


ALLOWED, _CALLABLE = _build_tables()


def _charge_args(args) -> int:
    """Bytes a call may copy from its arguments: pointers per element, bytes of strings."""
    total = 0
    for a in args if isinstance(args, tuple) else (args,):
        if isinstance(a, (bytes, bytearray, str)):
            total += len(a)
        elif isinstance(a, np.ndarray):
            total += a.nbytes
        elif isinstance(a, (list, tuple, dict, set, frozenset, deque)):
            total += _POINTER * len(a)
    return total


class BoundedUnpickler(pickle._Unpickler):
    """See the module docstring. ``budget`` [bytes] caps what calls and array states allocate."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, data: bytes, budget: int):
        super().__init__(io.BytesIO(data))
        self.size = len(data)
        self.budget = budget
        self.spent = 0

    def declared(self, fmt: str, what: str) -> int:
        """Read a length field; a length beyond the file is refused before anything is read or allocated."""
        (n,) = struct.unpack(fmt, self.read(struct.calcsize(fmt)))
        if n < 0 or n > self.size:
            raise PickleRefused(f"declares a {what} of {n} bytes in a file of {self.size}")
        return n

    def charge(self, nbytes: int, what: str) -> None:
        self.spent += int(nbytes)
        if self.spent > self.budget:
            raise PickleRefused(f"{what} would take the allocation past the cap of {self.budget} bytes")

    def find_class(self, module: str, name: str):
        obj = ALLOWED.get((module, name))
        if obj is None:
            raise PickleRefused(f"refused to unpickle global {module}.{name} (only containers and numpy)")
        return obj

    def call(self, func, args):
        if id(func) not in _CALLABLE:
            raise PickleRefused(f"refused to call {getattr(func, '__name__', type(func).__name__)} while unpickling")
        if not isinstance(args, tuple):
            raise PickleRefused("call arguments are not a tuple")
        if func is multiarray._reconstruct:  # (cls, shape, dtype): numpy writes an empty array, then BUILD
            if len(args) != 3 or args[0] is not np.ndarray:
                raise PickleRefused("numpy _reconstruct of something other than a plain ndarray")
            self.charge(np.prod(args[1], dtype=float) * np.dtype(args[2]).itemsize, "an array")
        self.charge(_charge_args(args), f"a {getattr(func, '__name__', 'call')} call")
        if func is np.dtype:  # always a copy (numpy writes copy=True): BUILD must not touch a shared dtype
            value = np.dtype(args[0], bool(args[1]) if len(args) > 1 else False, True)
        else:
            value = func(*args)
        if func is np.dtype or isinstance(value, np.dtype):
            self.charge(value.itemsize, "a dtype")
        elif isinstance(value, np.ndarray):
            self.charge(value.nbytes, "an array")
        return value

    def load_reduce(self):
        args = self.stack.pop()
        self.stack[-1] = self.call(self.stack[-1], args)

    def _instantiate(self, klass, args):  # INST / OBJ opcodes (protocols 0, 1)
        self.append(self.call(klass, tuple(args)))

    def load_newobj(self):
        raise PickleRefused("refused NEWOBJ (cls.__new__ is not admitted)")

    def load_build(self):
        state = self.stack[-1]
        inst = self.stack[-2]
        if isinstance(inst, np.ndarray):
            self._check_array_state(state)
        elif not isinstance(inst, np.dtype):
            raise PickleRefused(f"refused to set the state of a {type(inst).__name__}")
        super().load_build()
        if isinstance(inst, np.dtype) and inst.itemsize > self.budget:
            raise PickleRefused("a dtype whose item is larger than the allocation cap")

    def _check_array_state(self, state) -> None:
        """ndarray state (version, shape, dtype, fortran, data): the data must fill the shape exactly."""
        if not (isinstance(state, tuple) and len(state) == 5 and isinstance(state[2], np.dtype)):
            raise PickleRefused("malformed numpy array state")
        shape, dtype, data = state[1], state[2], state[4]
        if not (isinstance(shape, tuple) and all(isinstance(n, int) and n >= 0 for n in shape)):
            raise PickleRefused("numpy array shape is not a tuple of sizes")
        count = int(np.prod(shape, dtype=float))
        if dtype.hasobject:
            if not isinstance(data, list) or len(data) != count:
                raise PickleRefused(f"object array of {count} slots with {len(data)} elements")
            self.charge(_POINTER * count, "an object array")
        else:
            if not isinstance(data, (bytes, bytearray)) or len(data) != count * dtype.itemsize:
                raise PickleRefused(f"array data of {len(data)} bytes for shape {shape} of {dtype}")
            self.charge(len(data), "an array")

    def load_bytearray8(self):
        n = self.declared("<Q", "bytearray")
        self.charge(n, "a bytearray")
        b = bytearray(n)
        self.readinto(b)
        self.append(b)

    def load_frame(self):
        self._unframer.load_frame(self.declared("<Q", "frame"))

    def _bytes(fmt, what, decode=None):  # noqa: N805 - builds the length-checked readers below
        def load(self):
            data = self.read(self.declared(fmt, what))
            self.append(decode(self, data) if decode else data)

        return load

    load_binbytes8 = _bytes("<Q", "bytes")
    load_binbytes = _bytes("<I", "bytes")
    load_binunicode8 = _bytes("<Q", "string", lambda self, d: str(d, "utf-8", "surrogatepass"))
    load_binunicode = _bytes("<I", "string", lambda self, d: str(d, "utf-8", "surrogatepass"))
    load_long4 = _bytes("<i", "long", lambda self, d: pickle.decode_long(d))
    load_binstring = _bytes("<i", "string", lambda self, d: self._decode_string(d))

    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj
    dispatch[pickle.BUILD[0]] = load_build
    dispatch[pickle.BYTEARRAY8[0]] = load_bytearray8
    dispatch[pickle.FRAME[0]] = load_frame
    dispatch[pickle.BINBYTES8[0]] = load_binbytes8
    dispatch[pickle.BINBYTES[0]] = load_binbytes
    dispatch[pickle.BINUNICODE8[0]] = load_binunicode8
    dispatch[pickle.BINUNICODE[0]] = load_binunicode
    dispatch[pickle.LONG4[0]] = load_long4
    dispatch[pickle.BINSTRING[0]] = load_binstring


def safe_loads(data: bytes, source: str | Path, max_memory: int = DEFAULT_MAX_MEMORY):
    """Unpickle ``data`` (from ``source``, for messages); any problem is a one-line ImporterError."""
    budget = min(ALLOC_FACTOR * max(len(data), 1), int(max_memory))
    try:
        return BoundedUnpickler(data, budget).load()
    except PickleRefused as err:
        raise ImporterError(source, str(err)) from None
    except MemoryError:
        raise ImporterError(source, f"out of memory while unpickling (cap {budget} bytes)") from None
    except RecursionError:
        raise ImporterError(source, "nested too deeply to unpickle") from None
    except KeyError as err:  # the pure-Python unpickler's opcode table: this byte is no opcode
        raise ImporterError(source, f"not a pickle or corrupt (no opcode {err.args[0]!r})") from None
    except Exception as err:  # noqa: BLE001 - any other failure of a hostile or damaged stream
        raise ImporterError(source, f"truncated or corrupt pickle ({type(err).__name__}: {err})") from None


def safe_load(path: str | Path, max_memory: int = DEFAULT_MAX_MEMORY):
    """Read and unpickle a file through ``BoundedUnpickler``; any problem is a one-line ImporterError."""
    path = Path(path)
    if not path.exists():
        raise ImporterError(path, "file not found")
    if path.is_dir():
        raise ImporterError(path, "is a folder, expected a ScenarioNet .pkl file")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ImporterError(path, f"unreadable ({err.strerror or err})") from None
    return safe_loads(data, path, max_memory)
