"""Experience over Zenoh: the control loop never waits, and every transition the actor
produced is stored exactly once, across lost messages, learner restarts and actor restarts."""

import multiprocessing
import os
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import realtime_bars
from learner.experience_receiver import CarSeqs, ExperienceReceiver
from stored_counter import StoredCounter
from shared.keys import CarKeys, FleetKeys
from shared.messages import Ack, decode_ack, encode_ack, encode_experience
from vehicle.experience_sender import ExperienceSender
from vehicle.spool import Spool

from wire_util import (connect_config, endpoint, learner_process, listen_config, make_batch, make_transitions,
                       sessions, wait_until)

FLEET = FleetKeys("lab")


class Store(StoredCounter):
    """A stand-in replay buffer: counts every stored (car, seq), keeps observations and
    the order of storing; starts from a checkpoint's `seqs` if given."""

    def __init__(self, seqs=()):
        super().__init__()
        self.obs = {}
        for key in seqs:
            self.counts[key] = 1

    def __call__(self, batch):
        super().__call__(batch)
        for i in range(batch.n):
            self.obs[batch.car, batch.stream, batch.seq + i] = batch.obs[i].copy()

    def count(self):
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self):
        with self._lock:
            return list(self.counts)


def produce(sender, transitions, period=0.0):
    worst = 0.0
    for t in transitions:
        start = time.perf_counter()
        sender.put(t)
        worst = max(worst, time.perf_counter() - start)
        if period:
            time.sleep(period)
    return worst


# --- the sequence bookkeeping -----------------------------------------------------------

def test_car_seqs_store_each_seq_once_and_report_gaps():
    s = CarSeqs()
    assert s.add(0, 10) == [(0, 10)] and s.next == 10
    assert s.add(5, 15) == [(10, 15)]
    assert s.add(20, 30) == [(20, 30)] and s.next == 15 and s.above == [[20, 30]]
    assert s.missing(40) == [(15, 20), (30, 40)]
    assert s.add(12, 35) == [(15, 20), (30, 35)] and s.next == 35 and s.above == []
    s.add(40, 45), s.add(50, 55), s.add(60, 61)
    assert s.add(38, 62) == [(38, 40), (45, 50), (55, 60), (61, 62)]
    assert s.missing(62) == [(35, 38)]
    assert CarSeqs.load(s.export()).export() == s.export()
    with pytest.raises(ValueError):
        CarSeqs.load({"next": -1})
    with pytest.raises(ValueError):
        CarSeqs.load({"next": 0, "above": [[5, 3]]})


# --- over Zenoh -------------------------------------------------------------------------

@realtime_bars
def test_batches_arrive_once_and_are_acknowledged(tmp_path, bars):
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        spool = Spool(tmp_path / "spool")
        with ExperienceReceiver(learner_s, FLEET, store) as rx, \
                ExperienceSender(actor_s, FLEET.car("car1"), spool, batch_size=10) as tx:
            wait_until(lambda: tx.listening, what="the learner's subscriber")
            produce(tx, make_transitions(95))
            wait_until(lambda: store.count() == 95, what="95 transitions stored")
            wait_until(lambda: spool.acked == 94 and len(spool) == 0, what="the ack of seq 94")
            assert store.exactly_once("car1", 95)
            duplicates = rx.stats()["cars"]["car1"]["duplicates"]
            # a batch arrives twice only when a pull from the spool races its publication (a
            # busy machine delays it; it is stored once all the same), never published twice
            assert duplicates == 0 or tx.replays_served > 0, (duplicates, tx.stats())
            if bars:
                assert duplicates == 0, duplicates
            first = make_transitions(95)[0]
            assert np.array_equal(store.obs[("car1", spool.stream, 0)], first.obs)


@realtime_bars
def test_put_never_blocks_with_no_learner_or_a_stuck_sender(tmp_path, bars):
    with sessions(tmp_path) as (_, actor_s):
        hold = threading.Event()
        stuck = ExperienceSender(actor_s, CarKeys("lab", "car1"), Spool(tmp_path / "s"), batch_size=5,
                                 queue_size=50, drop_publish=lambda seq: hold.wait(10) and False)
        with stuck:
            worst = produce(stuck, make_transitions(400), period=0.0005)   # the sender thread is blocked
            assert worst < (0.005 if bars else 0.5), f"put took {worst * 1e3:.2f} ms"     # a waiting put: 10 s
            wait_until(lambda: stuck.dropped > 0, what="drops to be counted")
            # each transition was dropped (the dropped ones the thread saw got seqs: unspooled),
            # waits in the queue, or is spooled
            spooled = stuck.spool.next_seq - stuck.spool.unspooled
            assert stuck.dropped + stuck.queued + spooled == 400
            hold.set()
        with ExperienceSender(actor_s, CarKeys("lab", "car2"), Spool(tmp_path / "s2")) as lonely:
            assert produce(lonely, make_transitions(300), period=0.0005) < (0.005 if bars else 0.5)   # nobody listening
            wait_until(lambda: lonely.spool.next_seq == 300, what="everything spooled")
            assert lonely.dropped == 0


