"""`viable fake-car` and `viable ros2-check` as a user runs them, in separate processes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import realtime_bars
from test_deploy import free_port, make_certs

ROOT = Path(__file__).resolve().parents[1]


def viable(*args, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def fake_car(*args) -> subprocess.Popen:
    """Start `viable fake-car` and return once it listens (its first line on stderr)."""
    p = subprocess.Popen([sys.executable, "-m", "viable", "fake-car", *args, "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    line = p.stderr.readline()
    assert "Ctrl-C to stop" in line, line
    return p


def finish(p: subprocess.Popen) -> dict:
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    return json.loads(out)


@realtime_bars
def test_check_drives_the_fake_car_through_the_deploy_configs(tmp_path, bars):
    """The car's whole path as deployed: TLS-less loopback with the actor's password,
    the bridge's access-control list, CDR both ways."""
    local = free_port()
    assert make_certs(tmp_path, "--car-address", "127.0.0.1", "--local-port", str(local),
                      "--port", str(free_port())).returncode == 0
    car = fake_car("--config", str(tmp_path / "bridge.json5"), "--seconds", "9")
    try:
        r = viable("ros2-check", "--config", str(tmp_path / "car.json5"), "--speed", "2",
                   "--seconds", "5", "--json")
    finally:
        fake = finish(car)
    assert r.returncode == 0, r.stderr
    check = json.loads(r.stdout)
    assert check["healthy"] and check["scan_beams"] == 1080 and check["scan_fov_rad"] == 4.7
    # each stream at its rate (40, 40, 10 Hz): on a busy machine at least half of it,
    # with `bars` (a quiet machine) all but a few messages
    assert check["scan_hz"] > 20 and check["pose_hz"] > 20 and check["drive_hz"] >= 5, check
    if bars:
        assert check["scan_hz"] > 30 and check["pose_hz"] > 30 and check["drive_hz"] >= 10, check
    assert check["rejected"] == {}
    assert fake["collisions"] == 0 and fake["progress_m"] > 2.5 and fake["drive"]["messages"] > 25
    if bars:                                        # 5 s at 2 m/s and 10 Hz
        assert fake["progress_m"] > 5 and fake["drive"]["messages"] > 50, fake


def test_check_without_a_car_reports_unhealthy_and_stays_stopped():
    r = viable("ros2-check", "--connect", f"tcp/127.0.0.1:{free_port()}", "--seconds", "1", "--json")
    # nothing listens there: a client cannot open its session
    assert r.returncode == 2 and "cannot open the session" in r.stderr


def test_check_with_a_namespace(tmp_path):
    port = free_port()
    car = fake_car("--listen", f"tcp/127.0.0.1:{port}", "--namespace", "car1", "--seconds", "4")
    try:
        r = viable("ros2-check", "--connect", f"tcp/127.0.0.1:{port}", "--namespace", "/car1",
                   "--seconds", "2", "--json")
    finally:
        finish(car)
    check = json.loads(r.stdout)
    assert r.returncode == 0 and check["keys"]["scan"] == "car1/scan"
    assert check["pose"] is not None and check["drive_hz"] >= 5     # its 10 Hz: the test above, with `bars`


@pytest.mark.parametrize("args, where", [
    (["ros2-check", "--config", "missing.json5"], "missing.json5: no such file"),
    (["ros2-check"], "--config/--connect"),
    (["ros2-check", "--connect", "tcp/127.0.0.1:1", "--speed", "9"], "--speed"),
    (["fake-car", "--config", "missing.json5"], "missing.json5: no such file"),
    (["fake-car", "--map", "missing.yaml"], "missing.yaml"),
])
def test_bad_input_is_one_line_and_exit_2(args, where):
    r = viable(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and where in lines[0], r.stderr


def test_a_malformed_config_names_the_file(tmp_path):
    bad = tmp_path / "car.json5"
    bad.write_text("{ mode: 'client', bogus: 1 }")
    r = viable("ros2-check", "--config", str(bad))
    assert r.returncode == 2 and str(bad) in r.stderr and "bogus" in r.stderr
    bad.write_text("{ metadata: { viable: { ros2: { scan: 'sc an' } } } }")
    r = viable("ros2-check", "--config", str(bad))
    assert r.returncode == 2 and "metadata.viable.ros2" in r.stderr and "scan" in r.stderr


def test_help():
    for cmd in ("fake-car", "ros2-check"):
        r = viable(cmd, "--help")
        assert r.returncode == 0 and "usage: viable " + cmd in r.stdout


def test_the_car_side_imports_neither_torch_nor_rerun():
    code = ("import sys, vehicle.ros2.platform, vehicle.ros2.fake_car, vehicle.ros2.check, "
            "viable.commands.ros2_check, viable.commands.fake_car; "
            "print(sorted(m for m in ('torch', 'rerun') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr
