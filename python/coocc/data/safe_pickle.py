"""A restricted unpickler for data files that arrive as pickles (the field's info files).

A pickle is a program: its opcodes call any function the file names, and the standard
unpickler trusts the lengths and indices it reads. :func:`load_restricted` runs that
program on Python's own opcode interpreter (``pickle._Unpickler``) with every door that
reaches beyond plain data closed (docs/design.md §4, "threat model"):

- Names: only the handful that numpy's and Python's own pickles of plain data use
  resolve, and each resolves to a checking stand-in, never to the real callable. There is
  no ``NEWOBJ``, ``INST``/``OBJ``, extension code or persistent id.
- numpy: a dtype is rebuilt from its type string alone (kinds ``b i u f c ? U S``, no
  fields, no sub-array, no object, no metadata), and its pickled state is accepted only
  when it says what that type string already implies; an array is ``shape × itemsize``
  bytes of raw data that the file holds, a scalar exactly ``itemsize`` bytes. numpy never
  sees a dtype state or an object pointer from the file.
- Memory: every length is checked against the bytes that remain before anything is
  allocated, the memo is a dictionary (a large index costs nothing), and containers are
  charged against a budget proportional to the file's size, so a small file cannot ask
  for gigabytes.
- Depth: dictionary keys and set members are atoms (no tuple hashing that recurses), and
  the finished object may nest at most :data:`MAX_DEPTH` deep.

Anything else raises :class:`PickleRefused` with one line that names what was refused by
its type and size, never by its value.
"""

from __future__ import annotations

import _compat_pickle
import pickle
import re
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

__all__ = ["MAX_DEPTH", "PickleRefused", "load_restricted", "shown_text"]

MAX_DEPTH = 64  # info files nest 5-6 deep
# Budget of Python objects per byte of the file, plus a base: the densest real info
# pickle (small dicts of short keys) costs ~10 bytes of objects per byte of the file.
_BUDGET_PER_BYTE = 32
_BUDGET_BASE = 32 << 20
# The most a numpy string type may hold per element (nuScenes names are short).
_MAX_STRING_ITEMSIZE = 1 << 16


class PickleRefused(pickle.UnpicklingError):
    """A pickle asks for something a plain-data file has no use for, or is malformed."""


def shown_text(text: str, limit: int = 60) -> str:
    """``text`` quoted for a one-line message: escapes for anything unprintable, cut to
    ``limit`` characters."""
    cut = text[:limit]
    out = ascii(cut)
    return out + ("..." if len(text) > limit else "")


_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_.]{0,99}")


def _dotted(module: Any, name: Any) -> str:
    """``module.name`` as a pickle names a global, quoted where it is not identifiers."""
    parts = [p if isinstance(p, str) and _DOTTED.fullmatch(p) else shown_text(str(p))
             for p in (module, name)]  # fmt: skip
    return ".".join(parts)


class _Reader:
    """The file's bytes, read exactly: a read past the end is a truncated pickle, never a
    short result or an allocation of the requested length."""

    def __init__(self, data: bytes) -> None:
        self._data = memoryview(data)
        self._pos = 0

    @property
    def remaining(self) -> int:
        return len(self._data) - self._pos

    def read(self, n: int) -> bytes:
        if n < 0 or n > self.remaining:
            raise PickleRefused(
                f"truncated: an opcode asks for {n} bytes, {self.remaining} remain in the file"
            )
        out = bytes(self._data[self._pos : self._pos + n])
        self._pos += n
        return out

    def readline(self) -> bytes:
        end = self._pos
        data = self._data
        while end < len(data) and data[end] != 0x0A:
            end += 1
        if end == len(data):
            raise PickleRefused("truncated: a text opcode has no end of line")
        return self.read(end + 1 - self._pos)


# --- numpy, rebuilt from checked parts ---------------------------------------------------

_TYPESTR = re.compile(r"([<>|=]?)([biufcUS?])(\d{0,6})")
_PLAIN_KINDS = frozenset("biufcUS")


