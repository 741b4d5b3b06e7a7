"""Every malformed field of an index is refused on load with a DataFormatError naming the
file, the sample (``samples[i]``) and the field: no coercion of strings to numbers, no
NaN or Infinity, no sample without cameras, rigid transforms, pinhole intrinsics, image
sizes of two positive integers. On the command line each is one ``Error:`` line."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from coocc.cli import main
from coocc.data.datasets import NuScenesOccupancy
from coocc.data.errors import DataFormatError
from coocc.data.formats.nuscenes_index import load_index
from coocc.synth.presets import preset
from coocc.synth.sample import make_sample
from coocc.synth.writers import write_nuscenes
from tests.test_output_paths import one_line_error, root_and_split, write_checkpoint

Doc = dict[str, Any]
Edit = Callable[[Doc], None]


@pytest.fixture(scope="module")
def nusc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-sample dataset with six cameras and one sweep (``index_train.json``)."""
    root = tmp_path_factory.mktemp("nusc")
    write_nuscenes(root, [make_sample(41, preset("nusc-tiny", sweeps=2))], split="train")
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "last.pt")


def _sample(doc: Doc) -> Doc:
    s: Doc = doc["samples"][0]
    return s


def _cam(doc: Doc) -> Doc:
    c: Doc = _sample(doc)["cameras"]["CAM_FRONT"]
    return c


def _sweep(doc: Doc) -> Doc:
    w: Doc = _sample(doc)["sweeps"][0]
    return w


def _set(get: Callable[[Doc], Doc], key: str, value: object) -> Callable[[Doc], None]:
    def edit(doc: Doc) -> None:
        get(doc)[key] = value

    return edit


def _entry(get: Callable[[Doc], Doc], key: str, r: int, c: int, value: object) -> Edit:
    def edit(doc: Doc) -> None:
        get(doc)[key][r][c] = value

    return edit


def _row(get: Callable[[Doc], Doc], key: str, r: int, row: list[float]) -> Edit:
    def edit(doc: Doc) -> None:
        get(doc)[key][r] = row

    return edit


def _scale(get: Callable[[Doc], Doc], key: str, factor: float) -> Edit:
    def edit(doc: Doc) -> None:
        m = get(doc)[key]
        for r in range(3):
            for c in range(3):
                m[r][c] *= factor

    return edit


def _mirror(get: Callable[[Doc], Doc], key: str) -> Edit:
    def edit(doc: Doc) -> None:
        m = get(doc)[key]
        m[0][:3] = [-v for v in m[0][:3]]

    return edit


def _drop(get: Callable[[Doc], Doc], key: str) -> Edit:
    def edit(doc: Doc) -> None:
        del get(doc)[key]

    return edit


def _top(key: str, value: object) -> Callable[[Doc], None]:
    def edit(doc: Doc) -> None:
        doc[key] = value

    return edit


CAM = r"samples\[0\]\.cameras\.CAM_FRONT"
SWEEP = r"samples\[0\]\.sweeps\[0\]"
NAN, INF = math.nan, math.inf  # json.dumps writes them as NaN / Infinity (not JSON)

