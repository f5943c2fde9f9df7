"""Track loading in the layouts users have, on tracks generated here: the F1Tenth
racetracks collection's (`<T>_map.yaml`, `<T>_centerline.csv`, a `;` raceline under a
TUM header), --centerline / --raceline in place of the files beside a map, kernels that
carry their track (so `kernel check` needs no map files, a symlink or the old folder),
and one line with exit 2 for each bad map input."""

from __future__ import annotations

import dataclasses
import json
import pickle
import re
import shutil

import numpy as np
import pytest
from PIL import Image

from kernels import KernelParams, build_kernel, load_kernel, save_kernel
from kernels import file as kernel_file
from kernels.kernel import MapInfo
from shared.errors import InputError
from shared.track import TrackSource, load_track, read_raceline
from tests.conftest import MAPS_DIR, ring_track
from viable.cli import main

FAST = KernelParams.paper(cells_per_m=20, headings=32, modes=5)      # small and quick


def _racetrack(folder, name="Ring", outer=3.6, inner=2.0, resolution=0.05, origin=(-4.0, -4.5)):
    """A ring track as the racetracks collection lays one out; returns the YAML."""
    folder.mkdir(parents=True, exist_ok=True)
    n = int(round(2 * 4.0 / resolution))
    centres = (np.arange(n) + 0.5) * resolution
    xx, yy = np.meshgrid(centres + origin[0], centres + origin[1])        # row 0 = smallest y
    cx, cy = origin[0] + 4.0, origin[1] + 4.0
    r = np.hypot(xx - cx, yy - cy)
    free = (r < outer) & (r > inner)
    Image.fromarray(np.flipud(np.where(free, 255, 0).astype(np.uint8))).save(folder / f"{name}_map.png")
    (folder / f"{name}_map.yaml").write_text(
        f"image: {name}_map.png\nresolution: {resolution}\norigin: [{origin[0]},{origin[1]}, 0.000000]\n"
        "negate: 0\noccupied_thresh: 0.45\nfree_thresh: 0.196\n")
    mid, half = (outer + inner) / 2, (outer - inner) / 2
    a = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    x, y = cx + mid * np.cos(a - np.pi / 2), cy + mid * np.sin(a - np.pi / 2)     # counter-clockwise
    (folder / f"{name}_centerline.csv").write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + "".join(
        f"{px:.7f}, {py:.7f}, {half}, {half}\n" for px, py in zip(x, y)))
    (folder / f"{name}_raceline.csv").write_text(_raceline_text(cx, cy, mid - 0.2, dialect="tum"))
    return folder / f"{name}_map.yaml"


def _raceline_rows(cx, cy, radius, m=120):
    a = np.linspace(0, 2 * np.pi, m, endpoint=False)
    s = a * radius
    x, y = cx + radius * np.cos(a - np.pi / 2), cy + radius * np.sin(a - np.pi / 2)
    psi = a - np.pi / 2                                # TUMFTM heading (0 = +y) of travel along a
    vx = 3.0 + np.sin(a)                               # a speed profile to keep
    return np.column_stack([s, x, y, psi, np.full(m, 1 / radius), vx, np.zeros(m)])


def _raceline_text(cx, cy, radius, dialect):
    rows = _raceline_rows(cx, cy, radius)
    if dialect == "tum":           # three '#' lines, ';' separated, 7 decimals
        head = "# 0d4e1c7a-track\n# 9a1f3c\n# s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2\n"
        return head + "".join(";".join(f"{v:.7f}" for v in row) + "\n" for row in rows)
    return "".join(",".join(f"{v:.18e}" for v in row) + "\n" for row in rows)     # comma, no header


def _viable(capsys, *args: str) -> tuple[int, str, str]:
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:          # argparse's own refusals
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture
def racetrack(tmp_path):
    return _racetrack(tmp_path / "Ring")


# ---------------------------------------------------------------------- loading
def test_the_racetracks_layout_loads_with_its_raceline_and_speed_profile(racetrack):
    track = load_track(racetrack)
    assert track.files.path_csv.name == "Ring_centerline.csv" and track.files.raceline_csv.name == "Ring_raceline.csv"
    assert track.centerline.shape == (90, 2) and np.allclose(track.widths, 0.8)
    assert track.raceline.shape == (120, 2) and track.raceline_speed.shape == (120,)
    assert track.raceline_speed.min() == pytest.approx(2.0) and track.raceline_speed.max() == pytest.approx(4.0)
    assert track.is_free(track.raceline[:, 0], track.raceline[:, 1]).all()


