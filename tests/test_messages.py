"""Codecs: round trips, and every decoder refusing bad payloads with a counted reason."""

import logging
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import messages as m
from shared.messages import Ack, ExperienceBatch, MessageError, Rejections, ReplayStatus, Telemetry, VersionGate
from shared.policy import PolicyWeights

from wire_util import STREAM, make_batch, make_weights


def repack(payload, **changes):
    """The payload re-encoded with some fields changed (None deletes a field)."""
    d = msgpack.unpackb(payload, raw=False)
    for k, v in changes.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


def reason(fn, *args, **kw):
    with pytest.raises(MessageError) as e:
        fn(*args, **kw)
    return e.value.reason


# --- experience ------------------------------------------------------------------------

def test_experience_round_trip_is_exact():
    b = make_batch()
    out = m.decode_experience(m.encode_experience(b))
    assert (out.car, out.seq, out.n, out.end, out.sent_at) == ("car1", 100, 20, 120, 1234.5)
    for name in ("policy_version", "obs", "action", "reward", "next_obs", "terminal", "intervened", "lap"):
        assert np.array_equal(getattr(out, name), getattr(b, name)), name
    assert out.obs.dtype == np.float32 and out.obs.shape == (20, 20) and out.action.shape == (20, 1)
    assert out.terminal.dtype == bool and out.lap.sum() == 1


def test_experience_arrays_are_packed_bytes_not_lists():
    raw = msgpack.unpackb(m.encode_experience(make_batch()), raw=False)
    for name in ("obs", "action", "reward", "next_obs", "terminal", "intervened", "lap", "policy_version"):
        assert isinstance(raw[name], bytes), name
    assert len(m.encode_experience(make_batch(n=20))) < 20 * (2 * 20 * 4 + 20) + 400


def test_batch_slice_keeps_seqs_aligned():
    b = make_batch(n=10, seq=50)
    s = b.slice(53, 57)
    assert (s.seq, s.n) == (53, 4)
    assert np.array_equal(s.obs, b.obs[3:7]) and np.array_equal(s.policy_version, b.policy_version[3:7])
    assert b.slice(40, 52).n == 2 and b.slice(70, 80).n == 0


def test_experience_rejections_name_their_reason():
    good = m.encode_experience(make_batch())
    n = 20
    nan_obs = np.zeros((n, 20), np.float32)
    nan_obs[3, 4] = np.nan
    inf_reward = np.zeros(n, np.float32)
    inf_reward[0] = np.inf
    cases = {
        "oversize": b"\x00" * (m.MAX_EXPERIENCE_BYTES + 1),
        "malformed": b"\xc1\xff garbage",
        "schema": repack(good, schema=2),
        "kind": repack(good, kind="policy"),
        "field": repack(good, lap=None),
        "type": repack(good, seq="100"),
        "shape": repack(good, obs=b"\x00" * 12),
        "non-finite": repack(good, obs=nan_obs.tobytes()),
        "range": repack(good, terminal=bytes([2] * n)),
        "car": repack(good, car="car*1"),
        "stream": repack(good, stream="XYZ"),
    }
    for want, payload in cases.items():
        assert reason(m.decode_experience, payload) == want, want
    assert reason(m.decode_experience, repack(good, reward=inf_reward.tobytes())) == "non-finite"
    assert reason(m.decode_experience, repack(good, extra=1)) == "field"
    assert reason(m.decode_experience, repack(good, seq=-1)) == "range"
    assert reason(m.decode_experience, repack(good, n=0)) == "range"
    assert reason(m.decode_experience, repack(good, seq=True)) == "type"
    assert reason(m.decode_experience, good, obs_dim=30) == "shape"
    assert reason(m.decode_experience, "text") == "type"
    assert reason(m.decode_experience, msgpack.packb([1, 2])) == "malformed"


