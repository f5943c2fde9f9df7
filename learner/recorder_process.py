"""A `Recorder` in a process of its own, fed by the process that has the data.

    recorder = RecorderProcess(track, rrd_path="RUN_DIR/recording.rrd")    # raises InputError as Recorder does
    recorder.log_telemetry(telemetry, learner_version)   # from any thread: a bounded queue put, never blocks
    recorder.log_learner(stored, row)
    recorder.close()                                      # the child logs the rest, closes its sinks, exits

The learner node decodes the cars' telemetry anyway (for the policy lag and the push
timing).  Logging it to rerun in the same process made training about 20 % slower,
although the recorder's thread used under 1 % of a core: it competes with training for
the GIL.  So `viable learner` hands each record to a spawned child over a
multiprocessing queue (the pickling happens on the queue's feeder thread, and only
costs microseconds) and the child does the rerun work.  The queue is bounded: when the
child falls behind, records are dropped and counted (`stats.dropped`), and the learner
never waits.  `viable train --sim` and `viable view` need none of this: they subscribe
to the telemetry over Zenoh from a process of their own.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue as queue_module
import threading
import time
from dataclasses import dataclass, field

from shared.errors import InputError
from shared.messages import Telemetry
from shared.track import Track

log = logging.getLogger("viable.recorder")

_STOP = ("stop", None, None)


@dataclass
class RecorderProcessStats:
    sent: int = 0                   # records handed to the child
    dropped: int = 0                # records the full queue refused (the child fell behind)
    child: dict = field(default_factory=dict)   # the child Recorder's own counts, once it has closed

    def as_dict(self) -> dict:
        return {**self.child, "handed_over": self.sent, "handover_dropped": self.dropped}


class RecorderProcess:
    """The `Recorder` interface (`log_telemetry`, `log_learner`, `close`, `stats`), with
    the recorder in a spawned child.  Keyword arguments go to `Recorder`; a bad sink
    (a folder that does not exist, a port in use) is an `InputError` here, as it is there."""

    def __init__(self, track: Track, *, queue_size: int = 20_000, start_timeout_s: float = 60.0, **recorder_kwargs):
        ctx = mp.get_context("spawn")
        self.stats = RecorderProcessStats()
        self._queue = ctx.Queue(maxsize=queue_size)
        self._lock = threading.Lock()       # sent/dropped from several callers' threads
        parent, child = ctx.Pipe(duplex=False)
        self._results = parent
        self._proc = ctx.Process(target=_child, args=(track, recorder_kwargs, self._queue, child),
                                 name="viable-recorder", daemon=True)
        self._proc.start()
        child.close()
        if not parent.poll(start_timeout_s):
            self._proc.kill()
            raise RuntimeError(f"the recorder process did not start within {start_timeout_s:.0f} s")
        status, detail = parent.recv()
        if status == "input-error":
            self._proc.join(5)
            raise InputError(*detail)
        if status != "ready":
            self._proc.join(5)
            raise RuntimeError(f"the recorder process failed to start: {detail}")
        self.url = detail               # Recorder.url (where --serve listens), or None

    def log_telemetry(self, t: Telemetry, learner_version: int | None = None) -> None:
        self._put(("car", t, learner_version))

    def log_learner(self, stored: int, stats: dict) -> None:
        self._put(("learner", stored, dict(stats)))

    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
            ok = True
        except queue_module.Full:
            ok = False
        with self._lock:
            if ok:
                self.stats.sent += 1
            else:
                self.stats.dropped += 1

    @property
    def pid(self) -> int | None:
        """The child's process id (for a supervisor, or a test that stops it)."""
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self, timeout: float = 15.0) -> None:
        """Let the child log what it was sent and close its sinks (at most `timeout` in
        all; after that it is killed, and the file keeps what was written)."""
        if not self._proc.is_alive() and self._proc.exitcode is not None:
            self._finish()
            return
        deadline = time.monotonic() + timeout

        def left() -> float:
            return max(0.0, deadline - time.monotonic())

        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue_module.Full:
            log.warning("recorder process: not taking records; stopping it")
        if self._results.poll(left()):
            try:
                status, detail = self._results.recv()
                if status == "closed":
                    self.stats.child = detail
            except (EOFError, OSError):
                pass
        self._proc.join(max(left(), 1.0))       # it has said it closed: a moment to exit
        if self._proc.is_alive():
            log.warning("recorder process: did not exit; killing it")
            self._proc.kill()
            self._proc.join(5)
        self._finish()

    def _finish(self) -> None:
        self._queue.close()
        self._queue.cancel_join_thread()    # never hang at exit on records nobody will read
        self._results.close()

    def __enter__(self) -> "RecorderProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _child(track: Track, kwargs: dict, items, results) -> None:
    """The spawned recorder: log what arrives until told to stop."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C reaches the whole group: the parent decides
    from learner.recorder import Recorder

    try:
        recorder = Recorder(track, **kwargs)
    except InputError as e:
        results.send(("input-error", (e.where, e.problem)))
        return
    except Exception as e:                              # noqa: BLE001 - reported to the parent
        results.send(("error", f"{type(e).__name__}: {e}"))
        return
    results.send(("ready", recorder.url))
    parent = mp.parent_process()
    try:
        while True:
            try:
                kind, a, b = items.get(timeout=1.0)
            except queue_module.Empty:
                if parent is not None and not parent.is_alive():     # killed: nobody will close us
                    break
                continue
            if kind == "stop":
                break
            if kind == "car":
                recorder.log_telemetry(a, learner_version=b)
            else:
                recorder.log_learner(a, b)
    finally:
        recorder.close()
        results.send(("closed", recorder.stats.as_dict()))
