"""The learner's policy link: publish new weights without stalling training, and answer
late-starting actors.

`publish` only hands the weights to the publisher thread (newest wins: a version
superseded before it went out is skipped, and counted).  That thread encodes them
(with the sha256 and the time `publish` was called) and puts them with a reliable,
blocking publisher, so a slow link delays this thread only.  One put on
`<root>/<fleet>/*/policy` reaches every car; the queryable on
`<root>/<fleet>/*/policy/latest` answers with the newest encoded weights.  The learner's
liveliness token `<root>/<fleet>/*/alive/learner` is declared while it runs.

Given a `record` file, the versions it sends are reserved there (fsync'd) before they go
out, so a learner that dies after its last checkpoint and resumes can number its weights
above every version it ever sent (`read_record`).  They are reserved `RESERVED` at a time,
so one send in that many waits for the disk, not every one (a gap in the numbers is
harmless: a car takes any newer version).  A record that cannot be written (a full disk)
is counted and logged; the weights still go out.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

import zenoh

from shared.atomic import write_atomic
from shared.errors import InputError
from shared.keys import FleetKeys
from shared.messages import encode_policy
from shared.policy import MAX_POLICY_VERSION, PolicyWeights
from shared.presence import announce

log = logging.getLogger("viable.policy")

MSGPACK = zenoh.Encoding("application/msgpack")
RESERVED = 64              # versions reserved in the record at a time


def read_record(path: Path) -> int:
    """The version a `record` file reserved: at or above every one sent (-1: there is none)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return -1
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read the published version: {e}") from e
    try:
        version = int(text.strip())
    except ValueError:
        raise InputError(path, f"not a policy version number: {text.strip()[:40]!r}") from None
    if not 0 <= version < MAX_POLICY_VERSION:
        raise InputError(path, f"not a policy version number: {version} is out of range")
    return version


class PolicyPublisher:
    def __init__(self, session: zenoh.Session, fleet: FleetKeys, record: Path | None = None):
        self.session, self.fleet, self.record = session, fleet, record
        self.record_errors = 0
        self._reserved = -1                             # the record holds this: versions up to it may go out
        self._pending: tuple[PolicyWeights, float] | None = None
        self._latest: bytes | None = None               # the newest encoded weights (for the queryable)
        self.latest_version = -1
        self.published = self.superseded = self.errors = 0
        self._lock = threading.Lock()                   # between the learner's thread and this one
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="policy-publisher", daemon=True)
        self._pub = self._queryable = self._token = None

    def start(self) -> "PolicyPublisher":
        self._pub = self.session.declare_publisher(
            self.fleet.all_policy, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, priority=zenoh.Priority.DATA_HIGH)
        self._queryable = self.session.declare_queryable(self.fleet.all_policy_latest, self._on_query, complete=True)
        self._token = announce(self.session, self.fleet.all_alive_learner)
        self._thread.start()
        return self

    @property
    def listening(self) -> bool:
        """Whether any subscriber matches the key now."""
        return self._pub is not None and self._pub.matching_status.matching

    def publish(self, weights: PolicyWeights) -> None:
        """Hand over a new version (returns at once; the newest pending one wins)."""
        with self._lock:
            if self._pending is not None:
                self.superseded += 1
            self._pending = (weights, time.time())
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            with self._lock:
                item, self._pending = self._pending, None
            if item is None:
                continue
            weights, called_at = item
            if self.record is not None and weights.version > self._reserved:
                try:
                    reserve = int(weights.version) + RESERVED
                    write_atomic(self.record, f"{reserve}\n".encode())
                    self._reserved = reserve
                except OSError as e:
                    self.record_errors += 1
                    log.warning("policy publisher: version %s sent unrecorded (%s): a learner resumed "
                                "from an older checkpoint could number new weights the same", weights.version, e)
            try:
                payload = encode_policy(weights, published_at=called_at)
                self._latest, self.latest_version = payload, int(weights.version)
                self._pub.put(payload)
                self.published += 1
            except Exception as e:
                self.errors += 1
                log.warning("policy publisher: version %s not sent: %s", weights.version, e)

    def _on_query(self, query: zenoh.Query) -> None:
        with query:                                     # finalizes the query on exit
            latest = self._latest
            if latest is None:
                query.reply_err(b"no policy published yet")
            else:
                query.reply(query.key_expr, latest, encoding=MSGPACK)

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        for entity in (self._token, self._queryable, self._pub):
            if entity is not None:
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()

    def __enter__(self) -> "PolicyPublisher":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict:
        return {"published": self.published, "superseded": self.superseded, "errors": self.errors,
                "record_errors": self.record_errors, "latest_version": self.latest_version}
