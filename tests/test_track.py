"""Track loading, conventions, progress and laps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from shared.errors import InputError
from shared.track import PROJECT_WINDOW, LapCounter, TrackSource, load_track, project
from tests.conftest import ALL_MAPS, map_yaml


@pytest.mark.parametrize("name", ALL_MAPS)
def test_every_public_map_loads(name):
    track = load_track(map_yaml(name))
    assert track.free.any() and track.length > 20
    x, y, _ = track.start_pose()
    assert track.is_free(x, y), "the start pose must be on the track"
    # the centerline runs through free space (a few corner points may graze a wall)
    assert track.is_free(track.centerline[:, 0], track.centerline[:, 1]).mean() > 0.98


def test_paper_map_lengths_match_the_maps_readme():
    expected = {"f1_aut": 94.99, "f1_esp": 237.46, "f1_gbr": 202.73, "f1_mco": 178.94, "porto": 31.32}
    for name, length in expected.items():
        assert load_track(map_yaml(name)).length == pytest.approx(length, abs=0.01)


def _write_map(tmp_path, pixels: np.ndarray, yaml_extra: str = "", csv: str | None = None):
    Image.fromarray(pixels).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text(f"image: m.png\nresolution: 0.1\norigin: [-1.0, -2.0, 0.0]\n{yaml_extra}")
    if csv is None:
        csv = "# x_m, y_m, w_tr_right_m, w_tr_left_m\n0,0,1,1\n1,0,1,1\n1,1,1,1\n"
    (tmp_path / "m_centerline.csv").write_text(csv)
    return tmp_path / "m.yaml"


def test_image_is_flipped_and_thresholded_like_the_gym(tmp_path):
    pixels = np.zeros((4, 5), dtype=np.uint8)
    pixels[0, 1] = 255          # top row of the image -> largest y
    pixels[3, 2] = 129          # bottom row, just above the threshold: free
    pixels[3, 3] = 128          # exactly 128: occupied
    track = load_track(_write_map(tmp_path, pixels))
    assert track.free[3, 1] and track.free[0, 2] and not track.free[0, 3]
    assert track.free.sum() == 2
    # cell (row 3, col 1) spans x in [-0.9, -0.8), y in [-1.7, -1.6) given origin (-1, -2)
    assert track.is_free(-0.85, -1.65) and not track.is_free(-0.85, -1.75)
    assert tuple(np.ravel(track.world_to_cell(-0.85, -1.65))) == (3, 1)
    x, y = track.cell_to_world(3, 1)
    assert (float(x), float(y)) == pytest.approx((-0.85, -1.65))


def test_negate_inverts_the_image(tmp_path):
    pixels = np.zeros((4, 5), dtype=np.uint8)
    track = load_track(_write_map(tmp_path, pixels, "negate: 1\n"))
    assert track.free.all()


def test_origin_yaw_rotates_the_grid(tmp_path):
    pixels = np.zeros((4, 4), dtype=np.uint8)
    pixels[3, 0] = 255   # bottom-left cell
    path = _write_map(tmp_path, pixels)
    path.write_text("image: m.png\nresolution: 1.0\norigin: [10.0, 0.0, 1.5707963267948966]\n")
    track = load_track(path)
    # with yaw 90 deg the grid's x axis points along world +y
    assert track.is_free(9.5, 0.5) and not track.is_free(10.5, 0.5)


@pytest.mark.parametrize("yaml_text, problem", [
    ("resolution: 0.1\norigin: [0, 0, 0]\n", "missing 'image'"),
    ("image: m.png\norigin: [0, 0, 0]\n", "missing 'resolution'"),
    ("image: m.png\nresolution: 0.1\n", "missing 'origin'"),
    ("image: m.png\nresolution: abc\norigin: [0, 0, 0]\n", "'resolution' is not a number"),
    ("image: m.png\nresolution: 0.1\norigin: [0, 0]\n", "'origin' must be [x, y, yaw]"),
    ("image: [unclosed\n", "not valid YAML"),
])
def test_bad_yaml_names_the_file_and_field(tmp_path, yaml_text, problem):
    path = _write_map(tmp_path, np.full((4, 4), 255, np.uint8))
    path.write_text(yaml_text)
    with pytest.raises(InputError) as e:
        load_track(path)
    assert str(path) in str(e.value) and problem in str(e.value)


def test_a_tracks_folder_reads_as_the_one_map_yaml_in_it(tmp_path):
    track_dir = tmp_path / "T"
    track_dir.mkdir()
    path = _write_map(track_dir, np.full((4, 4), 255, np.uint8))
    (track_dir / "notes.yaml").write_text("author: someone\n")          # a YAML that is not a map
    assert load_track(track_dir).files.yaml_path == path
    assert TrackSource(track_dir).map == str(path)                   # what a run is named and logged by
    with pytest.raises(InputError, match=r"T: a folder with 2 map YAMLs \(m\.yaml, n\.yaml\); name one"):
        (track_dir / "n.yaml").write_text((track_dir / "m.yaml").read_text())
        load_track(track_dir)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty: a folder with no map YAML in it"):
        TrackSource(tmp_path / "empty")


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(InputError, match="map file not found"):
        load_track(tmp_path / "absent.yaml")
    path = _write_map(tmp_path, np.full((4, 4), 255, np.uint8))
    (tmp_path / "m.png").write_bytes(b"not a png at all")
    with pytest.raises(InputError, match=r"m\.png: not a PNG file"):
        load_track(path)
    (tmp_path / "m.png").unlink()
    with pytest.raises(InputError, match=r"m\.png: map image not found"):
        load_track(path)


def test_csv_with_wrong_column_count_is_refused(tmp_path):
    path = _write_map(tmp_path, np.full((4, 4), 255, np.uint8), csv="0,0,1\n1,0,1\n1,1,1\n")
    with pytest.raises(InputError, match=r"m_centerline\.csv: line 1: 3 columns, expected 4 or 6"):
        load_track(path)


def test_centerline_with_and_without_header(tmp_path):
    for csv in ("0,0,1,1\n1,0,1,1\n1,1,1,1\n", "x_m,y_m,w_right,w_left\n0,0,1,1\n1,0,1,1\n1,1,1,1\n",
                "# comment\n# x, y, wr, wl\n0,0,1,1\n1,0,1,1\n1,1,1,1\n"):
        track = load_track(_write_map(tmp_path, np.full((4, 4), 255, np.uint8), csv=csv))
        assert track.centerline.shape == (3, 2)
        assert track.length == pytest.approx(2 + math.sqrt(2))


def test_raceline_only_map_uses_the_raceline():
    track = load_track(map_yaml("example_map"))
    assert track.raceline is not None
    assert np.array_equal(track.centerline, track.raceline[:len(track.centerline)])  # closing point dropped
    assert track.length == pytest.approx(156.36, abs=0.05)
    assert (track.widths > 0).all()


def test_seven_column_racelines_load_beside_centerlines():
    track = load_track(map_yaml("f1_aut"))
    assert track.raceline is not None and track.raceline.shape[1] == 2
    assert track.raceline_speed.shape == (len(track.raceline),) and track.raceline_speed.max() == 8.0


def test_porto_keeps_its_std_centerline_and_reads_its_opti_raceline():
    track = load_track(map_yaml("porto"))
    assert track.files.path_csv.name == "porto_std.csv" and len(track.centerline) == 40
    assert track.files.raceline_csv.name == "porto_opti.csv" and len(track.raceline) == 39
    assert 0.9 < track.raceline_speed.min() < track.raceline_speed.max() == 5.0


def test_start_pose_faces_the_second_point(ring):
    x, y, yaw = ring.start_pose()
    (x0, y0), (x1, y1) = ring.centerline[:2]
    assert (x, y) == (x0, y0) and yaw == pytest.approx(math.atan2(y1 - y0, x1 - x0))


def test_progress_wraps_at_the_lap(ring):
    r = 5.1
    s0, _ = ring.progress(0.0, -r)
    assert s0 == pytest.approx(0.0, abs=1e-6) or s0 == pytest.approx(ring.length, abs=1e-6)
    quarter, _ = ring.progress(r, 0.0)           # counter-clockwise: (0,-r) -> (r, 0)
    assert quarter == pytest.approx(ring.length / 4, rel=0.01)
    just_before, _ = ring.progress(-0.05, -r)
    assert just_before == pytest.approx(ring.length, abs=0.1)
    # a hint gives the same answer as a global search
    s_hint, _ = ring.progress(r, 0.0, hint=50)
    assert s_hint == pytest.approx(quarter)


def test_lap_counter_is_not_fooled_by_reversing_over_the_line():
    counter = LapCounter(100.0, s0=0.0)
    # back over the line, forwards over it, back and forwards again: no lap
    laps = [counter.update(s) for s in (1.0, 99.0, 1.0, 98.0, 2.0)]
    assert not any(laps) and counter.laps == 0
    # the lap completes only when a full forward loop from the start line is done
    assert not any(counter.update(float(s)) for s in np.arange(3.0, 100.0, 1.0))
    assert counter.update(0.5) and counter.laps == 1


def test_lap_counter_driving_backwards_counts_nothing():
    counter = LapCounter(100.0)
    for s in np.arange(0.0, -350.0, -1.0) % 100.0:
        assert not counter.update(float(s))
    assert counter.total < -300


def test_projection_finds_the_nearest_point_of_the_loop_from_a_hint_across_the_wrap():
    track = load_track(map_yaml("f1_aut"))
    path, arc = track.centerline, track.arc
    n = len(path)
    a, b = path, np.roll(path, -1, axis=0)                 # segment i: point i to point i + 1, the last back to 0
    rng = np.random.default_rng(3)
    for i in [0, 1, 2, n - 3, n - 2, n - 1, *rng.integers(0, n, 40)]:
        x, y = path[i] + 0.3 * (b[i] - a[i]) + rng.normal(0.0, 0.2, 2)
        d = b - a
        t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / (d ** 2).sum(axis=1), 0.0, 1.0)
        d2 = (a[:, 0] + t * d[:, 0] - x) ** 2 + (a[:, 1] + t * d[:, 1] - y) ** 2
        nearest = int(np.argmin(d2))
        everywhere = project(x, y, path, arc, -1, PROJECT_WINDOW)
        assert everywhere[1] == nearest and everywhere[2] == pytest.approx(d2[nearest], abs=1e-12)
        assert everywhere[0] == pytest.approx((arc[nearest] + t[nearest] * (arc[nearest + 1] - arc[nearest])) % arc[n])
        for hint in (nearest, (nearest + PROJECT_WINDOW) % n, (nearest - PROJECT_WINDOW) % n):
            assert project(x, y, path, arc, hint, PROJECT_WINDOW) == everywhere, (i, hint)
        for far in ((nearest + n // 2) % n, (nearest + PROJECT_WINDOW + 1) % n, (nearest - PROJECT_WINDOW - 1) % n):
            assert project(x, y, path, arc, far, PROJECT_WINDOW)[1] != nearest, "a window that misses it"
