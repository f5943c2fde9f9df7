"""Racing kernels (speed levels in the state): one level is today's kernel bit for bit; the
fast builder against the plain recursion; closed, maximal and greatest; the speed modes
and the friction limit; the transient margin; memory on a big map; the file, the
lookups, the commands."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from kernels import KernelParams, build_kernel, load_kernel, save_kernel, state_index
from kernels import build as build_module
from kernels import lattice as lattice_module
from kernels.check import check_kernel
from kernels.envelope import path_states, raceline_coverage, speed_envelope
from kernels.file import FORMAT_VERSION, RACE_FORMAT_VERSION, read_header
from kernels.footprint import k0_rows, safe_footprints
from kernels.grid import cell_grid
from kernels.lattice import WORKING_BYTES_PER_WORD, Lattice, dense_planes, spread_k0
from kernels.transitions import _speed_commands, cornering, substate_map, transition_table
from shared.builtin_track import export_builtin
from shared.errors import InputError
from shared.track import Track, load_track
from shared.vehicle_model import SPEED, X, Y, YAW, VehicleParams, rollout, steady_state
from tests.conftest import PAPER_MAPS, map_yaml, ring_track
from tests.reference_kernel import reference_kernel

# small and quick: two levels on a coarse grid (the default racing kernel has five, 17 modes)
SMALL = KernelParams.race(cells_per_m=20, headings=32, modes=5, speeds=(2.0, 3.5))


def _dense(kernel) -> np.ndarray:
    mask = kernel.track_mask()
    out = np.zeros((kernel.planes,) + mask.shape, dtype=bool)
    out[:, mask] = kernel.states().reshape(kernel.planes, kernel.n_cells)
    return out


def _digest(kernel) -> str:
    h = hashlib.sha256(kernel.safe.tobytes())
    for name in ("d_row", "d_col", "heading", "steer", "valid"):
        h.update(getattr(kernel.table, name).tobytes())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------ one level
def test_one_speed_level_is_todays_kernel():
    """A single level is the fixed-speed kernel: the same parameters, the same record, and
    the kernel and table of the builder before speed levels, bit for bit (the digests of
    that builder's output on these tracks)."""
    assert KernelParams(speeds=(2.0,)) == KernelParams() and KernelParams(speeds=(3.0,)) == KernelParams(speed=3.0)
    assert set(KernelParams().to_dict()) == {"cells_per_m", "headings", "modes", "max_steer", "speed", "margin",
                                             "period", "physics_dt", "checks", "integrator", "steering"}
    ring = ring_track(3.0, 1.6)
    for track, params, digest in ((ring, KernelParams(cells_per_m=20, headings=32, modes=5), "d5633893455aa75c"),
                                  (ring, KernelParams.paper(cells_per_m=20), "eacaafd475f310f2")):
        assert _digest(build_kernel(track, params)) == digest
        assert _digest(build_kernel(track, KernelParams(**{**params.to_dict(), "speeds": (params.speed,)}))) == digest


# ------------------------------------------------------------------ the recursion
def _reference(track: Track, params: KernelParams) -> np.ndarray:
    vehicle = VehicleParams()
    grid = cell_grid(track, params.cell)
    table = transition_table(params, vehicle)
    rows = k0_rows(substate_map(params, vehicle), params.headings)
    lattice = Lattice.of(grid, table, params, rows)
    k0 = safe_footprints(grid, params, vehicle, lattice, table.transient)
    k0_dense = dense_planes(k0.ravel(), lattice, grid.rows, grid.cols)
    return reference_kernel(k0_dense, table, rows, params.kernel_checks(), params.check_spacing / params.cell)


@pytest.mark.parametrize("params, every_level_kept", [
    (SMALL, True),
    (KernelParams.race(cells_per_m=10, headings=32, modes=5, spread=0.5, speeds=(2.0, 3.0, 4.0), checks=6,
                       margin=0.02), True),
    # even modes: no straight-ahead angle; the top level holds no (speed, steering) pair, so
    # K0 has more planes than the planes read (and this ring keeps nothing at 3.5 m/s)
    (KernelParams.race(cells_per_m=20, headings=32, modes=4, speeds=(2.0, 3.5, 8.0)), False),
], ids=["two-levels", "three-levels-coarse", "a-level-with-no-pair"])
def test_racing_builder_matches_the_plain_recursion_state_for_state(params, every_level_kept):
    track = ring_track(3.0, 1.6)
    kernel = build_kernel(track, params)
    got, expected = _dense(kernel), _reference(track, params)
    assert 0 < got.sum() < expected.size and np.array_equal(got, expected)
    if every_level_kept:        # the ring is taken at each speed or by braking to one
        levels = kernel.states().reshape(params.headings, kernel.per_heading, -1)
        for v, row in enumerate(kernel.substates):
            assert levels[:, row[row >= 0]].any(), f"level {params.speed_levels()[v]} empty"


def test_racing_kernel_is_closed_maximal_and_greatest_and_check_finds_a_flip():
    track = ring_track(3.0, 1.6)
    kernel = build_kernel(track, SMALL)
    result = check_kernel(kernel, track)
    assert result["cells_match"] and result["table_matches_model"] and result["inside_k0"]
    assert result["closed"] and result["maximal"] and result["greatest"]
    states = kernel.states()
    bad = states.copy()
    bad[np.flatnonzero(states)[len(np.flatnonzero(states)) // 2]] = False
    kernel.safe = np.packbits(bad, bitorder="little")
    result = check_kernel(kernel, track)
    assert not result["maximal"] and not result["greatest"]


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_a_big_maps_bitmaps_are_the_same_kernel_on_small_pages(monkeypatch):
    """Past SMALL_PAGES_ABOVE the fixed point's arrays are mapped 4 kB at a time: the same
    kernel, state for state, and `kernel check` finds it closed, maximal and greatest."""
    track = ring_track(3.0, 1.6)
    on_large = build_kernel(track, SMALL)
    monkeypatch.setattr(lattice_module, "SMALL_PAGES_ABOVE", 0)
    on_small = build_kernel(track, SMALL)
    assert np.array_equal(on_small.safe, on_large.safe) and on_small.safe_states > 0
    result = check_kernel(on_small, track)
    assert result["closed"] and result["maximal"] and result["greatest"] and result["inside_k0"]


def _huge_pages_never() -> bool:
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            return "[never]" in f.read()
    except OSError:
        return True


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="reads the resident size from /proc")
@pytest.mark.skipif(_huge_pages_never(), reason="without large pages numpy's arrays are lean too: nothing to tell")
def test_a_big_maps_bitmaps_are_resident_only_near_the_track(monkeypatch):
    """The builder writes only the track's grid words of the padded box; on small pages
    only those become resident (numpy's 2 MB pages would map nearly the whole box of a
    big map: BrandsHatch's racing bitmap, 2.3 GB, was resident whole where 0.4 GB is near
    the track)."""
    params = KernelParams.race()
    track = load_track(export_builtin(tempfile.mkdtemp()))
    table = transition_table(params, VehicleParams())
    rows = k0_rows(substate_map(params, VehicleParams()), params.headings)
    lattice = Lattice.of(cell_grid(track, params.cell), table, params, rows)
    monkeypatch.setattr(lattice_module, "SMALL_PAGES_ABOVE", 0)
    assert lattice.small_pages
    k0 = np.full(rows.max(initial=0) * lattice.plane_words + lattice.plane_words, ~np.uint64(0))
    spread_k0(k0[:lattice.plane_words], np.zeros(1, np.int64), lattice.active[:1], lattice.plane_words,
              np.zeros(lattice.plane_words, np.uint64))                           # (compiles; maps nothing big)
    written = lattice.active.size * lattice.planes * 8
    box = lattice.size * 8
    assert written < box / 3, "the built-in track's box is not sparse enough to tell"
    before = _resident_bytes()
    bits = lattice.zeros(np.uint64)
    spread_k0(k0, rows, lattice.active, lattice.plane_words, bits)
    grown = _resident_bytes() - before
    assert bits.sum(dtype=np.uint64) > 0
    assert grown < 1.2 * written + (16 << 20), f"{grown / 2**20:.0f} MB resident for {written / 2**20:.0f} MB " \
                                               f"written of a {box / 2**20:.0f} MB box"
    assert lattice.working_bytes() < lattice.size * WORKING_BYTES_PER_WORD


# ------------------------------------------------------------ the discrete model
def test_speed_modes_reach_exactly_the_next_level_within_the_limits():
    """From every level the speed choices are one level down, hold and one level up, each
    ending the period at exactly that level by the shared model; the friction circle rules
    out braking hard while cornering hard; nothing goes above the top level."""
    params, vehicle = KernelParams.race(), VehicleParams()
    p, levels, angles = vehicle.array(), params.speed_levels(), params.mode_angles()
    qmap = substate_map(params, vehicle)
    Q, M = int(qmap.max()) + 1, params.modes
    commands = np.full((Q, params.table_modes), np.nan)
    lateral = cornering(params, vehicle)
    grip = params.grip * vehicle.mu * 9.81
    _speed_commands(angles, True, levels, qmap, vehicle.sv_max * params.period + 1e-9, lateral, grip, vehicle.mu * 9.81,
                    params.period,
                    p, params.physics_dt, params.physics_steps, 0, commands)
    mid = M // 2
    for v in range(len(levels)):
        q = qmap[v, mid]                                          # straight ahead
        for d in range(3):
            w = v + d - 1
            command = commands[q, d * M + mid]
            if not 0 <= w < len(levels):
                assert np.isnan(command)
                continue
            end = rollout(steady_state(0, 0, 0, levels[v], 0.0, p), 0.0, command, p, 0.01, 20, 0)[-1]
            assert abs(end[SPEED] - levels[w]) < 1e-6, (levels[v], levels[w], end[SPEED])
    # a pair is a state only if its steady cornering stays within grip x mu g
    assert ((lateral <= grip) == (qmap >= 0)).all()
    assert (qmap[-1] >= 0).sum() == 3 and (qmap[0] >= 0).all()          # 8 m/s: within +-0.05 rad; 2 m/s: all
    # braking from 8 m/s at 0.05 rad would need sqrt(6.3^2 + 7.5^2) m/s^2, more than the grip: not a mode
    assert np.isnan(commands[qmap[-1, mid + 1], 0 * M + mid + 1]) and np.isfinite(commands[qmap[-1, mid], mid])


def test_table_and_checked_points():
    params = KernelParams.race()
    table = transition_table(params)
    qmap = substate_map(params)
    mid = params.modes // 2
    hold = params.modes + mid
    for v, speed in enumerate(params.speed_levels()):   # straight along +x, holding: speed x 0.2 s, 40 cells/m
        assert table.d_col[0, qmap[v, mid], hold, -1] == round(speed * 0.2 * 40)
        assert table.steer[0, qmap[v, mid], hold, -1] == qmap[v, mid]
    assert params.check_spacing == pytest.approx(0.2) and params.kernel_checks().tolist() == [False] * 7 + [True] * 3
    assert table.shape[3] == params.table_checks == 10                  # 8 along it, the ends from the bin edges
    with pytest.raises(InputError, match="checked points 0.80 m apart"):
        build_kernel(ring_track(3.0, 1.6), KernelParams.race(cells_per_m=20, headings=32, modes=5, checks=2))


@pytest.mark.parametrize("depth", [2, 3])
def test_transient_margin_holds_for_two_transitions_in_a_row(depth):
    """The margin is measured over a transient one transition deep and scaled by
    TRANSIENT_DEPTH; the yaw rate and slip settle within about a period, so two and three
    transitions deep the checked points stay within it (sampled sequences of allowed
    modes)."""
    params, vehicle = KernelParams.race(), VehicleParams()
    p, levels, angles = vehicle.array(), params.speed_levels(), params.mode_angles()
    table = transition_table(params, vehicle)
    qmap = substate_map(params, vehicle)
    pair = {int(qmap[v, s]): (v, s) for v, s in zip(*np.nonzero(qmap >= 0))}
    at = params.check_steps() - 1
    radius = math.hypot(vehicle.length / 2, vehicle.width / 2)
    rng = np.random.default_rng(0)
    M = params.modes
    for _ in range(300):
        q = int(rng.integers(len(pair)))
        v, s = pair[q]
        car = steady_state(0, 0, 0, levels[v], angles[s], p)
        for step in range(depth + 1):
            modes = np.flatnonzero(table.valid[0, q])
            m = int(rng.choice(modes))
            w, u = v + m // M - 1, m % M
            command = _command_for(levels[v], levels[w], p)
            if step == depth:    # the last mode from the transient against the same from steady cornering
                steady = steady_state(0, 0, 0, levels[v], angles[s], p)
                real = rollout(car, angles[u], command, p, 0.01, 20, 0)
                model = rollout(steady, angles[u], command, p, 0.01, 20, 0)
                for k in at:
                    dev = math.hypot(*(real[k, :2] - model[k, :2])) + radius * abs(real[k, YAW] - model[k, YAW])
                    level = int(np.searchsorted(levels, model[k, SPEED] - 1e-6))
                    assert dev <= table.transient[level], (dev, level)
                break
            car = rollout(car, angles[u], command, p, 0.01, 20, 0)[-1].copy()
            car[X] = car[Y] = car[YAW] = 0.0
            q, v, s = int(table.steer[0, q, m, -1]), w, u


def _command_for(v0: float, v1: float, p) -> float:
    """The speed command that takes a straight car from v0 to exactly v1 in 0.2 s (speed
    does not depend on steering in the model): bisection, as the table's."""
    if v0 == v1:
        return v1
    lo, hi = (v1, v1 + 40.0) if v1 > v0 else (v1 - 40.0, v1)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if rollout(steady_state(0, 0, 0, v0, 0.0, p), 0.0, mid, p, 0.01, 20, 0)[-1, SPEED] < v1:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------------- file, lookups
def test_racing_file_round_trip_and_lookups(tmp_path):
    track = ring_track(3.0, 1.6)
    kernel = build_kernel(track, SMALL)
    path = tmp_path / "ring.kernel"
    save_kernel(kernel, path)
    header, _, _ = read_header(path)
    assert header["version"] == RACE_FORMAT_VERSION and header["params"]["speeds"] == [2.0, 3.5]
    loaded = load_kernel(path, track=track, params=SMALL)
    assert np.array_equal(loaded.states(), kernel.states()) and np.array_equal(loaded.substates, kernel.substates)
    states = kernel.states()
    rng = np.random.default_rng(1)
    for x, y, yaw, steer, speed in zip(rng.uniform(-3.2, 3.2, 3000), rng.uniform(-3.2, 3.2, 3000),
                                       rng.uniform(-7, 7, 3000), rng.uniform(-0.5, 0.5, 3000),
                                       rng.uniform(0.0, 4.0, 3000)):
        i = state_index(loaded.lut, x, y, yaw, steer, speed)
        assert loaded.contains(x, y, yaw, steer, speed) == (i >= 0 and bool(states[i]))
        if speed > 3.5 + 1e-6:
            assert i == -1                                       # above the top level: no state
    # a car between two levels is looked up at the faster one
    x, y, yaw = track.start_pose()
    assert loaded.contains(x, y, yaw, 0.0, 2.7) == loaded.contains(x, y, yaw, 0.0, 3.5)
    assert loaded.contains(x, y, yaw, 0.0, 1.0) == loaded.contains(x, y, yaw, 0.0, 2.0)
    # a fixed-speed kernel is still a version-2 file without racing fields
    fixed = tmp_path / "fixed.kernel"
    save_kernel(build_kernel(track, KernelParams(cells_per_m=20, headings=32, modes=5)), fixed)
    header, _, _ = read_header(fixed)
    assert header["version"] == FORMAT_VERSION and "speeds" not in header["params"]


def test_raceline_coverage_and_envelope_on_a_ring():
    """A ring whose raceline is its centerline at 3 m/s (a_y 3.9 m/s^2): every point of the
    profile is inside the kernel, and the envelope reaches the profile's speed all round."""
    ring = ring_track(3.0, 1.6)
    track = Track("ring-race", ring.free, ring.resolution, ring.origin, ring.centerline, ring.widths,
                  raceline=ring.centerline, raceline_speed=np.full(len(ring.centerline), 3.0))
    kernel = build_kernel(track, SMALL)
    yaw, steer = path_states(track.centerline, kernel.vehicle.wheelbase)
    assert np.allclose(np.abs(steer), math.atan(kernel.vehicle.wheelbase / 2.3), atol=0.01)
    coverage = raceline_coverage(kernel, track)
    assert coverage["points"] == len(track.centerline) and coverage["inside"] == 1.0
    assert (speed_envelope(kernel, track) == 3.5).all()


# ------------------------------------------------------------------- commands
def _viable(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=300)


def test_kernel_build_race_and_speeds_commands(tmp_path):
    yaml_path = export_builtin(tmp_path / "map")
    coarse = ("--cells-per-m", "20", "--headings", "32", "--map", str(yaml_path))
    race = tmp_path / "race.kernel"
    run = _viable("kernel", "build", *coarse, "--race", "--modes", "9", "-o", str(race), "--json")
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["speeds"] == [2.0, 3.5, 5.0, 6.5, 8.0] and 0 < result["safe_fraction"] < 1
    assert load_kernel(race).params == KernelParams.race(cells_per_m=20, headings=32, modes=9)
    png = tmp_path / "envelope.png"
    show = _viable("kernel", "show", str(race), "--png", str(png), "--json")
    assert show.returncode == 0, show.stderr
    assert png.stat().st_size > 0
    assert 2.0 <= json.loads(show.stdout)["envelope_mean_speed"] <= 8.0
    check = _viable("kernel", "check", str(race), "--json")
    assert check.returncode == 0, check.stderr
    assert json.loads(check.stdout)["greatest"] is True
    # one level is today's kernel: the same file sections as a plain build
    one, plain = tmp_path / "one.kernel", tmp_path / "plain.kernel"
    for out, extra in ((one, ("--speeds", "2")), (plain, ())):
        run = _viable("kernel", "build", *coarse, *extra, "-o", str(out), "--json")
        assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["speeds"] == [2.0]
    a, b = read_header(one)[0], read_header(plain)[0]
    assert a["params"] == b["params"] and a["version"] == b["version"] == FORMAT_VERSION
    assert {k: v["sha256"] for k, v in a["sections"].items()} == {k: v["sha256"] for k, v in b["sections"].items()}


@pytest.mark.parametrize("args, flag", [
    (("--speeds", "2,x"), "--speeds"), (("--speeds", "4,2"), "--speeds"), (("--speeds", "2,11"), "--speeds"),
    (("--race", "--speed", "3"), "--speed"), (("--grip", "0.5"), "--grip"), (("--race", "--grip", "2"), "--grip"),
    (("--spread", "0.5"), "--spread"), (("--race", "--spread", "-1"), "--spread"),
])
def test_bad_racing_flags_are_refused_in_one_line(tmp_path, args, flag):
    run = _viable("kernel", "build", "-o", str(tmp_path / "x.kernel"), *args)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], run.stderr


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_MAPS)
def test_default_racing_kernel_on_the_paper_maps(name):
    """The default racing kernel of each paper map: closed, maximal and greatest, and most
    of the raceline's (pose, speed) profile inside it (docs/kernels.md has the figures)."""
    track = load_track(map_yaml(name))
    kernel = build_kernel(track, KernelParams.race())
    result = check_kernel(kernel, track)
    assert result["table_matches_model"] and result["inside_k0"]
    assert result["closed"] and result["maximal"] and result["greatest"]
    # docs/kernels.md: 78.3-84.0 % of each raceline inside (the friction-limited model's)
    assert raceline_coverage(kernel, track)["inside"] > 0.75
    x, y, yaw = track.start_pose()
    assert kernel.contains(x, y, yaw, 0.0, 2.0)


