"""The supervisor under a racing kernel governs speed as well as steering: a safe
(steering, speed) passes untouched, an unsafe one is replaced by a checked one, the
prediction sweeps the footprint at every physics step, and agents meant to break it
drive the ring at speed without a crash.  A fixed-speed kernel's supervisor is unchanged
(tests/test_supervisor.py) and ignores an action's speed."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from kernels import KernelParams, build_kernel, save_kernel
from shared.builtin_track import builtin_track, export_builtin
from shared.collision import collides_at, map_frame
from shared.track import Track, load_track
from shared.vehicle_model import (SLIP, SPEED, STEER, X, Y, YAW, YAW_RATE, VehicleParams, hold,
                                  hold_until_contact, initial_state)
from vehicle.drivers import make_driver
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.drive import drive
from vehicle.supervisor import Supervisor, SupervisorConfig
from tests.conftest import SMALL_RACE, map_yaml, race_ring

SMALL = SMALL_RACE


@pytest.fixture(scope="module")
def gbr_race():
    """f1_gbr and its default racing kernel."""
    track = load_track(map_yaml("f1_gbr"))
    return track, build_kernel(track, KernelParams.race())


@pytest.fixture(scope="module")
def ring_race():
    """The racing ring and its small racing kernel."""
    track = race_ring()
    return track, build_kernel(track, SMALL)


def _on_line(track, speed):
    """(pose, speed, steering) on the ring's centerline, heading along it, steering its curve."""
    (x0, y0), (x1, y1) = track.centerline[0], track.centerline[1]
    steer = math.atan(VehicleParams().wheelbase / 2.3)
    return (float(x0), float(y0), math.atan2(y1 - y0, x1 - x0)), speed, steer


def test_a_safe_steering_and_speed_pass_untouched(ring_race):
    track, kernel = ring_race
    sup = Supervisor(kernel, track)
    assert sup.racing and sup.speed_range == (2.0, 3.5)
    pose, speed, steer = _on_line(track, 3.0)
    d = sup.check(pose, speed, steer, (steer, 3.0))
    assert (d.reason, d.action, d.speed, d.intervened) == ("safe", steer, 3.0, False)


def test_an_unsafe_speed_is_replaced_by_a_checked_one(ring_race):
    """Above the top level is never safe: the decision is the fallback's or a mode's, at
    a speed the kernel holds; a non-finite action is never let through."""
    track, kernel = ring_race
    sup = Supervisor(kernel, track)
    pose, speed, steer = _on_line(track, 3.0)
    for action in ((steer, 9.0), (math.nan, 3.0), (steer, math.inf)):
        sup.reset()
        d = sup.check(pose, speed, steer, action)
        assert d.intervened and not d.emergency and d.reason in ("pure-pursuit", "mode")
        assert math.isfinite(d.action) and 0.0 <= d.speed <= 3.5
        assert sup.accepts(pose, speed, steer, (d.action, d.speed))       # what it applies, it accepts
    assert list(sup.accepts(pose, speed, steer, [(steer, 3.0), (steer, 9.0), (math.nan, 3.0)])) == \
        [True, False, False]


def test_a_car_well_under_its_level_is_sped_up_to_that_level_not_past_it(ring_race):
    """Speeding up is a level per decision counted from the car's own speed: at 1 m/s,
    looked up at the 2 m/s level, the fallback (the raceline at 3 m/s) may ask for 2 m/s
    only, full throttle for the whole period being no way to steer on less grip; at
    1.8 m/s it has reached the level and may ask for the raceline's 3 m/s."""
    track, kernel = ring_race
    for speed, most in ((1.0, 2.0), (1.8, 3.0)):
        sup = Supervisor(kernel, track)
        pose, _, steer = _on_line(track, speed)
        d = sup.check(pose, speed, steer, (math.nan, 3.0))       # never let through: the fallback decides
        assert d.intervened and not d.emergency and d.speed == most, (speed, d)


def test_a_fixed_speed_supervisor_ignores_the_actions_speed(ring):
    kernel = build_kernel(ring, KernelParams(cells_per_m=20, headings=32, modes=5))
    sup = Supervisor(kernel, ring)
    pose = tuple(float(v) for v in ring.start_pose())
    plain = sup.check(pose, 2.0, 0.0, 0.1)
    sup.reset()
    governed = sup.check(pose, 2.0, 0.0, (0.1, 9.0))
    assert not sup.racing and governed == plain and governed.speed == 2.0
    sup.reset()
    sup.check(pose, 2.0, 0.0, 0.1)
    sup2 = Supervisor(kernel, ring)
    sup2.check(pose, 2.0, 0.0, 0.1)
    # at 2 m/s the predicted yaw rate stands: a gyro's does not change a decision
    assert sup.check(pose, 2.0, 0.0, 0.2, yaw_rate=3.0) == sup2.check(pose, 2.0, 0.0, 0.2)
    assert sup._last_start == sup2._last_start


