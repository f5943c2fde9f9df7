"""Crash-safe files: every file is written through `shared.atomic` (write, fsync, rename,
fsync the directory) and verified on load -- a write that fails leaves the old file, a
file damaged later is refused or counted, never half-used."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

from shared.atomic import write_atomic, write_json
from shared.errors import InputError
from vehicle.spool import PRODUCED, ProducedCounter, Spool

from tests.fault_scenarios import corrupt
from wire_util import make_batch

ROOT = Path(__file__).resolve().parents[1]


def test_write_atomic_syncs_file_and_directory_and_replaces(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.fstat(fd).st_mode), real(fd)))
    path = tmp_path / "a.json"
    write_json(path, {"x": 1})
    write_atomic(path, b"new")
    assert path.read_bytes() == b"new"
    files = sum(1 for mode in synced if not os.path.stat.S_ISDIR(mode))
    dirs = sum(1 for mode in synced if os.path.stat.S_ISDIR(mode))
    assert files == 2 and dirs == 2, "each write: the file, then the directory (the rename)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"], "no temporary file left"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "policy.npz"
    path.write_bytes(b"old")

    def half_then_fail(f):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        write_atomic(path, half_then_fail)
    assert path.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [path]


def test_nothing_writes_files_around_the_atomic_helper():
    """Run outputs, checkpoints, kernels, policies, spools: no module writes a file in
    place or renames a temporary of its own (streamed CSV logs are appended, not replaced)."""
    pattern = re.compile(r"\.write_text\(|\.write_bytes\(|os\.replace\(|\.replace\(tmp|tmp\.replace\(|np\.savez?\(\w+,")
    offenders = []
    for folder in ("shared", "vehicle", "learner", "kernels", "viable"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "atomic.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line) and "write_atomic(" not in line:
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, offenders


def test_checkpoint_damaged_truncated_or_foreign_is_one_input_error(tmp_path):
    from learner.replay import ReplayBuffer
    from learner.td3 import TD3, TD3Config, load_checkpoint, previous_checkpoint, save_checkpoint

    cfg = TD3Config(hidden=(8, 8), buffer_size=32)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, TD3(cfg), ReplayBuffer(32, cfg.obs_size), {"version": 1}, keep_previous=True)
    save_checkpoint(path, TD3(cfg), ReplayBuffer(32, cfg.obs_size), {"version": 2}, keep_previous=True)
    assert load_checkpoint(previous_checkpoint(path)).extra["version"] == 1, "the one before is kept"
    corrupt(path)
    with pytest.raises(InputError, match="sha256 mismatch"):
        load_checkpoint(path)
    path.write_bytes(previous_checkpoint(path).read_bytes()[:-100])
    with pytest.raises(InputError, match="truncated"):
        load_checkpoint(path)
    path.write_bytes(b"PK\x03\x04 not a torch file")
    with pytest.raises(InputError, match="cannot read checkpoint"):
        load_checkpoint(path)


def test_learner_falls_back_to_the_previous_checkpoint(tmp_path):
    """(The whole fault, with the car's spool filling the gap: tests/test_faults.py.)"""
    import zenoh

    from learner.learner_node import CHECKPOINT, LearnerNode, LearnerNodeConfig
    from learner.td3 import TD3Config, previous_checkpoint
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config

    cfg = LearnerNodeConfig(td3=TD3Config(hidden=(8, 8), buffer_size=64))
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        node = LearnerNode(s, FleetKeys("t"), tmp_path, cfg)
        node.trainer.version = 7
        node.checkpoint()
        node.trainer.version = 8
        node.checkpoint()
        node.receiver.close()
        corrupt(tmp_path / CHECKPOINT)
        again = LearnerNode(s, FleetKeys("t"), tmp_path, cfg)
        again.receiver.close()
    assert again.resumed_from == previous_checkpoint(tmp_path / CHECKPOINT).name and again.version == 7
    assert "sha256" in again.checkpoint_problems[0]
    assert (tmp_path / f"{CHECKPOINT}.corrupt").is_file()


def test_a_resumed_learner_numbers_new_weights_above_every_version_it_sent(tmp_path):
    """Weights sent after the last checkpoint keep their numbers: a learner that dies then
    and resumes from that checkpoint must not give a number to two policies."""
    import zenoh

    from learner.learner_node import PUBLISHED, LearnerNode, LearnerNodeConfig
    from learner.policy_publisher import RESERVED
    from learner.td3 import TD3Config
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config

    cfg = LearnerNodeConfig(td3=TD3Config(hidden=(8, 8), buffer_size=64))
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        node = LearnerNode(s, FleetKeys("t"), tmp_path, cfg)
        node.checkpoint()                                  # at version 0
        node.publisher.start()
        try:
            for _ in range(3):                             # versions 1, 2, 3 go out after it
                node._publish()
                deadline = time.monotonic() + 10
                while node.publisher.latest_version < node.version and time.monotonic() < deadline:
                    time.sleep(0.01)
        finally:
            node.publisher.close()
            node.receiver.close()
        # reserved once, at the first send, for the next RESERVED: one wait for the disk, not three
        assert node.publisher.latest_version == 3 and (tmp_path / PUBLISHED).read_text() == f"{1 + RESERVED}\n"
        again = LearnerNode(s, FleetKeys("t"), tmp_path, cfg)          # the learner died: resumed
        again.receiver.close()
    assert again.resumed_from == "checkpoint.pt"
    assert again.trainer.publish().version == 2 + RESERVED, "above every version sent, not the checkpoint's 0"


def test_a_damaged_published_version_file_is_a_one_line_error_naming_it(tmp_path):
    import zenoh

    from learner.learner_node import PUBLISHED, LearnerNode, LearnerNodeConfig
    from learner.td3 import TD3Config
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config

    cfg = LearnerNodeConfig(td3=TD3Config(hidden=(8, 8), buffer_size=64))
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        for text in ("seven\n", f"{1 << 63}\n", "-3\n"):
            (tmp_path / PUBLISHED).write_text(text)
            with pytest.raises(InputError, match=f"{PUBLISHED}.*not a policy version number"):
                LearnerNode(s, FleetKeys("t"), tmp_path, cfg)


def test_weights_go_out_when_their_version_cannot_be_recorded(tmp_path):
    import zenoh

    from learner.policy_publisher import PolicyPublisher
    from learner.td3 import TD3, TD3Config
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config

    weights = TD3(TD3Config(hidden=(8, 8), buffer_size=64)).policy_weights(5)
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        with PolicyPublisher(s, FleetKeys("t"), record=tmp_path / "gone" / "published_version") as pub:
            pub.publish(weights)
            deadline = time.monotonic() + 10
            while pub.latest_version < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
    assert pub.latest_version == 5 and pub.published == 1 and pub.record_errors == 1


def test_a_spooled_batch_damaged_on_disk_is_counted_lost_not_replayed(tmp_path):
    spool = Spool(tmp_path, car="car1")
    for n in (3, 4):
        seq = spool.next_seq
        spool.append(seq, n, _encoded(spool, seq, n))
    first = spool.batches[0]
    corrupt(tmp_path / first.name)
    got = spool.get_range(0, 100)
    assert [b.seq for b, _ in got] == [3], "only the intact batch is replayed"
    assert spool.lost_transitions == 3 and spool.corrupt == 1
    corrupt(tmp_path / spool.batches[0].name)
    reloaded = Spool(tmp_path, car="car1")                     # verified on load, too
    assert reloaded.batches == [] and reloaded.corrupt == 1 and reloaded.next_seq == 7


def test_transitions_a_kill_caught_before_the_spool_are_counted(tmp_path):
    spool = Spool(tmp_path, car="car1")
    spool.append(0, 3, _encoded(spool, 0, 3))
    counter = ProducedCounter(tmp_path / PRODUCED, spool.stream, spool.next_seq)
    counter.set(3 + 5)                     # five more handed to the sender, then kill -9
    del counter
    restarted = Spool(tmp_path, car="car1")
    assert restarted.next_seq == 8 and restarted.unspooled == 5 and restarted.stats()["unspooled"] == 5


def _encoded(spool: Spool, seq: int, n: int) -> bytes:
    from shared.messages import encode_experience

    return encode_experience(make_batch(n=n, seq=seq, stream=spool.stream))


def test_a_checkpoint_the_disk_refuses_is_counted_and_acknowledges_nothing(tmp_path, monkeypatch):
    import zenoh

    import learner.learner_node as node_module
    from learner.learner_node import LearnerNode, LearnerNodeConfig
    from learner.td3 import TD3Config
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config

    cfg = LearnerNodeConfig(td3=TD3Config(hidden=(8, 8), buffer_size=64))
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        node = LearnerNode(s, FleetKeys("t"), tmp_path, cfg)
        acked = []
        monkeypatch.setattr(node.receiver, "acknowledge", acked.append)
        node.checkpoint()
        node.checkpoint()                          # the first one's state is in both files: acknowledged
        assert len(acked) == 1

        def disk_full(*a, **k):
            raise OSError(28, "No space left on device")
        monkeypatch.setattr(node_module, "save_checkpoint", disk_full)
        node.checkpoint()
        node.receiver.close()
    assert node.stats.checkpoint_errors == 1 and node.stats.checkpoints == 2
    assert len(acked) == 1, "nothing acknowledged for a checkpoint that was not written"