def test_a_racing_kernels_heading_slice_is_its_lowest_levels_plane():
    """`kernel show` slices (--png of a heading, --rrd) read the plane of the lowest speed
    level: heading x (speed, steering) pairs, not heading x steering states."""
    from kernels.show import heading_slice

    kernel = build_kernel(ring_track(3.0, 1.6), SMALL)
    assert kernel.per_heading > kernel.params.steering_states
    dense = _dense(kernel)
    for heading, steering in ((0.3, 0.0), (2.0, 0.2)):
        safe, h, s = heading_slice(kernel, heading, steering)
        assert (safe == dense[h * kernel.per_heading + kernel.substate(0, s)]).all()
        assert safe.any()


def test_a_big_sparse_map_is_counted_by_its_track_not_its_box(monkeypatch):
    """On small pages the working memory is the track's pages, not the padded box: a map
    whose box would not fit but whose track does is built, not refused."""
    params = KernelParams.race(cells_per_m=40, headings=32, modes=5, speeds=(2.0, 3.5))
    track = load_track(export_builtin(tempfile.mkdtemp()))
    monkeypatch.setattr(lattice_module, "SMALL_PAGES_ABOVE", 0)
    table = transition_table(params, VehicleParams())
    lattice = Lattice.of(cell_grid(track, params.cell), table, params,
                         k0_rows(substate_map(params, VehicleParams()), params.headings))
    box = lattice.size * WORKING_BYTES_PER_WORD + lattice.plane_words * lattice.k0_planes * 8
    need = lattice.working_bytes()
    assert need < 0.9 * box, "the built-in track's box is not sparse enough to tell"
    monkeypatch.setattr(build_module, "MAX_BYTES", (need + box) // 2)
    assert build_kernel(track, params).safe_states > 0
    monkeypatch.setattr(build_module, "MAX_BYTES", need - 1)
    with pytest.raises(InputError, match="would need"):
        build_kernel(track, params)


def test_a_build_that_would_not_fit_is_refused_before_it_starts(monkeypatch):
    """Over `kernels.build.MAX_BYTES` of working memory (on small pages: the track's grid
    words, not the padded box) the build stops with one line naming the map and the fix."""
    track = ring_track(3.0, 1.6)
    stages = []
    monkeypatch.setattr(build_module, "MAX_BYTES", 1 << 10)
    with pytest.raises(InputError, match="would need .* GiB; lower --cells-per-m or --headings"):
        build_kernel(track, SMALL, on_stage=stages.append)
    assert stages == ["cells", "transitions"]
