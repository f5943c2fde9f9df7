"""The simulated car end to end, and `viable sim`."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from shared.builtin_track import builtin_track, export_builtin
from shared.track import load_track
from shared.vehicle_model import X, Y, YAW, YAW_RATE
from vehicle.drivers import make_driver
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.drive import drive
from tests.conftest import PAPER_MAPS, map_yaml


def test_observation_is_20_beams_in_unit_range():
    car = SimCar(builtin_track())
    obs, info = car.reset(seed=0)
    assert obs.shape == (20,) and obs.dtype == np.float32
    assert (obs >= 0).all() and (obs <= 1).all()
    assert car.scan.shape == (1080,)
    # beams ahead see farther on the start straight than beams to the side
    assert obs[9:11].mean() > obs[[0, -1]].mean()


def test_pure_pursuit_laps_the_builtin_track_at_2_m_s():
    track = builtin_track()
    result = drive(SimCar(track), make_driver("pure-pursuit", track), 2000, seed=0)
    assert result["collisions"] == 0 and result["laps"] >= 4
    # pure pursuit cuts corners a little: lap time within 6% of length / speed
    assert result["mean_lap_time_s"] == pytest.approx(track.length / 2.0, rel=0.06)


@pytest.mark.parametrize("name", PAPER_MAPS)
def test_pure_pursuit_laps_the_paper_maps(name):
    track = load_track(map_yaml(name))
    steps = int(1.1 * track.length / 0.2)        # a little over one lap
    result = drive(SimCar(track), make_driver("pure-pursuit", track), steps, seed=0)
    assert result["collisions"] == 0 and result["laps"] == 1
    assert result["lap_times_s"][0] == pytest.approx(track.length / 2.0, rel=0.06)


# minimum-time lap of each map's raceline speed profile, s (the maps' README)
PROFILE_LAP = {"f1_aut": 19.95, "f1_esp": 44.89, "f1_gbr": 36.13, "f1_mco": 32.82}


@pytest.mark.parametrize("name", PAPER_MAPS)
def test_the_raceline_driver_laps_near_the_profile_at_its_own_speed(name):
    """Pure pursuit on the raceline at its speed profile: no collision, and once on the
    line (the first lap starts from the centerline) each lap within 5 % of the profile's."""
    track = load_track(map_yaml(name))
    steps = int(2.4 * PROFILE_LAP[name] / 0.1)
    result = drive(SimCar(track), make_driver("raceline", track), steps, seed=0)
    assert result["collisions"] == 0 and result["laps"] == 2
    assert result["lap_times_s"][1] == pytest.approx(PROFILE_LAP[name], rel=0.05)
    assert result["mean_speed_mps"] > 4.0


def test_a_fixed_speed_driver_reports_its_speed_and_the_laps_it_drove():
    track = builtin_track()
    result = drive(SimCar(track), make_driver("pure-pursuit", track), 400, seed=0)
    assert result["mean_speed_mps"] == pytest.approx(2.0)


def test_the_breaking_agents_drive_a_speed_range_when_given_one():
    """random: uniform speeds in the range; bang-bang and full-speed: its top; without a
    range, all three leave the car at its constant speed (random's steering sequence as
    before, so the 2 m/s safety figures stand)."""
    track = builtin_track()
    info = {"pose": track.start_pose(), "speed": 2.0}
    rand = make_driver("random", track, seed=0, speeds=(2.0, 8.0))
    speeds = [rand.speed(info) for _ in range(200)]
    assert 2.0 <= min(speeds) < 2.5 and 7.5 < max(speeds) <= 8.0
    assert make_driver("bang-bang", track, seed=0, speeds=(2.0, 8.0)).speed(info) == 8.0
    assert make_driver("full-speed", track, seed=0, speeds=(2.0, 8.0)).speed(info) == 8.0
    for name in ("random", "bang-bang", "full-speed"):
        assert make_driver(name, track, seed=0).speed(info) is None
    plain, ranged = make_driver("random", track, seed=4), make_driver("full-speed", track, seed=4)
    assert [plain.act(None, info) for _ in range(5)] == [ranged.act(None, info) for _ in range(5)]


