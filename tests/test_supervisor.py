"""The supervisor: each branch of the decision, an agent that aims at a wall, a short
adversarial safety run, and `viable sim --supervisor`."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from kernels import build_kernel, save_kernel
from shared.builtin_track import builtin_track, export_builtin
from shared.errors import InputError
from shared.track import Track
from tests.conftest import ring_track
from vehicle.drivers import make_driver
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.drive import drive
from vehicle.pure_pursuit import PurePursuit
from vehicle.supervisor import Supervisor, SupervisorConfig


@pytest.fixture(scope="module")
def builtin():
    track = builtin_track()
    return track, build_kernel(track)


@pytest.fixture(scope="module")
def ring():
    track = ring_track(3.0, 1.6)             # a 1.4 m corridor round a circle of radius 2.3 m
    return track, build_kernel(track)


def _on_ring(angle: float, radius: float, towards: float = 0.0):
    """A pose on the ring at polar `angle`, driving counter-clockwise, turned `towards` rad
    to the left (outwards is negative)."""
    return radius * math.cos(angle), radius * math.sin(angle), angle + math.pi / 2 + towards


# ------------------------------------------------------------------ each branch
def test_a_safe_action_passes(ring):
    track, kernel = ring
    sup = Supervisor(kernel, track)
    pose = _on_ring(0.0, 2.3)
    steer = math.atan(sup.vehicle.wheelbase / 2.3)                # the ring's own curvature
    d = sup.check(pose, 2.0, steer, steer)
    assert (d.action, d.intervened, d.emergency, d.reason) == (steer, False, False, "safe")


def test_a_supervisor_that_has_checked_pickles_and_its_copy_decides_the_same(ring):
    import pickle

    track, kernel = ring
    sup = Supervisor(kernel, track)
    pose = _on_ring(0.0, 2.3)
    sup.check(pose, 2.0, 0.1, 0.1)
    copy_ = pickle.loads(pickle.dumps(sup))
    for action in (0.1, -0.4, 0.4):
        assert copy_.check(pose, 2.0, 0.1, action) == sup.check(pose, 2.0, 0.1, action)


def test_a_copy_checks_on_its_own(ring):
    """copy.copy of a supervisor (a what-if check) leaves the original's memory of its
    last decision as it was: its next decision is the one it would have made."""
    track, kernel = ring
    pose = _on_ring(0.0, 2.3)
    sup, untouched = Supervisor(kernel, track), Supervisor(kernel, track)
    for s in (sup, untouched):
        s.check(pose, 2.0, 0.1, 0.1)
    what_if = copy.copy(sup)
    what_if.reset()
    what_if.check(_on_ring(1.0, 2.6), 2.0, -0.3, 0.4)
    assert sup._last_start == untouched._last_start and sup.hint == untouched.hint
    near = _on_ring(0.05, 2.31)
    assert sup.check(near, 2.0, 0.1, -0.4) == untouched.check(near, 2.0, 0.1, -0.4)
    assert sup._last_start == untouched._last_start


def test_the_fixed_arrays_come_back_as_they_went(ring):
    """`_decide`'s fixed arrays travel packed in two buffers: unpacked, each is the array it
    was, in value, dtype and shape (a fixed-speed kernel and a racing one, whose route has
    a speed profile and whose kernel has several speed levels; the braking way's path and
    arc last)."""
    from shared.track import load_track
    from tests.conftest import SMALL_RACE, map_yaml
    from vehicle.supervisor import _packed, _unpacked

    track = load_track(map_yaml("f1_aut"))
    race = Supervisor(build_kernel(track, SMALL_RACE), track)
    for sup in (Supervisor(*reversed(ring)), race):
        arrays = (sup.kernel.lut, *sup._route[:3], sup._p, sup._p_low, sup._modes, sup._speeds, *sup._way[:2])
        lut, *rest = _unpacked(*_packed(sup.kernel.lut, sup._route, sup._p, sup._p_low, sup._modes, sup._speeds,
                                        sup._way))
        for got, want in zip((*lut, *rest), (*arrays[0], *arrays[1:]), strict=True):
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
    assert race._route[2].size > 0 and race.kernel.lut[4].shape[0] > 1


def test_the_heading_miss_is_math_remainders(ring):
    """The compiled heading match wraps an angle as math.remainder(a, tau) does, exactly
    (numba has no math.remainder), ties and the far side of several turns included."""
    from vehicle.supervisor import _angle_off

    rng = np.random.default_rng(0)
    values = [*rng.uniform(-20, 20, 2000), *rng.uniform(-1e4, 1e4, 500), 0.0, -0.0, 1e-300]
    values += [k * math.pi for k in range(-9, 10)] + [math.nextafter(k * math.pi, 0) for k in range(-9, 10)]
    for a in values:
        assert _angle_off(a) == abs(math.remainder(a, math.tau)), a


def test_any_numbers_are_taken_as_floats_whatever_the_first_check_was_given(ring):
    """The compiled decision is built once, at the first check: ints or float32s given
    there must not make it read the floats of later checks as ints."""
    track, kernel = ring
    x, y, yaw = _on_ring(0.3, 2.3)
    first = Supervisor(kernel, track)
    first.check((int(x), int(y), int(yaw)), 2, 0, 0)                 # ints, then floats
    as_floats = Supervisor(kernel, track)
    as_floats.check((float(int(x)), float(int(y)), float(int(yaw))), 2.0, 0.0, 0.0)
    for action in (0.05, -0.4, 0.4):
        pose = (x + 0.013, y - 0.007, yaw + 0.011)
        assert first.check(pose, 2.0, 0.05, action) == as_floats.check(pose, 2.0, 0.05, action)
    pose32 = tuple(np.float32(v) for v in (x, y, yaw))
    assert first.check(pose32, np.float32(2.0), np.float32(0.05), 0.1) == \
        as_floats.check(tuple(map(float, pose32)), 2.0, float(np.float32(0.05)), 0.1)
    with pytest.raises(TypeError, match="NoneType"):          # not a number: float()'s own words
        first.check((x, y, yaw), None, 0.0, 0.1)
    for bad in ((x, y, math.inf), (math.nan, y, yaw)):       # a pose no localiser gives is refused, not decided on
        with pytest.raises(ValueError, match="finite"):
            first.check(bad, 2.0, 0.0, 0.1)
    with pytest.raises(ValueError, match="finite"):
        first.check((x, y, yaw), 2.0, math.nan, 0.1)


def test_an_unsafe_action_gets_pure_pursuit(ring):
    """Near the outer wall, turned towards it, the agent steers further out: pure pursuit
    (whose prediction is checked) takes over."""
    track, kernel = ring
    sup = Supervisor(kernel, track)
    pose = _on_ring(0.0, 2.55, towards=-0.25)
    assert kernel.contains(*pose, 0.0)
    d = sup.check(pose, 2.0, 0.0, -0.4)
    assert d.intervened and not d.emergency and d.reason == "pure-pursuit"
    assert d.action > 0.1                          # back to the left, towards the centerline


def test_when_pure_pursuit_is_unsafe_the_closest_safe_mode_is_used(ring):
    """With a reference path drawn along the outer wall, pure pursuit itself heads for the
    wall; the supervisor checks it and falls back to a kernel mode."""
    track, kernel = ring
    wall_hugging = track.centerline * (2.95 / 2.3)
    bad = Track(track.name, track.free, track.resolution, track.origin, wall_hugging, track.widths)
    sup = Supervisor(kernel, bad, start_state=False)        # the path starts against the wall
    pose = _on_ring(0.0, 2.55, towards=-0.25)
    d = sup.check(pose, 2.0, 0.0, -0.4)
    assert d.intervened and not d.emergency and d.reason == "mode"
    assert any(abs(d.action - m) < 1e-12 for m in kernel.mode_angles())


def test_outside_the_kernel_is_an_emergency_with_the_best_recovery(ring):
    """Right at the outer wall, turned into it: no state of the kernel.  The supervisor
    flags an emergency and turns away as hard as it can."""
    track, kernel = ring
    sup = Supervisor(kernel, track)
    pose = _on_ring(0.0, 2.75, towards=-0.6)
    assert not kernel.contains(*pose, 0.0)
    d = sup.check(pose, 2.0, 0.0, -0.4)
    assert d.intervened and d.emergency and d.reason == "emergency"
    assert d.action >= 0.3


def test_a_kernel_for_another_map_or_car_is_refused(ring, builtin):
    track, kernel = ring
    with pytest.raises(InputError, match="built for map"):
        Supervisor(kernel, builtin[0])
    from shared.vehicle_model import VehicleParams
    with pytest.raises(InputError, match="vehicle parameters"):
        Supervisor(kernel, track, vehicle=VehicleParams(mu=0.8))


def test_a_broken_action_is_just_unsafe(ring):
    track, kernel = ring
    d = Supervisor(kernel, track).check(_on_ring(0.0, 2.3), 2.0, 0.0, float("nan"))
    assert math.isfinite(d.action)


# ------------------------------------------------------------- adversarial agents
def test_an_agent_that_drives_at_the_wall_is_stopped(builtin):
    """Wheels straight for a minute: without the supervisor the car hits the hairpin
    within seconds; with it, not once."""
    track, kernel = builtin
    alone = drive(SimCar(track), make_driver("straight", track), 600, seed=0)
    assert alone["collisions"] > 0
    supervised = drive(SimCar(track), make_driver("straight", track), 600, seed=0,
                       supervisor=Supervisor(kernel, track))
    assert supervised["collisions"] == 0 and supervised["emergencies"] == 0
    assert supervised["interventions"] > 0 and supervised["laps"] >= 1


@pytest.mark.parametrize("agent", ["random", "bang-bang"])
def test_adversarial_agents_never_crash(builtin, agent):
    """A short version of benchmarks/supervisor_safety.py: the nominal car has no
    emergency, and a car with pose noise and 10 % less grip than the model never crashes."""
    track, kernel = builtin
    sup = Supervisor(kernel, track)
    nominal = drive(SimCar(track), make_driver(agent, track, seed=3), 2000, seed=3, supervisor=sup)
    assert nominal["collisions"] == 0 and nominal["emergencies"] == 0
    faulty = SimCar(track, SimConfig(pose_noise=0.02, friction_scale=0.9))
    result = drive(faulty, make_driver(agent, track, seed=4), 2000, seed=4, supervisor=sup)
    assert result["collisions"] == 0
    assert 0.3 < result["agent_action_fraction"] < 1.0 and result["interventions_per_lap"] > 10


def test_random_starts_anywhere_in_the_kernel_are_safe(builtin):
    track, kernel = builtin
    rng = np.random.default_rng(5)
    result = drive(SimCar(track), make_driver("random", track, seed=5), 1500, seed=5,
                   supervisor=Supervisor(kernel, track), start=lambda: {"pose": kernel.random_pose(rng)})
    assert result["collisions"] == 0


def test_the_fallback_knows_where_the_car_is_after_a_long_safe_stretch(builtin):
    """Pure pursuit's place on the centerline is kept current by every check, not only by
    the ones that fall back: after 20 s of accepted actions an intervention steers for
    the centerline ahead of the car, not for where the last intervention happened."""
    track, kernel = builtin
    sup, follow = Supervisor(kernel, track), make_driver("pure-pursuit", track)
    car = SimCar(track)
    obs, info = car.reset(seed=0)

    def step(steps: int, intervene: bool):
        nonlocal obs, info
        for _ in range(steps):
            state = (info["pose"], info["speed"], info["steering"])
            unsafe = [a for a in (-0.4, 0.4) if copy.copy(sup).check(*state, a).intervened]
            if intervene and unsafe:
                return sup.check(*state, unsafe[0])
            d = sup.check(*state, follow.act(obs, info))
            assert not d.intervened
            obs, _, _, _, info = car.step(d.action)
        return None

    assert step(300, intervene=True) is not None              # an intervention sets the place
    step(200, intervene=False)                                # 20 s of accepted actions
    assert abs(sup.hint - track.progress(*info["pose"][:2])[1]) <= 1     # as of the last check, a step ago
    d = step(300, intervene=True)
    assert d is not None and d.reason == "pure-pursuit"
    assert d.action == pytest.approx(PurePursuit(track).steer(*info["pose"]))


def test_asking_about_an_action_agrees_with_check_and_leaves_the_supervisor_as_it_was(builtin):
    """`accepts` (the learner's labels) answers as `check` would from the same state, and
    the decisions that drive the car are the same whether or not it was asked."""
    track, kernel = builtin
    asked, plain = Supervisor(kernel, track), Supervisor(kernel, track)
    car, driver = SimCar(track), make_driver("random", track, seed=1)
    obs, info = car.reset(seed=1)
    rng = np.random.default_rng(1)
    answers = set()
    for _ in range(300):
        a = driver.act(obs, info)
        twin = copy.copy(asked)                    # the state the next check starts from
        d = asked.check(info["pose"], info["speed"], info["steering"], a)
        assert d == plain.check(info["pose"], info["speed"], info["steering"], a)
        for probe in rng.uniform(-0.4, 0.4, 4):
            yes = asked.accepts(info["pose"], info["speed"], info["steering"], probe)
            assert yes == (not copy.copy(twin).check(info["pose"], info["speed"], info["steering"], probe).intervened)
            answers.add(yes)
        obs, _, _, _, info = car.step(d.action)
    assert answers == {True, False}
    assert not asked.accepts(info["pose"], info["speed"], info["steering"], float("nan"))


def test_progress_gain_favours_the_inside_line_and_stops_where_the_kernel_ends(ring):
    """On a left-hand ring, from the centerline: turning in (left) gains centerline
    progress over pure pursuit's action, turning out loses it, and pure pursuit's own
    action gains nothing; near the outer wall, an action that leaves the kernel has its
    rollout cut short there."""
    track, kernel = ring
    sup = Supervisor(kernel, track)
    pose = _on_ring(0.0, 2.3)
    steer = math.atan(sup.vehicle.wheelbase / 2.3)
    sup.check(pose, 2.0, steer, steer)
    inward, outward, hard_out = sup.progress_gain(pose, 2.0, steer, np.array([steer + 0.1, steer - 0.1, -0.4]), 2.0)
    assert inward > 0 > outward > hard_out
    pp = sup.progress_gain(pose, 2.0, steer, np.array([steer]), 2.0)[0]
    assert abs(pp) < 0.05                                  # close to pure pursuit's own steering
    near_wall = _on_ring(0.0, 2.55, towards=-0.25)         # turned towards the outer wall
    sup.check(near_wall, 2.0, 0.0, 0.0)
    assert not sup.accepts(near_wall, 2.0, 0.0, -0.4)
    cut = sup.progress_gain(near_wall, 2.0, 0.0, np.array([-0.4]), 2.0)[0]
    assert cut < -2.0                                      # stopped at the kernel's edge, not driven on


def test_check_is_fast(builtin):
    """The bar (benchmarks/supervisor_speed.py) is a 20 us median; here, loosely, on a
    shared machine."""
    track, kernel = builtin
    sup = Supervisor(kernel, track, config=SupervisorConfig())
    car, driver = SimCar(track), make_driver("random", track, seed=0)
    obs, info = car.reset(seed=0)
    times = []
    for _ in range(500):
        a = driver.act(obs, info)
        t = time.perf_counter()
        d = sup.check(info["pose"], info["speed"], info["steering"], a)
        times.append(time.perf_counter() - t)
        obs, _, _, _, info = car.step(d.action)
    assert np.median(times) < 100e-6


# ------------------------------------------------------------------- viable sim
def _viable(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=300)


def test_viable_sim_with_the_supervisor(tmp_path, builtin):
    track, kernel = builtin
    yaml_path = export_builtin(tmp_path / "map")
    path = tmp_path / "builtin.kernel"
    save_kernel(kernel, path)
    run = _viable("sim", "--supervisor", str(path), "--policy", "bang-bang", "--steps", "400",
                  "--pose-noise", "0.02", "--friction-scale", "0.9", "--start-in-kernel", "--json")
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    for key in ("interventions", "interventions_per_lap", "emergencies", "agent_action_fraction"):
        assert key in result
    assert result["collisions"] == 0 and result["steps"] == 400
    same = _viable("sim", "--steps", "10", "--supervisor", str(path), "--map", str(yaml_path))   # the exported copy
    assert same.returncode == 0, same.stderr
    other = tmp_path / "other.kernel"
    save_kernel(build_kernel(ring_track(3.0, 1.6)), other)
    for args in (("--supervisor", str(other)),                                        # another map
                 ("--supervisor", str(path), "--speed", "3"),
                 ("--start-in-kernel",),
                 ("--supervisor", str(tmp_path / "missing.kernel"))):
        bad = _viable("sim", "--steps", "10", *args)
        assert bad.returncode == 2, (args, bad.stderr)
        assert len(bad.stderr.strip().splitlines()) == 1 and "error" in bad.stderr