class _DtypeSpec:
    """What a pickled ``numpy.dtype(obj, align, copy)`` names, before numpy sees it.

    Its BUILD state is compared with what the type string implies (and may only set the
    byte order); the real dtype is made by :meth:`resolve`."""

    def __init__(self, obj: Any = None, align: Any = False, copy: Any = True) -> None:
        if not isinstance(obj, str):
            raise PickleRefused(f"numpy.dtype of a {type(obj).__name__}: only type strings")
        match = _TYPESTR.fullmatch(obj)
        if match is None:
            raise PickleRefused(f"numpy.dtype {shown_text(obj)}: not a plain numeric type")
        if not isinstance(align, bool) or not isinstance(copy, bool) or align:
            raise PickleRefused("numpy.dtype: align/copy must be False/True flags")
        try:
            self._dtype = np.dtype(obj)
        except TypeError:
            raise PickleRefused(f"numpy.dtype {shown_text(obj)}: not a numpy type") from None
        self._check_plain()

    def _check_plain(self) -> None:
        d = self._dtype
        if d.kind not in _PLAIN_KINDS or d.fields is not None or d.subdtype is not None:
            raise PickleRefused(f"numpy.dtype {d.str}: only plain numeric and string types")
        if d.hasobject or d.metadata is not None:
            raise PickleRefused(f"numpy.dtype {d.str}: holds objects or metadata")
        if d.itemsize > _MAX_STRING_ITEMSIZE:
            raise PickleRefused(f"numpy.dtype: {d.itemsize}-byte elements")

    def __setstate__(self, state: Any) -> None:
        """numpy's dtype state ``(version, byteorder, subarray, names, fields, elsize,
        alignment, flags)``, accepted only where it restates the type (byte order aside)."""
        if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise PickleRefused("numpy.dtype state: not numpy's (version 3 or 4) layout")
        _, order, subarray, names, fields, elsize, alignment, flags = state[:8]
        if len(state) == 9 and state[8] is not None:
            raise PickleRefused("numpy.dtype state: metadata")
        if subarray is not None or names is not None or fields is not None:
            raise PickleRefused("numpy.dtype state: fields or a sub-array")
        if order not in ("<", ">", "|", "="):
            raise PickleRefused("numpy.dtype state: byte order is not one of < > | =")
        d = self._dtype
        if order in "<>" and d.itemsize > 1 and d.kind != "S":
            d = d.newbyteorder(order)
        elsize_ok = elsize == -1 if d.kind not in "US" else elsize == d.itemsize
        if not (elsize_ok and alignment in (-1, d.alignment) and flags == d.flags):
            raise PickleRefused(
                f"numpy.dtype state: size, alignment or flags differ from those of {d.str}"
            )
        self._dtype = d

    def resolve(self) -> np.dtype[Any]:
        return self._dtype


def _dtype_of(value: Any) -> np.dtype[Any]:
    if not isinstance(value, _DtypeSpec):
        raise PickleRefused(f"a numpy dtype expected, got a {type(value).__name__}")
    return value.resolve()


def _raw_bytes(value: Any, what: str) -> bytes:
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    raise PickleRefused(f"{what}: raw data expected as bytes, got a {type(value).__name__}")


def _shape(value: Any) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) > 32:
        raise PickleRefused("numpy array: its shape is not a tuple of at most 32 sizes")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in value):
        raise PickleRefused("numpy array: its shape holds something other than sizes")
    return value


def _array(
    raw: bytes, dtype: np.dtype[Any], shape: tuple[int, ...], fortran: bool
) -> np.ndarray[Any, Any]:
    count = 1
    for n in shape:
        count *= n
    if count * dtype.itemsize != len(raw):
        raise PickleRefused(
            f"numpy array: shape {shape} of {dtype.str} needs {count * dtype.itemsize} bytes, "
            f"the file gives {len(raw)}"
        )
    flat = np.frombuffer(raw, dtype=dtype).copy()
    return flat.reshape(shape, order="F" if fortran else "C")


