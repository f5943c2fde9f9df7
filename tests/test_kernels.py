"""Viability kernels: the fast builder against the plain recursion, K0 against the exact
footprint test, closure and maximality on every public map, the file format's refusals."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from kernels import KernelParams, build_kernel, contains, load_kernel, save_kernel, state_index
from kernels.check import check_kernel
from kernels.file import READS_VERSIONS, read_header
from kernels.footprint import covering_footprint, safe_footprints
from kernels.lattice import Lattice, dense_planes
from kernels.grid import cell_grid
from kernels.transitions import transition_table
from shared.builtin_track import builtin_track, export_builtin
from shared.errors import InputError
from shared.track import Track, load_track
from shared.vehicle_model import VehicleParams
from tests.conftest import ALL_MAPS, map_yaml, ring_track
from tests.reference_kernel import reference_kernel
from shared.collision import footprint_collides

FAST = KernelParams.paper(cells_per_m=20, headings=32, modes=5)      # small and quick


def _with_obstacle(track: Track, centre=(0.0, 2.4), half=0.12) -> Track:
    """The track with a square obstacle (a pillar) at a world point."""
    free = track.free.copy()
    r, c = track.world_to_cell(np.array([centre[0]]), np.array([centre[1]]))
    n = int(round(half / track.resolution))
    free[int(r[0]) - n:int(r[0]) + n + 1, int(c[0]) - n:int(c[0]) + n + 1] = False
    return Track(track.name + "-pillar", free, track.resolution, track.origin, track.centerline, track.widths)


def _dense(kernel, states: np.ndarray) -> np.ndarray:
    """Plane-major state flags -> bool [plane, row, col]."""
    mask = kernel.track_mask()
    out = np.zeros((kernel.planes,) + mask.shape, dtype=bool)
    out[:, mask] = states.reshape(kernel.planes, kernel.n_cells)
    return out


def _k0(track: Track, params: KernelParams, vehicle: VehicleParams = VehicleParams()) -> np.ndarray:
    """K0 as bool [heading, row, col]."""
    grid = cell_grid(track, params.cell)
    lattice = Lattice.of(grid, transition_table(params, vehicle))
    return dense_planes(safe_footprints(grid, params, vehicle, lattice).ravel(), lattice, grid.rows, grid.cols)


def _reference(track: Track, params: KernelParams) -> tuple[np.ndarray, np.ndarray]:
    k0_dense = _k0(track, params)
    return reference_kernel(k0_dense, transition_table(params)), k0_dense


# ------------------------------------------------------------------ the recursion
@pytest.mark.parametrize("track, params", [
    (ring_track(3.0, 1.6), FAST),
    (_with_obstacle(ring_track(3.0, 1.6)), KernelParams.paper(cells_per_m=20)),
    (_with_obstacle(ring_track(3.0, 1.6)), KernelParams.paper(cells_per_m=20, headings=32, modes=5, steering=True)),
    (ring_track(3.0, 1.6), KernelParams(cells_per_m=20, headings=32, modes=5)),
    (ring_track(3.0, 1.6), KernelParams.paper(cells_per_m=10, headings=48, modes=7, margin=0.05, checks=3)),
], ids=["ring", "pillar-paper", "steering-0.1s", "default-0.2s", "coarse-margin"])
def test_builder_matches_the_plain_recursion_state_for_state(track, params):
    kernel = build_kernel(track, params)
    expected, k0 = _reference(track, params)
    got = _dense(kernel, kernel.states())
    assert 0 < got.sum() < np.repeat(k0, params.steering_states, axis=0).sum()   # something was removed, not all
    assert np.array_equal(got, expected)


def test_k0_is_the_exact_footprint_test():
    """Painted K0 equals the simulator's separating-axis collision test of the covering
    footprint, state for state, when a pixel is a whole number of cells."""
    track = _with_obstacle(ring_track(3.0, 1.6))
    vehicle = VehicleParams()
    dist = track.distance
    for params in (KernelParams(cells_per_m=20, headings=16), KernelParams(cells_per_m=40, headings=8, margin=0.05)):
        grid = cell_grid(track, params.cell)
        k0 = _k0(track, params)[:, grid.track]
        rows, cols = grid.cell_coordinates()
        mx, my = (cols + 0.5) * params.cell, (rows + 0.5) * params.cell
        a, b = covering_footprint(params, vehicle)
        for h in range(params.headings):
            th = h * params.heading_bin
            exact = np.array([not footprint_collides(dist, track.resolution, x, y, th, a, b) for x, y in zip(mx, my)])
            assert np.array_equal(k0[h].astype(bool), exact), f"heading {h}"


def test_transitions_are_the_vehicle_model_from_a_cell_centre():
    params = KernelParams.paper()
    table = transition_table(params)
    mid = params.modes // 2
    # straight ahead along +x for 0.1 s at 2 m/s: 0.2 m = 8 cells, heading kept
    assert table.d_col[0, 0, mid, -1] == 8 and table.d_row[0, 0, mid, -1] == 0 and table.heading[0, 0, mid, -1] == 0
    assert table.d_col[0, 0, mid, 0] == 4                     # the midpoint check, 0.1 m
    # mirror symmetry: left at heading 0 mirrors right at heading 0 across the x axis
    assert np.array_equal(table.d_col[0, 0, 0], table.d_col[0, 0, -1])
    assert np.array_equal(table.d_row[0, 0, 0], -table.d_row[0, 0, -1])    # from the centre: floor(.5 - a) = -floor(.5 + a)
    assert np.array_equal(table.heading[0, 0, 0], (-table.heading[0, 0, -1]) % params.headings)
    # a full-lock period turns the car by its yaw rate x 0.1 s, rounded to bins
    steering = transition_table(KernelParams.paper(steering=True))
    # the steering turns 0.32 rad in 0.1 s at 3.2 rad/s: modes 3 apart (0.3 rad) are reachable, 4 are not
    assert steering.valid[0, 4, 7] and not steering.valid[0, 4, 8] and not steering.valid[0, 0, 4]
    reached = np.broadcast_to(np.arange(params.modes), steering.valid.shape)
    assert (steering.steer[:, :, :, -1][steering.valid] == reached[steering.valid]).all()
    # the default holds a mode 0.2 s: 0.64 rad, modes 6 apart; full lock turns ~0.47 rad = 3 bins, not more
    default = transition_table(KernelParams())
    assert default.valid[0, 0, 6] and not default.valid[0, 0, 7]
    assert default.heading[0, 8, 8, -1] == 3 and table.heading[0, 0, -1, -1] == 2     # the paper's: 1.5 bins -> 2


def test_off_map_successors_are_unsafe():
    """A straight corridor open at both ends of the map: nothing can stay in it, and a
    state at the very edge heading out is unsafe even for a car of no size."""
    res = 0.05
    free = np.zeros((40, 200), dtype=bool)
    free[10:30, :] = True                        # 1 m wide, 10 m long, touching both map edges
    x = np.linspace(0.5, 9.5, 20)
    track = Track("corridor", free, res, (0.0, 0.0, 0.0), np.column_stack([x, np.full_like(x, 1.0)]),
                  np.full((20, 2), 0.5))
    tiny = VehicleParams(length=0.0, width=0.0)
    kernel = build_kernel(track, FAST, tiny)
    assert kernel.safe_states == 0
    k0 = _k0(track, FAST, tiny)[0]                 # heading 0: along +x, out of the map on the right
    assert k0[:, -4:].any() and k0[:, 4:-4].all(axis=1).any()   # K0 reaches the edge: only the map's end kills
    # a clamping builder would keep a car parked against the edge; ours must not
    assert not kernel.contains(9.95, 1.0, 0.0)


def test_a_transition_cannot_jump_a_thin_wall():
    """A ring too narrow to turn around in, cut by a one-pixel wall: no car can lap it, so
    the kernel is empty.  A point-sized car checked only at the end of each step would hop
    the wall (the test can fail); checked densely it cannot."""
    ring = ring_track(2.6, 1.5)
    free = ring.free.copy()
    r, c = ring.world_to_cell(np.array([2.05]), np.array([0.0]))
    free[int(r[0]), int(c[0]) - 30:int(c[0]) + 30] = False       # across the corridor, 0.05 m thick
    cut = Track("cut-ring", free, ring.resolution, ring.origin, ring.centerline, ring.widths)
    assert build_kernel(ring, FAST).safe_states > 0
    assert build_kernel(cut, FAST).safe_states == 0
    point = VehicleParams(length=0.0, width=0.0)
    assert build_kernel(cut, KernelParams(cells_per_m=20, headings=32, modes=5, checks=1), point).safe_states > 0
    # checked every 0.04 m, closer than the wall is thick; only the end of a transition a
    # state (10 checked states per 0.2 s would round every turn away: an empty kernel anywhere)
    dense = KernelParams(cells_per_m=20, headings=32, modes=5, checks=10, decisions=1)
    assert build_kernel(ring, dense, point).safe_states > 0
    assert build_kernel(cut, dense, point).safe_states == 0


# ------------------------------------------------------------- the public maps
@pytest.mark.parametrize("name", [pytest.param(m, marks=pytest.mark.slow) if m == "example_map" else m
                                  for m in ALL_MAPS])                 # the gym's map is 100 m square: ~10 s
def test_kernel_is_closed_and_maximal_on_every_map(name):
    track = load_track(map_yaml(name))
    kernel = build_kernel(track)
    result = check_kernel(kernel, track)
    assert result["cells_match"] and result["table_matches_model"] and result["inside_k0"]
    assert result["closed"] and result["maximal"] and result["greatest"]
    assert 0.3 < result["safe_states"] / result["k0_states"] < 1.0
    x, y, yaw = track.start_pose()
    assert kernel.contains(x, y, yaw)               # the start pose, on the centerline facing along it


def test_check_finds_a_kernel_that_is_not_the_fixed_point():
    """Dropping one safe state leaves a kernel that is not maximal (the state could come
    back); adding one removed state leaves one that is not closed; the empty set is closed
    and, one state at a time, maximal - only the greatest-fixed-point check catches it."""
    track = ring_track(3.0, 1.6)
    kernel = build_kernel(track, FAST)
    states = kernel.states()
    k0 = _k0(track, FAST)[:, kernel.track_mask()].ravel()
    safe, removed = np.flatnonzero(states), np.flatnonzero(~states & k0)
    for flip, broken in ((safe[len(safe) // 2], "maximal"), (removed[len(removed) // 2], "closed")):
        bad = states.copy()
        bad[flip] = not bad[flip]
        kernel.safe = np.packbits(bad, bitorder="little")
        result = check_kernel(kernel, track)
        assert not result[broken] and not result["greatest"]
    kernel.safe = np.packbits(np.zeros_like(states), bitorder="little")
    result = check_kernel(kernel, track)
    assert result["closed"] and result["maximal"] and not result["greatest"]


# --------------------------------------------------------------- lookups, file
def test_file_round_trip_and_lookups(tmp_path):
    track = _with_obstacle(ring_track(3.0, 1.6))
    kernel = build_kernel(track, FAST)
    path = tmp_path / "ring.kernel"
    save_kernel(kernel, path)
    loaded = load_kernel(path, track=track, params=FAST, vehicle=VehicleParams())
    assert np.array_equal(loaded.states(), kernel.states()) and loaded.table.equal(kernel.table)
    assert loaded.safe_states == kernel.safe_states and loaded.build["sweeps"] >= 1
    # world lookups agree with the state array at random poses
    rng = np.random.default_rng(0)
    states = kernel.states()
    for x, y, yaw in zip(rng.uniform(-3.2, 3.2, 3000), rng.uniform(-3.2, 3.2, 3000), rng.uniform(-7, 7, 3000)):
        i = state_index(loaded.lut, x, y, yaw, 0.0)
        assert loaded.contains(x, y, yaw) == (i >= 0 and bool(states[i]))
        assert contains(loaded.lut, x, y, yaw, 0.0) == loaded.contains(x, y, yaw)
    assert not loaded.contains(50.0, 50.0, 0.0)        # off the map


def test_bad_kernel_files_are_refused_with_one_clear_message(tmp_path):
    track = ring_track(3.0, 1.6)
    path = tmp_path / "good.kernel"
    save_kernel(build_kernel(track, FAST), path)
    data = path.read_bytes()

    def refused(blob: bytes, match: str, **kw):
        bad = tmp_path / "bad.kernel"
        bad.write_bytes(blob)
        with pytest.raises(InputError, match=match) as e:
            load_kernel(bad, **kw)
        assert "\n" not in str(e.value) and str(bad) in str(e.value)

    refused(data[:len(data) // 2], "truncated")
    refused(data[:30], "not a kernel file|truncated")
    header, _, start = read_header(path)
    corrupt = bytearray(data)
    corrupt[start + header["sections"]["safe"]["offset"] + 7] ^= 0x10          # one safe bit
    refused(bytes(corrupt), "corrupted.*'safe' checksum")
    refused(data + b"\0", "corrupted.*after the last section")
    corrupt = bytearray(data)
    corrupt[100] ^= 0x01                                            # inside the JSON header
    refused(bytes(corrupt), "corrupted")
    refused(data[:8] + (max(READS_VERSIONS) + 1).to_bytes(4, "little") + data[12:], "format version")
    refused(b"hello" + data, "not a kernel file")
    refused(data, "built for map", track=ring_track(3.0, 1.7))
    refused(data, "other kernel parameters.*headings", params=KernelParams(cells_per_m=20, headings=33, modes=5))
    refused(data, "other vehicle parameters.*mu", vehicle=VehicleParams(mu=0.9))
    with pytest.raises(InputError, match="not found"):
        load_kernel(tmp_path / "missing.kernel")


@pytest.mark.parametrize("period", [1e308, float("inf"), 0.005, 0.105])
def test_kernel_parameters_refuse_a_period_that_is_not_a_whole_number_of_physics_steps(period):
    """A header's period of 1e308 s once overflowed the check itself (found by the fuzzer)."""
    with pytest.raises(InputError, match="period") as e:
        KernelParams(cells_per_m=10, headings=8, modes=3, period=period)
    assert "\n" not in str(e.value)