def test_lost_batches_are_pulled_back_from_the_spool(tmp_path):
    store = Store()
    lost = {20, 30, 90}                                   # first seqs of batches never published
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceReceiver(learner_s, FLEET, store, sync_every_s=0.5) as rx, \
                ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10,
                                 drop_publish=lambda seq: seq in lost) as tx:
            wait_until(lambda: tx.listening, what="the learner's subscriber")
            produce(tx, make_transitions(100))            # the last batch (90) is lost too: found by sync
            wait_until(lambda: store.count() == 100, what="100 transitions stored")
            # (by gap or sync pulls, or by the first look if the car was already done when
            # the learner looked; that one counts once its reply is done)
            wait_until(lambda: rx.stats()["cars"]["car1"]["pulls"] >= 1, what="a pull counted")
            time.sleep(0.3)
            assert store.exactly_once("car1", 100)
            wait_until(lambda: tx.spool.acked == 99, what="the final ack")


def test_a_learner_that_starts_after_the_car_pulls_what_it_missed_and_counts_it(tmp_path):
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10) as tx:
            produce(tx, make_transitions(50))             # nobody listening: all of it only in the spool
            wait_until(lambda: tx.batches_published == 5, what="everything published (to nobody)")
            with ExperienceReceiver(learner_s, FLEET, store, sync_every_s=0.5) as rx:
                wait_until(lambda: store.count() == 50, what="50 transitions stored")
                # (a first look counts once its reply is done, a moment after the last store)
                wait_until(lambda: rx.stats()["cars"]["car1"]["pulls"] >= 1, what="the pull counted")
                assert store.exactly_once("car1", 50)


def test_a_first_look_that_gets_no_answer_is_tried_again(tmp_path):
    """A car idle with a full spool (it drove while no learner ran) whose first pull got no
    answer (a reply lost on a flaky link) is looked at again, not forgotten until it drives."""
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10) as tx:
            produce(tx, make_transitions(30))
            wait_until(lambda: tx.batches_published == 3, what="everything published (to nobody)")
            rx = ExperienceReceiver(learner_s, FLEET, store, sync_every_s=0.5)
            pull, looks = rx._pull, []

            def first_look_lost(car, stream, first, last=None):
                looks.append(stream)
                if len(looks) > 1:
                    pull(car, stream, first, last)
            rx._pull = first_look_lost
            with rx:
                wait_until(lambda: store.count() == 30, what="30 transitions stored")
            assert looks[:2] == [None, None] and store.exactly_once("car1", 30)


def test_learner_restart_with_its_checkpoint_state_loses_nothing(tmp_path):
    """The learner (as the learner node does: an inbox its thread drains) checkpoints
    (buffer + per-car state) mid-stream, keeps storing, and is closed like a kill (what it
    stored after the checkpoint is gone); batches published while it is down are lost on
    the wire.  Restarted from the checkpoint, it pulls the rest from the spool, which
    still holds it because acks covered checkpointed data only."""
    transitions = make_transitions(300)
    spool = Spool(tmp_path / "spool")

    def stored(rx, store, n):
        rx.drain(store)
        return store.count() == n

    with zenoh.open(listen_config(tmp_path)) as actor_s:
        tx = ExperienceSender(actor_s, FLEET.car("car1"), spool, batch_size=10).start()
        try:
            store1 = Store()
            with zenoh.open(connect_config(tmp_path)) as learner1:
                with ExperienceReceiver(learner1, FLEET) as rx1:
                    wait_until(lambda: tx.listening, what="learner 1")
                    produce(tx, transitions[:120])
                    wait_until(lambda: stored(rx1, store1, 120), what="learner 1 stores 120")
                    state = rx1.checkpoint_state(store1)    # the checkpoint
                    checkpoint = (store1.snapshot(), state)
                    rx1.acknowledge(checkpoint[1])
                    produce(tx, transitions[120:200])
                    wait_until(lambda: stored(rx1, store1, 200), what="learner 1 stores 200")
            wait_until(lambda: spool.acked == 119, what="the checkpoint's ack")
            wait_until(lambda: not tx.listening, what="learner 1 to be gone")
            produce(tx, transitions[200:250])
            wait_until(lambda: spool.next_seq == 250, what="250 spooled")

            store2 = Store(checkpoint[0])
            with zenoh.open(connect_config(tmp_path)) as learner2:
                with ExperienceReceiver(learner2, FLEET, state=checkpoint[1]) as rx2:
                    wait_until(lambda: stored(rx2, store2, 250), what="learner 2 pulls what it lacks")
                    produce(tx, transitions[250:])
                    wait_until(lambda: stored(rx2, store2, 300), what="learner 2 stores 300")
                    time.sleep(0.2)
                    rx2.drain(store2)
                    assert store2.exactly_once("car1", 300)
                    assert rx2.stats()["skipped"] == 0
                    rx2.acknowledge(rx2.checkpoint_state(store2))
                    wait_until(lambda: spool.acked == 299, what="the final ack")
        finally:
            tx.close()