# (case, edit of the valid document, field, problem), field and problem as regexes.
CASES: list[tuple[str, Callable[[Doc], None], str, str]] = [
    ("samples-object", _top("samples", {"a": 1}), r"samples", r"expected a list, got an object"),
    ("samples-missing", _drop(lambda d: d, "samples"), r"samples", r"missing"),
    ("sample-list", _top("samples", [[1, 2]]), r"samples\[0\]", r"expected an object, got a list"),
    ("sample-string", _top("samples", ["s"]), r"samples\[0\]", r"expected an object, got the str"),
    ("gt-layout", _top("gt_layout", "occ4d"), r"gt_layout", r"expected one of"),
    ("split", _top("split", 3), r"split", r"expected a string, got 3"),
    (
        "timestamp-string",
        _set(_sample, "timestamp", "12"),
        r"samples\[0\]\.timestamp",
        r"expected an integer \(microseconds\), got the string '12'",
    ),
    (
        "timestamp-float",
        _set(_sample, "timestamp", 12.5),
        r"samples\[0\]\.timestamp",
        r"expected an integer .*got 12\.5",
    ),
    ("timestamp-nan", _set(_sample, "timestamp", NAN), r"samples\[0\]\.timestamp", r"got NaN"),
    ("timestamp-bool", _set(_sample, "timestamp", True), r"samples\[0\]\.timestamp", "boolean"),
    ("scene", _set(_sample, "scene", 7), r"samples\[0\]\.scene", r"expected a non-empty str"),
    ("lidar-path", _set(_sample, "lidar_path", None), r"samples\[0\]\.lidar_path", r"got null"),
    ("occ-path", _set(_sample, "occ_path", 5), r"samples\[0\]\.occ_path", r"a path or null"),
    ("cameras-empty", _set(_sample, "cameras", {}), r"samples\[0\]\.cameras", r"no cameras"),
    ("cameras-missing", _drop(_sample, "cameras"), r"samples\[0\]\.cameras", r"missing"),
    ("cameras-list", _set(_sample, "cameras", []), r"samples\[0\]\.cameras", r"expected an obj"),
    (
        "camera-string",
        lambda d: _sample(d)["cameras"].update(CAM_FRONT="x.png"),
        CAM,
        r"expected an object, got the string 'x\.png'",
    ),
    ("camera-path", _drop(_cam, "path"), CAM + r"\.path", r"missing"),
    ("camera-intrinsics", _drop(_cam, "intrinsics"), CAM + r"\.intrinsics", r"missing"),
    (
        "intrinsics-string",
        _entry(_cam, "intrinsics", 0, 0, "64.0"),
        CAM + r"\.intrinsics\[0\]\[0\]",
        r"expected a number, got the string '64\.0'",
    ),
    (
        "intrinsics-nan",
        _entry(_cam, "intrinsics", 0, 2, NAN),
        CAM + r"\.intrinsics\[0\]\[2\]",
        r"expected a number, got NaN",
    ),
    (
        "intrinsics-huge",
        _entry(_cam, "intrinsics", 0, 1, 10**400),
        CAM + r"\.intrinsics\[0\]\[1\]",
        r"too large for a number",
    ),
    (
        "intrinsics-shape",
        _set(_cam, "intrinsics", [[1, 0], [0, 1]]),
        CAM + r"\.intrinsics",
        r"expected a 3x3 matrix",
    ),
    (
        "intrinsics-row",
        _set(_cam, "intrinsics", [[64, 0, 160], [0, 64, 90], [1, 2, 3]]),
        CAM + r"\.intrinsics",
        r"expected a camera matrix",
    ),
    (
        "intrinsics-singular",
        _set(_cam, "intrinsics", [[0, 0, 160], [0, 64, 90], [0, 0, 1]]),
        CAM + r"\.intrinsics",
        r"fx = 0, fy = 64",
    ),
    (
        "intrinsics-zero",
        _set(_cam, "intrinsics", [[0] * 3] * 3),
        CAM + r"\.intrinsics",
        r"expected a camera matrix",
    ),
    (
        "principal-point",
        _set(_cam, "intrinsics", [[253, 0, 653], [0, 253, 393], [0, 0, 1]]),
        CAM + r"\.intrinsics",
        r"principal point \(cx, cy\) = \(653, 393\) lies outside .*\(180, 320\)",
    ),
    (
        "cam-to-lidar-string",
        _entry(_cam, "cam_to_lidar", 1, 3, "0.5"),
        CAM + r"\.cam_to_lidar\[1\]\[3\]",
        r"expected a number, got the string '0\.5'",
    ),
    (
        "cam-to-lidar-inf",
        _entry(_cam, "cam_to_lidar", 2, 3, INF),
        CAM + r"\.cam_to_lidar\[2\]\[3\]",
        r"got Infinity",
    ),
    (
        "cam-to-lidar-bottom",
        _row(_cam, "cam_to_lidar", 3, [0, 0, 1, 1]),
        CAM + r"\.cam_to_lidar\[3\]",
        r"the bottom row must be \[0, 0, 0, 1\], got \[0\.0, 0\.0, 1\.0, 1\.0\]",
    ),
    (
        "cam-to-lidar-scaled",
        _scale(_cam, "cam_to_lidar", 2.0),
        CAM + r"\.cam_to_lidar",
        r"not a rotation .*must be rigid",
    ),
    (
        "cam-to-lidar-mirror",
        _mirror(_cam, "cam_to_lidar"),
        CAM + r"\.cam_to_lidar",
        r"det\(R\) < 0",
    ),
    (
        "cam-to-lidar-shape",
        lambda d: _cam(d)["cam_to_lidar"].pop(),
        CAM + r"\.cam_to_lidar",
        r"expected a 4x4 matrix",
    ),
    (
        "image-size-string",
        _set(_cam, "image_size", ["180", 320]),
        CAM + r"\.image_size",
        r"two positive integers, got a list \['180', 320\]",
    ),
    (
        "image-size-float",
        _set(_cam, "image_size", [180.0, 320]),
        CAM + r"\.image_size",
        r"two positive integers",
    ),
    ("image-size-zero", _set(_cam, "image_size", [0, 320]), CAM + r"\.image_size", r"positive"),
    ("image-size-one", _set(_cam, "image_size", [180]), CAM + r"\.image_size", r"positive"),
    ("image-size-bool", _set(_cam, "image_size", [True, 3]), CAM + r"\.image_size", r"positive"),
    ("sweeps-object", _set(_sample, "sweeps", {}), r"samples\[0\]\.sweeps", r"expected a list"),
    (
        "sweep-number",
        lambda d: _sample(d)["sweeps"].__setitem__(0, 3),
        SWEEP,
        r"expected an object, got 3",
    ),
    (
        "sweep-time-string",
        _set(_sweep, "time", "-0.05"),
        SWEEP + r"\.time",
        r"expected a number, got the string",
    ),
    ("sweep-time-nan", _set(_sweep, "time", NAN), SWEEP + r"\.time", r"got NaN"),
    ("sweep-time-future", _set(_sweep, "time", 0.5), SWEEP + r"\.time", r"time <= 0"),
    (
        "sweep-to-lidar-ninf",
        _entry(_sweep, "sweep_to_lidar", 0, 3, -INF),
        SWEEP + r"\.sweep_to_lidar\[0\]\[3\]",
        r"got -Infinity",
    ),
    (
        "sweep-to-lidar-string",
        _entry(_sweep, "sweep_to_lidar", 0, 0, "1"),
        SWEEP + r"\.sweep_to_lidar\[0\]\[0\]",
        r"got the string '1'",
    ),
    (
        "sweep-to-lidar-bottom",
        _row(_sweep, "sweep_to_lidar", 3, [0, 0, 0, 2]),
        SWEEP + r"\.sweep_to_lidar\[3\]",
        r"the bottom row must be \[0, 0, 0, 1\]",
    ),
]