def test_viable_sim_refuses_a_raceline_it_cannot_drive(tmp_path):
    """The built-in track has no raceline; a fixed-speed kernel cannot govern the
    raceline's speeds: one line each, exit 2."""
    no_raceline = _viable("sim", "--policy", "raceline", "--steps", "5")
    assert no_raceline.returncode == 2 and "builtin" in no_raceline.stderr and "raceline" in no_raceline.stderr
    assert len(no_raceline.stderr.strip().splitlines()) == 1
    from kernels import KernelParams, build_kernel, save_kernel

    kernel = tmp_path / "k.kernel"
    save_kernel(build_kernel(track := builtin_track(), KernelParams(cells_per_m=20, headings=32, modes=5)), kernel)
    race = tmp_path / "race.csv"
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track.centerline, axis=0).T))])
    np.savetxt(race, np.column_stack([s, track.centerline, np.zeros((len(s), 2)), np.full(len(s), 2.0)]),
               delimiter=",")
    yaml_path = export_builtin(tmp_path / "map")
    governed = _viable("sim", "--map", str(yaml_path), "--raceline", str(race), "--policy", "raceline",
                       "--supervisor", str(kernel), "--steps", "5")
    assert governed.returncode == 2 and "--policy raceline" in governed.stderr, governed.stderr
    assert len(governed.stderr.strip().splitlines()) == 1


def test_straight_collides_and_resets_to_the_start():
    track = builtin_track()
    car = SimCar(track)
    obs, info = car.reset(seed=0)
    for _ in range(200):
        obs, reward, terminated, truncated, info = car.step(0.0)
        if terminated:
            break
    assert terminated and info["collision"] and reward == -1.0
    result = drive(SimCar(track), make_driver("straight", track), 300, seed=0)
    assert result["collisions"] >= 2


def test_reset_options_and_seeded_determinism():
    track = builtin_track()
    car = SimCar(track, SimConfig(pose_noise=0.02))
    obs, info = car.reset(seed=3, options={"pose": (5.0, 0.1, 0.05), "speed": 1.0})
    assert info["true_pose"] == (5.0, 0.1, 0.05) and info["speed"] == 1.0
    a = [car.step(0.1)[0] for _ in range(5)]
    car.reset(seed=3, options={"pose": (5.0, 0.1, 0.05), "speed": 1.0})
    b = [car.step(0.1)[0] for _ in range(5)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert info["pose"] != info["true_pose"], "pose noise reaches the reported pose"


def test_steering_delay_holds_the_old_command():
    track = builtin_track()
    car = SimCar(track, SimConfig(steer_delay=10))
    car.reset(seed=0)
    _, _, _, _, info = car.step(0.3)
    assert info["steering"] == 0.0          # the command has not reached the servo yet
    _, _, _, _, info = car.step(0.3)
    assert info["steering"] > 0.25


def test_pose_latency_reports_the_pose_of_that_many_physics_steps_ago():
    track = builtin_track()
    late = SimCar(track, SimConfig(pose_latency=0.1))        # one agent step
    now = SimCar(track)
    driver = make_driver("pure-pursuit", track)             # on the track: no crash cuts a step short
    _, info = late.reset(seed=0)
    obs, now_info = now.reset(seed=0)
    assert info["pose"] == info["true_pose"], "before the first step the car is where it starts"
    truth, rates = [now.true_pose()], [now_info["yaw_rate"]]
    for _ in range(50):
        action = driver.act(obs, now_info)
        _, _, _, _, info = late.step(action)
        obs, _, _, _, now_info = now.step(action)
        truth.append(now_info["true_pose"])
        rates.append(now_info["yaw_rate"])
        assert now_info["yaw_rate"] == now.state[YAW_RATE], "without latency or noise the gyro reads the car's"
        assert info["true_pose"] == truth[-1], "latency changes what is reported, not the car"
        assert info["pose"] == truth[-2]
        assert info["yaw_rate"] == rates[-2], "the yaw rate is as old as the pose"
    assert max(map(abs, rates)) > 0.05, "the car turned"
    # between physics steps the pose is interpolated: 0.034 s on a straight at 2 m/s is 6.8 cm behind
    car = SimCar(track, SimConfig(pose_latency=0.034))
    _, info = car.reset(seed=0, options={"pose": (0.0, 0.0, 0.0)})
    for _ in range(3):
        _, _, _, _, info = car.step(0.0)
    assert info["true_pose"][0] - info["pose"][0] == pytest.approx(0.068, abs=1e-9)


def test_a_latency_between_physics_steps_reports_the_pose_between_them():
    """25 ms at 0.01 s steps: halfway between the poses 20 and 30 ms old (the heading and
    the gyro's yaw rate too), not either of them."""
    track = builtin_track()
    late = SimCar(track, SimConfig(pose_latency=0.025, speed=1.0))
    start = (0.0, 0.0, math.pi - 0.02)                       # turning left, on through +pi
    late.reset(seed=0, options={"pose": start, "steering": 0.3})
    trace = []
    for _ in range(2):
        late.step(0.3)
        trace.extend(late._trace[:late.config.substeps].copy())
    x, y, yaw = late.measured_pose()
    a, b = trace[-4], trace[-3]                             # the true states 30 and 20 ms ago
    assert (x, y) == pytest.approx(((a[X] + b[X]) / 2, (a[Y] + b[Y]) / 2), abs=1e-12)
    assert math.remainder(b[YAW] - a[YAW], math.tau) > 0.005, "the car turns between the two"
    assert math.remainder(yaw - a[YAW], math.tau) == pytest.approx(math.remainder(b[YAW] - a[YAW], math.tau) / 2)
    assert late.measured_yaw_rate() == pytest.approx((a[YAW_RATE] + b[YAW_RATE]) / 2)


@pytest.mark.parametrize("field, value", [
    ("pose_latency", -0.01), ("pose_latency", float("nan")), ("pose_latency", 1.5),
    ("steer_delay", -1), ("steer_delay", 2.5), ("steer_delay", 101),
    ("yaw_rate_noise", -0.1), ("yaw_rate_noise", float("inf")),
])
def test_bad_fault_knobs_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})


