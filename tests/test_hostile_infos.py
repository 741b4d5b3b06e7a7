"""What a hostile info pickle may cause through ``coocc data nuscenes-index
--from-infos-pickle``: one ``Error:`` line and exit status 1, never a crash, a traceback,
a read outside the dataset root, a written index, or memory beyond a small multiple of
the file (docs/design.md §4, threat model). Each case builds its file; every numpy
reconstruct path is tried with the gadgets that corrupt memory through numpy's own
unpickling (a dtype state that hides an object field, a field past the element's end,
negative and huge item sizes)."""

from __future__ import annotations

import pickle
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from coocc.data.safe_pickle import MAX_DEPTH, PickleRefused, load_restricted
from tests import hostile as h

# The resident memory one command may add: Python and numpy's own working set, plus a
# small multiple of the (kilobyte-sized) hostile file. The blow-ups this guards against
# were gigabytes.
BOUND_MB = 150


def _object_field_state() -> bytes:
    """A state naming a field of dtype object at offset 0, flags 0 (no NPY_ITEM_HASOBJECT)."""
    fields = pickle.EMPTY_DICT + h.text("a") + h.tup(h.dtype("O"), h.integer(0)) + pickle.SETITEM
    return h.dtype_state("|", h.tup(h.text("a")), fields, 8, 8, 0)


def _oob_field_state() -> bytes:
    """A state placing an int64 field at byte 4096 of an 8-byte element."""
    fields = (
        pickle.EMPTY_DICT + h.text("a") + h.tup(h.dtype("i8"), h.integer(4096)) + pickle.SETITEM
    )
    return h.dtype_state("|", h.tup(h.text("a")), fields, 8, 8, 0)


F8 = h.dtype("f8", h.dtype_state())
EIGHT = b"\0" * 8

GADGET_DTYPES: dict[str, bytes] = {
    "object field hidden by flags": h.dtype("f8", _object_field_state()),
    "field past the element": h.dtype("f8", _oob_field_state()),
    "void with fields": h.dtype("V8", _oob_field_state()),
    "object type": h.dtype("O", h.dtype_state("|")),
    "negative itemsize": h.dtype("U1", h.dtype_state("<", elsize=-8, alignment=4, flags=8)),
    "huge itemsize": h.dtype("S1", h.dtype_state("|", elsize=1 << 40, alignment=1)),
    "itemsize of another type": h.dtype("f8", h.dtype_state("<", elsize=4096)),
    "flags of an object": h.dtype("f8", h.dtype_state("<", flags=63)),
    "a structured type string": h.dtype("f8,O", h.dtype_state()),
    "datetime": h.dtype("M8", h.dtype_state()),
}


def _reconstruct_paths(dt: bytes) -> dict[str, bytes]:
    """Every way numpy's pickles turn a dtype into memory: an array through
    ``_reconstruct`` + BUILD (protocols 0-4), ``_frombuffer`` (protocol 5), a scalar."""
    return {
        "ndarray": h.ndarray(dt, (1,), EIGHT),
        "frombuffer": h.call(
            h.glob("numpy.core.numeric", "_frombuffer"),
            h.data(EIGHT),
            dt,
            h.tup(h.integer(1)),
            h.text("C"),
        ),
        "scalar": h.call(h.glob("numpy.core.multiarray", "scalar"), dt, h.data(EIGHT)),
    }


CASES: dict[str, bytes] = {}
for _gadget, _dt in GADGET_DTYPES.items():
    for _path, _value in _reconstruct_paths(_dt).items():
        CASES[f"{_path}: {_gadget}"] = h.infos_with(_value)