# ------------------------------------------------------------------- commands
def _viable(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=300)


def test_kernel_commands_build_check_show(tmp_path):
    yaml_path = export_builtin(tmp_path / "map")
    out = tmp_path / "builtin.kernel"
    build = _viable("kernel", "build", "--map", str(yaml_path), "-o", str(out), "--json")
    assert build.returncode == 0, build.stderr
    result = json.loads(build.stdout)
    for key in ("map", "seconds", "states", "safe_states", "safe_fraction", "memory_bytes"):
        assert key in result
    assert result["states"] == load_kernel(out).n_states and 0 < result["safe_fraction"] < 1
    check = _viable("kernel", "check", str(out), "--json")
    assert check.returncode == 0, check.stderr
    verdict = json.loads(check.stdout)
    assert verdict["closed"] is True and verdict["maximal"] is True
    assert verdict["states"] == result["states"] and verdict["safe_states"] == result["safe_states"]
    png = tmp_path / "slice.png"
    show = _viable("kernel", "show", str(out), "--png", str(png), "--heading", str(math.pi / 2), "--json")
    assert show.returncode == 0, show.stderr
    from PIL import Image
    with Image.open(png) as im:
        kernel = load_kernel(out)
        width, height = im.size          # the cells, one pixel each, below a title and a legend
        assert width >= kernel.cols and kernel.rows < height < kernel.rows + 200
        assert im.convert("RGB").getpixel((0, 0)) == (255, 255, 255)
    assert json.loads(show.stdout)["heading_bin"] == round(kernel.params.headings / 4)


