"""The actor's telemetry link to viewers and recorders: drop when congested, never block.

    telemetry = TelemetryPublisher(session, CarKeys("lab", "car1"), scan_decimation=4).start()
    telemetry.publish(Telemetry(...))      # in the loop: one reference assignment
    telemetry.close()

`publish` appends the record to a short bounded queue; a publisher thread decimates
the scan, encodes and puts each with congestion control DROP at a low priority, so
telemetry can neither stall the control loop nor delay experience or weights.  Every
step reaches a recorder (one intervention marker per intervention) unless more than
`backlog` records wait -- then the oldest go (telemetry is a live view, not a log).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import threading

import numpy as np
import zenoh

from shared.keys import CarKeys
from shared.messages import Telemetry, encode_telemetry

log = logging.getLogger("viable.telemetry")


class TelemetryPublisher:
    def __init__(self, session: zenoh.Session, keys: CarKeys, *, scan_decimation: int = 1,
                 poll_s: float = 0.01, backlog: int = 50):
        if scan_decimation < 1:
            raise ValueError(f"scan_decimation must be >= 1, got {scan_decimation}")
        self.keys, self.scan_decimation, self.poll_s = keys, scan_decimation, poll_s
        self._pending: collections.deque = collections.deque(maxlen=max(1, backlog))
        self.published = self.errors = 0
        self.dropped = 0                    # the oldest records a full backlog pushed out
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{keys.car}", daemon=True)
        self._pub = session.declare_publisher(keys.telemetry, encoding=zenoh.Encoding("application/msgpack"),
                                              congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.DATA_LOW)

    def start(self) -> "TelemetryPublisher":
        self._thread.start()
        return self

    @property
    def listening(self) -> bool:
        """Whether any subscriber matches the key now."""
        return self._pub is not None and self._pub.matching_status.matching

    def publish(self, record: Telemetry) -> None:
        """Queue a record (a deque append; the oldest goes, counted, when `backlog` wait).  Never blocks."""
        if len(self._pending) == self._pending.maxlen:
            self.dropped += 1
        self._pending.append(record)

    def _run(self) -> None:
        while True:
            stopping = self._stop.wait(self.poll_s)
            while self._pending:                    # at close too: the last steps go out
                self._send(self._pending.popleft())
            if stopping:
                return

    def _send(self, record: Telemetry) -> None:
        try:
            self._pub.put(encode_telemetry(self._decimated(record)))
            self.published += 1
        except Exception as e:
            self.errors += 1
            if self.errors == 1:
                log.warning("telemetry: put failed (later failures are only counted): %s", e)

    def stats(self) -> dict:
        return {"published": self.published, "dropped": self.dropped, "errors": self.errors}

    def _decimated(self, t: Telemetry) -> Telemetry:
        k = self.scan_decimation
        if k == 1 or len(t.scan) == 0:
            return t
        return dataclasses.replace(t, scan=np.ascontiguousarray(t.scan[::k]),
                                   scan_angle_increment=t.scan_angle_increment * k)

    def close(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        with contextlib.suppress(zenoh.ZError):
            self._pub.undeclare()

    def __enter__(self) -> "TelemetryPublisher":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
