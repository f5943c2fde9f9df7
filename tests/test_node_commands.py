"""`viable learner` and `viable actor` as a user runs them: separate processes, config files,
SIGTERM; and the car's whole code path, `viable fake-car` + `viable actor --platform ros2`
+ `viable learner`, training with no collision."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.processes import children, processes_mentioning, still_running, terminate

ROOT = Path(__file__).resolve().parents[1]

# the actor as the car runs it: any import of torch or rerun fails
CAR_PYTHON = [sys.executable, "-c", "import sys; sys.modules.update(torch=None, rerun=None); "
                                    "from viable.cli import main; sys.exit(main())"]


def write_config(path: Path, mode: str, *, listen=(), connect=(), car: str | None = "car1") -> Path:
    viable = {"fleet": "test"} | ({"car": car} if car else {})
    path.write_text(json.dumps({
        "mode": mode, "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}}, "metadata": {"viable": viable}}))
    return path


def start(args: list[str], *, python=(sys.executable,), ready: str = "Ctrl-C to stop") -> subprocess.Popen:
    """Start a command; return once its stderr says it is running."""
    cmd = [*python, *(["-m", "viable"] if len(python) == 1 else []), *args]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    seen = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        seen.append(line)
        if ready in line:
            return p
        if not line and p.poll() is not None:
            break
    p.kill()
    raise AssertionError(f"{args[0]} did not start: {''.join(seen)[-2000:]}")


def finish(p: subprocess.Popen, timeout: float = 30.0) -> dict:
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err[-3000:]
    return json.loads(out)


@pytest.fixture(scope="module")
def kernel_file(tmp_path_factory) -> Path:
    from kernels.file import save_kernel
    from kernels.cache import kernel_for
    from shared.builtin_track import builtin_track

    path = tmp_path_factory.mktemp("kernel") / "builtin.kernel"
    save_kernel(kernel_for(builtin_track()), path)
    return path


@pytest.fixture(scope="module")
def race_kernel_file(tmp_path_factory) -> Path:
    """A small racing kernel of the built-in track, over the default racing range (2-8 m/s:
    the learner's `--race` policies)."""
    from kernels import KernelParams, build_kernel, save_kernel
    from shared.builtin_track import builtin_track

    path = tmp_path_factory.mktemp("kernel") / "builtin-race.kernel"
    save_kernel(build_kernel(builtin_track(), KernelParams.race(cells_per_m=20, headings=32, modes=5)), path)
    return path


def stop_in_time(p: subprocess.Popen, within: float) -> tuple[dict, float]:
    """SIGTERM it; its JSON result (exit 0 asserted) and how long it took to exit."""
    t0 = time.monotonic()
    try:
        out, err = terminate(p, timeout=within + 10)
    except subprocess.TimeoutExpired as e:      # killed: say what it was doing
        err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        pytest.fail(f"still running {within + 10:.0f} s after SIGTERM; its stderr:\n{err[-3000:]}")
    assert p.returncode == 0, err[-3000:]
    return json.loads(out), time.monotonic() - t0


def test_sigterm_stops_learner_and_actor_in_seconds_with_exit_0_and_the_learner_resumes(tmp_path):
    endpoint = f"unixsock-stream/{tmp_path}/car.sock"
    car_cfg = write_config(tmp_path / "car.json5", "peer", listen=[endpoint])
    laptop_cfg = write_config(tmp_path / "laptop.json5", "peer", connect=[endpoint], car=None)
    run_dir = tmp_path / "run"
    learner = start(["learner", "--config", str(laptop_cfg), "--run-dir", str(run_dir),   # recording, as by default
                     "--checkpoint-every", "2", "--json"])
    actor = None
    try:
        actor = start(["actor", "--platform", "sim", "--config", str(car_cfg), "--spool", str(tmp_path / "spool"),
                       "--speedup", "3", "--json"])
        time.sleep(6.0)                                   # driving, until stopped
        helpers = children(learner.pid)                   # the recorder's process
        # in seconds: the actor drains for up to 3 s, then closes (a few s more on a loaded
        # machine); a node that ignored SIGTERM would be killed, and fail on its exit code
        driven, actor_s = stop_in_time(actor, within=15.0)
        first, learner_s = stop_in_time(learner, within=15.0)
    finally:
        for p in (actor, learner):
            if p is not None and p.poll() is None:
                p.kill()
    assert actor_s < 15.0 and learner_s < 15.0, (actor_s, learner_s)
    assert not processes_mentioning(str(tmp_path)), "no process is left behind"
    assert helpers and not still_running(helpers, within=5.0), "the recorder's process ended too"
    assert driven["steps"] > 50 and driven["crashes"] == 0 and driven["unacked_at_exit"] == 0
    assert first["transitions_stored"] == driven["transitions_produced"] == first["by_car"]["car1"]
    assert first["policy_version"] > 0 and driven["policy_swaps"] > 0
    assert (run_dir / "checkpoint.pt").is_file() and (run_dir / "policy.npz").is_file()
    recording = json.loads((run_dir / "recording.json").read_text())     # recorded in a process of its own
    assert recording["handover_dropped"] == 0 and recording["dropped"] == 0 and recording["errors"] == 0
    # telemetry is best-effort (DROP): a loaded machine drops more of it, but the recording keeps coming
    assert recording["by_car"]["car1"]["frames"] > 0.2 * driven["steps"]
    assert recording["interventions"] <= driven["interventions"] and recording["learner_rows"] > 0
    assert (run_dir / "recording.rrd").stat().st_size > 0

    again = start(["learner", "--config", str(laptop_cfg), "--run-dir", str(run_dir), "--no-recording", "--json"],
                  ready="resumed from")
    second, _ = stop_in_time(again, within=5.0)
    assert second["resumed"] and second["transitions_stored"] == first["transitions_stored"]
    assert second["policy_version"] > first["policy_version"], "versions go on from the checkpoint"


@pytest.mark.parametrize("speedup, steps, race", [
    pytest.param(3, 300, False, id="3x"),
    pytest.param(1, 900, False, id="real-time", marks=pytest.mark.slow),
    pytest.param(3, 600, True, id="racing-3x", marks=pytest.mark.slow),
])
def test_actor_on_the_fake_car_trains_with_no_collision(tmp_path, request, speedup, steps, race):
    """The real car's code path: CDR scans and poses through a stand-in bridge, the
    supervisor on the localised pose, /drive back; the actor imports no torch.  Racing:
    the car and the learner with --race, /drive carrying the decided speed."""
    kernel_file = request.getfixturevalue("race_kernel_file" if race else "kernel_file")
    race_flag = ["--race"] if race else []
    endpoint = f"unixsock-stream/{tmp_path}/bridge.sock"
    car_cfg = write_config(tmp_path / "car.json5", "client", connect=[endpoint])
    laptop_cfg = write_config(tmp_path / "laptop.json5", "peer", connect=[endpoint], car=None)
    procs = []
    try:
        fake = start(["fake-car", "--listen", endpoint, "--speedup", str(speedup), "--json"])
        procs.append(fake)
        learner = start(["learner", "--config", str(laptop_cfg), "--run-dir", str(tmp_path / "run"),
                         "--no-recording", "--json", *race_flag])
        procs.append(learner)
        actor = start(["actor", "--platform", "ros2", "--config", str(car_cfg), "--kernel", str(kernel_file),
                       *race_flag,
                       "--steps", str(steps), "--speedup", str(speedup), "--spool", str(tmp_path / "spool"),
                       "--drain", "15", "--json"], python=CAR_PYTHON)   # acks follow a checkpoint: slow under load
        procs.append(actor)
        driven = finish(actor, timeout=steps / 10 / speedup + 60)
        stored, _ = stop_in_time(learner, within=5.0)
        car, _ = stop_in_time(fake, within=5.0)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert driven["steps"] == steps
    assert car["collisions"] == 0 and car["progress_m"] > 0.8 * steps * 0.2
    assert driven["transitions_produced"] == stored["transitions_stored"] == stored["by_car"]["car1"]
    assert driven["unacked_at_exit"] == 0
    assert driven["policy_swaps"] > 0 and driven["policy_version"] > 0, "the learner's weights drove the car"
    assert driven["interventions"] < steps / 2, "it learned (more slowly when the learner gets less CPU)"
    if race:
        assert car["progress_m"] > steps * 0.1 * 2.0, "on average faster than the lowest level, 2 m/s"
    assert driven["ros2"]["rejected"] == {}
    # the watchdog holds the car on a stale scan: a few times on a quiet machine, more on a loaded one
    assert driven["held_steps"] <= steps // 10, driven["held_by_reason"]


@pytest.mark.parametrize("args, where", [
    (["actor", "--platform", "ros2", "--config", "deploy/loopback/car.json5"], "--kernel"),
    (["actor", "--platform", "sim", "--config", "missing.json5"], "missing.json5: no such file"),
    (["actor", "--platform", "sim", "--config", "deploy/loopback/sim-car.json5", "--map", "missing.yaml"],
     "missing.yaml"),
    (["actor", "--platform", "sim", "--config", "deploy/loopback/sim-car.json5", "--speedup", "0"], "--speedup"),
    (["actor", "--platform", "bogus", "--config", "x"], "--platform"),
    (["actor", "--platform", "ros2", "--config", "deploy/loopback/car.json5", "--flow-window", "100"],
     "--flow-window"),
    (["actor", "--platform", "sim", "--config", "deploy/loopback/sim-car.json5", "--flow-window", "-1"],
     "--flow-window"),
    (["learner", "--config", "missing.json5"], "missing.json5: no such file"),
    (["learner"], "--config"),
    (["learner", "--config", "deploy/loopback/laptop.json5", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["learner", "--config", "deploy/loopback/laptop.json5", "--race", "--recipe", "fast"], "--recipe"),
])
def test_bad_input_is_one_line_and_exit_2(args, where):
    r = subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and where in lines[0], r.stderr


@pytest.mark.parametrize("flags, where", [
    (["--race"], "--race"),                                 # a fixed-speed kernel
    (["--race", "--speed", "3"], "--speed"),
    (["--race", "--recipe", "fast"], "--recipe"),
    ([], "--race"),                                         # a racing kernel, no --race
])
def test_the_actors_racing_flags_are_checked(kernel_file, race_kernel_file, flags, where):
    kernel = race_kernel_file if where == "--race" and not flags else kernel_file
    r = subprocess.run([sys.executable, "-m", "viable", "actor", "--platform", "ros2", "--config",
                        "deploy/loopback/car.json5", "--kernel", str(kernel), *flags],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and where in lines[0], r.stderr


def test_a_racing_car_drives_its_policy_under_the_racing_kernel(tmp_path, race_kernel_file):
    """`viable actor --race` on the simulator with no learner: the untrained racing
    policy (the middle of the range) under the racing supervisor, no collision."""
    car_cfg = write_config(tmp_path / "car.json5", "peer", listen=[f"unixsock-stream/{tmp_path}/car.sock"])
    r = subprocess.run([*CAR_PYTHON, "actor", "--platform", "sim", "--config", str(car_cfg), "--race",
                        "--kernel", str(race_kernel_file), "--steps", "60", "--speedup", "4", "--drain", "0",
                        "--spool", str(tmp_path / "spool"), "--json"], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    driven = json.loads(r.stdout)
    assert driven["steps"] == 60 and driven["crashes"] == 0 and driven["emergencies"] == 0
    assert driven["transitions_produced"] > 60, "its racing labels too"


def test_a_kernel_for_another_speed_is_refused(kernel_file):
    r = subprocess.run([sys.executable, "-m", "viable", "actor", "--platform", "ros2", "--config",
                        "deploy/loopback/car.json5", "--kernel", str(kernel_file), "--speed", "3"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "--speed" in r.stderr and "2 m/s" in r.stderr, r.stderr


def test_the_loopback_configs_load():
    from shared.zenoh_session import load_config
    from vehicle.ros2 import Ros2Config

    for name in ("laptop", "car", "sim-car"):
        cfg = load_config(ROOT / "deploy" / "loopback" / f"{name}.json5")
        assert cfg.fleet == "lab"
    assert Ros2Config.from_node_config(load_config(ROOT / "deploy" / "loopback" / "car.json5")).scan_key == "scan"


def test_help():
    for cmd in ("learner", "actor"):
        r = subprocess.run([sys.executable, "-m", "viable", cmd, "--help"], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        assert r.returncode == 0 and f"usage: viable {cmd}" in r.stdout
