"""Session set-up: explicit configs, config files with one-line errors, clean close."""

import json
import signal
import subprocess
import sys
import textwrap
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from shared.errors import InputError
from shared.zenoh_session import load_config, make_config, open_session, session

from tests.processes import terminate
from wire_util import endpoint, wait_until

ROOT = Path(__file__).resolve().parents[1]


def test_make_config_is_explicit():
    c = make_config(mode="client", connect=["tcp/127.0.0.1:7447"], lease_ms=3000)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(make_config(shared_memory=True).get_json("transport/shared_memory/enabled")) is True
    with pytest.raises(InputError, match="mode"):
        make_config(mode="perr")
    with pytest.raises(InputError, match="lease_ms"):
        make_config(lease_ms=0)


def test_config_file_carries_viable_settings_in_metadata(tmp_path):
    path = tmp_path / "car.json5"
    path.write_text(textwrap.dedent(f"""\
        // the car's config
        {{
          metadata: {{ viable: {{ fleet: "lab", car: "car7" }} }},
          mode: "peer",
          listen: {{ endpoints: ["{endpoint(tmp_path)}"] }},
          transport: {{ shared_memory: {{ enabled: false }} }},
        }}
        """))
    cfg = load_config(path)
    assert (cfg.fleet, cfg.car, cfg.path) == ("lab", "car7", str(path))
    assert cfg.car_keys.experience == "viable/lab/car7/experience"
    assert cfg.fleet_keys.all_experience == "viable/lab/*/experience"
    assert json.loads(cfg.zenoh.get_json("scouting/multicast/enabled")) is False   # off unless turned on
    with session(cfg) as s:
        assert not s.is_closed()
    assert s.is_closed()
    plain = tmp_path / "plain.json5"
    plain.write_text('{mode: "peer", scouting: {multicast: {enabled: true}}}')
    c = load_config(plain)
    assert (c.fleet, c.car) == ("local", "car0")
    assert json.loads(c.zenoh.get_json("scouting/multicast/enabled")) is True     # as written


@pytest.mark.parametrize("text, says", [
    ("{mode: peer}", "line 1, column 8"),
    ('{mode: "peer", lissen: {}}', "unknown field `lissen`"),
    ('{listen: {endpoints: "tcp/1"}}', "expected list of endpoints"),
    ('{mode: "perr"}', "unknown variant `perr`"),
    ('{metadata: {viable: {car: "a/*"}}}', "metadata.viable.car"),
    ('{metadata: {viable: {cars: "x"}}}', "unknown setting"),
    ('{metadata: {viable: 3}}', "metadata.viable"),
    ("", "the file is empty"),
    ('{mode: "peer", scouting: {multicast: {enabled: ', "3 bracket(s) still open: truncated?"),
    ('{mode: "peer", metadata: {viable: {fleet: "lab"', "truncated?"),
    ('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:7447?prio=1-5"', "column 38: expected"),  # not cut at "="
])
def test_malformed_config_is_one_line_naming_the_file(tmp_path, text, says):
    path = tmp_path / "bad.json5"
    path.write_text(text)
    with pytest.raises(InputError) as e:
        load_config(path)
    message = str(e.value)
    assert str(path) in message and says in message and "\n" not in message
    assert ".rs:" not in message                            # no Rust source locations


def test_missing_config_file(tmp_path):
    with pytest.raises(InputError, match="absent.json5: no such file"):
        load_config(tmp_path / "absent.json5")


def test_client_without_router_is_an_input_error():
    with pytest.raises(InputError, match="cannot open a Zenoh session"):
        open_session(make_config(mode="client", connect=["tcp/127.0.0.1:9"]))


