"""Property tests of the label and calib readers: a corrupted file gives KittiFormatError (naming
the file, and a line that exists) or a parse that agrees with the corrupted text and passes every
check of the format, never another exception.

Corruptions (1-3 per example) act on tokens and lines (replace with NaN/inf/garbage/other numbers,
scale, delete, duplicate, swap, insert garbage lines), then maybe on bytes (truncate, insert
arbitrary bytes, flip a bit). The files are the real KITTI samples (``kitti_root``) and, so that
the properties run without them, files written by the module's own writers from random valid
labels and calibrations.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from occjax.data import (
    Calib,
    KittiFormatError,
    ObjectLabel,
    read_calib,
    read_labels,
    write_calib,
    write_labels,
)
from occjax.data.kitti import KITTI_TYPES, RIGID_TOLERANCE

# Each example overwrites the same file in tmp_path, so sharing tmp_path across examples is safe.
PROPERTY = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
WRITTEN = settings(PROPERTY, max_examples=100)
ROUND_TRIP = settings(PROPERTY, max_examples=50)

NASTY_TOKENS = (
    "nan", "-nan", "inf", "-inf", "1e999", "1e-320", "-0", "0", "-1", "1.5", "4", "1e308", "0x10",
    "1_0", "x", "", ":", "Car", "DontCare", "P2:", "R0_rect:", "Tr_velo_to_cam:", "\u0661",
)  # fmt: skip
LINE_OPS = (
    "replace",
    "delete_token",
    "duplicate_token",
    "delete_line",
    "duplicate_line",
    "swap_lines",
    "insert_line",
)
BYTE_OPS = ("none", "truncate", "insert_bytes", "flip_bit")
CALIB_SHAPES = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}


# ------------------------------------------------------------------------------ corruptions


def _index(draw, items) -> int:
    return draw(st.integers(0, len(items) - 1))


def _new_token(draw, token: str) -> str:
    """A replacement for ``token``: a nasty constant, random text, a random or scaled number."""
    choice = draw(st.sampled_from(("nasty", "text", "float", "scaled", "negated")))
    if choice == "nasty":
        return draw(st.sampled_from(NASTY_TOKENS))
    if choice == "text":
        return draw(st.text(max_size=6))
    if choice == "float":
        return repr(draw(st.floats()))
    try:
        value = float(token)
    except ValueError:
        return token
    if choice == "negated":
        return repr(-value)
    return f"{value * draw(st.sampled_from((0.0, 0.9995, 1.0005, 1.01, 2.0, 1e300))):.12e}"


@st.composite
def corrupted(draw, text: str) -> bytes:
    """``text`` with 1-3 random token/line corruptions, then maybe one byte-level corruption."""
    lines = [line.split(" ") for line in text.split("\n")]
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(LINE_OPS))
        if not lines:
            lines.append([""])
        i = _index(draw, lines)
        tokens = lines[i] or [""]
        lines[i] = tokens
        j = _index(draw, tokens)
        if op == "replace":
            tokens[j] = _new_token(draw, tokens[j])
        elif op == "delete_token":
            del tokens[j]
        elif op == "duplicate_token":
            tokens.insert(j, tokens[j])
        elif op == "delete_line":
            del lines[i]
        elif op == "duplicate_line":
            lines.insert(_index(draw, lines), list(tokens))
        elif op == "swap_lines":
            k = _index(draw, lines)
            lines[i], lines[k] = lines[k], lines[i]
        else:
            lines.insert(i, draw(st.text(max_size=30)).split(" "))
    data = "\n".join(" ".join(tokens) for tokens in lines).encode()
    op = draw(st.sampled_from(BYTE_OPS))
    at = draw(st.integers(0, len(data)))
    if op == "truncate":
        return data[:at]
    if op == "insert_bytes":
        return data[:at] + draw(st.binary(min_size=1, max_size=4)) + data[at:]
    if op == "flip_bit" and at < len(data):
        flipped = data[at] ^ (1 << draw(st.integers(0, 7)))
        return data[:at] + bytes([flipped]) + data[at + 1 :]
    return data


# ---------------------------------------------------------------------------------- oracles


def _check_error(err: KittiFormatError, path: Path, data: bytes) -> None:
    event("KittiFormatError")
    assert err.path == str(path) and str(err).startswith(f"{path}:")
    if err.line is not None:
        assert 1 <= err.line <= data.count(b"\n") + 1, err


def _label_numbers(label: ObjectLabel) -> list[float]:
    score = [] if label.score is None else [label.score]
    head = [label.truncated, label.occluded, label.alpha, *label.bbox, *label.dimensions]
    return [*head, *label.location, label.rotation_y, *score]


def check_labels(path: Path, data: bytes) -> None:
    """``read_labels`` raises KittiFormatError or returns exactly the lines of ``data``."""
    path.write_bytes(data)
    try:
        labels = read_labels(path)
    except KittiFormatError as err:
        _check_error(err, path, data)
        return
    event("parsed")
    lines = [line.split() for line in data.decode().split("\n") if line.strip()]
    assert len(labels) == len(lines)
    for label, tokens in zip(labels, lines, strict=True):
        assert label.type == tokens[0] and label.type in KITTI_TYPES
        assert _label_numbers(label) == [float(t) for t in tokens[1:]]
        assert all(math.isfinite(v) for v in _label_numbers(label))
        dont_care = label.type == "DontCare"
        assert 0 <= label.truncated <= 1 or (dont_care and label.truncated == -1)
        assert label.occluded in (0, 1, 2, 3) or (dont_care and label.occluded == -1)
        assert dont_care or min(label.dimensions) > 0


def check_calib(path: Path, data: bytes) -> None:
    """``read_calib`` raises KittiFormatError or returns the (unique) keys' values, rigid."""
    path.write_bytes(data)
    try:
        calib = read_calib(path)
    except KittiFormatError as err:
        _check_error(err, path, data)
        return
    event("parsed")
    entries: dict[str, list[float]] = {}
    for line in data.decode().split("\n"):
        if line.strip():
            key, _, values = line.partition(":")
            assert key.strip() not in entries
            entries[key.strip()] = [float(v) for v in values.split()]
    for key, shape in CALIB_SHAPES.items():
        np.testing.assert_array_equal(getattr(calib, key), np.reshape(entries[key], shape))
    assert all(np.isfinite(values).all() for values in entries.values())
    for rotation in (calib.R0_rect, calib.Tr_velo_to_cam[:, :3]):
        assert np.abs(rotation @ rotation.T - np.eye(3)).max() <= RIGID_TOLERANCE
        assert abs(np.linalg.det(rotation) - 1) <= RIGID_TOLERANCE
    np.testing.assert_allclose(calib.rect_to_velo @ calib.velo_to_rect, np.eye(4), atol=1e-6)