class _NdarrayName:
    """What ``numpy.ndarray`` resolves to: a name to pass to ``_reconstruct``, not a
    class that could be instantiated with an attacker's shape."""


class _ArrayUnderConstruction:
    """The empty array ``_reconstruct`` returns; its BUILD state makes the real one."""

    def __init__(self) -> None:
        self.array: np.ndarray[Any, Any] | None = None

    def __setstate__(self, state: Any) -> None:
        if self.array is not None:
            raise PickleRefused("numpy array: built twice")
        if not isinstance(state, tuple) or len(state) != 5:
            raise PickleRefused("numpy array state: not (version, shape, dtype, order, data)")
        version, shape, dtype, fortran, raw = state
        if version != 1 or not isinstance(fortran, bool):
            raise PickleRefused("numpy array state: unknown version or order flag")
        self.array = _array(
            _raw_bytes(raw, "numpy array"), _dtype_of(dtype), _shape(shape), fortran
        )


def _reconstruct(subtype: Any, shape: Any, typecode: Any) -> _ArrayUnderConstruction:
    if subtype is not _NdarrayName:
        raise PickleRefused("numpy _reconstruct of something other than numpy.ndarray")
    return _ArrayUnderConstruction()


def _frombuffer(buffer: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray[Any, Any]:
    if order not in ("C", "F"):
        raise PickleRefused("numpy array: order is not 'C' or 'F'")
    return _array(_raw_bytes(buffer, "numpy array"), _dtype_of(dtype), _shape(shape), order == "F")


def _scalar(dtype: Any, data: Any = None) -> Any:
    d = _dtype_of(dtype)
    raw = _raw_bytes(data, "numpy scalar")
    if len(raw) != d.itemsize:
        raise PickleRefused(f"numpy scalar of {d.str}: {len(raw)} bytes, not {d.itemsize}")
    return np.frombuffer(raw, dtype=d)[0].copy()


# --- the plain builtins that pickles of plain data name ----------------------------------

_LATIN1 = ("latin1", "latin-1")


def _encode(text: Any, encoding: Any = "utf-8") -> bytes:
    """``_codecs.encode``: protocol 2 writes bytes as latin-1 text; nothing else."""
    if not isinstance(text, str) or encoding not in _LATIN1:
        raise PickleRefused("_codecs.encode: only text in latin-1 (how bytes are pickled)")
    return text.encode("latin1")


def _bytes_from(args: tuple[Any, ...], what: str) -> bytes:
    if not args:
        return b""
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytes(args[0])
    if len(args) == 2 and isinstance(args[0], str) and args[1] in _LATIN1:
        return args[0].encode("latin1")
    raise PickleRefused(f"{what}: only from bytes or latin-1 text, not a size or an iterable")


def _make_bytes(*args: Any) -> bytes:
    return _bytes_from(args, "bytes")


def _make_bytearray(*args: Any) -> bytearray:
    return bytearray(_bytes_from(args, "bytearray"))


def _atoms(items: Any, what: str) -> list[Any]:
    if not isinstance(items, (list, tuple)):
        raise PickleRefused(f"{what}: only from a list")
    for item in items:
        _check_atom(item, what)
    return list(items)


def _make_set(items: Any = ()) -> set[Any]:
    return set(_atoms(items, "set"))


def _make_frozenset(items: Any = ()) -> frozenset[Any]:
    return frozenset(_atoms(items, "frozenset"))


def _make_complex(real: Any = 0.0, imag: Any = 0.0) -> complex:
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (real, imag)):
        raise PickleRefused("complex: only from two numbers")
    return complex(real, imag)


def _make_ordered_dict(*args: Any) -> dict[Any, Any]:
    if args:  # OrderedDict pickles as OrderedDict() followed by its items
        raise PickleRefused("collections.OrderedDict: only empty, its items set after")
    return {}