def test_a_measured_yaw_rate_replaces_the_predicted_one(ring_race):
    """Racing, a gyro's yaw rate is where both models' predictions start: a supervisor
    that carried a wrong yaw rate, told the car's, decides and predicts as one that
    carried the car's own; not told, it predicts another path."""
    track, kernel = ring_race
    pose, speed, steer = _on_line(track, 3.0)
    yaw_rate = speed * math.tan(steer) / VehicleParams().wheelbase       # cornering on the line
    truth, told, wrong = (Supervisor(kernel, track) for _ in range(3))
    truth.reset(yaw_rate_slip=(yaw_rate, 0.0))
    for sup in (told, wrong):
        sup.reset(yaw_rate_slip=(-1.0, 0.0))
    action = (steer, 3.0)
    assert told.check(pose, speed, steer, action, yaw_rate=yaw_rate) == truth.check(pose, speed, steer, action)
    wrong.check(pose, speed, steer, action)
    (_, after_truth), (_, after_told), (_, after_wrong) = (s.predict(pose, speed, steer, action)
                                                           for s in (truth, told, wrong))
    assert after_told == pytest.approx(after_truth, abs=1e-12)
    assert abs(after_wrong[YAW] - after_truth[YAW]) > 0.05


def test_the_prediction_sweeps_the_footprint_every_physics_step():
    """A one-cell wall 8 cm ahead of a car at 8 m/s: the footprint is clear where a 0.1 s
    hold ends (0.8 m on, past the wall), so only a test at every physics step sees it."""
    res = 0.05
    free = np.ones((40, 80), dtype=bool)
    free[:, 30] = False                                     # the wall, x = 1.5-1.55 m
    track = Track("wall", free, res, (0.0, 0.0, 0.0), np.array([[0.2, 1.0], [3.8, 1.0], [3.8, 1.5]]),
                  np.full((3, 2), 0.5))
    p, frame = VehicleParams().array(), map_frame(track, 0.29, 0.155)
    start = initial_state(1.42 - 0.29, 1.0, 0.0, speed=8.0)       # the front at 1.42 m
    plain = start.copy()
    hold(plain, 0.0, 8.0, p, 0.01, 10, 0)
    assert plain[X] > 1.55 + 0.29 and not collides_at(track.distance, res, frame, plain[X], 1.0, 0.0)
    swept = start.copy()
    assert not hold_until_contact(swept, 0.0, 8.0, p, 0.01, 10, 0, track.distance, res, frame)
    assert swept[X] < 1.55 and swept[SPEED] > 7.0


@pytest.mark.parametrize("agent", ["random", "bang-bang", "full-speed"])
def test_agents_meant_to_break_it_never_crash_at_speed(ring_race, agent):
    """Uniform steering and speed, full lock at top speed, top speed and random steering:
    on the nominal car no collision and no emergency, and the car does drive faster than
    the lowest level."""
    track, kernel = ring_race
    sup = Supervisor(kernel, track)
    car = SimCar(track, SimConfig(speed=2.0))
    result = drive(car, make_driver(agent, track, seed=3, speeds=sup.speed_range), 1500, seed=3, supervisor=sup)
    assert result["collisions"] == 0 and result["emergencies"] == 0, result
    assert result["mean_speed_mps"] > 2.2 and result["laps"] >= 2



# Two of the nominal car's emergencies in benchmarks/race_safety.py on f1_gbr (the car at
# 7.5-7.9 m/s into turn 1, inside the kernel one checked period after the last safe plan
# ran out): (pose, speed, steering, (yaw rate, slip) carried, the action, the fallback's
# place).  The first has a mode only on the model's own tyres, not on the slipperier
# ones too; the second only one a level faster than the raceline's speed there.
_GBR_EDGE = [
    ((30.854571501576554, 7.925726327004583, 578.7432064562381), 7.524076221552431, -0.04999999999999999,
     (-0.5512753210331938, 0.03790693431891594), (-0.3936286414415493, 6.02238345674079), 168),
    ((25.42602879148699, 15.143164192574424, 664.2234317754203), 7.827902074341261, 0.01845792969620334,
     (0.33201904145244393, -0.027486509868498682), (-0.31566352870514375, 8.0), 498),
]