def test_oversize_is_refused_before_unpacking(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("unpacked an oversize payload")
    monkeypatch.setattr(m.msgpack, "unpackb", boom)
    assert reason(m.decode_experience, b"\x80" * (m.MAX_EXPERIENCE_BYTES + 1)) == "oversize"
    assert reason(m.decode_policy, b"\x80" * (m.MAX_POLICY_BYTES + 1)) == "oversize"
    assert reason(m.decode_ack, b"\x80" * (m.MAX_ACK_BYTES + 1)) == "oversize"
    assert reason(m.decode_telemetry, b"\x80" * (m.MAX_TELEMETRY_BYTES + 1)) == "oversize"


# --- ack, replay status ----------------------------------------------------------------

def test_ack_and_replay_status_round_trip_and_validate():
    assert m.decode_ack(m.encode_ack(Ack("car1", STREAM, 41))) == Ack("car1", STREAM, 41)
    assert m.decode_ack(m.encode_ack(Ack("car1", STREAM, -1))).seq == -1
    assert reason(m.decode_ack, repack(m.encode_ack(Ack("car1", STREAM, 4)), seq=-2)) == "range"
    s = ReplayStatus("car1", STREAM, 20, 80, 60)
    assert m.decode_replay_status(m.encode_replay_status(s)) == s
    assert reason(m.decode_replay_status, m.encode_replay_status(ReplayStatus("car1", STREAM, 90, 80, 60))) == "range"
    assert m.decode_replay_reply(m.encode_replay_status(s)) == s
    small = make_batch(n=1)
    assert isinstance(m.decode_replay_reply(m.encode_experience(small)), ExperienceBatch)
    assert reason(m.decode_replay_reply, m.encode_ack(Ack("car1", STREAM, 1))) == "kind"


def test_ack_stored_is_optional_at_least_seq_and_validated():
    progress = Ack("car1", STREAM, 41, 97)                      # durable to 41, in replay to 97
    assert m.decode_ack(m.encode_ack(progress)) == progress
    assert Ack("car1", STREAM, 41).stored == 41
    durable_only = m.encode_ack(Ack("car1", STREAM, 41))
    assert "stored" not in msgpack.unpackb(durable_only, raw=False)     # what an older actor decodes
    assert m.decode_ack(durable_only).stored == 41              # an older learner's ack: stored = seq
    good = m.encode_ack(progress)
    assert reason(m.decode_ack, repack(good, stored=40)) == "range"     # below the durable seq
    assert reason(m.decode_ack, repack(good, stored="97")) == "type"
    assert m.decode_ack(repack(good, stored=None)) == Ack("car1", STREAM, 41)      # (None: left out)
    assert reason(m.decode_ack, repack(good, stored=True)) == "type"
    assert reason(m.decode_ack, repack(good, extra=1)) == "field"
    assert reason(m.decode_ack, repack(good, seq=None)) == "field"     # the durable seq is not optional


# --- policy ----------------------------------------------------------------------------

def test_policy_round_trip_keeps_weights_and_digest():
    w = make_weights()
    msg = m.decode_policy(m.encode_policy(w, published_at=99.5))
    assert msg.weights.version == 3 and msg.published_at == 99.5
    assert msg.sha256 == w.digest() == msg.weights.digest()
    for name, a in w.arrays.items():
        assert np.array_equal(msg.weights.arrays[name], a)


def test_policy_with_tuple_layers_still_verifies():
    w = make_weights()
    arch = dict(w.architecture, layers=tuple(w.architecture["layers"]))
    assert m.decode_policy(m.encode_policy(PolicyWeights(3, arch, w.arrays))).weights.version == 3


def test_policy_rejections():
    w = make_weights()
    good = m.encode_policy(w)
    raw = msgpack.unpackb(good, raw=False)
    bad_nan = dict(raw["arrays"])
    arr = np.array(w.arrays["l1.weight"])
    arr[0, 0] = np.nan
    bad_nan["l1.weight"] = {"shape": [100, 100], "data": arr.tobytes()}
    bad_shape = dict(raw["arrays"], **{"l0.weight": {"shape": [20, 100], "data": w.arrays["l0.weight"].tobytes()}})
    short = dict(raw["arrays"], **{"l0.bias": {"shape": [100], "data": b"\x00" * 396}})
    missing = {k: v for k, v in raw["arrays"].items() if k != "l2.bias"}
    tampered = dict(raw["arrays"])
    t = np.array(w.arrays["l2.bias"])
    t[0] += 1.0
    tampered["l2.bias"] = {"shape": [1], "data": t.tobytes()}
    assert reason(m.decode_policy, repack(good, arrays=bad_nan)) == "non-finite"
    assert reason(m.decode_policy, repack(good, arrays=bad_shape)) == "shape"
    assert reason(m.decode_policy, repack(good, arrays=short)) == "shape"
    assert reason(m.decode_policy, repack(good, arrays=missing)) == "field"
    assert reason(m.decode_policy, repack(good, arrays=tampered)) == "sha256"
    assert reason(m.decode_policy, repack(good, sha256="0" * 64)) == "sha256"
    assert reason(m.decode_policy, repack(good, architecture=dict(raw["architecture"], activation="gelu"))) == "range"
    assert reason(m.decode_policy, repack(good, architecture=dict(raw["architecture"], layers=[20] * 40))) == "range"
    assert reason(m.decode_policy, repack(good, architecture=dict(raw["architecture"], scale=float("inf")))) == "range"
    assert reason(m.decode_policy, repack(good, version=-1)) == "range"
    assert reason(m.decode_policy, repack(good, schema=0)) == "schema"


def test_policy_versions_must_increase_at_the_receiver():
    gate = VersionGate()
    for v in (0, 1, 5):
        gate.accept(m.decode_policy(m.encode_policy(make_weights(v)), gate).weights.version)
    assert reason(m.decode_policy, m.encode_policy(make_weights(5)), gate) == "stale version"   # replayed
    assert reason(m.decode_policy, m.encode_policy(make_weights(4)), gate) == "stale version"   # older
    assert gate.current == 5


# --- telemetry -------------------------------------------------------------------------

def test_telemetry_round_trip_and_rejections():
    scan = np.linspace(0.5, 30, 1080).astype(np.float32)
    scan[5] = np.inf                                            # no return: a valid range
    t = Telemetry("car1", 42, 1000.25, (1.0, -2.0, 0.5), 2.0, 0.3, 0.1, True, 7, -1.0, 2, False, "scan stale",
                  scan, -2.35, 0.00435)
    out = m.decode_telemetry(m.encode_telemetry(t))
    assert (out.car, out.step, out.pose, out.intervened, out.policy_version, out.laps, out.emergency) == \
        ("car1", 42, (1.0, -2.0, 0.5), True, 7, 2, "scan stale")
    assert np.array_equal(out.scan, scan)
    good = m.encode_telemetry(t)
    assert reason(m.decode_telemetry, repack(good, pose=[1.0, 2.0])) == "shape"
    assert reason(m.decode_telemetry, repack(good, speed=float("nan"))) == "non-finite"
    assert reason(m.decode_telemetry, repack(good, scan=np.full(3, np.nan, np.float32).tobytes())) == "non-finite"
    assert reason(m.decode_telemetry, repack(good, scan=b"\x00" * 7)) == "shape"
    assert reason(m.decode_telemetry, repack(good, intervened=1)) == "type"
    assert reason(m.decode_telemetry, repack(good, emergency="x" * 1000)) == "range"


# --- counting --------------------------------------------------------------------------

def test_rejections_count_by_reason_and_log_each_reason_once(caplog):
    r = Rejections("experience")
    with caplog.at_level(logging.WARNING, logger="viable.wire"):
        for payload in (b"\xc1", b"\xc1", m.encode_ack(Ack("car1", STREAM, 1)), b"\xc1"):
            try:
                m.decode_experience(payload)
            except MessageError as e:
                r.count(e, "viable/lab/car1/experience")
    assert r.as_dict() == {"malformed": 3, "kind": 1} and r.total == 4
    assert len(caplog.records) == 2
    assert "viable/lab/car1/experience" in caplog.records[0].getMessage()


# --- property: decoders never crash, only refuse ----------------------------------------

DECODERS = (m.decode_experience, m.decode_policy, m.decode_ack, m.decode_telemetry, m.decode_replay_reply)
GOOD = (m.encode_experience(make_batch(n=3)), m.encode_policy(make_weights()), m.encode_ack(Ack("car1", STREAM, 5, 9)),
        m.encode_telemetry(Telemetry("car1", 1, 1.0, (0.0, 0.0, 0.0), 1.0, 0.0, 0.0, False, 0)),
        m.encode_replay_status(ReplayStatus("car1", STREAM, 0, 10, 10)))

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats(allow_subnormal=False) | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=6),
    max_leaves=20)


