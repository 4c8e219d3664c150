"""KITTI file readers: real frames, round trips, and one clear error for each kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from occjax.data import (
    Calib,
    KittiFormatError,
    ObjectLabel,
    list_frames,
    load_frame,
    read_calib,
    read_labels,
    read_velodyne,
    write_calib,
    write_labels,
    write_velodyne,
)
from occjax.data.kitti import RIGID_TOLERANCE, parse_label_line

GOOD_LINE = "Car 0.00 0 1.55 614.24 181.78 727.31 284.77 1.57 1.73 4.15 1.00 1.75 13.22 1.62"
DONT_CARE_LINE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
# velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd), 0.3 m behind the sensor.
RIGID_TR = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, -0.3]])


def test_real_frame_reads(kitti_root):
    frame = load_frame(kitti_root, "000003")
    raw = np.fromfile(kitti_root / "training/velodyne/000003.bin", dtype=np.float32)
    assert frame.points.shape == (raw.size // 4, 4)
    np.testing.assert_array_equal(frame.points.ravel(), raw)
    assert [lab.type for lab in frame.labels] == ["Car", "DontCare", "DontCare"]
    car = frame.labels[0]
    assert car.dimensions == (1.57, 1.73, 4.15) and car.location == (1.0, 1.75, 13.22)
    assert car.rotation_y == 1.62 and car.occluded == 0
    assert frame.calib.P2.shape == (3, 4) and frame.calib.R0_rect.shape == (3, 3)
    p2 = (kitti_root / "training/calib/000003.txt").read_text().splitlines()[2].split()[1:]
    np.testing.assert_allclose(frame.calib.P2.ravel(), [float(v) for v in p2])


def test_testing_split_has_no_labels(kitti_root):
    frame = load_frame(kitti_root, 2, split="testing")
    assert frame.frame_id == "000002" and frame.labels == () and len(frame.points) > 100_000


def test_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.normal(0, 10, (100, 3)), rng.uniform(0, 1, (100, 1))], 1)
    points = points.astype(np.float32)
    write_velodyne(tmp_path / "a.bin", points)
    np.testing.assert_array_equal(read_velodyne(tmp_path / "a.bin"), points)
    labels = read_labels(
        _write(tmp_path / "l.txt", GOOD_LINE + "\n\n" + GOOD_LINE.replace("Car", "Van"))
    )
    write_labels(tmp_path / "l2.txt", labels)
    assert read_labels(tmp_path / "l2.txt") == labels
    calib = Calib(P2=np.arange(12.0).reshape(3, 4), R0_rect=np.eye(3), Tr_velo_to_cam=RIGID_TR)
    write_calib(tmp_path / "c.txt", calib)
    back = read_calib(tmp_path / "c.txt")
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        np.testing.assert_allclose(getattr(back, key), getattr(calib, key))


def _write(path, text):
    path.write_text(text)
    return path


def _raises(fn, path, *fragments):
    with pytest.raises(KittiFormatError) as info:
        fn(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    return info.value


def test_velodyne_size_not_multiple_of_16(tmp_path):
    path = tmp_path / "bad.bin"
    path.write_bytes(b"\0" * 20)
    _raises(read_velodyne, path, "not a multiple of 16")


def test_velodyne_empty(tmp_path):
    path = tmp_path / "empty.bin"
    path.write_bytes(b"")
    _raises(read_velodyne, path, "empty scan")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_velodyne_non_finite(tmp_path, bad):
    points = np.zeros((10, 4), np.float32)
    points[7, 1] = bad
    write_velodyne(tmp_path / "nan.bin", points)
    _raises(read_velodyne, tmp_path / "nan.bin", "NaN/inf", "point index 7")


def _real_scan(kitti_root) -> np.ndarray:
    return np.fromfile(kitti_root / "training/velodyne/000000.bin", "<f4").reshape(-1, 4)


def test_every_real_scan_passes_the_layout_checks(kitti_root):
    """The checks of a scan's layout accept each real scan of the sample (training, testing,
    SemanticKITTI)."""
    scans = sorted(kitti_root.glob("**/velodyne/*.bin"))
    assert len(scans) >= 20
    for path in scans:
        assert read_velodyne(path).shape[1] == 4


def test_float64_scan_is_named(kitti_root, tmp_path):
    path = tmp_path / "f64.bin"
    _real_scan(kitti_root).astype("<f8").tofile(path)
    _raises(read_velodyne, path, "not a KITTI scan", "float64")


@pytest.mark.parametrize("drop", [0, 1])
def test_xyz_only_scan_is_named(kitti_root, tmp_path, drop):
    """x, y, z float32 without reflectance: with 4k points its size is a multiple of 16 bytes
    (read as 4 columns, scrambled), else not; both are named."""
    xyz = _real_scan(kitti_root)[:, :3]
    xyz = xyz[: (len(xyz) // 4) * 4 - drop]
    path = tmp_path / "xyz.bin"
    np.ascontiguousarray(xyz).tofile(path)
    _raises(read_velodyne, path, "without the reflectance")


@pytest.mark.parametrize("column, value, fragment", [
    (3, 1.5, "reflectance outside [0, 1]"), (3, -0.1, "reflectance outside [0, 1]"),
    (0, 2000.0, "further than 500 m"),
])
def test_implausible_values_are_named(tmp_path, column, value, fragment):
    points = np.tile(np.float32([[10.0, 2.0, -1.7, 0.3]]), (50, 1))
    points[13, column] = value
    write_velodyne(tmp_path / "bad.bin", points)
    _raises(read_velodyne, tmp_path / "bad.bin", fragment, "point index 13")


def test_scan_far_above_or_below_the_sensor_is_named(tmp_path):
    """z is not the height (e.g. columns in another order): most points far from the sensor's
    height."""
    points = np.tile(np.float32([[1.0, 2.0, 30.0, 0.3]]), (50, 1))
    write_velodyne(tmp_path / "z.bin", points)
    _raises(read_velodyne, tmp_path / "z.bin", "of the sensor's height")


def test_missing_files(tmp_path):
    _raises(read_velodyne, tmp_path / "none.bin", "not found")
    _raises(read_labels, tmp_path / "none.txt", "not found")
    _raises(read_calib, tmp_path / "none.txt", "not found")


def test_label_wrong_field_count(tmp_path):
    path = _write(tmp_path / "l.txt", GOOD_LINE + "\n" + " ".join(GOOD_LINE.split()[:12]) + "\n")
    err = _raises(read_labels, path, ":2:", "expected 15 fields", "found 12")
    assert err.line == 2


def test_label_unknown_class(tmp_path):
    path = _write(tmp_path / "l.txt", GOOD_LINE.replace("Car", "Bus"))
    _raises(read_labels, path, ":1:", "unknown object type 'Bus'")


def test_label_bad_number_and_non_finite(tmp_path):
    _raises(
        read_labels,
        _write(tmp_path / "a.txt", GOOD_LINE.replace("13.22", "x13")),
        ":1:",
        "location",
    )
    _raises(
        read_labels, _write(tmp_path / "b.txt", GOOD_LINE.replace("13.22", "nan")), "not finite"
    )
    _raises(
        read_labels, _write(tmp_path / "c.txt", GOOD_LINE.replace(" 0 1.55", " 7 1.55")), "occluded"
    )


def test_calib_missing_key(tmp_path, kitti_root):
    text = (kitti_root / "training/calib/000000.txt").read_text()
    kept = "\n".join(line for line in text.splitlines() if not line.startswith("Tr_velo_to_cam"))
    _raises(read_calib, _write(tmp_path / "c.txt", kept), "missing key 'Tr_velo_to_cam'")


def test_calib_wrong_value_count(tmp_path):
    text = (
        "P2: "
        + " ".join(["1"] * 12)
        + "\nR0_rect: 1 0 0 0 1 0 0 0\nTr_velo_to_cam: "
        + " ".join(["0"] * 12)
    )
    err = _raises(
        read_calib, _write(tmp_path / "c.txt", text), "'R0_rect'", "expected 9 values, found 8"
    )
    assert err.line == 2


def test_label_line_serialises_like_devkit():
    label = parse_label_line(GOOD_LINE)
    assert isinstance(label, ObjectLabel) and label.to_line() == GOOD_LINE


# ------------------------------------------------------------------ label value checks


@pytest.mark.parametrize("value", ["1.01", "-0.01", "-1.00"])
def test_label_truncated_out_of_range(tmp_path, value):
    path = _write(tmp_path / "l.txt", GOOD_LINE + "\n" + GOOD_LINE.replace("0.00 0", f"{value} 0"))
    err = _raises(read_labels, path, ":2:", "field 'truncated'", "[0, 1]", value)
    assert err.line == 2


@pytest.mark.parametrize("value", ["-1", "4", "1.5"])
def test_label_occluded_out_of_range(tmp_path, value):
    path = _write(tmp_path / "l.txt", GOOD_LINE.replace(" 0 1.55", f" {value} 1.55"))
    _raises(read_labels, path, ":1:", "field 'occluded'", "0, 1, 2 or 3", value)


def test_label_dont_care_keeps_devkit_placeholders(tmp_path):
    (label,) = read_labels(_write(tmp_path / "l.txt", DONT_CARE_LINE))
    assert (label.truncated, label.occluded, label.dimensions) == (-1.0, -1, (-1.0, -1.0, -1.0))


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [("0.00 0", "inf 0", "truncated"), ("1.55", "-inf", "alpha"), ("1.62", "nan", "rotation_y")],
)
def test_label_non_finite_names_field(tmp_path, old, new, field):
    path = _write(tmp_path / "l.txt", "\n" + GOOD_LINE.replace(old, new))
    _raises(read_labels, path, ":2:", f"field {field!r}", "not finite")


@pytest.mark.parametrize("dims", ["0.00 1.73 4.15", "1.57 -1.73 4.15"])
def test_label_non_positive_dimensions(tmp_path, dims):
    path = _write(tmp_path / "l.txt", GOOD_LINE.replace("1.57 1.73 4.15", dims))
    _raises(read_labels, path, ":1:", "field 'dimensions'", "non-positive")


def test_label_not_utf8_names_line(tmp_path):
    path = tmp_path / "l.txt"
    path.write_bytes((GOOD_LINE + "\n").encode() + b"Car \xff\n")
    _raises(read_labels, path, ":2:", "not UTF-8")


# ------------------------------------------------------------------ calib value checks

P2_LINE = "P2: " + " ".join(["1"] * 12)
R0_LINE = "R0_rect: 1 0 0 0 1 0 0 0 1"
TR_LINE = "Tr_velo_to_cam: " + " ".join(str(v) for v in RIGID_TR.ravel())


def _calib_text(*lines):
    return "\n".join(lines) + "\n"


def test_calib_repeated_key(tmp_path):
    text = _calib_text(P2_LINE, R0_LINE, TR_LINE, TR_LINE.replace("-0.3", "-0.4"))
    err = _raises(
        read_calib, _write(tmp_path / "c.txt", text), ":4:", "'Tr_velo_to_cam'", "first on line 3"
    )
    assert err.line == 4


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "1e999"])
def test_calib_non_finite(tmp_path, bad):
    text = _calib_text(P2_LINE, R0_LINE.replace("0 1 0", f"0 {bad} 0"), TR_LINE)
    _raises(read_calib, _write(tmp_path / "c.txt", text), ":2:", "key 'R0_rect'", "not finite")


def test_calib_non_number(tmp_path):
    text = _calib_text(P2_LINE, R0_LINE, TR_LINE, "Tr_imu_to_velo: " + "1 " * 11 + "x")
    _raises(read_calib, _write(tmp_path / "c.txt", text), ":4:", "key 'Tr_imu_to_velo'", "'x'")


@pytest.mark.parametrize(
    ("rotation", "what"),
    [
        ("0 0 0 0 0 0 0 0 0", "singular"),
        ("1 0 0 0 1 0 0 0 0", "rank 2"),
        ("1.01 0 0 0 1 0 0 0 1", "scaled"),
        ("1 0.01 0 0 1 0 0 0 1", "sheared"),
        ("-1 0 0 0 1 0 0 0 1", "reflection"),
        ("1e200 0 0 0 1e200 0 0 0 -1e200", "overflowing"),
    ],
)
def test_calib_r0_rect_not_rigid(tmp_path, rotation, what):
    text = _calib_text(P2_LINE, f"R0_rect: {rotation}", TR_LINE)
    err = _raises(read_calib, _write(tmp_path / "c.txt", text), ":2:", "'R0_rect'", "not rigid")
    assert err.line == 2, what


def test_calib_tr_velo_to_cam_not_rigid(tmp_path):
    scaled = RIGID_TR.copy()
    scaled[:, :3] *= 1.002
    tr_line = "Tr_velo_to_cam: " + " ".join(str(v) for v in scaled.ravel())
    text = _calib_text(P2_LINE, R0_LINE, tr_line)
    _raises(read_calib, _write(tmp_path / "c.txt", text), ":3:", "'Tr_velo_to_cam'", "not rigid")


def test_calib_optional_key_wrong_count(tmp_path):
    text = _calib_text("P0: " + "0 " * 11, P2_LINE, R0_LINE, TR_LINE)
    _raises(read_calib, _write(tmp_path / "c.txt", text), ":1:", "'P0'", "expected 12 values")


@pytest.mark.parametrize(
    ("line", "message"),
    [("P2 1 2 3", "expected 'KEY: values'"), ("P 2: 1", "malformed key"), (": 1", "malformed key")],
)
def test_calib_malformed_line(tmp_path, line, message):
    text = _calib_text(P2_LINE, R0_LINE, TR_LINE, line)
    _raises(read_calib, _write(tmp_path / "c.txt", text), ":4:", message)


def test_real_calib_rotations_are_rigid_well_inside_tolerance(kitti_root):
    files = sorted(kitti_root.glob("*/calib/*.txt"))
    assert len(files) >= 25
    for path in files:
        calib = read_calib(path)
        for rotation in (calib.R0_rect, calib.Tr_velo_to_cam[:, :3]):
            assert np.abs(rotation @ rotation.T - np.eye(3)).max() < RIGID_TOLERANCE / 1000
            assert abs(np.linalg.det(rotation) - 1) < RIGID_TOLERANCE / 1000


# ------------------------------------------------------------------ frame discovery


def test_list_frames_skips_hidden_and_resource_forks(tmp_path):
    velodyne = tmp_path / "training" / "velodyne"
    velodyne.mkdir(parents=True)
    for name in (
        "000002.bin",
        "000001.bin",
        "._000001.bin",
        ".000003.bin",
        "000004 copy.bin",
        "abc.bin",
        "000005.txt",
        "000006.bin.tmp",
        "\u0660\u0660\u0660\u0660\u0660\u0667.bin",  # Arabic-Indic digits
    ):
        (velodyne / name).write_bytes(b"\0" * 16)
    (velodyne / "000008.bin").mkdir()
    assert list_frames(tmp_path) == ("000001", "000002")