_HUGE = 10**12
CASES.update(
    {
        # shapes, sizes and subtypes that numpy would honour
        "array larger than its data": h.infos_with(h.ndarray(F8, (100000, 100000), EIGHT)),
        "array of object data": h.infos_with(
            h.call(
                h.glob("numpy.core.multiarray", "_reconstruct"),
                h.glob("numpy", "ndarray"),
                h.tup(h.integer(0)),
                h.data(b"b"),
            )
            + h.tup(h.integer(1), h.tup(h.integer(1)), F8, h.FALSE, pickle.EMPTY_LIST)
            + pickle.BUILD
        ),
        "reconstruct of another class": h.infos_with(
            h.call(
                h.glob("numpy.core.multiarray", "_reconstruct"),
                h.glob("numpy", "dtype"),
                h.tup(h.integer(0)),
                h.data(b"b"),
            )
        ),
        "array built twice": h.infos_with(
            h.ndarray(F8, (1,), EIGHT)
            + h.tup(h.integer(1), h.tup(h.integer(1)), F8, h.FALSE, h.data(EIGHT))
            + pickle.BUILD
        ),
        "ndarray through NEWOBJ": h.infos_with(
            h.glob("numpy", "ndarray")
            + h.tup(h.tup(h.integer(100000), h.integer(100000)))
            + pickle.NEWOBJ
        ),
        "scalar of the wrong length": h.infos_with(
            h.call(h.glob("numpy.core.multiarray", "scalar"), F8, h.data(b"\0" * 4096))
        ),
        # lengths and indices that ask for memory the file does not hold
        "memo put at 2**28": h.program(
            pickle.NONE + pickle.LONG_BINPUT + struct.pack("<I", 1 << 28)
        ),
        "memo get at 2**31": h.program(pickle.LONG_BINGET + struct.pack("<I", 1 << 31)),
        "BINBYTES8 of 10**12": h.program(pickle.BINBYTES8 + struct.pack("<Q", _HUGE)),
        "BINUNICODE8 of 10**12": h.program(pickle.BINUNICODE8 + struct.pack("<Q", _HUGE)),
        "BYTEARRAY8 of 10**12": pickle.PROTO
        + b"\x05"
        + pickle.BYTEARRAY8
        + struct.pack("<Q", _HUGE)
        + pickle.STOP,
        "FRAME of 10**12": pickle.PROTO + b"\x04" + pickle.FRAME + struct.pack("<Q", _HUGE),
        "bytes(10**12)": h.infos_with(h.call(h.glob("__builtin__", "bytes"), h.integer(10**9))),
        "bytearray(10**9)": h.infos_with(
            h.call(h.glob("__builtin__", "bytearray"), h.integer(10**9))
        ),
        "LONG4 of 10**12 digits": h.program(pickle.LONG4 + struct.pack("<i", 2**31 - 1)),
        "many empty sets": pickle.PROTO
        + b"\x04"
        + pickle.EMPTY_LIST
        + (pickle.EMPTY_SET + pickle.APPEND) * 1_000_000
        + pickle.STOP,
        # structure
        "nested 200k deep": h.program(
            pickle.EMPTY_LIST
            + pickle.BINPUT
            + b"\0"
            + (pickle.EMPTY_LIST + pickle.BINGET + b"\0" + pickle.APPEND + pickle.BINPUT + b"\0")
            * 200_000
        ),
        "a tuple 100k deep as a key": h.program(
            pickle.EMPTY_DICT
            + pickle.EMPTY_TUPLE
            + (pickle.TUPLE1 * 100_000)
            + h.integer(1)
            + pickle.SETITEM
        ),
        "a list that holds itself": h.program(
            pickle.EMPTY_LIST + pickle.BINPUT + b"\0" + pickle.BINGET + b"\0" + pickle.APPEND
        ),
        "mixed-type keys": pickle.dumps({1: "a", "b": 2, None: 3}),
        # names and calls that a data file has no use for
        "os.system": h.infos_with(h.call(h.glob("os", "system"), h.text("true"))),
        "a name with a newline": pickle.PROTO
        + b"\x04"
        + h.text("os")
        + h.text("sys\ntem")
        + pickle.STACK_GLOBAL
        + pickle.STOP,
        "_codecs.encode with another codec": h.infos_with(
            h.call(h.glob("_codecs", "encode"), h.text("x"), h.text("zlib_codec"))
        ),
        "persistent id": h.program(h.text("x") + pickle.BINPERSID),
        "extension code": h.program(pickle.EXT1 + b"\x01"),
        "BUILD on a dict": h.infos_with(pickle.EMPTY_DICT + pickle.EMPTY_DICT + pickle.BUILD),
        "REDUCE of a string": h.infos_with(h.call(h.text("os.system"), h.text("x"))),
        "APPEND to a bytearray": h.infos_with(
            h.call(h.glob("__builtin__", "bytearray")) + h.integer(1) + pickle.APPEND
        ),
        "truncated": h.program(pickle.EMPTY_DICT)[:-1],
        "trailing bytes": h.program(pickle.NONE) + b"garbage",
        "empty file": b"",
        "not a pickle": b"PK\x03\x04 a zip file",
    }
)


def _info(**change: object) -> bytes:
    """An old-layout info file whose one entry has the fields ``change`` sets."""
    entry: dict[str, object] = {
        "token": "tok",
        "timestamp": 1533201470448696,
        "lidar_path": "samples/LIDAR_TOP/x.pcd.bin",
    }
    entry.update(change)
    return pickle.dumps({"infos": [entry]}, protocol=4)