RAW_CASES: list[tuple[str, bytes, str, str]] = [
    ("latin1", '{"format": "coocc-nuscenes-index", "é": 1}'.encode("latin-1"), "index", "UTF-8"),
    ("utf16", '{"format": 1}'.encode("utf-16"), "index", "not UTF-8"),
    ("truncated", b'{"format": "coocc-nuscenes-index", "samples": [', "index", "not JSON"),
    ("array", b"[]", "index", "expected a JSON object, got list"),
]


def _write(root: Path, case: str, edit: Callable[[Doc], None]) -> Path:
    doc = json.loads((root / "index_train.json").read_text())
    edit(doc)
    path = root / f"index_{case}.json"
    path.write_text(json.dumps(doc))  # NaN / Infinity as Python's json writes them
    return path


def _pattern(path: Path, field: str, problem: str) -> str:
    return rf"{re.escape(str(path))}: {field}: .*{problem}"


def test_the_valid_index_loads(nusc: Path) -> None:
    index = load_index(nusc / "index_train.json")
    (sample,) = index.samples
    assert len(sample.cameras) == 6 and len(sample.sweeps) == 1
    assert isinstance(sample.timestamp, int) and sample.sweeps[0].time < 0
    assert all(c.image_size == (180, 320) for c in sample.cameras.values())


