"""Readers and writers for the KITTI 3D-object benchmark files.

Layout of a KITTI object root (``KITTI_ROOT``)::

    <root>/training/velodyne/000000.bin   float32 (x, y, z, reflectance), velodyne frame, m
    <root>/training/label_2/000000.txt    one object per line, 15 fields (devkit format)
    <root>/training/calib/000000.txt      P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    <root>/testing/...                    the same without label_2
    <root>/ImageSets/{train,val}.txt      optional split files, one 6-digit id per line

Every problem with a file raises :class:`KittiFormatError`, whose message names the file and,
where it applies, the line or key. Nothing is dropped silently.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from occjax.files import atomic_write_bytes

KITTI_TYPES = (
    "Car",
    "Van",
    "Truck",
    "Pedestrian",
    "Person_sitting",
    "Cyclist",
    "Tram",
    "Misc",
    "DontCare",
)


class KittiFormatError(ValueError):
    """A KITTI file is missing or malformed. The message names the file (and line or key)."""

    def __init__(self, path: str | os.PathLike, message: str, *, line: int | None = None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclasses.dataclass(frozen=True)
class Calib:
    """Calibration of one frame.

    Attributes:
      P2: (3, 4) projection of rectified camera coordinates to the left colour image, px.
      R0_rect: (3, 3) rectifying rotation of the reference camera.
      Tr_velo_to_cam: (3, 4) rigid transform velodyne -> reference camera, m.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    @property
    def velo_to_rect(self) -> np.ndarray:
        """(4, 4) homogeneous transform velodyne -> rectified camera: R0_rect @ Tr_velo_to_cam."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr

    @property
    def rect_to_velo(self) -> np.ndarray:
        """(4, 4) homogeneous transform rectified camera -> velodyne."""
        return np.linalg.inv(self.velo_to_rect)


@dataclasses.dataclass(frozen=True)
class ObjectLabel:
    """One line of a KITTI ``label_2`` file (camera frame; devkit field order).

    ``dimensions`` is (h, w, l) in m; ``location`` is the box's bottom centre in rectified camera
    coordinates, m; ``rotation_y`` is the yaw about the camera's y axis (down), rad.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    def to_line(self) -> str:
        fields = [
            self.type,
            f"{self.truncated:.2f}",
            f"{self.occluded:d}",
            f"{self.alpha:.2f}",
            *(f"{v:.2f}" for v in self.bbox),
            *(f"{v:.2f}" for v in self.dimensions),
            *(f"{v:.2f}" for v in self.location),
            f"{self.rotation_y:.2f}",
        ]
        if self.score is not None:
            fields.append(f"{self.score:.4f}")
        return " ".join(fields)


@dataclasses.dataclass(frozen=True)
class Frame:
    """One KITTI frame: its scan, calibration and (training split only) labels.

    Attributes:
      frame_id: 6-digit id, e.g. "000042".
      points: (N, 4) float32 x, y, z (m, velodyne frame) and reflectance.
      calib: the frame's :class:`Calib`.
      labels: the label file's objects in file order, DontCare included (empty for testing).
    """

    frame_id: str
    points: np.ndarray
    calib: Calib
    labels: tuple[ObjectLabel, ...] = ()


# --------------------------------------------------------------------------------------- velodyne


# What a scan of a vehicle's lidar (KITTI: a Velodyne HDL-64E, 1.73 m above the road, 120 m
# range) satisfies, with wide margins: values of another layout (float64, or x, y, z without the
# reflectance) read as KITTI's four float32 break one of these on almost every point.
MAX_SCAN_RANGE_M = 500.0  # no point further from the sensor
REFLECTANCE_RANGE = (0.0, 1.0)  # KITTI's reflectance is normalised to [0, 1]
NEAR_SENSOR_HEIGHT_M = 10.0  # |z| within this of the sensor's height ...
MIN_NEAR_SENSOR_SHARE = 0.5  # ... for at least this share of the points (road, cars, walls)