ENTRY_CASES = {
    "a 1 MB bytearray as lidar_path": _info(lidar_path=bytearray(1 << 20)),
    "a newline in lidar_path": _info(lidar_path="samples/x\nError: forged"),
    "timestamp inf": _info(timestamp=float("inf")),
    "timestamp 10**30": _info(timestamp=10**30),
    "timestamp as text": _info(timestamp="1533201470448696"),
    "token a nested list": _info(token=[[["x"]]]),
    "token a path": _info(token="../../x"),
    "cams a list": _info(cams=[1, 2]),
    "a camera named ..": _info(cams={"..": {}}),
    "a 3x3 rotation of text": _info(
        sweeps=[
            {
                "sensor2lidar_rotation": np.array([["1"] * 3] * 3),
                "data_path": "x",
                "sensor2lidar_translation": [0, 0, 0],
                "timestamp": 1533201470448696,
            }
        ]
    ),
    "a scaled rotation": _info(
        sweeps=[
            {
                "sensor2lidar_rotation": 2 * np.eye(3),
                "data_path": "x",
                "sensor2lidar_translation": [0, 0, 0],
                "timestamp": 1533201470448696,
            }
        ]
    ),
}
CASES.update(ENTRY_CASES)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[h.Outcome, Path, int]]:
    """Every case imported once, in one process: (outcome, scratch folder, file size)."""
    base = tmp_path_factory.mktemp("hostile-infos")
    root = base / "nuscenes"
    (root / "samples").mkdir(parents=True)
    batch, sizes = [], []
    for i, case in enumerate(sorted(CASES)):
        pkl = base / f"case{i}" / "infos.pkl"
        pkl.parent.mkdir()
        pkl.write_bytes(CASES[case])
        sizes.append(len(CASES[case]))
        batch.append(
            [
                "data",
                "nuscenes-index",
                "--from-infos-pickle",
                str(pkl),
                "--allow-pickle",
                "--dataroot",
                str(root),
                "--out",
                str(root / f"index{i}.json"),
            ]
        )
    results = h.run_measured(batch, base)
    return {c: (r, root, n) for c, r, n in zip(sorted(CASES), results, sizes, strict=True)}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_hostile_pickle_is_one_line_and_costs_little(outcomes, case: str):
    outcome, root, size = outcomes[case]
    line = h.one_error_line(outcome)
    assert "infos.pkl" in line
    assert outcome.added_mb < BOUND_MB + 8 * size / 2**20, outcome
    assert list(root.glob("index*.json")) == []  # nothing written


def test_the_gadgets_never_reach_numpy():
    """The same gadgets straight through the unpickler: each is refused by name."""
    for gadget, dt in GADGET_DTYPES.items():
        for path, value in _reconstruct_paths(dt).items():
            with pytest.raises(PickleRefused, match="numpy"):
                _load(h.program(value))
            assert gadget and path


def test_plain_data_round_trips_in_every_protocol():
    value = {
        "f": np.arange(6, dtype=">f4").reshape(2, 3),
        "fortran": np.asfortranarray(np.eye(3)),
        "names": np.array(["car", "truck"]),
        "bytes": np.array([b"ab"]),
        "flags": np.ones(2, bool),
        "scalars": [np.float64(2.5), np.int64(-3), np.bool_(True), np.str_("x"), np.float16(1)],
        "plain": [1, 2.5, "s", b"b", bytearray(b"ba"), (1, (2,)), {1, 2}, frozenset("a"), 1j, None],
    }
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        out = _load(pickle.dumps(value, protocol=protocol))
        for key in ("f", "fortran", "names", "bytes", "flags"):
            assert out[key].dtype == value[key].dtype and np.array_equal(out[key], value[key])
        assert out["fortran"].flags.f_contiguous
        assert [type(v) for v in out["scalars"]] == [type(v) for v in value["scalars"]]
        assert out["scalars"] == value["scalars"] and out["plain"] == value["plain"]


def test_depth_and_sharing():
    shared = [1]
    assert _load(pickle.dumps([shared] * 1000))[999] == [1]  # shared, not deep
    deep: list[object] = []
    for _ in range(MAX_DEPTH - 1):
        deep = [deep]
    assert _load(pickle.dumps(deep)) == deep
    with pytest.raises(PickleRefused, match="nested more than"):
        _load(pickle.dumps([deep]))


def _load(raw: bytes) -> Any:
    with tempfile.NamedTemporaryFile(suffix=".pkl") as f:
        f.write(raw)
        f.flush()
        return load_restricted(Path(f.name))