def test_actor_restart_reloads_its_spool_and_continues_the_sequence(tmp_path):
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceReceiver(learner_s, FLEET, store, ack="manual"):
            tx = ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10).start()
            wait_until(lambda: tx.listening, what="the learner")
            produce(tx, make_transitions(50))
            wait_until(lambda: store.count() == 50, what="50 stored")
            tx.close()                                      # the actor stops (its spool stays on disk)

            tx2 = ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10).start()
            assert tx2.spool.next_seq == 50 and len(tx2.spool) == 5      # nothing acknowledged yet
            wait_until(lambda: tx2.listening, what="the learner again")
            produce(tx2, make_transitions(30, seed=1))
            wait_until(lambda: store.count() == 80, what="80 stored")
            time.sleep(0.2)
            assert store.exactly_once("car1", 80)
            tx2.close()


def test_several_cars_into_one_learner(tmp_path):
    store = Store()
    with sessions(tmp_path, n_connecting=3) as (learner_s, *actors):
        with ExperienceReceiver(learner_s, FLEET, store) as rx:
            senders = [ExperienceSender(s, FLEET.car(f"car{i}"), Spool(tmp_path / f"spool{i}"), batch_size=10).start()
                       for i, s in enumerate(actors)]
            try:
                for tx in senders:
                    wait_until(lambda: tx.listening, what="the learner")
                for i, tx in enumerate(senders):
                    produce(tx, make_transitions(60, seed=i))
                wait_until(lambda: store.count() == 180, what="180 stored")
                for i in range(3):
                    assert store.exactly_once(f"car{i}", 60)
                assert set(rx.stats()["cars"]) == {"car0", "car1", "car2"}
            finally:
                for tx in senders:
                    tx.close()


def test_bad_batches_are_counted_and_dropped(tmp_path):
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceReceiver(learner_s, FLEET, store) as rx:
            pub = actor_s.declare_publisher(FLEET.car("car9").experience,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: pub.matching_status.matching, what="the subscriber")
            pub.put(b"\xc1 not msgpack")
            pub.put(b"\x00" * (5 << 20))
            wait_until(lambda: rx.rejected.total == 2, what="2 rejections")
            assert rx.rejected.as_dict() == {"malformed": 1, "oversize": 1}
            assert store.count() == 0
            pub.undeclare()


def test_a_full_spool_loses_the_oldest_and_both_sides_count_it(tmp_path):
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        tx = ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool", max_batches=3), batch_size=10)
        with tx:
            produce(tx, make_transitions(100))              # no learner yet: 10 batches into a 3-batch spool
            wait_until(lambda: tx.spool.next_seq == 100, what="everything batched")
            assert tx.spool.lost_transitions == 70
            with ExperienceReceiver(learner_s, FLEET, store) as rx:
                wait_until(lambda: store.count() == 30, what="the 30 the spool kept")
                assert store.seqs("car1") == list(range(70, 100))
                wait_until(lambda: rx.stats()["skipped"] == 70, what="the loss counted at the learner")
                produce(tx, make_transitions(10, seed=5))
                wait_until(lambda: store.count() == 40, what="new data after the loss")