def scan_problem(points: np.ndarray) -> str | None:
    """Why ``points`` (N, 4) float32 is not a plausible KITTI scan (None when it is): NaN/inf,
    a point beyond MAX_SCAN_RANGE_M, a reflectance outside REFLECTANCE_RANGE, or fewer than
    MIN_NEAR_SENSOR_SHARE of the points within NEAR_SENSOR_HEIGHT_M of the sensor's height."""
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        return (f"{bad.size} point(s) with NaN/inf values, first at point index {bad[0]}: "
                f"{points[bad[0]].tolist()}")
    xyz = points[:, :3]
    with np.errstate(over="ignore"):  # a huge value's square is inf: beyond the range too
        far = np.flatnonzero(np.einsum("ij,ij->i", xyz, xyz) > MAX_SCAN_RANGE_M**2)
    if far.size:
        return (f"{far.size} point(s) further than {MAX_SCAN_RANGE_M:g} m from the sensor, "
                f"first at point index {far[0]}: {points[far[0]].tolist()}")
    lo, hi = REFLECTANCE_RANGE
    off = np.flatnonzero((points[:, 3] < lo) | (points[:, 3] > hi))
    if off.size:
        return (f"{off.size} point(s) with a reflectance outside [{lo:g}, {hi:g}], first at "
                f"point index {off[0]}: {points[off[0]].tolist()}")
    near = float(np.mean(np.abs(points[:, 2]) <= NEAR_SENSOR_HEIGHT_M))
    if near < MIN_NEAR_SENSOR_SHARE:
        return (f"only {near:.0%} of the points lie within {NEAR_SENSOR_HEIGHT_M:g} m of the "
                f"sensor's height (a vehicle's lidar: at least {MIN_NEAR_SENSOR_SHARE:.0%}); is "
                "z the third column?")
    return None