_NAMES: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _NdarrayName,
    ("numpy", "dtype"): _DtypeSpec,
    ("_codecs", "encode"): _encode,
    ("builtins", "bytes"): _make_bytes,
    ("builtins", "bytearray"): _make_bytearray,
    ("builtins", "set"): _make_set,
    ("builtins", "frozenset"): _make_frozenset,
    ("builtins", "complex"): _make_complex,
    ("collections", "OrderedDict"): _make_ordered_dict,
}
for _package in ("numpy.core", "numpy._core"):  # written by numpy 1.x and 2.x
    _NAMES[(f"{_package}.multiarray", "_reconstruct")] = _reconstruct
    _NAMES[(f"{_package}.multiarray", "scalar")] = _scalar
    _NAMES[(f"{_package}.numeric", "_frombuffer")] = _frombuffer

_ATOMS = (str, bytes, int, float, complex, bool, type(None), np.generic)


def _check_atom(value: Any, what: str) -> None:
    if not isinstance(value, _ATOMS):
        raise PickleRefused(f"{what}: a {type(value).__name__} as a key or member (atoms only)")


# Python objects a container opcode creates, charged against the budget (bytes; about
# sys.getsizeof of the empty object), and what each item it adds costs.
_CONTAINER_COST = {
    pickle.EMPTY_DICT[0]: 64, pickle.DICT[0]: 64, pickle.EMPTY_LIST[0]: 56,
    pickle.LIST[0]: 56, pickle.EMPTY_SET[0]: 216, pickle.FROZENSET[0]: 216,
    pickle.TUPLE[0]: 40, pickle.TUPLE1[0]: 48, pickle.TUPLE2[0]: 56, pickle.TUPLE3[0]: 64,
    pickle.MARK[0]: 56, pickle.PUT[0]: 64, pickle.BINPUT[0]: 64, pickle.LONG_BINPUT[0]: 64,
    pickle.MEMOIZE[0]: 64,
}  # fmt: skip
_ITEM_COST = 32
_MARKED = {pickle.APPENDS[0], pickle.SETITEMS[0], pickle.ADDITEMS[0], pickle.DICT[0],
           pickle.LIST[0], pickle.TUPLE[0], pickle.FROZENSET[0]}  # fmt: skip
_REFUSED_OPCODES = {
    pickle.NEWOBJ[0]: "NEWOBJ (creates an instance of a class)",
    pickle.NEWOBJ_EX[0]: "NEWOBJ_EX (creates an instance of a class)",
    pickle.INST[0]: "INST (creates an instance of a class)",
    pickle.OBJ[0]: "OBJ (creates an instance of a class)",
    pickle.EXT1[0]: "an extension code",
    pickle.EXT2[0]: "an extension code",
    pickle.EXT4[0]: "an extension code",
    pickle.PERSID[0]: "a persistent id",
    pickle.BINPERSID[0]: "a persistent id",
    pickle.NEXT_BUFFER[0]: "an out-of-band buffer",
    pickle.READONLY_BUFFER[0]: "an out-of-band buffer",
}


