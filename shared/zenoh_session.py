"""Zenoh sessions, configured explicitly and closed explicitly.

A node's config is one JSON5 file that is a plain Zenoh config (zenohd and the ROS 2
bridge read the same keys), with viable's own settings in Zenoh's free-form `metadata`
section:

    {
      metadata: { viable: { fleet: "lab", car: "car1", ros2: { namespace: "" } } },
      mode: "peer",
      connect: { endpoints: ["tcp/192.168.1.10:7447"] },
      scouting: { multicast: { enabled: false } },
      transport: { shared_memory: { enabled: false } },
    }

Multicast scouting is turned off unless the file turns it on: it is unreliable over
WiFi, and explicit endpoints are what a car and a laptop should use.

Sessions must be closed, or callback threads keep the interpreter alive at exit; use
`with open_session(cfg) as session:` and, in nodes, `shutdown_on_signals()` so
SIGTERM/SIGINT end the main loop and the `with` closes the session.
"""

from __future__ import annotations

import faulthandler
import json
import re
import signal
import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import zenoh

from shared.errors import InputError
from shared.keys import DEFAULT_CAR, DEFAULT_FLEET, DEFAULT_ROOT, CarKeys, FleetKeys, check_name, check_root

MODES = ("peer", "client", "router")
VIABLE_SETTINGS = {"fleet", "car", "root", "ros2"}


def make_config(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                shared_memory: bool = False, lease_ms: int | None = None,
                multicast_scouting: bool = False, gossip: bool = True) -> zenoh.Config:
    """A Zenoh config built key by key: explicit endpoints, multicast scouting off and
    shared memory off by default (same-host shared memory hides the network path).
    A router scouts for nothing, so it opens at once."""
    if mode not in MODES:
        raise InputError("mode", f"{mode!r} is not one of {', '.join(MODES)}")
    c = zenoh.Config()
    _insert(c, "mode", mode)
    _insert(c, "scouting/multicast/enabled", bool(multicast_scouting))
    _insert(c, "transport/shared_memory/enabled", bool(shared_memory))
    if not gossip:
        _insert(c, "scouting/gossip/enabled", False)
    if mode == "router":
        _insert(c, "scouting/delay", 0)
    if listen:
        _insert(c, "listen/endpoints", list(listen))
    if connect:
        _insert(c, "connect/endpoints", list(connect))
    if lease_ms is not None:
        if lease_ms <= 0:
            raise InputError("lease_ms", f"must be > 0, got {lease_ms}")
        _insert(c, "transport/link/tx/lease", int(lease_ms))
    return c


def _insert(c: zenoh.Config, key: str, value, where: str | None = None) -> None:
    try:
        c.insert_json5(key, json.dumps(value))          # insert_json5 takes JSON5 *text*
    except zenoh.ZError as e:
        raise InputError(where or key, _one_line(e)) from None


@dataclass(frozen=True)
class NodeConfig:
    """A loaded config file: the Zenoh config and viable's settings from `metadata.viable`."""

    zenoh: zenoh.Config
    fleet: str = DEFAULT_FLEET
    car: str = DEFAULT_CAR
    root: str = DEFAULT_ROOT
    path: str = ""
    ros2: dict | None = None      # the car's ROS side (vehicle.ros2.config.Ros2Config fields)

    @property
    def car_keys(self) -> CarKeys:
        return CarKeys(self.fleet, self.car, self.root)

    @property
    def fleet_keys(self) -> FleetKeys:
        return FleetKeys(self.fleet, self.root)


def load_config(path: str | Path) -> NodeConfig:
    """Read a node's JSON5 config file; any problem is one `InputError` naming the file
    (and the line or field where Zenoh says so)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
    if not text.strip():
        raise InputError(path, "the file is empty (a Zenoh JSON5 config, { ... }, was expected)")
    try:
        cfg = zenoh.Config.from_json5(text)
    except zenoh.ZError as e:
        open_brackets = _unclosed(text)
        hint = f" (the file ends with {open_brackets} bracket(s) still open: truncated?)" if open_brackets else ""
        raise InputError(path, _one_line(e) + hint) from None
    settings = _viable_settings(cfg, path)
    if json.loads(cfg.get_json("scouting/multicast/enabled")) is None:
        _insert(cfg, "scouting/multicast/enabled", False, str(path))
    return NodeConfig(cfg, settings.get("fleet", DEFAULT_FLEET), settings.get("car", DEFAULT_CAR),
                      settings.get("root", DEFAULT_ROOT), str(path), settings.get("ros2"))


def _viable_settings(cfg: zenoh.Config, path: Path) -> dict:
    meta = json.loads(cfg.get_json("metadata"))
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise InputError(f"{path}: metadata", "must be an object")
    settings = meta.get("viable", {})
    if not isinstance(settings, dict):
        raise InputError(f"{path}: metadata.viable", "must be an object")
    unknown = set(settings) - VIABLE_SETTINGS
    if unknown:
        raise InputError(f"{path}: metadata.viable", f"unknown setting(s) {sorted(unknown)}; "
                                                     f"known: {sorted(VIABLE_SETTINGS)}")
    for name in ("fleet", "car"):
        if name in settings:
            check_name(settings[name], f"{path}: metadata.viable.{name}")
    if "root" in settings:
        try:
            check_root(settings["root"])
        except InputError as e:
            raise InputError(f"{path}: metadata.viable.root", e.problem) from None
    return settings


def _one_line(error: Exception) -> str:
    """Zenoh's error text without source locations and line art, on one line."""
    text = str(error)
    text = re.sub(r"\s+at /\S+:\d+\.?", "", text)                       # " at /root/.cargo/...rs:86."
    m = re.search(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+)', text)
    if m:
        return f"line {m.group(2)}, column {m.group(3)}: {m.group(1)}".replace('\\"', '"')
    m = re.search(r"-->\s*(\d+):(\d+).*\n\s*=\s*(.*)", text, re.S)         # pest parse errors: "  = expected ..."
    if m:
        return f"line {m.group(1)}, column {m.group(2)}: {' '.join(m.group(3).split())}"
    text = re.sub(r'^Str\("(.*)"\)$', r"\1", text.strip())
    return " ".join(text.split()) or type(error).__name__