def test_both_raceline_dialects_parse_alike(tmp_path):
    for dialect in ("tum", "comma"):
        (tmp_path / f"{dialect}.csv").write_text(_raceline_text(1.0, 2.0, 2.5, dialect))
    (tum_xy, tum_v), (comma_xy, comma_v) = (read_raceline(tmp_path / f"{d}.csv") for d in ("tum", "comma"))
    assert np.allclose(tum_xy, comma_xy, atol=1e-6) and np.allclose(tum_v, comma_v, atol=1e-6)
    assert np.allclose(comma_xy, _raceline_rows(1.0, 2.0, 2.5)[:, 1:3])


def test_a_raceline_alone_stands_in_for_the_centerline(racetrack):
    (racetrack.parent / "Ring_centerline.csv").unlink()
    track = load_track(racetrack)
    assert track.files.path_csv.name == "Ring_raceline.csv" and np.array_equal(track.centerline, track.raceline)
    assert (track.widths > 0.3).all()


def test_a_symlinked_yaml_finds_the_files_beside_its_target(racetrack, tmp_path):
    link = tmp_path / "elsewhere" / "current.yaml"
    link.parent.mkdir()
    link.symlink_to(racetrack)
    track = load_track(link)
    assert track.files.path_csv == racetrack.parent / "Ring_centerline.csv" and track.raceline is not None
    assert np.array_equal(track.free, load_track(racetrack).free)


def test_centerline_and_raceline_given_replace_the_files_beside_the_map(racetrack, tmp_path):
    other = tmp_path / "mine"
    other.mkdir()
    for name in ("Ring_centerline.csv", "Ring_raceline.csv"):
        shutil.move(racetrack.parent / name, other / name.replace("Ring_", "my_"))
    with pytest.raises(InputError, match="no centerline beside it.*Ring_centerline.csv.*--centerline"):
        load_track(racetrack)
    source = TrackSource(str(racetrack), centerline=str(other / "my_centerline.csv"),
                         raceline=str(other / "my_raceline.csv"))
    track = source.load()
    assert len(track.centerline) == 90 and len(track.raceline) == 120
    assert str(source) == f"{racetrack} (centerline {other / 'my_centerline.csv'}, raceline {other / 'my_raceline.csv'})"
    assert pickle.loads(pickle.dumps(source)) == source
    assert str(TrackSource()) == "builtin" and TrackSource().load().name == "builtin"


# ---------------------------------------------------------------------- commands
def test_sim_laps_a_racetracks_layout_map(racetrack, capsys):
    rc, out, err = _viable(capsys, "sim", "--map", racetrack, "--policy", "pure-pursuit", "--steps", "300", "--json")
    assert rc == 0, err
    result = json.loads(out)
    assert result["laps"] >= 2 and result["collisions"] == 0 and result["map"] == str(racetrack)


def test_sim_takes_centerline_and_raceline_options(racetrack, tmp_path, capsys):
    center, race = tmp_path / "c.csv", tmp_path / "r.csv"
    shutil.move(racetrack.parent / "Ring_centerline.csv", center)
    rc, out, err = _viable(capsys, "sim", "--map", racetrack, "--centerline", center, "--steps", "300", "--json")
    assert rc == 0, err
    result = json.loads(out)
    assert result["laps"] >= 2 and result["map"] == f"{racetrack} (centerline {center})"
    assert result["track_length_m"] == pytest.approx(load_track(racetrack, centerline=center).length, abs=1e-3)
    # a raceline given alone is the reference path (the one beside the map is gone too)
    shutil.move(racetrack.parent / "Ring_raceline.csv", race)
    rc, out, err = _viable(capsys, "sim", "--map", racetrack, "--raceline", race, "--steps", "300", "--json")
    assert rc == 0, err
    result = json.loads(out)
    assert result["laps"] >= 2 and result["track_length_m"] == pytest.approx(2 * np.pi * 2.6, rel=1e-3)