class _RestrictedUnpickler(pickle._Unpickler):
    """Python's opcode interpreter with the doors listed in the module docstring shut."""

    # What pickle._Unpickler.load sets up (its stubs are those of the C Unpickler).
    stack: list[Any]
    proto: int
    read: Callable[[int], bytes]

    def pop_mark(self) -> list[Any]:
        items: list[Any] = pickle._Unpickler.pop_mark(self)  # type: ignore[attr-defined]
        return items

    def __init__(self, reader: _Reader, budget: int) -> None:
        super().__init__(reader, encoding="latin1")
        self._reader = reader
        self._budget = budget

    def find_class(self, module: str, name: str) -> Any:
        if self.proto < 3:  # protocols 0-2 use Python 2's names (__builtin__, ...)
            module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
            module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        found = _NAMES.get((module, name))
        if found is None:
            raise PickleRefused(
                f"refused {_dotted(module, name)}: a data file holds plain "
                "containers and numpy arrays only, and loading anything else could run code"
            )
        return found

    def _charge(self, key: int) -> None:
        cost = _CONTAINER_COST.get(key, 0)
        if key in _MARKED:
            cost += _ITEM_COST * len(self.stack)
        self._budget -= cost
        if self._budget < 0:
            raise PickleRefused(
                "the objects it builds outgrow the file's size many times over (a pickle "
                "made to exhaust memory)"
            )

    def _load_bytearray8(self) -> None:
        (n,) = struct.unpack("<Q", self.read(8))
        self.stack.append(bytearray(self.read(n)))  # read() checks n against the file first

    def _load_reduce(self) -> None:
        args = self.stack.pop()
        func = self.stack[-1]
        if not isinstance(args, tuple):
            raise PickleRefused("REDUCE: its arguments are not a tuple")
        if not callable(func) or func is _NdarrayName:
            raise PickleRefused(f"REDUCE: calls a {type(func).__name__}")
        self.stack[-1] = func(*args)

    def _load_build(self) -> None:
        state = self.stack.pop()
        inst = self.stack[-1]
        if not isinstance(inst, (_DtypeSpec, _ArrayUnderConstruction)):
            raise PickleRefused(f"BUILD: sets the state of a {type(inst).__name__}")
        inst.__setstate__(state)

    def _load_setitem(self) -> None:
        value = self.stack.pop()
        key = self.stack.pop()
        target = self.stack[-1]
        if not isinstance(target, dict):
            raise PickleRefused(f"SETITEM on a {type(target).__name__}")
        _check_atom(key, "dict")
        target[key] = value

    def _load_setitems(self) -> None:
        items = self.pop_mark()
        target = self.stack[-1]
        if not isinstance(target, dict) or len(items) % 2:
            raise PickleRefused("SETITEMS: not key/value pairs into a dict")
        for i in range(0, len(items), 2):
            _check_atom(items[i], "dict")
            target[items[i]] = items[i + 1]

    def _load_dict(self) -> None:
        items = self.pop_mark()
        if len(items) % 2:
            raise PickleRefused("DICT: not key/value pairs")
        for i in range(0, len(items), 2):
            _check_atom(items[i], "dict")
        self.stack.append({items[i]: items[i + 1] for i in range(0, len(items), 2)})

    def _load_append(self) -> None:
        value = self.stack.pop()
        target = self.stack[-1]
        if not isinstance(target, list):
            raise PickleRefused(f"APPEND to a {type(target).__name__}")
        target.append(value)

    def _load_appends(self) -> None:
        items = self.pop_mark()
        target = self.stack[-1]
        if not isinstance(target, list):
            raise PickleRefused(f"APPENDS to a {type(target).__name__}")
        target.extend(items)

    def _load_additems(self) -> None:
        items = self.pop_mark()
        target = self.stack[-1]
        if not isinstance(target, set):
            raise PickleRefused(f"ADDITEMS to a {type(target).__name__}")
        target.update(_atoms(items, "set"))

    def _load_frozenset(self) -> None:
        items = self.pop_mark()  # before self.stack, which pop_mark rebinds
        self.stack.append(frozenset(_atoms(items, "frozenset")))

    dispatch: ClassVar[dict[int, Callable[[Any], None]]] = dict(pickle._Unpickler.dispatch)


def _charging(key: int, load: Callable[[Any], None]) -> Callable[[Any], None]:
    def charged(self: _RestrictedUnpickler) -> None:
        self._charge(key)
        load(self)

    return charged


def _refusing(what: str) -> Callable[[Any], None]:
    def refuse(self: _RestrictedUnpickler) -> None:
        raise PickleRefused(f"refused {what}: a data file has no use for it")

    return refuse


