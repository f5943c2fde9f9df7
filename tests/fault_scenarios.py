"""Fault scenarios on the distributed actor-learner (spawned processes over Zenoh on
this machine), shared by tests/test_faults.py (short runs, asserted) and
benchmarks/faults.py (longer runs, printed as JSON).

One car drives under the supervisor while the learner trains; when the car reaches
`at_step` a fault is injected, lasts `down_s` seconds, and is undone:

    learner_killed       kill -9 the learner, then restart it (it resumes from its checkpoint)
    learner_paused       SIGSTOP the learner (a frozen laptop; the link goes silent), then SIGCONT
    link_cut             sever the TCP link (every connection closed, new ones refused), then restore it
    actor_killed         kill -9 the actor, then restart it on the same spool
    spool_full           kill -9 the learner for longer than the car's spool holds, then restart it
    checkpoint_corrupt   kill -9 the learner, damage its latest checkpoint, then restart it

`run_fault` returns the figures that say what happened: the car's safety and timing,
whether training resumed, and every transition's fate (stored once, or lost and counted
at both ends).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from learner.distributed import DistributedConfig, LocalRun
from vehicle.spool import PRODUCED, STATE, ProducedCounter

FAULTS = ("learner_killed", "learner_paused", "link_cut", "actor_killed", "spool_full", "checkpoint_corrupt")
CAR = "car0"
# After the fault the car drives its `steps`, and on until training has resumed (the
# learner updated past where it was at the fault, the car took newer weights), for at
# most this long; then it is stopped (SIGTERM: it drains and writes its figures).  On a
# quiet machine that is at its `steps`; on a busy one a restarted learner (nice 10) can
# take longer to come back than those steps last.
RESUME_S = 180.0


@dataclass(frozen=True)
class FaultPlan:
    fault: str
    steps: int = 300                # the car's steps, at least (after a restart: the restarted actor's)
    speedup: float = 2.0            # 1: real time (10 Hz)
    at_step: int = 80               # inject when the car has driven this many steps
    down_s: float = 4.0             # how long the fault lasts
    spool_batches: int = 10_000
    checkpoint_every_s: float = 1.0


class TcpRelay:
    """A TCP relay standing in for the network between the car and the laptop.
    `cut()` closes every connection and refuses new ones, like a WiFi link that drops;
    `restore()` accepts again on the same port."""

    def __init__(self, target: str):
        host, port = target.removeprefix("tcp/").rsplit(":", 1)
        self.target = (host, int(port))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.connections = 0
        self._lock = threading.Lock()
        self._socks: set[socket.socket] = set()
        self._listener: socket.socket | None = None

    def restore(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(8)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    start = restore

    def cut(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            try:                                 # wakes the blocked accept(): a bare close() would not,
                listener.shutdown(socket.SHUT_RDWR)     # and the socket would go on accepting
            except OSError:
                pass
            listener.close()
        with self._lock:
            socks, self._socks = self._socks, set()
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    close = cut

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                inbound, _ = listener.accept()
            except OSError:                      # cut
                return
            try:
                outbound = socket.create_connection(self.target, timeout=5)
            except OSError:
                inbound.close()
                continue
            with self._lock:
                self._socks |= {inbound, outbound}
                self.connections += 1
            for a, b in ((inbound, outbound), (outbound, inbound)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class Watch:
    """The status rows of a LocalRun, time-stamped (seconds since the watch began)."""

    def __init__(self, run: LocalRun):
        self.run, self.t0 = run, time.monotonic()
        self.rows: list[tuple[float, str, dict]] = []

    def now(self) -> float:
        return time.monotonic() - self.t0

    def poll(self, timeout: float = 0.1) -> None:
        for who, row in self.run.poll(timeout):
            self.rows.append((self.now(), who, row))

    def sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.poll(min(0.1, max(0.0, end - time.monotonic())))

    def last(self, who: str, since: float = 0.0) -> dict | None:
        rows = [r for t, w, r in self.rows if w == who and t >= since]
        return rows[-1] if rows else None

    def until_step(self, step: int, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            row = self.last(CAR)
            if row is not None and row["step"] >= step:
                return
            if not self.run.process(CAR).is_alive():
                raise RuntimeError(f"{CAR} exited early (code {self.run.process(CAR).exitcode})")
        raise RuntimeError(f"{CAR} did not reach step {step} in {timeout} s")

    def until_learner(self, timeout: float = 300.0) -> None:
        """Until the learner reports (it is up: on a busy machine its start-up, at nice 10,
        can take longer than a car's whole run, so the car starts after it)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            if self.last("learner") is not None:
                return
            if not self.run.process("learner").is_alive():
                raise RuntimeError(f"the learner exited early (code {self.run.process('learner').exitcode})")
        raise RuntimeError(f"the learner did not start in {timeout} s")

    def until_training(self, timeout: float = 120.0) -> None:
        """Until the learner stores experience and the car drives a trained policy."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            learner, car = self.last("learner"), self.last(CAR)
            if learner is not None and learner["stored"] > 0 and car is not None and car["version"] > 0:
                return
        raise RuntimeError(f"no training within {timeout} s")

    def first_time(self, who: str, since: float, condition) -> float | None:
        for t, w, r in self.rows:
            if w == who and t >= since and condition(r):
                return t
        return None


def spool_left(spool_dir: Path) -> dict:
    """What a killed actor left in its spool directory, read without touching it (a Spool
    opened on it would count the loss itself): `produced`, the transitions its control
    loop had handed over (the memory-mapped counter); `spooled`, the seqs that had reached
    the spool (its state's next seq, or the end of its last batch file if the kill came
    between the two writes); `unspooled`, the loss counted before.  `produced - spooled`
    is what the kill caught in the sender's queue (`produced` is None if the counter is
    missing or not this stream's)."""
    state = json.loads((spool_dir / STATE).read_text())
    ends = [int(seq) + int(n) for seq, n in (p.stem.split("-") for p in spool_dir.glob("*.batch"))]
    produced = ProducedCounter.read(spool_dir / PRODUCED, state["stream"])
    spooled = max([state["next_seq"], *ends])
    return {"produced": produced, "spooled": spooled,
            "unspooled": state.get("unspooled", 0)}


def corrupt(path: Path) -> None:
    """Damage a file in the middle, as a failing disk would: the size stays, bytes change."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0x5A for b in data[mid:mid + 64])
    path.write_bytes(bytes(data))


def _written(path: Path, exit_code: int | None) -> str:
    """A node's result file; if it wrote none, a failure that says how the node ended
    (-9: it did not stop in time and was killed; its stderr above says where it was)."""
    if not path.is_file():
        raise AssertionError(f"{path.name} was not written; the node's exit code: {exit_code}")
    return path.read_text()


def run_fault(plan: FaultPlan, run_dir: str | Path) -> dict:
    """Drive, inject `plan.fault`, recover, finish; the figures (see the module docstring)."""
    if plan.fault not in FAULTS:
        raise ValueError(f"unknown fault {plan.fault!r}; known: {', '.join(FAULTS)}")
    cfg = DistributedConfig.from_recipe(steps=plan.steps + int(RESUME_S * 10 * plan.speedup), clean_laps=0,
                                        eval_laps=0, record=False,
                                        speedup=plan.speedup, checkpoint_every_s=plan.checkpoint_every_s,
                                        spool_batches=plan.spool_batches)
    run = LocalRun(cfg, run_dir)
    relay = TcpRelay(run.endpoint) if plan.fault == "link_cut" else None
    watch = Watch(run)
    try:
        if relay is not None:
            relay.start()
        run.start_learner()
        watch.until_learner()
        run.start_actor(0, endpoint=relay.endpoint if relay else None)
        watch.until_step(plan.at_step)
        watch.until_training()
        car_before = watch.last(CAR)
        learner_before = watch.last("learner") or {"updates": 0, "stored": 0}
        t_fault = watch.now()
        _inject(plan, run, relay)
        killed = spool_left(run.run_dir / "spool" / CAR) if plan.fault == "actor_killed" else None
        watch.sleep(plan.down_s)
        t_recover = watch.now()
        car_at_recover = watch.last(CAR)
        during = [r["stored"] for t, w, r in watch.rows if w == "learner" and t_fault + 1.0 <= t <= t_recover]
        _recover(plan, run, relay)
        deadline = time.monotonic() + RESUME_S + 120
        while run.cars_running() and time.monotonic() < deadline:
            watch.poll(0.2)
            if _resumed(watch, plan, t_recover, car_at_recover, learner_before):
                run.stop(CAR)
        learner_exit = run.stop("learner")
        t_done = watch.now()
    finally:
        run.close()
        if relay is not None:
            relay.close()
    actor = json.loads(_written(run.run_dir / "actors" / f"{CAR}.json", run.process(CAR).exitcode))
    learner = json.loads(_written(run.run_dir / "learner.json", learner_exit))
    exp, seqs = actor["experience"], learner["receiver"]["cars"][CAR]
    assigned = exp["spool_next_seq"]                # every transition produced in the car's stream got a seq
    # training resumed: the car takes weights newer than those it ran when the fault ended
    later = watch.first_time(CAR, t_recover, lambda r: r["version"] > car_at_recover["version"])
    return {
        "fault": plan.fault,
        "plan": asdict(plan),
        "learner_exit_code": learner_exit,
        "timeline_s": {"fault": round(t_fault, 2), "recover": round(t_recover, 2), "done": round(t_done, 2)},
        # the car
        "steps": actor["steps"], "collisions": actor["crashes"], "emergencies": actor["emergencies"],
        "interventions": actor["interventions"], "control_period_ms": actor["control_period_ms"],
        "period_ms": 100.0 / plan.speedup,
        # experience: produced (= seqs assigned), stored, lost and counted
        "transitions_assigned": assigned,
        "transitions_produced_by_last_actor": actor["transitions_produced"],
        "transitions_stored": learner["by_car"].get(CAR, 0),
        "distinct_seqs_stored": seqs["stored"],
        "stored_above_gaps": len(seqs["above"]),
        "duplicates_received": seqs["duplicates"],
        "lost_at_car": {"spool_full": exp["spool_lost_transitions"], "unspooled": exp["spool_unspooled"],
                        "queue_full": exp["dropped_queue_full"]},
        # what the killed actor left in its spool (actor_killed only; see spool_left)
        "spool_left_by_kill": killed,
        "skipped_at_learner": seqs["skipped"],
        "pulls": seqs["pulls"],
        "streams": seqs["streams"],
        "spool_corrupt_files": exp["spool_corrupt_files"],
        # training
        "car_policy_version": {"at_fault": car_before["version"], "at_recovery": car_at_recover["version"],
                               "final": actor["policy_version"]},
        "resume_s": None if later is None else round(later - t_recover, 2),
        "learner_updates": {"at_fault": learner_before["updates"], "final": learner["learner_updates"]},
        # what the learner stored while the fault lasted (from 1 s in; it drains what it had received)
        "learner_stored_during_fault": (during[-1] - during[0]) if len(during) >= 2 else None,
        "learner_resumed_from": learner.get("resumed_from"),
        "checkpoint_problems": learner.get("checkpoint_problems", []),
        "relay_connections": relay.connections if relay else None,
    }


def _resumed(watch: Watch, plan: FaultPlan, t_recover: float, car_at_recover: dict, learner_before: dict) -> bool:
    """Whether the car, after the fault, has driven its steps and training has resumed
    (see RESUME_S)."""
    row = watch.last(CAR, since=t_recover)
    learner = watch.last("learner", since=t_recover)
    return (row is not None and row["step"] >= plan.steps and row["version"] > car_at_recover["version"]
            and learner is not None and learner.get("updates", 0) > learner_before.get("updates", 0))


def _inject(plan: FaultPlan, run: LocalRun, relay: TcpRelay | None) -> None:
    fault = plan.fault
    if fault in ("learner_killed", "spool_full", "checkpoint_corrupt"):
        _kill(run, "learner")
        if fault == "checkpoint_corrupt":
            ckpt = run.run_dir / "checkpoint.pt"
            if not ckpt.is_file():
                raise RuntimeError("no checkpoint to damage yet")
            corrupt(ckpt)
    elif fault == "learner_paused":
        os.kill(run.process("learner").pid, signal.SIGSTOP)
    elif fault == "link_cut":
        relay.cut()
    elif fault == "actor_killed":
        _kill(run, CAR)


def _recover(plan: FaultPlan, run: LocalRun, relay: TcpRelay | None) -> None:
    fault = plan.fault
    if fault in ("learner_killed", "spool_full", "checkpoint_corrupt"):
        run.start_learner()
    elif fault == "learner_paused":
        os.kill(run.process("learner").pid, signal.SIGCONT)
    elif fault == "link_cut":
        relay.restore()
    elif fault == "actor_killed":
        run.start_actor(0)


def _kill(run: LocalRun, name: str) -> None:
    proc = run.process(name)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)


def lossless(f: dict) -> bool:
    """Every transition the car produced was stored exactly once."""
    return (f["transitions_stored"] == f["distinct_seqs_stored"] == f["transitions_assigned"]
            and f["skipped_at_learner"] == 0 and f["stored_above_gaps"] == 0
            and sum(f["lost_at_car"].values()) == 0)


def loss_counted(f: dict) -> bool:
    """What was not stored was counted at both ends: exactly at the learner (the seqs it
    gave up), and at the car as what it dropped unacknowledged (at least as many: a
    dropped batch the learner had received but not yet acknowledged counts there too);
    the rest was stored exactly once."""
    lost = f["lost_at_car"]["spool_full"] + f["lost_at_car"]["unspooled"]
    return (f["transitions_stored"] == f["distinct_seqs_stored"]
            and f["transitions_stored"] + f["skipped_at_learner"] == f["transitions_assigned"]
            and f["skipped_at_learner"] <= lost
            and f["stored_above_gaps"] == 0)