def test_kernel_check_needs_no_map_files_a_symlink_or_the_old_folder(racetrack, tmp_path, capsys):
    link = tmp_path / "links" / "track.yaml"
    link.parent.mkdir()
    link.symlink_to(racetrack)
    out_kernel = tmp_path / "ring.kernel"
    rc, out, err = _viable(capsys, "kernel", "build", "--map", link, "-o", out_kernel, "--json")
    assert rc == 0, err
    assert load_kernel(out_kernel).map.path == str(link)        # as given, not resolved

    def check(kernel, *extra) -> dict:
        rc, out, err = _viable(capsys, "kernel", "check", kernel, *extra, "--json")
        assert rc == 0, err
        result = json.loads(out)
        assert result["closed"] and result["maximal"] and result["greatest"] and result["cells_match"]
        return result

    assert check(out_kernel)["track_from"] == "the kernel file"
    check(out_kernel, "--map", link)
    check(out_kernel, "--map", racetrack)
    # move the map and the kernel; drop the link
    link.unlink()
    moved = shutil.move(racetrack.parent, tmp_path / "moved" / "Ring")
    moved_kernel = shutil.move(out_kernel, tmp_path / "moved" / "k.kernel")
    assert check(moved_kernel)["track_from"] == "the kernel file"
    check(moved_kernel, "--map", f"{moved}/Ring_map.yaml")


def test_kernel_files_of_version_1_still_load_and_check(racetrack, tmp_path, monkeypatch, capsys):
    """An older file (no track inside, file digests only) loads against its map, and
    `kernel check` finds the map where it was built."""
    track = load_track(racetrack)
    kernel = build_kernel(track, FAST)
    old = dataclasses.replace(kernel, map=dataclasses.replace(kernel.map, grid_sha256=None, centerline=None,
                                                              raceline=None), track_data=None)
    path = tmp_path / "old.kernel"
    monkeypatch.setattr(kernel_file, "FORMAT_VERSION", 1)
    save_kernel(old, path)
    monkeypatch.undo()
    assert kernel_file.read_header(path)[0]["version"] == 1
    loaded = load_kernel(path, track=track)
    assert loaded.built_track() is None and np.array_equal(loaded.states(), kernel.states())
    rc, out, err = _viable(capsys, "kernel", "check", path, "--json")
    assert rc == 0 and json.loads(out)["greatest"], err
    shutil.move(racetrack.parent, tmp_path / "gone")
    rc, out, err = _viable(capsys, "kernel", "check", path)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "pass --map, or rebuild it" in err


def test_a_kernel_for_another_map_says_what_differs(tmp_path):
    ring = ring_track(3.0, 1.6)
    path = tmp_path / "ring.kernel"
    save_kernel(build_kernel(ring, FAST), path)
    with pytest.raises(InputError, match="the free cells differ"):
        load_kernel(path, track=ring_track(3.0, 1.7))
    with pytest.raises(InputError, match="resolution is 0.05 m, this one's 0.1|grid is"):
        load_kernel(path, track=ring_track(3.0, 1.6, resolution=0.1))
    shifted = dataclasses.replace(ring, origin=(ring.origin[0] + 0.5, ring.origin[1], 0.0))
    with pytest.raises(InputError, match="its origin is"):
        load_kernel(path, track=shifted)
    # the same grid from a track made anew is the same map
    assert load_kernel(path, track=ring_track(3.0, 1.6)).map.same_map(MapInfo.of(ring))


# -------------------------------------------------------------------- bad input
def _truncate_png(yaml_path):
    png = yaml_path.parent / "Ring_map.png"
    png.write_bytes(png.read_bytes()[:-40])                 # the end of the image data and the IEND chunk
    return png, "truncated or corrupt PNG"


def _no_reference_path(yaml_path):
    for name in ("Ring_centerline.csv", "Ring_raceline.csv"):
        (yaml_path.parent / name).unlink()
    return yaml_path, "no centerline beside it"


def _malformed_centerline(yaml_path):
    path = yaml_path.parent / "Ring_centerline.csv"
    lines = path.read_text().splitlines()
    lines[5] = "0.5, zero, 0.8, 0.8"
    path.write_text("\n".join(lines) + "\n")
    return path, "line 6: not numeric"


def _malformed_raceline(yaml_path):
    path = yaml_path.parent / "Ring_raceline.csv"
    path.write_text("# s_m; x_m; y_m\n" + "0;1;2\n" * 5)
    return path, r"line 2: 3 columns, expected 6 or 7 \(s, x, y, psi, kappa, vx\[, ax\]\)"