def _only_refuses(decoder, payload):
    try:
        decoder(payload)
    except MessageError as e:
        assert e.reason in {"oversize", "malformed", "schema", "kind", "field", "type", "shape", "range",
                            "non-finite", "sha256", "car", "stream"}


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=512))
def test_random_bytes_are_refused_not_crashed(data):
    for decoder in DECODERS:
        _only_refuses(decoder, data)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(value=msgpack_values)
def test_random_msgpack_values_are_refused_not_crashed(value):
    payload = msgpack.packb(value, use_bin_type=True)
    for decoder in DECODERS:
        _only_refuses(decoder, payload)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(which=st.integers(0, len(GOOD) - 1), field=st.integers(0, 20), value=msgpack_values)
def test_one_field_replaced_is_decoded_or_refused(which, field, value):
    d = msgpack.unpackb(GOOD[which], raw=False)
    key = sorted(d)[field % len(d)]
    d[key] = value
    payload = msgpack.packb(d, use_bin_type=True)
    for decoder in DECODERS:
        _only_refuses(decoder, payload)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(which=st.integers(0, len(GOOD) - 1), cut=st.integers(0, 10_000), flip=st.integers(0, 255))
def test_truncated_or_flipped_payloads_are_refused_not_crashed(which, cut, flip):
    good = GOOD[which]
    i = cut % len(good)
    for payload in (good[:i], good[:i] + bytes([good[i] ^ flip]) + good[i + 1:]):
        for decoder in DECODERS:
            _only_refuses(decoder, payload)


def test_unexpected_keys_of_mixed_types_are_refused_with_a_reason():
    """A map whose extra keys are of several types (a str and a bytes key, as fuzzing
    made) is refused as a `field` error naming them, not a TypeError from sorting them."""
    payload = msgpack.packb({"schema": m.SCHEMA_VERSION, "kind": "x", "a": 1, "zz": 2, b"yy": 3}, use_bin_type=True)
    with pytest.raises(MessageError) as e:
        m._unpack(payload, 1 << 20, "x", ["a"])
    assert e.value.reason == "field" and "zz" in e.value.detail and "yy" in e.value.detail
