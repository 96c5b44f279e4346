"""Lesion paths, the hole frame, path CSV files and the constant-speed reference."""

import math
import os

import numpy as np
import pytest

from rcmsnake.errors import DataFileError, InputError, RcmSnakeError
from rcmsnake.planning import path_csv
from rcmsnake.planning.paths import (
    BUILTIN_PATHS,
    HoleFrame,
    Reference,
    corner_indices,
    lesion_boundary,
    raster_sweep,
    read_path_csv,
    smooth_loop,
    write_path_csv,
)

STEP = 0.0005


def turn_angles(points: np.ndarray) -> np.ndarray:
    """Turn [deg] at every interior vertex."""
    d = np.diff(points, axis=0)
    u = d / np.linalg.norm(d, axis=1)[:, None]
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", u[:-1], u[1:]), -1.0, 1.0)))


# --------------------------------------------------------------------------- generators
@pytest.mark.parametrize("name", sorted(BUILTIN_PATHS))
def test_builtin_paths_are_dense_finite_polylines(name):
    pts = BUILTIN_PATHS[name](0.065)
    assert pts.ndim == 2 and pts.shape[1] == 3 and pts.shape[0] > 100
    assert pts.dtype == np.float64 and np.all(np.isfinite(pts))
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert seg.max() <= STEP + 1e-12
    assert seg.min() > 0.2 * STEP  # no degenerate segments either


@pytest.mark.parametrize("gen", [lesion_boundary, smooth_loop])
def test_loops_are_closed(gen):
    pts = gen()
    np.testing.assert_array_equal(pts[0], pts[-1])


def test_depth_shifts_the_path_along_the_hole_axis():
    for gen in BUILTIN_PATHS.values():
        a, b = gen(0.060), gen(0.070)
        np.testing.assert_allclose(b[:, 2] - a[:, 2], 0.010, atol=1e-12)
        np.testing.assert_allclose(b[:, :2], a[:, :2], atol=1e-12)


def test_lesion_has_sharp_right_angle_corners():
    pts = lesion_boundary()
    corners = corner_indices(pts, angle_deg=60.0)
    assert len(corners) >= 1
    turns = turn_angles(pts)
    for i in corners:
        assert 0 < i < len(pts) - 1
        assert turns[i - 1] == pytest.approx(90.0, abs=5.0)
    # Away from the corners the contour is smooth: one sharp change, not a jagged line.
    others = np.delete(turns, corners - 1)
    assert others.max() < 20.0


def test_lesion_fits_the_paper_cube_and_the_stated_size():
    pts = lesion_boundary()
    # Paper section IV: inside a 70 mm cube; here its top face is 35 mm past the hole.
    margin = 0.005
    assert np.all(np.abs(pts[:, :2]) <= 0.035 - margin)
    assert np.all(pts[:, 2] >= 0.035 + margin) and np.all(pts[:, 2] <= 0.105 - margin)
    assert 0.015 <= np.abs(pts[:, :2]).max() <= 0.020
    assert 0.050 <= pts[:, 2].min() and pts[:, 2].max() <= 0.080
    assert np.ptp(pts[:, 2]) >= 0.003  # a 3-D contour, not a planar one


def test_smooth_loop_has_no_corner():
    pts = smooth_loop()
    assert corner_indices(pts, angle_deg=20.0).size == 0
    assert turn_angles(pts).max() < 20.0
    assert np.ptp(pts[:, 2]) >= 0.003
    assert np.abs(pts[:, :2]).max() <= 0.020


def test_raster_covers_its_rectangle():
    width, height, spacing, depth = 0.030, 0.020, 0.004, 0.065
    pts = raster_sweep(depth, width, height, spacing)
    np.testing.assert_allclose(pts[:, 2], depth)
    np.testing.assert_allclose(pts[:, :2].min(axis=0), [-width / 2, -height / 2], atol=1e-12)
    np.testing.assert_allclose(pts[:, :2].max(axis=0), [width / 2, height / 2], atol=1e-12)
    lanes = np.unique(np.round(pts[np.abs(pts[:, 0]) < width / 4, 1], 12))
    assert np.diff(lanes).max() <= spacing + 1e-12
    # Every point of the rectangle lies within half a lane spacing of the sweep.
    gx, gy = np.meshgrid(np.linspace(-width / 2, width / 2, 31),
                         np.linspace(-height / 2, height / 2, 21))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    dist = np.linalg.norm(grid[:, None, :] - pts[None, :, :2], axis=2).min(axis=1)
    assert dist.max() <= spacing / 2 + STEP
    assert len(corner_indices(pts)) == 2 * (len(lanes) - 1)