def test_kernel_commands_refuse_bad_input_in_one_line(tmp_path):
    yaml_path = export_builtin(tmp_path / "map")
    good = tmp_path / "builtin.kernel"
    save_kernel(build_kernel(builtin_track(), FAST), good)
    bad = tmp_path / "bad.kernel"
    bad.write_bytes(good.read_bytes()[:1000])
    for args in (("kernel", "check", str(bad)),
                 ("kernel", "show", str(bad), "--png", str(tmp_path / "x.png")),
                 ("kernel", "check", str(good), "--map", str(map_yaml("porto"))),
                 ("kernel", "build", "--map", str(tmp_path / "nope.yaml"), "-o", str(tmp_path / "x.kernel")),
                 ("kernel", "build", "--map", str(yaml_path), "-o", str(tmp_path / "x.kernel"), "--headings", "2")):
        run = _viable(*args)
        assert run.returncode == 2, (args, run.stderr)
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("viable kernel") and "error" in lines[0], run.stderr


def test_covering_footprint_holds_the_car_anywhere_in_its_cell_and_bin():
    """Sampled poses of a cell and bin: the car's corners (plus margin) lie inside the
    covering rectangle at the cell centre and bin heading."""
    params, vehicle = KernelParams(margin=0.02), VehicleParams()
    a, b = covering_footprint(params, vehicle)
    assert a > vehicle.length / 2 + 0.02 and b > vehicle.width / 2 + 0.02
    rng = np.random.default_rng(0)
    la, lb = vehicle.length / 2 + params.margin, vehicle.width / 2 + params.margin
    for h in range(params.headings):
        th = h * params.heading_bin
        for _ in range(50):
            dx, dy = rng.uniform(-0.5, 0.5, 2) * params.cell
            t = th + rng.uniform(-0.5, 0.5) * params.heading_bin
            for su, sv in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                px = dx + su * la * math.cos(t) - sv * lb * math.sin(t)
                py = dy + su * la * math.sin(t) + sv * lb * math.cos(t)
                u, v = px * math.cos(th) + py * math.sin(th), -px * math.sin(th) + py * math.cos(th)
                assert abs(u) <= a + 1e-12 and abs(v) <= b + 1e-12