def test_yaw_rate_noise_is_gaussian_about_the_true_yaw_rate():
    track = builtin_track()
    car, driver = SimCar(track, SimConfig(yaw_rate_noise=0.05)), make_driver("pure-pursuit", track)
    obs, info = car.reset(seed=3)
    errors = []
    for _ in range(400):
        obs, _, crashed, _, info = car.step(driver.act(obs, info))
        assert not crashed
        errors.append(info["yaw_rate"] - car.state[YAW_RATE])
    assert abs(np.mean(errors)) < 0.01 and np.std(errors) == pytest.approx(0.05, rel=0.15)


def _viable(*args):
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=120)


def test_viable_sim_json():
    out = _viable("sim", "--policy", "pure-pursuit", "--steps", "800", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for key in ("map", "policy", "steps", "collisions", "laps", "lap_times_s", "progress_m"):
        assert key in result
    assert result["map"] == "builtin" and result["collisions"] == 0 and result["laps"] >= 2


def test_viable_sim_with_a_late_pose_and_a_slow_servo():
    out = _viable("sim", "--policy", "pure-pursuit", "--steps", "300", "--pose-latency", "0.05",
                  "--steer-delay", "2", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["faults"]["pose_latency"] == 0.05 and result["faults"]["steer_delay"] == 2
    assert result["collisions"] == 0 and result["progress_m"] > 50


def test_viable_sim_straight_says_it_collided():
    out = _viable("sim", "--policy", "straight", "--steps", "300")
    assert out.returncode == 0 and "collisions" in out.stdout
    assert " 0 collisions" not in out.stdout


@pytest.mark.parametrize("args, needle", [
    (["--map", "/no/such/map.yaml"], "/no/such/map.yaml: map file not found"),
    (["--steps", "0"], "must be > 0"),
    (["--policy", "teleport"], "invalid choice"),
    (["--pose-latency", "-0.1"], "argument --pose-latency: must be a finite number in [0, 1] s, got -0.1"),
    (["--pose-latency", "inf"], "argument --pose-latency: must be a finite number"),
    (["--pose-latency", "2"], "argument --pose-latency: must be a finite number in [0, 1] s, got 2"),
    (["--steer-delay", "-1"], "argument --steer-delay: must be a whole number in [0, 100] physics steps"),
    (["--steer-delay", "0.5"], "argument --steer-delay: must be a whole number"),
    (["--steer-delay", "1000"], "argument --steer-delay: must be a whole number in [0, 100]"),
])
def test_viable_sim_bad_input_exits_2_with_one_line(args, needle):
    out = _viable("sim", *args)
    assert out.returncode == 2
    assert needle in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_bad_map_file_is_one_line(tmp_path):
    (tmp_path / "m.yaml").write_text("image: m.png\norigin: [0, 0, 0]\n")
    out = _viable("sim", "--map", str(tmp_path / "m.yaml"))
    assert out.returncode == 2
    assert out.stderr.strip() == f"viable sim: error: {tmp_path / 'm.yaml'}: missing 'resolution'"
