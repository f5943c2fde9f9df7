"""The wire messages (docs/design.md §5, docs/wire.md): msgpack maps with validating decoders.

Every message is a msgpack map with `schema` and `kind`.  Schema 1 (SCHEMA_VERSION) is
the steering-only contract; a racing policy (steering and speed) and its experience
(two action dimensions) go as schema 2 (RACING_SCHEMA), so a peer older than racing
refuses them in one line ("schema"), while a steering car and learner still talk to
older peers.  Arrays
travel as packed little-endian bytes (float32, int64, uint8), never as lists, so a
batch of transitions costs tens of microseconds to encode or decode.

Decoders trust nothing: the payload size is checked against the kind's limit before
unpacking, then the schema version, the kind, the exact set of fields, each field's
type, every array's length, 0/1 flags and finite values.  Any failure raises
`MessageError` with a short, stable `reason` ("oversize", "malformed", "schema",
"kind", "field", "type", "shape", "range", "non-finite", "sha256", "stale version",
"car", "stream") and a detail; `Rejections` counts them by reason and logs each reason once,
so a bad message is dropped without stopping the actor or the learner.
"""

from __future__ import annotations

import logging
import math
import re
import secrets
import threading
from dataclasses import dataclass, field
from typing import Any, Iterable

import msgpack
import numpy as np

from shared.keys import is_valid_name
from shared.policy import PolicyWeights, layer_names

SCHEMA_VERSION = 1
RACING_SCHEMA = 2
_SCHEMAS = (SCHEMA_VERSION, RACING_SCHEMA)

# Size limits, checked before a payload is unpacked.
MAX_EXPERIENCE_BYTES = 4 << 20        # a 1024-transition batch of 20-beam observations is ~190 KB
MAX_POLICY_BYTES = 32 << 20           # the paper's 20-100-100-1 actor is ~49 KB
MAX_ACK_BYTES = 256
MAX_REPLAY_STATUS_BYTES = 256
MAX_TELEMETRY_BYTES = 64 << 10        # a full 1080-beam scan is 4.3 KB
MAX_LEARNER_STATS_BYTES = 512

MAX_BATCH = 4096                      # transitions per experience batch
MAX_OBS_DIM = 4096
MAX_ACTION_DIM = 16
MAX_LAYERS = 16
MAX_LAYER_WIDTH = 1 << 16
MAX_SCAN_BEAMS = 8192
MAX_TEXT = 256                        # bytes in a free-text field (emergency reason)

F32, I64, U8 = np.dtype("<f4"), np.dtype("<i8"), np.dtype("u1")
_STREAM = re.compile(r"[0-9a-f]{16}")