@pytest.mark.parametrize("kwargs", [{"depth": 0.0}, {"depth": float("nan")}, {"size": -0.01},
                                    {"step": 0.0}, {"step": 1.0}])
def test_generators_validate_their_arguments(kwargs):
    with pytest.raises(InputError):
        lesion_boundary(**kwargs)


def test_raster_refuses_absurd_lane_counts():
    with pytest.raises(InputError, match="spacing"):
        raster_sweep(spacing=1e-9)


# --------------------------------------------------------------------------- corners
def test_corner_indices_on_a_closed_square_with_repeated_points():
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], float)
    np.testing.assert_array_equal(corner_indices(sq), [0, 2, 3, 4])
    assert corner_indices(sq, angle_deg=120.0).size == 0
    assert corner_indices(np.zeros((3, 3))).size == 0


# --------------------------------------------------------------------------- hole frame
def test_hole_frame_round_trip_and_axes():
    rng = np.random.default_rng(3)
    frame = HoleFrame([0.4, -0.1, 0.2], [0.3, 0.2, -2.0])
    axis = np.array([0.3, 0.2, -2.0]) / np.linalg.norm([0.3, 0.2, -2.0])
    np.testing.assert_allclose(frame.axis, axis)
    pts = rng.normal(size=(50, 3)) * 0.05
    np.testing.assert_allclose(frame.to_hole(frame.to_world(pts)), pts, atol=1e-15)
    np.testing.assert_allclose(frame.to_world([0.0, 0.0, 0.01]) - frame.origin, 0.01 * axis,
                               atol=1e-15)
    np.testing.assert_allclose(frame.to_world(np.zeros(3)), frame.origin)
    m = frame.matrix
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-15)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
    # x is world x projected on the plane normal to the axis.
    x_ref = np.array([1.0, 0, 0]) - axis[0] * axis
    np.testing.assert_allclose(m[:3, 0], x_ref / np.linalg.norm(x_ref))
    np.testing.assert_allclose(np.cross(m[:3, 2], m[:3, 0]), m[:3, 1], atol=1e-15)
    homog = np.column_stack([pts, np.ones(50)]) @ m.T
    np.testing.assert_allclose(homog[:, :3], frame.to_world(pts))


def test_hole_frame_near_world_x_uses_world_y():
    axis = np.array([1.0, 0.05, 0.02])
    frame = HoleFrame(np.zeros(3), axis)
    y_ref = np.array([0.0, 1.0, 0.0]) - frame.axis[1] * frame.axis
    np.testing.assert_allclose(frame.rotation[:, 0], y_ref / np.linalg.norm(y_ref))


@pytest.mark.parametrize("origin, axis", [([0, 0, 0], [0, 0, 0]), ([0, 0, np.nan], [0, 0, 1]),
                                          ([0, 0], [0, 0, 1]), ([0, 0, 0], [0, np.inf, 1])])
def test_hole_frame_validates(origin, axis):
    with pytest.raises(InputError):
        HoleFrame(origin, axis)


def test_hole_frame_is_frozen():
    frame = HoleFrame([0, 0, 0], [0, 0, 1])
    with pytest.raises(AttributeError):
        frame.origin = np.ones(3)
    with pytest.raises(ValueError):
        frame.origin[0] = 1.0


# --------------------------------------------------------------------------- CSV
def test_csv_round_trip(tmp_path):
    pts = lesion_boundary()
    f = write_path_csv(tmp_path / "lesion.csv", pts)
    assert f.read_text().splitlines()[0] == "x_mm,y_mm,z_mm"
    back = read_path_csv(f)
    # The closing point repeats the first but is not consecutive to it: kept.
    assert back.shape == pts.shape
    np.testing.assert_allclose(back, pts, atol=1e-9)
    assert [p.name for p in tmp_path.iterdir()] == ["lesion.csv"]  # no temp file left


