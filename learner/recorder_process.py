"""A `Recorder` in a process of its own, fed by the process that has the data.

`viable learner` decodes the cars' telemetry anyway; logging it to rerun in its own
process made training about 20 % slower (the recorder's thread competes with training
for the GIL; docs/recording.md, Measured).  So each record goes to a spawned child over
a bounded multiprocessing queue (pickled on the queue's feeder thread, in microseconds):
when the child falls behind, records are dropped and counted (`stats.dropped`), and the
learner never waits.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import queue as queue_module
import signal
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
        self._results, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_child, args=(track, recorder_kwargs, self._queue, child),
                                 name="viable-recorder", daemon=True)
        self._proc.start()
        child.close()
        if not self._results.poll(start_timeout_s):
            self._proc.kill()
            raise RuntimeError(f"the recorder process did not start within {start_timeout_s:.0f} s")
        status, detail = self._results.recv()
        if status != "ready":
            self._proc.join(5)
            if status == "input-error":
                raise InputError(*detail)
            raise RuntimeError(f"the recorder process failed to start: {detail}")
        self.url = detail               # Recorder.url (where --serve listens), or None

    def log_telemetry(self, t: Telemetry, learner_version: int | None = None) -> None:
        self._put(("car", t, learner_version))

    def log_learner(self, stored: int, stats: dict) -> None:
        self._put(("learner", stored, dict(stats)))

    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue_module.Full:
            with self._lock:
                self.stats.dropped += 1
        else:
            with self._lock:
                self.stats.sent += 1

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
        if self._proc.is_alive() or self._proc.exitcode is None:     # not exited yet
            deadline = time.monotonic() + timeout
            try:
                self._queue.put(_STOP, timeout=timeout)
            except queue_module.Full:
                log.warning("recorder process: not taking records; stopping it")
            if self._results.poll(max(0.0, deadline - time.monotonic())):
                with contextlib.suppress(EOFError, OSError):
                    status, detail = self._results.recv()
                    if status == "closed":
                        self.stats.child = detail
            self._proc.join(max(deadline - time.monotonic(), 1.0))      # it has said it closed: a moment to exit
            if self._proc.is_alive():
                log.warning("recorder process: did not exit; killing it")
                self._proc.kill()
                self._proc.join(5)
        self._queue.close()
        self._queue.cancel_join_thread()    # never hang at exit on records nobody will read
        self._results.close()

    def __enter__(self) -> "RecorderProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _child(track: Track, kwargs: dict, items, results) -> None:
    """The spawned recorder: log what arrives until told to stop."""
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
