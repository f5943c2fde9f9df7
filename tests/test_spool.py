"""The actor's on-disk spool: bounded, atomic, restart-safe, loss counted."""

import json

import pytest

from shared.messages import ExperienceBatch, decode_experience, encode_experience
from vehicle.spool import Spool

from wire_util import make_transitions


def add(spool, n=10, car="car1", stream=None):
    seq = spool.allocate(n)
    payload = encode_experience(ExperienceBatch.from_transitions(car, stream or spool.stream, seq,
                                                                 make_transitions(n, seed=seq)))
    spool.append(seq, n, payload)
    return seq


def test_append_get_range_and_ack(tmp_path):
    s = Spool(tmp_path)
    seqs = [add(s) for _ in range(5)]
    assert seqs == [0, 10, 20, 30, 40] and s.next_seq == 50 and len(s) == 5
    got = s.get_range(15, 32)
    assert [b.seq for b, _ in got] == [10, 20, 30]
    assert decode_experience(got[0][1]).seq == 10
    assert [b.seq for b, _ in s.get_range(0, 100, limit=2)] == [0, 10]
    assert s.ack(24) == 2                                   # batch 20-29 is only partly acknowledged
    assert s.first_seq == 20 and len(s) == 3
    assert s.ack(10) == 0                                   # an older ack changes nothing
    assert s.ack(49) == 3 and len(s) == 0 and s.first_seq == 50
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_restart_reloads_batches_and_continues_numbering(tmp_path):
    s = Spool(tmp_path)
    for _ in range(4):
        add(s)
    s.ack(19)
    s2 = Spool(tmp_path)
    assert s2.next_seq == 40 and s2.acked == 19 and [b.seq for b in s2.batches] == [20, 30]
    assert add(s2) == 40


def test_numbering_continues_after_everything_was_acknowledged(tmp_path):
    s = Spool(tmp_path)
    add(s), add(s)
    s.ack(19)
    assert Spool(tmp_path).next_seq == 20


def test_full_spool_drops_the_oldest_and_counts_the_loss(tmp_path):
    s = Spool(tmp_path, max_batches=3)
    for _ in range(5):
        add(s)
    assert [b.seq for b in s.batches] == [20, 30, 40]
    assert (s.lost_batches, s.lost_transitions) == (2, 20)
    assert Spool(tmp_path, max_batches=3).lost_transitions == 20     # the count survives a restart
    by_bytes = Spool(tmp_path / "b", max_bytes=2 * s.batches[0].size + 10)
    for _ in range(4):
        add(by_bytes)
    assert len(by_bytes) == 2 and by_bytes.lost_transitions == 20


def test_corrupt_and_partial_files_are_removed_and_counted(tmp_path):
    s = Spool(tmp_path)
    for _ in range(3):
        add(s)
    victim = tmp_path / s.batches[1].name
    victim.write_bytes(victim.read_bytes()[:50])            # damaged on disk
    (tmp_path / "00000000000000000099-000010.batch.tmp").write_bytes(b"half")   # a write cut short
    (tmp_path / "junk.batch").write_bytes(b"?")
    s2 = Spool(tmp_path)
    assert [b.seq for b in s2.batches] == [0, 20] and s2.corrupt == 2 and s2.next_seq == 30
    assert not list(tmp_path.glob("*.tmp"))


def test_a_batch_of_another_car_is_not_loaded(tmp_path):
    s = Spool(tmp_path, car="car1")
    add(s, car="car2")
    assert len(Spool(tmp_path, car="car1")) == 0


def test_unreadable_state_file_does_not_stop_the_spool(tmp_path):
    s = Spool(tmp_path)
    add(s)
    (tmp_path / "state.json").write_text("{not json")
    s2 = Spool(tmp_path)
    assert s2.next_seq == 10 and s2.corrupt == 1
    (tmp_path / "state.json").write_text(json.dumps({"next_seq": "x"}))
    assert Spool(tmp_path).next_seq == 10


def test_bad_limits_are_refused(tmp_path):
    with pytest.raises(ValueError):
        Spool(tmp_path, max_batches=0)


def test_a_spool_keeps_its_stream_and_a_wiped_one_starts_a_new_stream(tmp_path):
    s = Spool(tmp_path / "a")
    assert len(s.stream) == 16
    add(s), add(s)
    assert Spool(tmp_path / "a").stream == s.stream
    (tmp_path / "a" / "state.json").unlink()                 # state lost: the batches name the stream
    again = Spool(tmp_path / "a")
    assert again.stream == s.stream and again.next_seq == 20
    wiped = Spool(tmp_path / "b")
    assert wiped.stream != s.stream and wiped.next_seq == 0


def test_a_batch_of_another_stream_is_not_loaded(tmp_path):
    s = Spool(tmp_path)
    add(s)
    add(s, stream="f" * 16)
    s2 = Spool(tmp_path)
    assert [b.seq for b in s2.batches] == [0] and s2.corrupt == 1


def test_batches_the_disk_refuses_are_kept_in_memory(tmp_path, monkeypatch):
    import vehicle.spool as spool_module
    s = Spool(tmp_path, max_batches=3)
    add(s)

    def full_disk(path, data):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(spool_module, "write_atomic", full_disk)
    for _ in range(3):
        add(s)
    assert s.write_errors == 6 and s.stats()["in_memory"] == 3          # 3 batches + 3 state files
    assert [b.seq for b in s.batches] == [10, 20, 30] and s.lost_transitions == 10
    assert [decode_experience(p).seq for _, p in s.get_range(0, 100)] == [10, 20, 30]
    s.ack(29)
    assert s.stats()["in_memory"] == 1 and [b.seq for b in s.batches] == [30]