class MessageError(ValueError):
    """A payload that is not a valid message.  `reason` is one short stable word or
    phrase (for counting); `detail` says what exactly was wrong."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


# ---------------------------------------------------------------------------------------
# Counting rejections


class Rejections:
    """Counts bad messages by reason; logs the first one of each reason (docs/design.md §5:
    counted, logged once, dropped).  Safe to call from any network thread."""

    def __init__(self, what: str, logger: logging.Logger | None = None):
        self.what = what
        self.log = logger or logging.getLogger("viable.wire")
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def count(self, error: MessageError, source: str = "") -> None:
        with self._lock:
            first = error.reason not in self._counts
            self._counts[error.reason] = self._counts.get(error.reason, 0) + 1
        if first:
            where = f" from {source}" if source else ""
            self.log.warning("dropped a bad %s message%s: %s (later ones with this reason are only counted)",
                             self.what, where, error)

    def decode(self, decoder, sample):
        """`decoder(payload)` of a Zenoh sample, or None once a refusal is counted (what a
        subscriber's callback does with every message)."""
        try:
            return decoder(sample.payload.to_bytes())
        except MessageError as e:
            self.count(e, str(sample.key_expr))
            return None

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class VersionGate:
    """Policy versions must increase at the receiver: older and replayed ones are refused."""

    def __init__(self, current: int = -1):
        self.current = current

    def check(self, version: int) -> None:
        if version <= self.current:
            raise MessageError("stale version", f"version {version} is not newer than {self.current}")

    def accept(self, version: int) -> None:
        self.check(version)
        self.current = version


# ---------------------------------------------------------------------------------------
# Validation helpers


def _unpack(payload: Any, limit: int, kind: str, fields: Iterable[str], optional: Iterable[str] = ()) -> dict:
    """Size check, unpack, schema, kind and the exact field set (`fields`, and any of
    `optional`: fields added later, which older senders leave out)."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError("type", f"payload is {type(payload).__name__}, expected bytes")
    if len(payload) > limit:
        raise MessageError("oversize", f"{len(payload)} bytes > limit {limit} for {kind}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:                                  # msgpack raises several types
        raise MessageError("malformed", f"not msgpack: {type(e).__name__}: {e}") from None
    if type(msg) is not dict:
        raise MessageError("malformed", f"top level is {type(msg).__name__}, expected a map")
    schema = msg.get("schema")
    if type(schema) is not int or schema not in _SCHEMAS:
        raise MessageError("schema", f"schema version {schema!r}, expected one of {list(_SCHEMAS)}")
    if msg.get("kind") != kind:
        raise MessageError("kind", f"kind {msg.get('kind')!r}, expected {kind!r}")
    expected = {"schema", "kind", *fields}
    allowed = expected | set(optional)
    if not expected <= set(msg) <= allowed:
        missing, extra = sorted(expected - set(msg)), sorted(set(msg) - allowed, key=repr)   # keys of any type
        raise MessageError("field", f"{kind}: missing {missing}, unexpected {extra}")
    return msg


def _int(msg: dict, name: str, lo: int = -(1 << 63), hi: int = (1 << 63) - 1) -> int:
    v = msg[name]
    if type(v) is not int:
        raise MessageError("type", f"{name} is {type(v).__name__}, expected int")
    if not lo <= v <= hi:
        raise MessageError("range", f"{name} = {v} outside [{lo}, {hi}]")
    return v


def _float(msg: dict, name: str) -> float:
    v = msg[name]
    if type(v) not in (float, int):
        raise MessageError("type", f"{name} is {type(v).__name__}, expected float")
    v = float(v)
    if not math.isfinite(v):
        raise MessageError("non-finite", f"{name} = {v}")
    return v


def _bool(msg: dict, name: str) -> bool:
    v = msg[name]
    if type(v) is not bool:
        raise MessageError("type", f"{name} is {type(v).__name__}, expected bool")
    return v


def _text(msg: dict, name: str, limit: int = MAX_TEXT) -> str:
    v = msg[name]
    if type(v) is not str:
        raise MessageError("type", f"{name} is {type(v).__name__}, expected str")
    if len(v.encode()) > limit:
        raise MessageError("range", f"{name} is longer than {limit} bytes")
    return v


def _stream(msg: dict) -> str:
    stream = msg["stream"]
    if not is_stream_id(stream):
        raise MessageError("stream", f"stream id {stream!r} is not 16 hex digits")
    return stream


def _car(msg: dict) -> str:
    car = _text(msg, "car", 64)
    if not is_valid_name(car):
        raise MessageError("car", f"car id {car!r} is not a valid id")
    return car


def _array(msg: dict, name: str, dtype: np.dtype, count: int, finite: bool = False) -> np.ndarray:
    """A packed array field of exactly `count` elements (read-only view of the payload)."""
    raw = msg[name]
    if type(raw) is not bytes:
        raise MessageError("type", f"{name} is {type(raw).__name__}, expected bytes")
    if len(raw) != count * dtype.itemsize:
        raise MessageError("shape", f"{name}: {len(raw)} bytes, expected {count} x {dtype.itemsize}")
    a = np.frombuffer(raw, dtype=dtype)
    if finite and not np.isfinite(a).all():
        raise MessageError("non-finite", f"{name} has NaN or inf")
    return a


def _flags(msg: dict, name: str, count: int) -> np.ndarray:
    a = _array(msg, name, U8, count)
    if (a > 1).any():
        raise MessageError("range", f"{name}: flags must be 0 or 1")
    return a.astype(bool)


def _pack(msg: dict) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


# ---------------------------------------------------------------------------------------
# Experience


@dataclass(frozen=True)
class Transition:
    """One step as the actor records it.  `action` is the agent's action, also when the
    supervisor replaced it (then `intervened` and, in supervised training, `terminal`)."""

    obs: np.ndarray
    action: float | np.ndarray
    reward: float
    next_obs: np.ndarray
    terminal: bool
    intervened: bool = False
    lap: bool = False
    policy_version: int = 0
    counterfactual: bool = False    # a candidate action the supervisor labelled, never driven
    first: bool = False             # the first of an episode: obs does not follow the car's previous
                                    # transition (a start, a reset, a hold, a restart), so no n-step
                                    # return may reach back across it
    reference: bool = False         # racing: the raceline's own action, let through by the supervisor (a
                                    # predicted transition): what the learner pulls its actor toward


def new_stream_id() -> str:
    """A fresh id for a car's sequence of seqs (one per spool)."""
    return secrets.token_hex(8)


def is_stream_id(text) -> bool:
    return isinstance(text, str) and _STREAM.fullmatch(text) is not None


@dataclass(frozen=True, eq=False)
class ExperienceBatch:
    """Transitions `seq, seq+1, ..., seq+n-1` of one car, column-wise.  Seqs count within
    a `stream`: the id of the actor's spool, new whenever the spool starts empty, so a
    wiped spool's restarted numbering is never mistaken for data already stored."""

    car: str
    stream: str                     # 16 hex digits
    seq: int
    policy_version: np.ndarray      # int64 (n,)
    obs: np.ndarray                 # float32 (n, obs_dim)
    action: np.ndarray              # float32 (n, action_dim)
    reward: np.ndarray              # float32 (n,)
    next_obs: np.ndarray            # float32 (n, obs_dim)
    terminal: np.ndarray            # bool (n,)
    intervened: np.ndarray          # bool (n,)
    lap: np.ndarray                 # bool (n,)
    counterfactual: np.ndarray      # bool (n,): labelled by the supervisor, not driven
    sent_at: float = 0.0            # sender's wall clock (time.time()) when encoded
    first: np.ndarray | None = None     # bool (n,): an episode's first transition (None: all False)
    reference: np.ndarray | None = None     # bool (n,): the raceline's own action (None: all False)

    def __post_init__(self):
        for name in ("first", "reference"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(len(self.reward), dtype=bool))

    @property
    def n(self) -> int:
        return len(self.reward)

    @property
    def end(self) -> int:
        """One past the last seq."""
        return self.seq + self.n

    def slice(self, start: int, stop: int) -> "ExperienceBatch":
        """The transitions with seqs in [start, stop) (clipped to this batch)."""
        i, j = max(start, self.seq) - self.seq, min(stop, self.end) - self.seq
        cut = slice(i, max(i, j))
        return ExperienceBatch(self.car, self.stream, self.seq + i, self.policy_version[cut], self.obs[cut],
                               self.action[cut], self.reward[cut], self.next_obs[cut],
                               self.terminal[cut], self.intervened[cut], self.lap[cut],
                               self.counterfactual[cut], self.sent_at, self.first[cut], self.reference[cut])

    @classmethod
    def from_transitions(cls, car: str, stream: str, seq: int, transitions: list,
                         sent_at: float = 0.0) -> "ExperienceBatch":
        """Stack transition-like objects (attributes as in `Transition`)."""
        ts = transitions
        return cls(car, stream, seq,
                   np.array([t.policy_version for t in ts], dtype=np.int64),
                   np.array([np.asarray(t.obs, np.float32) for t in ts], dtype=np.float32),
                   np.array([np.atleast_1d(np.asarray(t.action, np.float32)) for t in ts], dtype=np.float32),
                   np.array([t.reward for t in ts], dtype=np.float32),
                   np.array([np.asarray(t.next_obs, np.float32) for t in ts], dtype=np.float32),
                   np.array([t.terminal for t in ts], dtype=bool),
                   np.array([t.intervened for t in ts], dtype=bool),
                   np.array([t.lap for t in ts], dtype=bool),
                   np.array([getattr(t, "counterfactual", False) for t in ts], dtype=bool),
                   sent_at,
                   np.array([getattr(t, "first", False) for t in ts], dtype=bool),
                   np.array([getattr(t, "reference", False) for t in ts], dtype=bool))


_EXPERIENCE_FIELDS = ("car", "stream", "seq", "n", "obs_dim", "action_dim", "policy_version", "obs", "action",
                      "reward", "next_obs", "terminal", "intervened", "lap", "counterfactual",
                      "sent_at")


def encode_experience(b: ExperienceBatch) -> bytes:
    n = b.n
    obs_dim = b.obs.shape[1] if b.obs.ndim == 2 else 0
    action_dim = b.action.shape[1] if b.action.ndim == 2 else 1
    return _pack({
        "schema": SCHEMA_VERSION if action_dim == 1 else RACING_SCHEMA, "kind": "experience", "car": b.car, "stream": b.stream, "seq": int(b.seq),
        "n": n,
        "obs_dim": int(obs_dim), "action_dim": int(action_dim),
        "policy_version": np.ascontiguousarray(b.policy_version, I64).tobytes(),
        "obs": np.ascontiguousarray(b.obs, F32).tobytes(),
        "action": np.ascontiguousarray(b.action, F32).tobytes(),
        "reward": np.ascontiguousarray(b.reward, F32).tobytes(),
        "next_obs": np.ascontiguousarray(b.next_obs, F32).tobytes(),
        "terminal": np.ascontiguousarray(b.terminal, U8).tobytes(),
        "intervened": np.ascontiguousarray(b.intervened, U8).tobytes(),
        "lap": np.ascontiguousarray(b.lap, U8).tobytes(),
        "counterfactual": np.ascontiguousarray(b.counterfactual, U8).tobytes(),
        "first": np.ascontiguousarray(b.first, U8).tobytes(),
        "sent_at": float(b.sent_at),
        # a racing car's only (a steering learner's field set is as it was)
        **({"reference": np.ascontiguousarray(b.reference, U8).tobytes()} if action_dim > 1 else {}),
    })


def decode_experience(payload: bytes, obs_dim: int | None = None, action_dim: int | None = None) -> ExperienceBatch:
    """Validate and decode an experience batch; `obs_dim` and `action_dim`, if given,
    must match (a steering learner refuses a racing car's batches, and the reverse)."""
    m = _unpack(payload, MAX_EXPERIENCE_BYTES, "experience", _EXPERIENCE_FIELDS, optional=("first", "reference"))
    return _experience_from_map(m, obs_dim, action_dim)


def _experience_from_map(m: dict, obs_dim: int | None, action_dim: int | None) -> ExperienceBatch:
    car = _car(m)
    seq = _int(m, "seq", 0)
    n = _int(m, "n", 1, MAX_BATCH)
    d = _int(m, "obs_dim", 1, MAX_OBS_DIM)
    a = _int(m, "action_dim", 1, MAX_ACTION_DIM)
    if obs_dim is not None and d != obs_dim:
        raise MessageError("shape", f"obs_dim {d}, expected {obs_dim}")
    if (a == 1) != (m["schema"] == SCHEMA_VERSION):
        raise MessageError("schema", f"schema {m['schema']} with action_dim {a} (schema 1 is steering-only, "
                                     f"{RACING_SCHEMA} steering and speed)")
    if action_dim is not None and a != action_dim:
        raise MessageError("shape", f"action_dim {a}, expected {action_dim} (a "
                                    f"{'racing' if a > 1 else 'steering'} car's experience)")
    versions = _array(m, "policy_version", I64, n)
    if (versions < 0).any():
        raise MessageError("range", "policy_version must be >= 0")
    return ExperienceBatch(
        car, _stream(m), seq, versions,
        _array(m, "obs", F32, n * d, finite=True).reshape(n, d),
        _array(m, "action", F32, n * a, finite=True).reshape(n, a),
        _array(m, "reward", F32, n, finite=True),
        _array(m, "next_obs", F32, n * d, finite=True).reshape(n, d),
        _flags(m, "terminal", n), _flags(m, "intervened", n), _flags(m, "lap", n),
        _flags(m, "counterfactual", n), _float(m, "sent_at"),
        _flags(m, "first", n) if "first" in m else None,
        _flags(m, "reference", n) if "reference" in m else None)


# ---------------------------------------------------------------------------------------
# Ack and replay status


@dataclass(frozen=True)
class Ack:
    """The learner holds every transition of `car`'s `stream` up to and including `seq`
    durably (-1: none yet): the actor may delete them from its spool.  `stored` (>= `seq`;
    default `seq`) is how far it has stored them in replay, not yet durably: a
    flow-controlled simulated car paces itself by it, and deletes nothing on it."""

    car: str
    stream: str
    seq: int
    stored: int | None = None

    def __post_init__(self):
        if self.stored is None:
            object.__setattr__(self, "stored", self.seq)


def encode_ack(ack: Ack) -> bytes:
    msg = {"schema": SCHEMA_VERSION, "kind": "ack", "car": ack.car, "stream": ack.stream, "seq": int(ack.seq)}
    if ack.stored != ack.seq:               # left out when equal: what an older actor decodes
        msg["stored"] = int(ack.stored)
    return _pack(msg)


def decode_ack(payload: bytes) -> Ack:
    m = _unpack(payload, MAX_ACK_BYTES, "ack", ("car", "stream", "seq"), optional=("stored",))
    seq = _int(m, "seq", -1)
    stored = _int(m, "stored", -1) if "stored" in m else seq
    if stored < seq:
        raise MessageError("range", f"ack stored = {stored} below the durable seq {seq}")
    return Ack(_car(m), _stream(m), seq, stored)


@dataclass(frozen=True)
class ReplayStatus:
    """The last reply to an `experience/replay` query: the actor's spool is `stream` and
    holds seqs from `first` (everything below was acknowledged or dropped when the spool
    was full); its next seq is `next`; this reply's batches cover seqs below `upto`
    (0 and no batches when the query asked for another stream)."""

    car: str
    stream: str
    first: int
    next: int
    upto: int


def encode_replay_status(s: ReplayStatus) -> bytes:
    return _pack({"schema": SCHEMA_VERSION, "kind": "replay_status", "car": s.car, "stream": s.stream,
                  "first": int(s.first), "next": int(s.next), "upto": int(s.upto)})


def decode_replay_status(payload: bytes) -> ReplayStatus:
    m = _unpack(payload, MAX_REPLAY_STATUS_BYTES, "replay_status", ("car", "stream", "first", "next", "upto"))
    s = ReplayStatus(_car(m), _stream(m), _int(m, "first", 0), _int(m, "next", 0), _int(m, "upto", 0))
    if not s.first <= s.next or s.upto > s.next:
        raise MessageError("range", f"replay status first={s.first} next={s.next} upto={s.upto}")
    return s


def decode_replay_reply(payload: bytes, obs_dim: int | None = None,
                        action_dim: int | None = None) -> ExperienceBatch | ReplayStatus:
    """A reply to `experience/replay`: a batch, or the closing status."""
    if len(payload) <= MAX_REPLAY_STATUS_BYTES:
        try:
            return decode_replay_status(payload)
        except MessageError as e:
            if e.reason != "kind":
                raise
    return decode_experience(payload, obs_dim, action_dim)


# ---------------------------------------------------------------------------------------
# Policy


@dataclass(frozen=True, eq=False)
class PolicyMessage:
    weights: PolicyWeights
    sha256: str
    published_at: float         # publisher's wall clock (time.time()) at the put


def _plain(obj):
    """What `obj` becomes after a msgpack round trip (tuples -> lists), so the digest
    the publisher computes equals the one the receiver computes."""
    return msgpack.unpackb(msgpack.packb(obj, use_bin_type=True), raw=False)


def normalised(weights: PolicyWeights) -> PolicyWeights:
    """The same weights with the architecture in wire form and contiguous float32 arrays."""
    return PolicyWeights(int(weights.version), _plain(weights.architecture),
                         {k: np.ascontiguousarray(v, F32) for k, v in weights.arrays.items()})


def encode_policy(weights: PolicyWeights, published_at: float = 0.0) -> bytes:
    w = normalised(weights)
    return _pack({
        "schema": SCHEMA_VERSION if "speeds" not in w.architecture else RACING_SCHEMA, "kind": "policy",
        "version": w.version, "architecture": w.architecture,
        "arrays": {k: {"shape": list(a.shape), "data": a.tobytes()} for k, a in w.arrays.items()},
        "sha256": w.digest(), "published_at": float(published_at),
    })


def _architecture(m: dict) -> dict:
    arch = m["architecture"]
    keys = {"kind", "layers", "activation", "output", "scale"} | ({"speeds"} if m["schema"] == RACING_SCHEMA else set())
    if type(arch) is not dict or set(arch) != keys:
        raise MessageError("field", f"architecture must have {', '.join(sorted(keys))} (schema {m['schema']})")
    if (arch["kind"], arch["activation"], arch["output"]) != ("mlp", "relu", "tanh"):
        raise MessageError("range", f"unsupported architecture {arch['kind']!r}/{arch['activation']!r}/"
                                    f"{arch['output']!r}")
    layers = arch["layers"]
    if (type(layers) is not list or not 2 <= len(layers) <= MAX_LAYERS
            or any(type(n) is not int or not 1 <= n <= MAX_LAYER_WIDTH for n in layers)):
        raise MessageError("range", "architecture layers must be 2-16 ints in [1, 65536]")
    scale = arch["scale"]
    if type(scale) is not float or not math.isfinite(scale) or scale <= 0:
        raise MessageError("range", f"architecture scale {scale!r} must be a positive finite float")
    speeds = arch.get("speeds")
    if speeds is not None and not (type(speeds) is list and len(speeds) == 2
                                   and all(type(v) is float and math.isfinite(v) for v in speeds)
                                   and 0 <= speeds[0] < speeds[1]):
        raise MessageError("range", f"architecture speeds {speeds!r} must be [low, high] m/s, 0 <= low < high")
    if layers[-1] != (1 if speeds is None else 2):
        raise MessageError("shape", f"{layers[-1]} outputs for a {'racing' if speeds else 'steering'} policy")
    return arch


def decode_policy(payload: bytes, gate: VersionGate | None = None) -> PolicyMessage:
    """Validate and decode policy weights: schema, architecture, every array's name and
    shape, finite values, the sha256, and (with `gate`) a newer version than the last
    accepted.  The gate is only advanced by the caller (`gate.accept`) once it uses them."""
    m = _unpack(payload, MAX_POLICY_BYTES, "policy", ("version", "architecture", "arrays", "sha256",
                                                      "published_at"))
    version = _int(m, "version", 0)
    if gate is not None:
        gate.check(version)
    arch = _architecture(m)
    arrays_in = m["arrays"]
    expected = dict(layer_names(arch))
    if type(arrays_in) is not dict or set(arrays_in) != set(expected):
        got = sorted(arrays_in) if type(arrays_in) is dict else type(arrays_in).__name__
        raise MessageError("field", f"arrays {got} do not match the architecture {sorted(expected)}")
    arrays = {}
    for name, shape in expected.items():
        entry = arrays_in[name]
        if type(entry) is not dict or set(entry) != {"shape", "data"}:
            raise MessageError("field", f"arrays.{name} must have shape and data")
        if entry["shape"] != list(shape):
            raise MessageError("shape", f"{name}: shape {entry['shape']!r}, expected {list(shape)}")
        arrays[name] = _array(entry, "data", F32, int(np.prod(shape)), finite=True).reshape(shape)
    sha = _text(m, "sha256", 64)
    weights = PolicyWeights(version, arch, arrays)
    if weights.digest() != sha:
        raise MessageError("sha256", f"sha256 {sha[:12]}... does not match the weights")
    return PolicyMessage(weights, sha, _float(m, "published_at"))


# ---------------------------------------------------------------------------------------
# Telemetry


@dataclass(frozen=True, eq=False)
class Telemetry:
    """One control step as viewers and recorders see it."""

    car: str
    step: int
    time: float                         # actor's wall clock (time.time())
    pose: tuple[float, float, float]    # x, y, yaw (map frame)
    speed: float
    steer_agent: float                  # what the policy asked for (rad)
    steer_applied: float                # what went to the car (rad)
    intervened: bool
    policy_version: int
    reward: float = 0.0
    laps: int = 0
    collision: bool = False
    emergency: str = ""                 # why the car was stopped, "" when it was not
    scan: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # ranges (m), maybe decimated
    scan_angle_min: float = 0.0
    scan_angle_increment: float = 0.0   # between the beams sent
    speed_agent: float | None = None    # a racing car (schema 2): the speed the policy asked for (m/s) ...
    speed_applied: float | None = None  # ... and the one commanded


_TELEMETRY_FIELDS = ("car", "step", "time", "pose", "speed", "steer_agent", "steer_applied", "intervened",
                     "policy_version", "reward", "laps", "collision", "emergency", "scan", "scan_angle_min",
                     "scan_angle_increment")


def encode_telemetry(t: Telemetry) -> bytes:
    racing = t.speed_agent is not None
    extra = {"speed_agent": float(t.speed_agent), "speed_applied": float(t.speed_applied)} if racing else {}
    return _pack({
        **extra, "schema": RACING_SCHEMA if racing else SCHEMA_VERSION, "kind": "telemetry", "car": t.car, "step": int(t.step), "time": float(t.time),
        "pose": [float(v) for v in t.pose], "speed": float(t.speed), "steer_agent": float(t.steer_agent),
        "steer_applied": float(t.steer_applied), "intervened": bool(t.intervened),
        "policy_version": int(t.policy_version), "reward": float(t.reward), "laps": int(t.laps),
        "collision": bool(t.collision), "emergency": str(t.emergency),
        "scan": np.ascontiguousarray(t.scan, F32).tobytes(), "scan_angle_min": float(t.scan_angle_min),
        "scan_angle_increment": float(t.scan_angle_increment),
    })


def decode_telemetry(payload: bytes) -> Telemetry:
    racing = ("speed_agent", "speed_applied")
    m = _unpack(payload, MAX_TELEMETRY_BYTES, "telemetry", _TELEMETRY_FIELDS, optional=racing)
    present = [k in m for k in racing]
    if any(present) != all(present) or all(present) != (m["schema"] == RACING_SCHEMA):
        raise MessageError("field", f"telemetry: schema {m['schema']} with {sorted(k for k in racing if k in m)} "
                                    f"(schema 2 carries speed_agent and speed_applied, schema 1 neither)")
    pose = m["pose"]
    if type(pose) is not list or len(pose) != 3:
        raise MessageError("shape", "pose must be [x, y, yaw]")
    pose = tuple(_float({"pose": p}, "pose") for p in pose)
    raw = m["scan"]
    if type(raw) is not bytes or len(raw) % 4 or len(raw) // 4 > MAX_SCAN_BEAMS:
        raise MessageError("shape", f"scan must be float32 bytes of at most {MAX_SCAN_BEAMS} beams")
    scan = _array(m, "scan", F32, len(raw) // 4)
    if np.isnan(scan).any():                            # inf is a valid "no return" range
        raise MessageError("non-finite", "scan has NaN")
    return Telemetry(_car(m), _int(m, "step", 0), _float(m, "time"), pose, _float(m, "speed"),
                     _float(m, "steer_agent"), _float(m, "steer_applied"), _bool(m, "intervened"),
                     _int(m, "policy_version", 0), _float(m, "reward"), _int(m, "laps", 0),
                     _bool(m, "collision"), _text(m, "emergency"), scan, _float(m, "scan_angle_min"),
                     _float(m, "scan_angle_increment"),
                     *((_float(m, "speed_agent"), _float(m, "speed_applied")) if "speed_agent" in m else ()))


# ---------------------------------------------------------------------------------------
# Learner statistics (for viewers)


@dataclass(frozen=True)
class LearnerReport:
    """The learner's figures at `time` (its wall clock); a loss or Q is None until the
    first update computed it."""

    time: float
    updates: int
    updates_per_s: float
    stored: int                         # transitions stored so far
    buffer_size: int                    # transitions in replay now
    policy_version: int
    critic_loss: float | None = None
    actor_loss: float | None = None
    q: float | None = None

    def row(self) -> dict:
        """As `Recorder.log_learner` takes it."""
        return {"updates": self.updates, "updates_per_s": self.updates_per_s, "buffer_size": self.buffer_size,
                "policy_version": self.policy_version, "critic_loss": self.critic_loss,
                "actor_loss": self.actor_loss, "q": self.q, "wall": self.time}


_LEARNER_STATS_FIELDS = ("time", "updates", "updates_per_s", "stored", "buffer_size", "policy_version",
                         "critic_loss", "actor_loss", "q")
_OPTIONAL = ("critic_loss", "actor_loss", "q")


def encode_learner_stats(r: LearnerReport) -> bytes:
    def opt(v):
        return float(v) if v is not None and math.isfinite(float(v)) else None

    return _pack({"schema": SCHEMA_VERSION, "kind": "learner_stats", "time": float(r.time),
                  "updates": int(r.updates), "updates_per_s": float(r.updates_per_s), "stored": int(r.stored),
                  "buffer_size": int(r.buffer_size), "policy_version": int(r.policy_version),
                  **{name: opt(getattr(r, name)) for name in _OPTIONAL}})


def decode_learner_stats(payload: bytes) -> LearnerReport:
    m = _unpack(payload, MAX_LEARNER_STATS_BYTES, "learner_stats", _LEARNER_STATS_FIELDS)
    optional = {name: None if m[name] is None else _float(m, name) for name in _OPTIONAL}
    return LearnerReport(_float(m, "time"), _int(m, "updates", 0), _float(m, "updates_per_s"), _int(m, "stored", 0),
                         _int(m, "buffer_size", 0), _int(m, "policy_version", 0), **optional)
