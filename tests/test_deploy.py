"""The deploy configs, as make-certs.sh writes them: TLS, passwords, and who may send what.

zenoh-bridge-ros2dds cannot run here, so a Python router session opened from
bridge.json5 stands in for it (the same Zenoh settings; the ROS plugin section is
ignored), and its own subscriber on `drive` stands in for ackermann_mux.  Every denial
is checked against its allowed counterpart, sent at the same time, so a test fails
if nothing gets through at all.
"""

import json
import re
import socket
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "make-certs.sh"
KEY = "viable/lab/car1/"
WINDOW = 0.5      # s to wait for something that must not arrive


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certs(dir: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), "--dir", str(dir), *args],
                          capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def deploy(tmp_path_factory):
    d = tmp_path_factory.mktemp("deploy")
    r = make_certs(d, "--car-address", "127.0.0.1", "--local-port", str(free_port()),
                   "--port", str(free_port()))
    assert r.returncode == 0, r.stderr
    return d


def config(deploy: Path, name: str, **overrides) -> zenoh.Config:
    c = zenoh.Config.from_file(str(deploy / f"{name}.json5"))
    for key, value in overrides.items():
        c.insert_json5(key.replace(".", "/"), json.dumps(value))
    return c


class Inbox:
    """Payloads a session receives on a key."""

    def __init__(self, session: zenoh.Session, key: str):
        self.payloads: list[bytes] = []
        self.sub = session.declare_subscriber(key, lambda s: self.payloads.append(s.payload.to_bytes()))

    def wait_for(self, payload: bytes, timeout: float = 3.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if payload in self.payloads:
                return True
            time.sleep(0.01)
        return False


class Sessions:
    """Opens sessions and closes every one of them, last first."""

    def __init__(self):
        self.opened: list[zenoh.Session] = []

    def open(self, cfg: zenoh.Config) -> zenoh.Session:
        s = zenoh.open(cfg)
        self.opened.append(s)
        return s

    def close(self):
        for s in reversed(self.opened):
            s.close()


@pytest.fixture(scope="module")
def car(deploy):
    """The bridge (router), the actor and the learner, connected as on the car."""
    sessions = Sessions()
    try:
        bridge = sessions.open(config(deploy, "bridge"))
        actor = sessions.open(config(deploy, "car"))
        learner = sessions.open(config(deploy, "laptop"))
        net = {"bridge": bridge, "actor": actor, "learner": learner,
               "drive": Inbox(bridge, "drive"),                       # ackermann_mux
               "policy": Inbox(actor, KEY + "policy"),
               "ack": Inbox(actor, KEY + "ack"),
               "telemetry": Inbox(learner, "viable/lab/*/telemetry"),
               "experience": Inbox(learner, "viable/lab/*/experience")}
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not (
                list(actor.info.routers_zid()) and list(learner.info.routers_zid())):
            time.sleep(0.05)
        time.sleep(0.3)       # let the subscriptions reach the router
        yield net
    finally:
        sessions.close()


@pytest.fixture
def extra():
    sessions = Sessions()
    try:
        yield sessions
    finally:
        sessions.close()


_count = 0


def tag(name: str) -> bytes:
    """A payload no other test sends."""
    global _count
    _count += 1
    return f"{name}-{_count}".encode()


# ------------------------------------------------------------------ the script
def test_the_script_makes_a_ca_certificates_passwords_and_configs(deploy):
    sec = deploy / "secrets"
    r = subprocess.run(["openssl", "verify", "-CAfile", sec / "ca" / "ca.pem",
                        sec / "car" / "car.pem", sec / "laptop" / "laptop.pem"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = subprocess.run(["openssl", "x509", "-in", sec / "car" / "car.pem", "-noout", "-text"],
                          capture_output=True, text=True).stdout
    assert "CN = car1" in text and "IP Address:127.0.0.1" in text and "DNS:car1" in text
    users = (sec / "car" / "usrpwd.txt").read_text().split()
    assert [u.split(":")[0] for u in users] == ["actor", "learner"]
    assert all(len(u.split(":")[1]) == 48 for u in users)
    for name in ("bridge", "car", "laptop"):
        text = (deploy / f"{name}.json5").read_text()
        assert "@" not in text, f"{name}.json5 has an unfilled placeholder"
        zenoh.Config.from_file(str(deploy / f"{name}.json5"))
    assert (sec / "car" / "car.key").stat().st_mode & 0o077 == 0
    assert users[0].split(":")[1] in (deploy / "car.json5").read_text()
    assert users[0].split(":")[1] not in (deploy / "laptop.json5").read_text()


def test_the_script_refuses_to_overwrite_secrets_and_bad_options(deploy, tmp_path):
    r = make_certs(deploy, "--car-address", "127.0.0.1")
    assert r.returncode == 2 and "--force" in r.stderr
    r = make_certs(tmp_path)
    assert r.returncode == 2 and "--car-address" in r.stderr
    r = make_certs(tmp_path, "--car-address", "10.0.0.2", "--car", "car/1")
    assert r.returncode == 2


def test_the_committed_templates_hold_no_secrets():
    templates = SCRIPT.parent / "templates"
    assert '"@ACTOR_PASSWORD@"' in (templates / "car.json5").read_text()
    assert '"@LEARNER_PASSWORD@"' in (templates / "laptop.json5").read_text()
    for path in templates.glob("*.json5"):
        assert not re.search(r"[0-9a-f]{24}", path.read_text()), path.name


def test_a_namespace_moves_the_ros_keys_everywhere(tmp_path):
    from shared.zenoh_session import load_config
    from vehicle.ros2.config import Ros2Config

    assert make_certs(tmp_path, "--car-address", "car1.local", "--namespace", "car1").returncode == 0
    bridge = (tmp_path / "bridge.json5").read_text()
    assert 'namespace: "/car1"' in bridge and '"car1/drive"' in bridge and '"car1/scan"' in bridge
    ros = Ros2Config.from_node_config(load_config(tmp_path / "car.json5"))
    assert (ros.scan_key, ros.odom_key, ros.drive_key) == ("car1/scan", "car1/pf/pose/odom", "car1/drive")
    assert "tls/car1.local:7448" in (tmp_path / "laptop.json5").read_text()


# ------------------------------------------------------------------ what is allowed
def test_the_allowed_traffic_flows(car):
    a, l, b = car["actor"], car["learner"], car["bridge"]
    sent = {name: tag(name) for name in ("experience", "telemetry", "policy", "ack", "drive")}
    a.put(KEY + "experience", sent["experience"])
    a.put(KEY + "telemetry", sent["telemetry"])
    a.put("drive", sent["drive"])
    l.put(KEY + "policy", sent["policy"])
    l.put(KEY + "ack", sent["ack"])
    for name, payload in sent.items():
        assert car[name].wait_for(payload), name
    scans = Inbox(a, "scan")
    time.sleep(0.3)
    payload = tag("scan")
    b.put("scan", payload)                                        # the bridge's /scan
    assert scans.wait_for(payload)


def test_queries_and_liveliness_pass(car):
    a, l = car["actor"], car["learner"]

    def reply(body):
        def on_query(q):
            with q:
                q.reply(q.key_expr, body)
        return on_query

    latest = l.declare_queryable(KEY + "policy/latest", reply(b"weights"))
    replay = a.declare_queryable(KEY + "experience/replay", reply(b"batch"))
    token = l.liveliness().declare_token(KEY + "alive/learner")
    try:
        time.sleep(0.3)
        got = [r.ok.payload.to_bytes() for r in a.get(KEY + "policy/latest", timeout=2.0) if r.ok]
        assert got == [b"weights"]
        got = [r.ok.payload.to_bytes() for r in l.get(KEY + "experience/replay", timeout=2.0) if r.ok]
        assert got == [b"batch"]
        alive = [r.ok for r in a.liveliness().get(KEY + "alive/learner", timeout=2.0) if r.ok]
        assert len(alive) == 1
    finally:
        token.undeclare()
        replay.undeclare()
        latest.undeclare()


def test_control_and_weights_travel_on_separate_links(car):
    for name in ("actor", "learner"):
        bands = sorted(link.priorities for link in car[name].info.links())
        assert bands == [(1, 5), (6, 7)], name


# ------------------------------------------------------------------ what is denied
def intruder_configs(deploy: Path, tmp_path: Path):
    """Laptop configs that lack one credential each."""
    other = tmp_path / "other"
    assert make_certs(other, "--car-address", "127.0.0.1").returncode == 0
    o = other / "secrets" / "laptop"
    return {
        "wrong password": config(deploy, "laptop", **{"transport.auth.usrpwd.password": "guess"}),
        "no password": config(deploy, "laptop", **{"transport.auth.usrpwd": {}}),
        "no certificate": config(deploy, "laptop", **{"transport.link.tls.connect_certificate": None,
                                                      "transport.link.tls.connect_private_key": None}),
        "another CA's certificate": config(deploy, "laptop", **{
            "transport.link.tls.connect_certificate": str(o / "laptop.pem"),
            "transport.link.tls.connect_private_key": str(o / "laptop.key")}),
    }


def test_a_session_without_its_password_or_certificate_gets_nothing_and_sends_nothing(
        car, deploy, tmp_path, extra):
    intruders = {name: extra.open(cfg) for name, cfg in intruder_configs(deploy, tmp_path).items()}
    listening = {name: Inbox(s, "viable/lab/*/telemetry") for name, s in intruders.items()}
    time.sleep(0.5)
    for name, s in intruders.items():
        assert list(s.info.routers_zid()) == [], f"{name}: got a session"
        s.put(KEY + "policy", name.encode())
        s.put("drive", name.encode())
    telemetry, policy = tag("telemetry"), tag("policy")
    car["actor"].put(KEY + "telemetry", telemetry)
    car["learner"].put(KEY + "policy", policy)
    assert car["telemetry"].wait_for(telemetry) and car["policy"].wait_for(policy)
    time.sleep(WINDOW)
    for name, inbox in listening.items():
        assert inbox.payloads == [], f"{name} received data"
        assert name.encode() not in car["policy"].payloads + car["drive"].payloads, f"{name} published"


def test_the_car_on_its_loopback_needs_the_actor_password(car, deploy, extra):
    s = extra.open(config(deploy, "car", **{"transport.auth.usrpwd.password": "guess"}))
    scans = Inbox(s, "scan")
    time.sleep(0.5)
    s.put("drive", b"no-password")
    car["bridge"].put("scan", b"scan-for-the-actor")
    time.sleep(WINDOW)
    assert list(s.info.routers_zid()) == [] and scans.payloads == []
    assert b"no-password" not in car["drive"].payloads


def test_the_cars_identity_cannot_publish_policy(car, deploy, extra):
    impostor = extra.open(config(deploy, "car"))     # the actor's own password, a second session
    time.sleep(0.5)
    assert list(impostor.info.routers_zid())          # it is connected and authenticated ...
    for key in ("policy", "ack"):
        impostor.put(KEY + key, b"from-the-car")
    legit = tag("policy")
    car["learner"].put(KEY + "policy", legit)
    assert car["policy"].wait_for(legit)
    time.sleep(WINDOW)
    assert b"from-the-car" not in car["policy"].payloads + car["ack"].payloads   # ... yet denied
    experience = tag("experience")
    impostor.put(KEY + "experience", experience)      # what the car may send still goes
    assert car["experience"].wait_for(experience)


def test_the_car_may_send_the_laptop_nothing_but_experience_and_telemetry(car, extra):
    learner = car["learner"]
    others = {key: Inbox(learner, KEY + key) for key in ("ack", "policy/latest", "alive/actor")}
    time.sleep(0.3)
    for key in others:
        car["actor"].put(KEY + key, b"car-sent-" + key.encode())
    experience = tag("experience")
    car["actor"].put(KEY + "experience", experience)
    assert car["experience"].wait_for(experience)
    time.sleep(WINDOW)
    for key, inbox in others.items():
        assert inbox.payloads == [], key


def test_nobody_but_the_actor_publishes_drive(car, deploy, extra):
    # the learner, and the learner's password on the car's loopback (no certificate)
    local = extra.open(config(deploy, "car", **{"transport.auth.usrpwd.user": "learner",
                                                "transport.auth.usrpwd.password": learner_password(deploy)}))
    time.sleep(0.5)
    assert list(local.info.routers_zid())             # authenticated, but not as the actor
    car["learner"].put("drive", b"learner-drive")
    local.put("drive", b"local-learner-drive")
    legit = tag("drive")
    car["actor"].put("drive", legit)
    assert car["drive"].wait_for(legit)
    time.sleep(WINDOW)
    assert b"learner-drive" not in car["drive"].payloads
    assert b"local-learner-drive" not in car["drive"].payloads


def learner_password(deploy: Path) -> str:
    users = dict(line.split(":") for line in (deploy / "secrets" / "car" / "usrpwd.txt").read_text().split())
    return users["learner"]


def test_the_laptop_refuses_a_compromised_cars_policy(deploy, extra):
    """With the car's own access control off, the laptop's still lets only experience
    and telemetry in: a compromised car cannot reach, through the laptop's router, a
    policy subscriber (another car's actor, say)."""
    local, tls = free_port(), free_port()
    extra.open(config(deploy, "bridge", **{"access_control.enabled": False, "listen.endpoints": [
        f"tcp/127.0.0.1:{local}", f"tls/127.0.0.1:{tls}"]}))
    actor = extra.open(config(deploy, "car", **{"connect.endpoints": [f"tcp/127.0.0.1:{local}"]}))
    learner = extra.open(config(deploy, "laptop", **{"connect.endpoints": [f"tls/127.0.0.1:{tls}"]}))
    policy, experience = Inbox(learner, KEY + "policy"), Inbox(learner, "viable/lab/*/experience")
    time.sleep(1.0)
    actor.put(KEY + "policy", b"compromised")
    sent = tag("experience")
    actor.put(KEY + "experience", sent)
    assert experience.wait_for(sent)
    time.sleep(WINDOW)
    assert policy.payloads == []