@pytest.mark.parametrize("spoil", [_truncate_png, _no_reference_path, _malformed_centerline, _malformed_raceline])
@pytest.mark.parametrize("command", [("sim", "--steps", "5"), ("kernel", "build", "-o", "x.kernel")])
def test_each_bad_map_input_is_one_line_naming_the_file(racetrack, capsys, monkeypatch, tmp_path, spoil, command):
    monkeypatch.chdir(tmp_path)
    where, problem = spoil(racetrack)
    rc, out, err = _viable(capsys, *command, "--map", racetrack)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"viable {command[0]}") and f": error: {where}: " in lines[0]
    assert re.search(problem, lines[0]), lines[0]
    assert not (tmp_path / "x.kernel").exists()


@pytest.mark.parametrize("args, flag", [
    (("--centerline", "c.csv"), "--centerline"),
    (("--raceline", "r.csv"), "--raceline"),
])
@pytest.mark.parametrize("command", [("sim", "--steps", "5"), ("kernel", "build", "-o", "x.kernel"),
                                     ("eval", "--policy", "pure-pursuit", "--laps", "1")])
def test_centerline_or_raceline_without_a_map_is_refused(capsys, monkeypatch, tmp_path, args, flag, command):
    monkeypatch.chdir(tmp_path)
    rc, out, err = _viable(capsys, *command, *args)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"viable {command[0]}")
    assert f": error: {flag}: needs --map" in lines[0]


def test_a_centerline_given_that_is_not_there_is_named(racetrack, capsys, tmp_path):
    rc, out, err = _viable(capsys, "sim", "--map", racetrack, "--centerline", tmp_path / "nope.csv")
    assert rc == 2 and err.strip() == f"viable sim: error: {tmp_path / 'nope.csv'}: centerline file not found"


# ------------------------------------------------------------- the real sample
def _sample():
    yaml_path = MAPS_DIR / "BrandsHatch" / "BrandsHatch_map.yaml"
    if not yaml_path.is_file():
        pytest.skip(f"sample track not available at {MAPS_DIR}")
    return yaml_path


def test_the_racetracks_sample_loads_and_pure_pursuit_laps_it(capsys):
    """The collection's own files (BrandsHatch: 356 m, 2000 x 2000 px, 8 m/s raceline)."""
    track = load_track(_sample())
    assert track.files.path_csv.name == "BrandsHatch_centerline.csv" and len(track.centerline) == 781
    assert len(track.raceline) == 1756 and track.raceline_speed.max() == 8.0
    rc, out, err = _viable(capsys, "sim", "--map", _sample(), "--steps", "3000", "--json")
    assert rc == 0, err
    assert json.loads(out)["laps"] >= 1 and json.loads(out)["collisions"] == 0


@pytest.mark.slow
def test_the_racetracks_samples_kernel_builds_and_checks(tmp_path, capsys):
    """About 10 s: 1.5 million cells, a 72 MB kernel."""
    rc, out, err = _viable(capsys, "kernel", "build", "--map", _sample(), "-o", tmp_path / "bh.kernel", "--json")
    assert rc == 0, err
    rc, out, err = _viable(capsys, "kernel", "check", tmp_path / "bh.kernel", "--json")
    assert rc == 0 and json.loads(out)["greatest"], err


def test_train_inline_and_eval_take_a_racetracks_layout_map(racetrack, capsys, tmp_path, monkeypatch):
    """`viable train --sim --inline` trains on a <T>_map.yaml (its kernel built and
    cached for it) and `viable eval` drives that map: the layout, not a sample, is what
    the commands are given."""
    monkeypatch.setenv("VIABLE_CACHE", str(tmp_path / "cache"))
    rc, out, err = _viable(capsys, "train", "--sim", "--inline", "--map", racetrack, "--steps", "120",
                           "--out", tmp_path / "run", "--json")
    assert rc == 0, err
    summary = json.loads(out)
    assert summary["steps"] == 120 and summary["crashes"] == 0 and summary["map"] == "Ring_map"
    rc, out, err = _viable(capsys, "eval", "--policy", "pure-pursuit", "--map", racetrack, "--laps", "1", "--json")
    assert rc == 0, err
    assert json.loads(out)["laps_completed"] == 1