_d = _RestrictedUnpickler.dispatch
_d[pickle.BYTEARRAY8[0]] = _RestrictedUnpickler._load_bytearray8
_d[pickle.REDUCE[0]] = _RestrictedUnpickler._load_reduce
_d[pickle.BUILD[0]] = _RestrictedUnpickler._load_build
_d[pickle.SETITEM[0]] = _RestrictedUnpickler._load_setitem
_d[pickle.SETITEMS[0]] = _RestrictedUnpickler._load_setitems
_d[pickle.DICT[0]] = _RestrictedUnpickler._load_dict
_d[pickle.APPEND[0]] = _RestrictedUnpickler._load_append
_d[pickle.APPENDS[0]] = _RestrictedUnpickler._load_appends
_d[pickle.ADDITEMS[0]] = _RestrictedUnpickler._load_additems
_d[pickle.FROZENSET[0]] = _RestrictedUnpickler._load_frozenset
for _key, _what in _REFUSED_OPCODES.items():
    _d[_key] = _refusing(_what)
for _key in set(_CONTAINER_COST) | _MARKED:
    _d[_key] = _charging(_key, _d[_key])
del _d


def _finished(value: Any) -> Any:
    """``value`` with every array stand-in replaced by its array, checked to nest at most
    :data:`MAX_DEPTH` deep (shared and cyclic structure included), without recursion."""
    done: dict[int, tuple[Any, int]] = {}  # id → (finished object, height)
    in_progress: set[int] = set()
    keep: list[Any] = []  # keeps ids stable while the walk runs
    stack: list[tuple[Any, bool]] = [(value, False)]
    while stack:
        obj, children_done = stack.pop()
        key = id(obj)
        if key in done and not children_done:
            continue
        if isinstance(obj, _ArrayUnderConstruction):
            if obj.array is None:
                raise PickleRefused("numpy array: reconstructed without its data")
            done[key] = (obj.array, 0)
            continue
        if isinstance(obj, _DtypeSpec):
            done[key] = (obj.resolve(), 0)
            continue
        if isinstance(obj, dict):
            children = list(obj.values())
        elif isinstance(obj, (list, tuple)):
            children = list(obj)
        else:  # atoms, sets of atoms, bytes, arrays
            done[key] = (obj, 0)
            continue
        if not children_done:
            if key in in_progress:
                raise PickleRefused("a container holds itself (a cycle)")
            in_progress.add(key)
            keep.append(obj)
            stack.append((obj, True))
            stack.extend((c, False) for c in children if id(c) not in done)
            continue
        in_progress.discard(key)
        height = 1 + max((done[id(c)][1] for c in children), default=0)
        if height > MAX_DEPTH:
            raise PickleRefused(f"nested more than {MAX_DEPTH} deep")
        if isinstance(obj, dict):
            for k in obj:
                obj[k] = done[id(obj[k])][0]
            done[key] = (obj, height)
        elif isinstance(obj, list):
            obj[:] = [done[id(c)][0] for c in children]
            done[key] = (obj, height)
        else:
            done[key] = (tuple(done[id(c)][0] for c in children), height)
    return done[id(value)][0]


def load_restricted(path: Path) -> Any:
    """The plain data in the pickle at ``path`` (module docstring). Raises
    :class:`PickleRefused` (one line) for anything else; OSError for an unreadable file."""
    data = path.read_bytes()
    reader = _Reader(data)
    unpickler = _RestrictedUnpickler(reader, _BUDGET_BASE + _BUDGET_PER_BYTE * len(data))
    try:
        value = unpickler.load()
    except PickleRefused:
        raise
    except RecursionError:  # pragma: no cover - nothing here recurses; kept as a guard
        raise PickleRefused("nested too deeply") from None
    except Exception as e:  # a malformed program: any of the interpreter's own errors
        raise PickleRefused(f"malformed ({type(e).__name__}: {_first_line(e)})") from None
    if reader.remaining:
        raise PickleRefused(f"{reader.remaining} bytes after the end of the pickle")
    return _finished(value)


def _first_line(e: BaseException) -> str:
    """The first line of ``e``'s message, unprintable characters escaped, cut short."""
    text = str(e).splitlines()[0] if str(e) else ""
    return ascii(text[:120])[1:-1]