@pytest.mark.parametrize("reader", ["load_index", "dataset"])
@pytest.mark.parametrize(("case", "edit", "field", "problem"), CASES, ids=[c[0] for c in CASES])
def test_a_bad_field_names_file_sample_and_field(
    nusc: Path, reader: str, case: str, edit: Callable[[Doc], None], field: str, problem: str
) -> None:
    path = _write(nusc, case, edit)
    with pytest.raises(DataFormatError) as e:
        load_index(path) if reader == "load_index" else NuScenesOccupancy(path, sweeps=2)
    message = str(e.value)
    assert re.fullmatch(_pattern(path, field, problem) + ".*", message), message
    assert "\n" not in message and e.value.path == path


@pytest.mark.parametrize(
    ("case", "raw", "field", "problem"), RAW_CASES, ids=[c[0] for c in RAW_CASES]
)
def test_a_file_that_is_not_utf8_json_is_refused(
    nusc: Path, case: str, raw: bytes, field: str, problem: str
) -> None:
    path = nusc / f"index_{case}.json"
    path.write_bytes(raw)
    with pytest.raises(DataFormatError, match=_pattern(path, field, problem)):
        load_index(path)


def test_a_string_number_is_not_coerced(nusc: Path) -> None:
    """The old loader's np.asarray turned "1.0" into 1.0 and int("12") into 12."""
    path = _write(nusc, "coerce", _entry(_cam, "cam_to_lidar", 3, 3, "1"))
    with pytest.raises(DataFormatError, match=r"cam_to_lidar\[3\]\[3\]: expected a number"):
        load_index(path)


# One CLI case per kind of problem: type, string number, NaN, no cameras, transform,
# intrinsics, image size, encoding.
CLI_CASES = {
    "samples-object": "samples",
    "timestamp-string": r"samples\[0\]\.timestamp",
    "intrinsics-nan": CAM + r"\.intrinsics\[0\]\[2\]",
    "cameras-empty": r"samples\[0\]\.cameras",
    "cam-to-lidar-bottom": CAM + r"\.cam_to_lidar\[3\]",
    "principal-point": CAM + r"\.intrinsics",
    "image-size-string": CAM + r"\.image_size",
    "sweep-to-lidar-ninf": SWEEP + r"\.sweep_to_lidar\[0\]\[3\]",
    "latin1": "index",
}


@pytest.mark.parametrize("command", ["viz-sample", "eval"])
@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_shows_one_line(
    nusc: Path, checkpoint: Path, tmp_path: Path, case: str, command: str
) -> None:
    edits = {c[0]: c[1] for c in CASES}
    if case in edits:
        path = _write(nusc, case, edits[case])
    else:
        path = nusc / f"index_{case}.json"
        path.write_bytes(dict((c[0], c[1]) for c in RAW_CASES)[case])
    if command == "viz-sample":
        args = ["viz", "sample", *root_and_split(path), "--out", str(tmp_path / "out")]
    else:
        args = ["eval", "--ckpt", str(checkpoint), "--data", str(nusc), "--split", case]
        args += ["--device", "cpu"]
    line = one_line_error(CliRunner().invoke(main, args))
    assert re.match(rf"Error: {re.escape(str(path))}: {CLI_CASES[case]}: ", line), line