def test_csv_columns_any_order_extra_columns_bom_blank_lines_duplicates(tmp_path):
    f = tmp_path / "p.csv"
    f.write_bytes("\ufeffZ_mm, note ,x_mm,y_mm\n1,a,10,20\n\n1,b,10,20\n2,c,11,21\n".encode())
    np.testing.assert_allclose(read_path_csv(f), [[0.010, 0.020, 0.001], [0.011, 0.021, 0.002]])


def test_a_single_point_csv_is_a_zero_length_path(tmp_path):
    for content in ("x_mm,y_mm,z_mm\n10,20,65\n", "x_mm,y_mm,z_mm\n10,20,65\n10,20,65\n"):
        f = tmp_path / "still.csv"
        f.write_text(content)
        pts = read_path_csv(f)
        np.testing.assert_allclose(pts, [[0.010, 0.020, 0.065]] * 2)
        assert Reference(pts, 0.005).duration == 0.0


def _hostile(tmp_path, content):
    f = tmp_path / "hostile_path.csv"
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    return f


HOSTILE = [
    (b"", 1, "empty"),
    (b"\n\n", 1, "empty"),
    (b"x_mm,y_mm,z_mm\n", 1, "no path points"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,\x005,6\n", 3, "binary"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", 3, "binary"),
    (b"x_mm,y_mm,z_mm\n" + b"1,2,3\n" * 3000 + b"\x00", 3002, "binary"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,\xff5,6\n", 3, "UTF-8"),
    (b"x_mm,y_mm\n1,2\n", 1, "z_mm"),
    (b"1,2,3\n4,5,6\n", 1, "first line must be the header"),
    (b"x_m,y_m,z_m\n0.01,0.02,0.03\n", 1, "mm"),
    (b"x_mm,y_mm,z_mm,x_mm\n1,2,3,4\n", 1, "appears 2 times"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,five,6\n", 3, "'five' is not a number"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,,6\n", 3, "empty"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,5\n", 3, "only 2 cells"),
    (b"x_mm,y_mm,z_mm\n1,2,3\nnan,5,6\n", 3, "non-finite"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,-inf,6\n", 3, "non-finite"),
    (b"x_mm,y_mm,z_mm\n1,2,3\n4,5,6\n4,5,2500\n", 4, "implausible"),
    (b"x_mm,y_mm,z_mm\n0.01,0.02,0.065\n0.012,0.02,0.066\n", "lines 2-3", "look like metres"),
    (b"x_mm,y_mm,z_mm\n" + b"1," * 600_000 + b"\n", 2, "longer than"),
]


@pytest.mark.parametrize("content, line, problem", HOSTILE)
def test_hostile_csv_raises_data_file_error_naming_file_and_line(tmp_path, content, line, problem):
    f = _hostile(tmp_path, content)
    with pytest.raises(DataFileError) as info:
        read_path_csv(f)
    msg = str(info.value)
    assert "hostile_path.csv" in msg
    assert (f"line {line}:" if isinstance(line, int) else line) in msg
    assert problem in msg
    assert isinstance(info.value, RcmSnakeError)


def test_missing_unreadable_and_directory_paths(tmp_path):
    with pytest.raises(DataFileError, match="nope.csv.*cannot read"):
        read_path_csv(tmp_path / "nope.csv")
    with pytest.raises(DataFileError, match="directory"):
        read_path_csv(tmp_path)


def test_huge_csv_is_refused(tmp_path, monkeypatch):
    # The limit is 1e6 rows; lower it rather than write a 30 MB file in a unit test.
    monkeypatch.setattr(path_csv, "MAX_CSV_ROWS", 50)
    rows = "".join(f"{i},0,60\n" for i in range(60))
    f = _hostile(tmp_path, "x_mm,y_mm,z_mm\n" + rows)
    with pytest.raises(DataFileError, match=r"hostile_path.csv: line 52: more than 50 data rows"):
        read_path_csv(f)


def test_write_path_csv_validates_and_is_atomic(tmp_path):
    with pytest.raises(InputError, match="not mm"):
        write_path_csv(tmp_path / "mm.csv", lesion_boundary() * 1000.0)
    with pytest.raises(InputError):
        write_path_csv(tmp_path / "bad.csv", [[0.0, np.nan, 0.0]])
    with pytest.raises(DataFileError, match="cannot write"):
        write_path_csv(tmp_path / "missing_dir" / "p.csv", lesion_boundary())
    target = tmp_path / "keep.csv"
    target.write_text("old")
    os.mkdir(tmp_path / "dir.csv")
    with pytest.raises(DataFileError):
        write_path_csv(tmp_path / "dir.csv", lesion_boundary())
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.csv", "keep.csv"]


# --------------------------------------------------------------------------- reference
def test_reference_ends_length_and_clamping():
    pts = lesion_boundary()
    ref = Reference(pts, speed=0.005)
    assert ref.length == pytest.approx(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    assert ref.duration == pytest.approx(ref.length / 0.005)
    np.testing.assert_array_equal(ref.at(0.0), pts[0])
    np.testing.assert_allclose(ref.at(ref.duration), pts[-1], atol=1e-15)
    np.testing.assert_array_equal(ref.at(ref.duration + 10.0), pts[-1])
    np.testing.assert_array_equal(ref.at(-1.0), pts[0])
    assert ref.index_at(0.0) == 0 and ref.index_at(ref.duration + 1) == len(pts) - 1


def test_reference_moves_at_constant_speed_on_straight_parts():
    speed, dt = 0.004, 0.008
    ref = Reference(raster_sweep(), speed)
    rng = np.random.default_rng(0)
    corners = ref.cumulative_length[corner_indices(ref.points)]
    checked = 0
    for t in rng.uniform(0.0, ref.duration - dt, 300):
        s0, s1 = speed * t, speed * (t + dt)
        if np.any((corners > s0 - 1e-12) & (corners < s1 + 1e-12)):
            continue  # the interval cuts a corner: the chord is shorter than the arc
        assert np.linalg.norm(ref.at(t + dt) - ref.at(t)) == pytest.approx(speed * dt, rel=1e-9)
        checked += 1
    assert checked > 250


def test_reference_passes_through_vertices_at_their_arc_length():
    pts = smooth_loop()
    ref = Reference(pts, 0.01)
    for i in (0, 7, 50, len(pts) // 2):
        np.testing.assert_allclose(ref.at(ref.cumulative_length[i] / 0.01), pts[i], atol=1e-13)
    ts = np.linspace(-1.0, ref.duration + 1.0, 101)
    np.testing.assert_allclose(ref.sample(ts), np.array([ref.at(t) for t in ts]), atol=1e-15)


def test_reference_zero_length_and_repeated_points():
    p = np.array([0.01, 0.02, 0.06])
    ref = Reference(np.tile(p, (4, 1)), 0.005)
    assert ref.length == 0.0 and ref.duration == 0.0
    for t in (0.0, 1.0, 1e6):
        np.testing.assert_array_equal(ref.at(t), p)
    np.testing.assert_array_equal(ref.sample([0.0, 2.0]), [p, p])
    twice = Reference([[0, 0, 0], [0, 0, 0], [0.01, 0, 0], [0.01, 0, 0], [0.01, 0.01, 0]], 0.01)
    assert twice.length == pytest.approx(0.02)
    np.testing.assert_allclose(twice.at(0.5), [0.005, 0, 0])
    np.testing.assert_allclose(twice.at(1.5), [0.01, 0.005, 0])


SEGMENT = [[0, 0, 0], [1, 0, 0]]


@pytest.mark.parametrize("points, speed", [([[0, 0, 0]], 0.01), ([[0, 0, 0], [1, 0, np.nan]], 0.01),
                                           (SEGMENT, 0.0), (SEGMENT, -1), (SEGMENT, math.inf),
                                           (np.zeros((3, 2)), 0.01), (SEGMENT, "fast")])
def test_reference_validates(points, speed):
    with pytest.raises(InputError):
        Reference(points, speed)


def test_reference_refuses_nan_time_and_is_read_only():
    ref = Reference(lesion_boundary(), 0.005)
    with pytest.raises(InputError):
        ref.at(float("nan"))
    with pytest.raises(ValueError):
        ref.points[0, 0] = 1.0