def _unclosed(text: str) -> int:
    """How many { and [ a JSON5 text leaves open (strings and comments skipped): more
    than 0 means it was cut short, whatever the parser expected at the cut."""
    depth, i, n = 0, 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":
            i += 1
            while i < n and text[i] != c:
                i += 2 if text[i] == "\\" else 1
        elif text.startswith("//", i):
            i = text.find("\n", i)
            i = n if i < 0 else i
        elif text.startswith("/*", i):
            i = text.find("*/", i + 2)
            i = n if i < 0 else i + 1
        elif c in "{[":
            depth += 1
        elif c in "}]":
            depth -= 1
        i += 1
    return max(depth, 0)


def open_session(config: zenoh.Config | NodeConfig) -> zenoh.Session:
    """Open a session (a context manager: `with open_session(cfg) as s:` closes it).
    A client that finds no router, or an endpoint that cannot be bound, is an
    `InputError` naming the config."""
    where = "zenoh config"
    if isinstance(config, NodeConfig):
        where, config = config.path or where, config.zenoh
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise InputError(where, f"cannot open a Zenoh session: {_one_line(e)}") from None


@contextmanager
def session(config: zenoh.Config | NodeConfig) -> Iterator[zenoh.Session]:
    """Open, yield, and always close."""
    s = open_session(config)
    try:
        yield s
    finally:
        s.close()


# s: a node still running this long after it was asked to stop prints where each of its
# threads is (stderr), so a shutdown that hangs says where instead of only timing out
STUCK_REPORT_S = 20.0


def _on_stderr(arm: Callable[..., None]) -> None:
    """`arm(file=...)` a faulthandler report on stderr: where stderr is no file (an
    embedding that replaced it), on the process's own stderr, or on nothing.  Never
    raises (`report_if_stuck` runs inside a signal handler)."""
    for stream in (sys.stderr, sys.__stderr__):
        if stream is None:
            continue
        try:
            arm(file=stream)
            return
        except (AttributeError, OSError, ValueError, RuntimeError):   # no usable fileno()
            continue


def report_if_stuck(after_s: float | None = None) -> None:
    """From now, if this process is still running `after_s` (default `STUCK_REPORT_S`)
    later, print every thread's stack to stderr (once; the process goes on).  Safe to
    call from a signal handler."""
    _on_stderr(lambda file: faulthandler.dump_traceback_later(STUCK_REPORT_S if after_s is None else after_s,
                                                              exit=False, file=file))


# a node prints every thread's stack to stderr on this signal and goes on: a parent sends
# it to a node that did not stop in time, and kills it STACKS_WAIT_S later
STACKS_SIGNAL = signal.SIGUSR1
STACKS_WAIT_S = 2.0


def report_stacks_on_crash_or_signal() -> None:
    """A crash in native code (SIGSEGV, SIGABRT, ...) prints every thread's stack to
    stderr before the process dies, and `STACKS_SIGNAL` prints them at any time.  Both
    are done in C, so they work where Python's own signal handlers never run (the main
    thread stuck in a native call)."""
    _on_stderr(lambda file: faulthandler.enable(file=file, all_threads=True))
    _on_stderr(lambda file: faulthandler.register(STACKS_SIGNAL, file=file, all_threads=True))


class SignalSafeEvent(threading.Event):
    """A `threading.Event` that a signal handler may set.  Python runs a handler on the
    main thread between two of its bytecodes, and there it can land while that thread is
    inside the event's own `wait()`, holding the event's lock: `set()` then waits for a
    lock its own thread holds, for ever (a node that never stopped after SIGTERM).  Its
    condition's lock is re-entrant instead, so the handler's `set()` goes through."""

    def __init__(self):
        super().__init__()
        self._cond = threading.Condition(threading.RLock())     # (the lock every Event method takes)


def shutdown_on_signals(signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT), *,
                        exit_on_second: bool = True) -> threading.Event:
    """An event (a `SignalSafeEvent`) set by the first SIGTERM/SIGINT, for a node's main
    loop to poll (`while not stop.is_set()`); the loop then leaves its `with session(...)` and the
    session closes.  A second signal raises SystemExit at once (`exit_on_second`; a node
    of a local run, which Ctrl-C reaches beside its parent's SIGTERM, ignores it and
    finishes saving).  Call from the main thread.  A node that has not exited
    `STUCK_REPORT_S` after the first prints its threads' stacks, and so does one that
    crashes or gets `STACKS_SIGNAL` (`report_stacks_on_crash_or_signal`).

    Background processes started by a non-interactive shell ignore SIGINT, so SIGTERM
    is the signal a supervisor (systemd, a parent process) should send."""
    stop = SignalSafeEvent()
    report_stacks_on_crash_or_signal()

    def handler(signum, frame):
        if stop.is_set():
            if exit_on_second:
                raise SystemExit(128 + signum)
            return
        stop.set()
        report_if_stuck()

    for s in signals:
        signal.signal(s, handler)
    return stop