# ------------------------------------------------------------------------ real KITTI files


@pytest.fixture(scope="module")
def real_files(kitti_root) -> dict[str, list[Path]]:
    """The real label and calib files, by kind."""
    return {
        "label": sorted(kitti_root.glob("training/label_2/*.txt")),
        "calib": sorted(kitti_root.glob("*/calib/*.txt")),
    }


@PROPERTY
@given(data=st.data())
def test_corrupted_real_labels(tmp_path, real_files, data):
    source = data.draw(st.sampled_from(real_files["label"]))
    check_labels(tmp_path / source.name, data.draw(corrupted(source.read_text())))


@PROPERTY
@given(data=st.data())
def test_corrupted_real_calib(tmp_path, real_files, data):
    source = data.draw(st.sampled_from(real_files["calib"]))
    check_calib(tmp_path / source.name, data.draw(corrupted(source.read_text())))


# --------------------------------------------------------------- files from the writers


def _cents(low: float, high: float) -> st.SearchStrategy[float]:
    """Multiples of 0.01 in [low, high]: the writer's 2 decimals keep them exactly."""
    return st.integers(round(low * 100), round(high * 100)).map(lambda c: c / 100)


_OBJECT = st.builds(
    ObjectLabel,
    type=st.sampled_from([t for t in KITTI_TYPES if t != "DontCare"]),
    truncated=_cents(0, 1),
    occluded=st.integers(0, 3),
    alpha=_cents(-3.14, 3.14),
    bbox=st.tuples(*[_cents(0, 1242)] * 4),
    dimensions=st.tuples(*[_cents(0.01, 30)] * 3),
    location=st.tuples(_cents(-50, 50), _cents(-5, 5), _cents(0, 80)),
    rotation_y=_cents(-3.14, 3.14),
    score=st.none() | _cents(0, 1),
)
_DONT_CARE = st.builds(
    ObjectLabel,
    type=st.just("DontCare"),
    truncated=st.just(-1.0),
    occluded=st.just(-1),
    alpha=st.just(-10.0),
    bbox=st.tuples(*[_cents(0, 1242)] * 4),
    dimensions=st.just((-1.0, -1.0, -1.0)),
    location=st.just((-1000.0, -1000.0, -1000.0)),
    rotation_y=st.just(-10.0),
)
LABELS = st.lists(_OBJECT | _DONT_CARE, min_size=1, max_size=4)


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) rotation Rz(yaw) Ry(pitch) Rx(roll), rad."""
    cz, sz, cy, sy, cx, sx = (f(a) for a in (yaw, pitch, roll) for f in (np.cos, np.sin))
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


_ANGLES = st.tuples(*[st.floats(-math.pi, math.pi)] * 3)
_METRES = st.floats(-10, 10)
CALIBS = st.builds(
    lambda p2, r0, tr, t: Calib(
        P2=np.reshape(p2, (3, 4)), R0_rect=_rotation(*r0), Tr_velo_to_cam=np.c_[_rotation(*tr), t]
    ),
    st.lists(st.floats(-1e4, 1e4), min_size=12, max_size=12),
    _ANGLES,
    _ANGLES,
    st.tuples(_METRES, _METRES, _METRES),
)


@ROUND_TRIP
@given(labels=LABELS)
def test_written_labels_read_back(tmp_path, labels):
    write_labels(tmp_path / "l.txt", labels)
    assert read_labels(tmp_path / "l.txt") == tuple(labels)


@ROUND_TRIP
@given(calib=CALIBS)
def test_written_calib_reads_back(tmp_path, calib):
    write_calib(tmp_path / "c.txt", calib)
    back = read_calib(tmp_path / "c.txt")
    for key in CALIB_SHAPES:
        np.testing.assert_allclose(getattr(back, key), getattr(calib, key), rtol=1e-11, atol=1e-12)


@WRITTEN
@given(labels=LABELS, data=st.data())
def test_corrupted_written_labels(tmp_path, labels, data):
    write_labels(tmp_path / "l.txt", labels)
    check_labels(tmp_path / "l.txt", data.draw(corrupted((tmp_path / "l.txt").read_text())))


@WRITTEN
@given(calib=CALIBS, data=st.data())
def test_corrupted_written_calib(tmp_path, calib, data):
    write_calib(tmp_path / "c.txt", calib)
    check_calib(tmp_path / "c.txt", data.draw(corrupted((tmp_path / "c.txt").read_text())))