def _layout_hint(raw: bytes) -> str:
    """A guess at the layout of a scan that is not KITTI's (N, 4) float32, for the error."""
    if len(raw) % 32 == 0:
        with np.errstate(over="ignore", invalid="ignore"):  # any bytes: huge values are inf
            as_f64 = np.frombuffer(raw, dtype="<f8").reshape(-1, 4).astype(np.float32)
        if scan_problem(as_f64) is None:
            return "; it reads as a plausible scan of float64 values: write it as float32"
    if len(raw) % 12 == 0:
        xyz = np.frombuffer(raw, dtype="<f4").reshape(-1, 3)
        with_r = np.concatenate([xyz, np.zeros((len(xyz), 1), np.float32)], axis=1)
        if scan_problem(with_r) is None:
            return ("; it reads as a plausible scan of x, y, z float32 without the reflectance "
                    "column: write x, y, z, reflectance")
    return ""


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """Reads a ``velodyne/*.bin`` scan as an (N, 4) float32 array (x, y, z in m, reflectance).

    Raises KittiFormatError for a missing file, a size that is not a multiple of 16 bytes, an
    empty scan, or values no KITTI scan has (:func:`scan_problem`: NaN/inf, out of range,
    reflectance outside [0, 1]; a scan of float64 values or of x, y, z only is named as such).
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(path, "velodyne scan not found")
    raw = path.read_bytes()
    if len(raw) % 16:
        raise KittiFormatError(
            path,
            f"size {len(raw)} bytes is not a multiple of 16 (4 float32 per point)"
            + _layout_hint(raw),
        )
    if not raw:
        raise KittiFormatError(path, "empty scan (0 points)")
    points = np.frombuffer(raw, dtype="<f4").reshape(-1, 4).astype(np.float32)
    problem = scan_problem(points)
    if problem is not None:
        raise KittiFormatError(path, f"not a KITTI scan (x, y, z, reflectance float32): "
                                     f"{problem}{_layout_hint(raw)}")
    return points


def write_velodyne(path: str | os.PathLike, points: np.ndarray) -> None:
    """Writes an (N, 4) array as a KITTI ``.bin`` scan, atomically."""
    points = np.ascontiguousarray(points, dtype="<f4")
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4), got {points.shape}")
    atomic_write_bytes(Path(path), points.tobytes())


# ------------------------------------------------------------------------------------------ labels


def _read_lines(path: Path, what: str) -> list[str]:
    """The lines of a UTF-8 text file, split at newlines only (numbered as ``grep -n`` does)."""
    if not path.is_file():
        raise KittiFormatError(path, f"{what} file not found")
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8").split("\n")
    except UnicodeDecodeError as err:
        line_no = raw.count(b"\n", 0, err.start) + 1
        raise KittiFormatError(path, f"not UTF-8 text: {err.reason}", line=line_no) from None


def _parse_floats(path: Path, line_no: int, what: str, tokens: Sequence[str]) -> list[float]:
    """``tokens`` as floats; ``what`` ("field 'bbox'", "key 'P2'") names them in errors."""
    try:
        values = [float(t) for t in tokens]
    except ValueError as err:
        raise KittiFormatError(path, f"{what}: {err}", line=line_no) from None
    if not all(np.isfinite(values)):
        raise KittiFormatError(path, f"{what} is not finite: {list(tokens)}", line=line_no)
    return values


# (name, first token, end token) of the numeric fields of a label line, devkit order.
_LABEL_FIELDS = (
    ("truncated", 1, 2),
    ("occluded", 2, 3),
    ("alpha", 3, 4),
    ("bbox", 4, 8),
    ("dimensions", 8, 11),
    ("location", 11, 14),
    ("rotation_y", 14, 15),
    ("score", 15, 16),
)


def parse_label_line(line: str, *, path: str | os.PathLike = "<string>", line_no: int = 1):
    """Parses one label line (15 fields, or 16 with a score) into an :class:`ObjectLabel`.

    Besides the field count, type and finite numbers it checks ``truncated`` in [0, 1],
    ``occluded`` in 0..3 (DontCare may use -1 for both, as the devkit does) and positive
    dimensions (not required of DontCare, whose dimensions are -1).
    """
    path = Path(path)
    tokens = line.split()
    if len(tokens) not in (15, 16):
        raise KittiFormatError(
            path, f"expected 15 fields (16 with a score), found {len(tokens)}", line=line_no
        )
    kind = tokens[0]
    if kind not in KITTI_TYPES:
        raise KittiFormatError(
            path, f"unknown object type {kind!r}; known: {', '.join(KITTI_TYPES)}", line=line_no
        )
    fields = {
        name: _parse_floats(path, line_no, f"field {name!r}", tokens[start:end])
        for name, start, end in _LABEL_FIELDS
    }
    dont_care = kind == "DontCare"
    (truncated,), (occluded,), dims = fields["truncated"], fields["occluded"], fields["dimensions"]
    if not (0.0 <= truncated <= 1.0 or (dont_care and truncated == -1.0)):
        raise KittiFormatError(
            path,
            f"field 'truncated' must be in [0, 1] (-1 for DontCare), got {tokens[1]}",
            line=line_no,
        )
    if occluded not in (0, 1, 2, 3) and not (dont_care and occluded == -1):
        raise KittiFormatError(
            path,
            f"field 'occluded' must be 0, 1, 2 or 3 (-1 for DontCare), got {tokens[2]}",
            line=line_no,
        )
    if not dont_care and min(dims) <= 0:
        raise KittiFormatError(
            path, f"field 'dimensions': non-positive box size (h, w, l) = {dims}", line=line_no
        )
    return ObjectLabel(
        type=kind,
        truncated=truncated,
        occluded=int(occluded),
        alpha=fields["alpha"][0],
        bbox=tuple(fields["bbox"]),
        dimensions=tuple(dims),
        location=tuple(fields["location"]),
        rotation_y=fields["rotation_y"][0],
        score=fields["score"][0] if fields["score"] else None,
    )


def read_labels(path: str | os.PathLike) -> tuple[ObjectLabel, ...]:
    """Reads a ``label_2/*.txt`` file; blank lines are skipped, every other line must parse."""
    path = Path(path)
    return tuple(
        parse_label_line(line, path=path, line_no=line_no)
        for line_no, line in enumerate(_read_lines(path, "label"), start=1)
        if line.strip()
    )


def write_labels(path: str | os.PathLike, labels: Sequence[ObjectLabel]) -> None:
    """Writes labels in the devkit's format, atomically."""
    text = "".join(label.to_line() + "\n" for label in labels)
    atomic_write_bytes(Path(path), text.encode())


# ------------------------------------------------------------------------------------------- calib

# Value counts of the keys of an object-benchmark calib file; other keys may hold any count.
_CALIB_SIZES = {
    "P0": 12,
    "P1": 12,
    "P2": 12,
    "P3": 12,
    "R0_rect": 9,
    "Tr_velo_to_cam": 12,
    "Tr_imu_to_velo": 12,
}
_CALIB_SHAPES = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
# Largest |R R^T - I| entry and |det R - 1| accepted for the rotations (KITTI's: < 1e-7).
RIGID_TOLERANCE = 1e-3


def _check_rotation(path: Path, line_no: int, key: str, rotation: np.ndarray) -> None:
    """Raises KittiFormatError unless the (3, 3) ``rotation`` is orthonormal with det +1."""
    with np.errstate(over="ignore", invalid="ignore"):
        orthogonality = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
        det = float(np.linalg.det(rotation))
    if not (orthogonality <= RIGID_TOLERANCE and abs(det - 1.0) <= RIGID_TOLERANCE):
        raise KittiFormatError(
            path,
            f"key {key!r}: rotation is not rigid (max |R R^T - I| = {orthogonality:.3g}, "
            f"det = {det:.6g}; tolerance {RIGID_TOLERANCE:g})",
            line=line_no,
        )


def read_calib(path: str | os.PathLike) -> Calib:
    """Reads a ``calib/*.txt`` file of ``KEY: values`` lines; P2, R0_rect, Tr_velo_to_cam required.

    Every key appears once and holds finite numbers (the count its matrix needs, for the keys of
    the object benchmark); the rotations of R0_rect and Tr_velo_to_cam must be rigid within
    ``RIGID_TOLERANCE``, so ``Calib.rect_to_velo`` always exists.
    """
    path = Path(path)
    entries: dict[str, tuple[int, list[float]]] = {}
    for line_no, line in enumerate(_read_lines(path, "calib"), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep:
            raise KittiFormatError(path, f"expected 'KEY: values', got {line[:40]!r}", line=line_no)
        if len(key.split()) != 1:
            raise KittiFormatError(path, f"malformed key {key[:40]!r}", line=line_no)
        if key in entries:
            raise KittiFormatError(
                path, f"key {key!r} repeated (first on line {entries[key][0]})", line=line_no
            )
        tokens = rest.split()
        size = _CALIB_SIZES.get(key, len(tokens))
        if len(tokens) != size:
            raise KittiFormatError(
                path, f"key {key!r}: expected {size} values, found {len(tokens)}", line=line_no
            )
        entries[key] = (line_no, _parse_floats(path, line_no, f"key {key!r}", tokens))
    for key in _CALIB_SHAPES:
        if key not in entries:
            raise KittiFormatError(path, f"missing key {key!r}")
    matrices = {key: np.reshape(entries[key][1], shape) for key, shape in _CALIB_SHAPES.items()}
    for key in ("R0_rect", "Tr_velo_to_cam"):
        _check_rotation(path, entries[key][0], key, matrices[key][:, :3])
    return Calib(**matrices)


def write_calib(path: str | os.PathLike, calib: Calib) -> None:
    """Writes a calib file with P0..P3 (P0, P1, P3 copied from P2), R0_rect, Tr_velo_to_cam."""

    def fmt(m: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.asarray(m).ravel())

    lines = [f"P{i}: {fmt(calib.P2)}" for i in range(4)]
    lines += [f"R0_rect: {fmt(calib.R0_rect)}", f"Tr_velo_to_cam: {fmt(calib.Tr_velo_to_cam)}"]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


# ------------------------------------------------------------------------------------------- frame


def frame_paths(root: str | os.PathLike, split: str, frame_id: str) -> dict[str, Path]:
    """Paths of one frame's files: keys 'velodyne', 'label', 'calib'."""
    base = Path(root) / split
    return {
        "velodyne": base / "velodyne" / f"{frame_id}.bin",
        "label": base / "label_2" / f"{frame_id}.txt",
        "calib": base / "calib" / f"{frame_id}.txt",
    }


def load_frame(
    root: str | os.PathLike,
    frame_id: str | int,
    split: str = "training",
    *,
    labels: bool | None = None,
) -> Frame:
    """Loads one frame. ``labels`` defaults to True for 'training' and False otherwise."""
    frame_id = f"{int(frame_id):06d}" if not isinstance(frame_id, str) else frame_id
    paths = frame_paths(root, split, frame_id)
    if labels is None:
        labels = split == "training"
    return Frame(
        frame_id=frame_id,
        points=read_velodyne(paths["velodyne"]),
        calib=read_calib(paths["calib"]),
        labels=read_labels(paths["label"]) if labels else (),
    )