@contextmanager
def node_script(script: str, *args: str):
    """Run `script` as a node (a Python process of its own) until it prints "ready";
    killed on the way out if it is still running."""
    proc = subprocess.Popen([sys.executable, "-c", script, *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


NODE = textwrap.dedent("""
    import sys, time
    from shared.zenoh_session import make_config, session, shutdown_on_signals
    stop = shutdown_on_signals()
    with session(make_config(listen=[sys.argv[1]])) as s:
        sub = s.declare_subscriber("viable/**", lambda sample: None)      # a callback thread
        q = s.declare_queryable("viable/q", lambda query: query.drop())
        print("ready", flush=True)
        while not stop.is_set():
            time.sleep(0.05)
    print("closed", flush=True)
""")


def test_node_closes_its_session_and_exits_on_sigterm(tmp_path):
    with node_script(NODE, endpoint(tmp_path)) as proc, \
            zenoh.open(make_config(connect=[endpoint(tmp_path)])) as peer:
        wait_until(lambda: peer.info.peers_zid(), what="the node")
        start = time.monotonic()
        out, err = terminate(proc, timeout=10)
        assert proc.returncode == 0, err
        assert out.strip() == "closed" and time.monotonic() - start < 5


STUCK_NODE = textwrap.dedent("""
    import time
    import shared.zenoh_session as z
    z.STUCK_REPORT_S = 0.5
    stop = z.shutdown_on_signals()
    print("ready", flush=True)
    stop.wait()

    def close_that_hangs():
        time.sleep(3.0)

    close_that_hangs()
    print("closed", flush=True)
""")


def test_a_node_whose_shutdown_hangs_prints_where_its_threads_are():
    with node_script(STUCK_NODE) as proc:
        out, err = terminate(proc, timeout=20)
        assert proc.returncode == 0 and out.strip() == "closed", err
        assert "most recent call first" in err and "close_that_hangs" in err, err


HUNG_NODE = textwrap.dedent("""
    import threading
    import shared.zenoh_session as z
    z.STUCK_REPORT_S = 60.0
    z.shutdown_on_signals()
    print("ready", flush=True)

    def a_call_that_never_returns():
        threading.Event().wait()

    a_call_that_never_returns()
""")


def test_a_node_that_never_stops_prints_where_its_threads_are_before_it_is_killed():
    with node_script(HUNG_NODE) as proc:
        with pytest.raises(subprocess.TimeoutExpired) as e:
            terminate(proc, timeout=1.0)            # SIGTERM, then STACKS_SIGNAL, then SIGKILL
        assert proc.returncode == -signal.SIGKILL
        assert "a_call_that_never_returns" in e.value.stderr, e.value.stderr


LOCKED_WHEN_SIGNALLED = textwrap.dedent("""
    import os, signal
    from shared.zenoh_session import shutdown_on_signals
    stop = shutdown_on_signals()
    with stop._cond:            # the lock stop.wait() holds between its checks (a node's main loop)
        os.kill(os.getpid(), signal.SIGTERM)    # the handler runs here, on this thread, the lock held
        landed = True           # (a bytecode to run the handler before)
    print("stopped" if stop.is_set() and stop.wait(0) else "running", flush=True)
""")


def test_a_signal_that_lands_inside_the_stop_events_wait_still_stops_the_node():
    """The handler runs between two bytecodes of the main thread, which may be inside
    `stop.wait()` holding the event's lock: setting a plain `threading.Event` there waits
    for that lock for ever (a learner that never stopped after SIGTERM)."""
    done = subprocess.run([sys.executable, "-c", LOCKED_WHEN_SIGNALLED], cwd=ROOT, capture_output=True, text=True,
                          timeout=20)                 # (a node that deadlocks is killed at the timeout)
    assert done.returncode == 0 and done.stdout.strip() == "stopped", done.stderr


def test_the_stuck_report_never_raises_where_stderr_is_no_file(monkeypatch):
    import faulthandler
    import io

    from shared.zenoh_session import report_if_stuck

    try:
        for stderr in (io.StringIO(), None):     # an embedding's stand-in, or none at all
            monkeypatch.setattr(sys, "stderr", stderr)
            report_if_stuck(60.0)
        monkeypatch.setattr(sys, "__stderr__", None)
        report_if_stuck(60.0)
    finally:
        faulthandler.cancel_dump_traceback_later()