@realtime_bars
def test_put_never_blocks_while_a_stalled_learner_blocks_the_sender(tmp_path, bars):
    """A learner process is paused (SIGSTOP: no FIN, the link just goes silent) while the
    actor streams large observations: the sender thread's blocking put waits, the
    control loop's put does not; after SIGCONT everything is stored exactly once."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    learner = ctx.Process(target=learner_process, args=(endpoint(tmp_path), child), daemon=True)
    learner.start()
    try:
        assert parent.poll(20) and parent.recv() == "ready"
        with zenoh.open(connect_config(tmp_path)) as actor_s:
            tx = ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=20).start()
            wait_until(lambda: tx.listening, timeout=10, what="the learner process")
            big = make_transitions(200, obs_dim=1080)                  # 173 KB per batch
            produce(tx, big[:20])
            os.kill(learner.pid, signal.SIGSTOP)
            worst, produced = 0.0, 20
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:                         # ~2 s of a fast loop
                worst = max(worst, produce(tx, [big[produced % 200]]))
                produced += 1
                time.sleep(0.002)
            backlog = tx.queued
            os.kill(learner.pid, signal.SIGCONT)
            assert backlog > 100, "the sender thread was never blocked: the test did not stall the link"
            assert worst < (0.005 if bars else 0.5), f"put took {worst * 1e3:.2f} ms while the link was stalled"

            def stored():
                parent.send("count")
                return parent.recv().get("car1", (0, 0))
            wait_until(lambda: stored()[0] == produced, timeout=30, poll=0.1, what="everything stored")
            assert stored() == (produced, 0) and tx.dropped == 0
            tx.close()
    finally:
        os.kill(learner.pid, signal.SIGCONT)
        parent.send("stop")
        learner.join(10)
        if learner.is_alive():
            learner.kill()


def refusing_once(store, seq=10):
    """A sink that refuses (raises on) the batch starting at `seq` the first time, as a
    busy replay buffer would, and stores everything else in `store`; and the seqs it
    refused."""
    failures = []

    def sink(batch):
        if batch.seq == seq and not failures:
            failures.append(batch.seq)
            raise RuntimeError("buffer busy")
        store(batch)
    return sink, failures


def test_a_batch_the_sink_refuses_is_pulled_again(tmp_path):
    store = Store()
    flaky, failures = refusing_once(store)
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceReceiver(learner_s, FLEET, flaky, sync_every_s=0.3) as rx, \
                ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10) as tx:
            wait_until(lambda: tx.listening, what="the learner")
            produce(tx, make_transitions(30))
            wait_until(lambda: store.count() == 30, what="30 stored")
            assert failures == [10] and rx.sink_errors == 1
            assert store.exactly_once("car1", 30)


def test_a_batch_the_sink_refuses_in_a_pull_is_not_given_up_as_gone(tmp_path):
    """The learner starts after the car: its first look pulls all three batches, and
    the one the sink refuses there is still in the spool, so it is pulled again, not
    counted as skipped."""
    store = Store()
    flaky, failures = refusing_once(store)
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10) as tx:
            produce(tx, make_transitions(30))
            with ExperienceReceiver(learner_s, FLEET, flaky, sync_every_s=0.3) as rx:
                wait_until(lambda: store.count() == 30, what="30 stored")
                assert failures == [10] and rx.sink_errors == 1
                assert store.exactly_once("car1", 30) and rx.stats()["skipped"] == 0


def test_batches_the_disk_refuses_are_kept_in_memory_and_still_replayed(tmp_path, monkeypatch):
    store = Store()
    lost = {0, 10}
    spool = Spool(tmp_path / "spool")
    import vehicle.spool as spool_module

    def full_disk(path, data):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(spool_module, "write_atomic", full_disk)
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceReceiver(learner_s, FLEET, store, sync_every_s=0.3), \
                ExperienceSender(actor_s, FLEET.car("car1"), spool, batch_size=10,
                                 drop_publish=lambda seq: seq in lost) as tx:
            wait_until(lambda: tx.listening, what="the learner")
            produce(tx, make_transitions(30))
            wait_until(lambda: store.count() == 30, what="30 stored, 20 of them pulled from memory")
            assert store.exactly_once("car1", 30)
            assert spool.write_errors >= 3 and not list((tmp_path / "spool").glob("*.batch"))
            wait_until(lambda: spool.stats()["in_memory"] == 0, what="acks to free the memory")


def test_a_wiped_spool_starts_a_new_stream_that_is_stored_not_taken_for_repeats(tmp_path):
    store = Store()
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceReceiver(learner_s, FLEET, store) as rx:
            with ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "old"), batch_size=10) as tx:
                wait_until(lambda: tx.listening, what="the learner")
                produce(tx, make_transitions(50))
                wait_until(lambda: store.count() == 50, what="50 stored")
                old = tx.spool.stream
            with ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "new"), batch_size=10) as tx2:
                assert tx2.spool.stream != old and tx2.spool.next_seq == 0
                wait_until(lambda: tx2.listening, what="the learner")
                produce(tx2, make_transitions(30, seed=1))
                wait_until(lambda: store.count() == 80, what="the new stream stored too")
                wait_until(lambda: tx2.spool.acked == 29, what="the new stream acknowledged")
                assert store.exactly_once("car1", 50, old) and store.exactly_once("car1", 30, tx2.spool.stream)
                assert rx.stats()["cars"]["car1"]["stream"] == tx2.spool.stream
                assert rx.stats()["cars"]["car1"]["streams"] == 2


def test_acks_for_another_stream_delete_nothing(tmp_path):
    with sessions(tmp_path) as (learner_s, actor_s):
        with ExperienceSender(actor_s, FLEET.car("car1"), Spool(tmp_path / "spool"), batch_size=10) as tx:
            produce(tx, make_transitions(20))
            wait_until(lambda: tx.spool.next_seq == 20, what="spooled")
            pub = learner_s.declare_publisher(FLEET.car("car1").ack)
            wait_until(lambda: pub.matching_status.matching, what="the actor's ack subscriber")
            pub.put(encode_ack(Ack("car1", "f" * 16, 19)))
            wait_until(lambda: tx.rejected.total == 1, what="the ack to be refused")
            assert tx.rejected.as_dict() == {"stream": 1} and len(tx.spool) == 2
            pub.put(encode_ack(Ack("car1", tx.spool.stream, 19)))
            wait_until(lambda: len(tx.spool) == 0, what="the right ack to apply")
            pub.undeclare()


@realtime_bars
def test_progress_acks_come_at_most_every_ack_every_s_and_after_a_store_or_a_confirmation_alone(tmp_path, bars):
    """What a flow-controlled car paces itself by: while batches stream in, a progress
    ack every `ack_every_s`; after a quiet spell, one for the next batch; and with
    an inbox, one for a `drain` that comes with no new message."""
    with sessions(tmp_path) as (learner_s, actor_s):
        acks = []                                           # (arrival time, ack)
        sub = actor_s.declare_subscriber(FLEET.car("car1").ack,
                                         lambda s: acks.append((time.monotonic(), decode_ack(s.payload.to_bytes()))))
        pub = actor_s.declare_publisher(FLEET.car("car1").experience)
        try:
            for confirm in (False, True):
                acks.clear()
                stream = "0123456789abcde" + str(int(confirm))
                drained = []                            # the inbox's batches, as the learner node drains them

                def drained_up_to(seq):
                    rx.drain(drained.append)
                    return bool(drained) and drained[-1].end - 1 >= seq

                with ExperienceReceiver(learner_s, FLEET, None if confirm else (lambda b: None),
                                        sync_every_s=60.0, ack_every_s=0.1) as rx:
                    wait_until(lambda: pub.matching_status.matching, what="the learner's subscriber")
                    began = time.monotonic()
                    for seq in range(60):                   # a batch every 10 ms for 0.6 s
                        pub.put(encode_experience(make_batch(1, seq, stream=stream)))
                        if confirm and seq % 5 == 4:
                            wait_until(lambda: drained_up_to(seq - 2), what="stored")
                        time.sleep(0.01)
                    wait_until(lambda: acks and acks[-1][1].stored >= (54 if confirm else 59), what="the last ack")
                    times = [t for t, _ in acks]
                    # sent at least ack_every_s apart, so at most one per 0.1 s of what the test
                    # measured (however late a busy machine delivers them): not one a batch
                    assert 3 <= len(acks) <= (times[-1] - began) / 0.1 + 1, (len(acks), times[-1] - began)
                    if bars:                                # a quiet machine: they also arrive apart
                        assert min(b - a for a, b in zip(times, times[1:])) > 0.07, times
                    assert all(a.seq == (-1 if confirm else a.stored) for _, a in acks)
                    time.sleep(0.15)
                    n = len(acks)
                    time.sleep(0.3)                         # quiet: nothing new, nothing said
                    assert len(acks) == n
                    # (the last batches may still wait in the inbox: the loop drained up to seq - 2)
                    queued = rx.waiting
                    pub.put(encode_experience(make_batch(1, 60, stream=stream)))
                    if confirm:
                        wait_until(lambda: rx.waiting == queued + 1, what="the batch in the inbox")
                        time.sleep(0.2)
                        assert acks[-1][1].stored < 60, "not drained yet: not said"
                        assert drained_up_to(60)            # no message follows
                    wait_until(lambda: acks[-1][1].stored == 60, what="the ack of seq 60")
        finally:
            pub.undeclare()
            sub.undeclare()