def test_at_the_kernels_edge_a_mode_is_found_not_an_emergency(gbr_race):
    """Where no mode no faster than the fallback is safe by both tyres, a faster one (a
    level up at most) is tried, then one safe by the model alone: what the kernel promises,
    so the nominal car has no emergency.  The mode chosen is clear of the walls for the
    0.2 s and ends in the kernel by the model."""
    track, kernel = gbr_race
    sup = Supervisor(kernel, track)
    p, frame = VehicleParams().array(), map_frame(track, 0.29, 0.155)
    decisions = []
    for pose, speed, steering, (yaw_rate, slip), action, hint in _GBR_EDGE:
        sup.reset(yaw_rate_slip=(yaw_rate, slip))
        sup.hint = hint
        d = sup.check(pose, speed, steering, action)
        assert d.reason == "mode" and not d.emergency, d
        s = initial_state(*pose, speed=speed, steer=steering)
        s[YAW_RATE], s[SLIP] = yaw_rate, slip
        assert hold_until_contact(s, d.action, d.speed, p, 0.01, 20, 0, track.distance, track.resolution, frame)
        assert kernel.contains(s[X], s[Y], s[YAW], s[STEER], s[SPEED])
        decisions.append(d)
    assert decisions[1].speed == 8.0        # the raceline's speed there is 7.83 m/s


def test_the_raceline_is_let_through_on_its_braking_way_on(gbr_race):
    """An action near the fallback's steering whose 0.2 s does not end in the kernel passes
    when the braking way on after it does reach the kernel: the raceline agent on f1_gbr
    (8 m/s on its straights) is intervened on less than half as often as with the 0.2 s
    end alone, with no collision and no emergency (a car let through on its way on finds
    that way on as a fallback at the next decision).  `accepts` (the learner's labels)
    answers as `check` did, way on included."""
    track, kernel = gbr_race
    counts = {}
    for way_on in (True, False):
        sup = Supervisor(kernel, track, config=SupervisorConfig(braking_way=way_on))
        car, driver = SimCar(track, SimConfig(speed=2.0)), make_driver("raceline", track)
        obs, info = car.reset(seed=0)
        sup.reset()
        interventions = emergencies = 0
        for _ in range(600):
            action = (driver.act(obs, info), driver.speed(info))
            d = sup.check(info["pose"], info["speed"], info["steering"], action, info["yaw_rate"])
            assert sup.accepts(info["pose"], info["speed"], info["steering"], action) == (not d.intervened)
            interventions += d.intervened
            emergencies += d.emergency
            obs, _, crashed, _, info = car.step(d.action, speed=d.speed)
            assert not crashed
        assert emergencies == 0
        counts[way_on] = interventions
    assert counts[True] < counts[False] / 2, counts


def test_on_a_slipperier_floor_than_the_model_the_car_does_not_crash():
    """Tyres with 10 % less friction than the model: full throttle or full braking then
    leaves them nothing to steer with, and the car slides where the model corners.  With
    each model carrying its own yaw rate and slip, a slide building over several periods
    is seen before it is a crash: top speed and random steering on the built-in track, no
    collision and no emergency (the supervisor before crashed twice in each run)."""
    track = builtin_track()
    kernel = build_kernel(track, KernelParams.race())
    for seed in (0, 3):
        sup = Supervisor(kernel, track)
        car = SimCar(track, SimConfig(speed=2.0, friction_scale=0.9))
        result = drive(car, make_driver("full-speed", track, seed=seed, speeds=sup.speed_range), 2000, seed=seed,
                       supervisor=sup)
        assert result["collisions"] == 0 and result["emergencies"] == 0, result


def _viable(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=300)


def test_viable_sim_under_a_racing_kernel(tmp_path):
    """`viable sim --supervisor K` with a racing kernel: the agents drive its speed range,
    the raceline agent its profile, and the JSON reports the mean speed."""
    track = builtin_track()
    kernel = tmp_path / "race.kernel"
    save_kernel(build_kernel(track, SMALL), kernel)
    race = tmp_path / "race.csv"
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track.centerline, axis=0).T))])
    np.savetxt(race, np.column_stack([s, track.centerline, np.zeros((len(s), 2)), np.full(len(s), 3.0)]),
               delimiter=",")
    yaml_path = export_builtin(tmp_path / "map")
    for policy in ("full-speed", "raceline"):
        run = _viable("sim", "--map", str(yaml_path), "--raceline", str(race), "--supervisor", str(kernel),
                      "--policy", policy, "--steps", "600", "--json")
        assert run.returncode == 0, run.stderr
        result = json.loads(run.stdout)
        assert result["collisions"] == 0 and result["emergencies"] == 0, result
        assert 2.0 < result["mean_speed_mps"] <= 3.5 and result["stalls"] == 0
