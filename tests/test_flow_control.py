"""Flow control of simulated cars: a car stepping as fast as it can pauses while more
than its window of transitions is not yet stored at the learner, resumes as the
learner's acks say it stored them, and loses nothing however slow the learner is."""

from __future__ import annotations

import threading
import time

from fakes import LookaheadSupervisor, constant_policy
from learner.experience_receiver import ExperienceReceiver
from stored_counter import StoredCounter
from shared.flow import RECEIVER_QUEUE_BATCHES, default_flow_window, flow_window
from shared.keys import CarKeys, FleetKeys
from vehicle.actor import Actor, ActorConfig
from vehicle.actor_loop import LoopConfig
from vehicle.actor_node import ActorNodeConfig, run_node
from vehicle.sim import SimCar
from vehicle.sim.platform import SimPlatform

from wire_util import sessions, wait_until

FLEET = "lab"
BURST = 1e-6                    # a control period no step meets: as fast as it can


class Car(threading.Thread):
    """One simulated car's actor node on its own session, stepping flat out."""

    def __init__(self, ring, session, tmp_path, name: str, steps: int, window: int, drain_s: float):
        super().__init__(daemon=True)
        actor = Actor(constant_policy(0.0), LookaheadSupervisor(ring), None,
                      ActorConfig(exploration_noise=0.1, counterfactuals=2, seed=hash(name) % 1000))
        self.platform = SimPlatform(SimCar(ring), seed=0)
        self.args = (self.platform, actor, session, CarKeys(FLEET, name),
                     ActorNodeConfig(LoopConfig(period_s=BURST, steps=steps, flow_window=window),
                                     spool_dir=str(tmp_path / "spool" / name), fetch_timeout_s=0.1,
                                     drain_timeout_s=drain_s))
        self.stop, self.steps, self.result = threading.Event(), 0, None

    def run(self):
        self.result = run_node(*self.args, self.stop, on_step=self._on_step, reset=self.platform.reset)

    def _on_step(self, step, _s, _info):
        self.steps = step


def test_a_flow_controlled_car_pauses_without_a_learner_and_resumes_when_it_stores(ring, tmp_path):
    window = 60
    with sessions(tmp_path) as (car_session, learner_session):
        car = Car(ring, car_session, tmp_path, "car1", steps=400, window=window, drain_s=0.1)
        car.start()
        try:
            wait_until(lambda: car.steps > 0, what="the car to drive")
            time.sleep(1.0)                                 # no learner: it stops at its window
            paused_at = car.steps
            time.sleep(0.5)
            assert car.steps == paused_at, "a car with nothing stored does not drive on"
            assert paused_at <= window, paused_at           # >= 1 transition a step, a few a step here
            store = StoredCounter()
            # The learner node's mode: nothing durably acknowledged, only progress acks.
            with ExperienceReceiver(learner_session, FleetKeys(FLEET), store, ack="manual"):
                car.join(30)
                assert not car.is_alive(), "the car resumed once the learner stored its experience"
        finally:
            car.stop.set()
            car.join(10)
    r = car.result
    assert r["steps"] == 400 and r["flow_waits"] > 0 and r["flow_wait_s"] >= 1.0
    assert store.exactly_once("car1", r["transitions_produced"])
    assert r["experience"]["spool_acked"] == -1, "progress acks delete nothing from the spool"
    assert r["control_period_ms"]["max"] < 1000, "the pause is not counted as a control period"


def test_batches_queued_for_replay_but_not_yet_in_it_hold_the_car(ring, tmp_path):
    """The learner node's receiver queues batches in an inbox its training thread drains:
    only what that thread has stored lets the car go on."""
    window, store = 60, StoredCounter()
    with sessions(tmp_path) as (car_session, learner_session):
        receiver = ExperienceReceiver(learner_session, FleetKeys(FLEET))
        car = Car(ring, car_session, tmp_path, "car1", steps=300, window=window, drain_s=0.1)
        with receiver:
            car.start()
            try:
                wait_until(lambda: receiver.waiting > 0, what="batches in the inbox")
                time.sleep(1.0)
                paused_at = car.steps
                time.sleep(0.5)
                assert car.steps == paused_at <= window, "handed over is not stored: the car waits"
                assert receiver.stats()["stored"] > 0
                while car.is_alive():                       # the training thread
                    receiver.drain(store)
                    car.join(0.005)
                # the car's last batches may still be on their way (a busy machine): stored as they land
                produced = car.result["transitions_produced"]

                def all_stored():
                    receiver.drain(store)
                    return store.exactly_once("car1", produced)
                wait_until(all_stored, what="every transition stored")
            finally:
                car.stop.set()
                car.join(10)
    r = car.result
    assert r["steps"] == 300 and r["flow_waits"] > 0
    assert store.exactly_once("car1", r["transitions_produced"])


def test_bursting_cars_into_a_slow_learner_lose_nothing(ring, tmp_path):
    cars, window, steps = 3, 40, 600
    slow = StoredCounter()

    def sink(batch):                    # a learner far slower than the cars
        time.sleep(0.002)
        slow(batch)

    with sessions(tmp_path, n_connecting=cars) as (learner_session, *car_sessions):
        # A queue no bigger than what the windows let be in flight, even one transition a batch.
        receiver = ExperienceReceiver(learner_session, FleetKeys(FLEET), sink, queue_size=cars * (window + 3))
        with receiver:
            fleet = [Car(ring, s, tmp_path, f"car{i}", steps=steps, window=window, drain_s=10.0)
                     for i, s in enumerate(car_sessions)]
            for car in fleet:
                car.start()
            try:
                for car in fleet:
                    car.join(60)
                    assert not car.is_alive()
            finally:
                for car in fleet:
                    car.stop.set()
                    car.join(10)
            stats = receiver.stats()
    assert stats["queue_drops"] == 0 and stats["skipped"] == 0
    for i, car in enumerate(fleet):
        r = car.result
        assert r["steps"] == steps and r["flow_waits"] > 0, r
        assert r["experience"]["dropped_queue_full"] == 0 and r["unacked_at_exit"] == 0
        assert slow.exactly_once(f"car{i}", r["transitions_produced"])


def test_the_window_keeps_the_receiver_queue_from_overflowing_at_one_transition_a_batch():
    for cars in (1, 2, 8, 31):
        for step in (1, 33):
            w = flow_window(cars, step)
            assert w >= 1 and cars * (w + step) <= RECEIVER_QUEUE_BATCHES
            assert cars * (w + 1 + step) > RECEIVER_QUEUE_BATCHES - cars, "and not much smaller"
    assert flow_window(8, 33) == 479
    assert ExperienceReceiver.__init__.__kwdefaults__["queue_size"] == RECEIVER_QUEUE_BATCHES


def test_by_default_only_a_simulated_car_faster_than_real_time_waits_for_the_learner():
    assert default_flow_window("sim", 10.0, 2, 33) == flow_window(2, 33)
    assert default_flow_window("sim", 1.0, 2, 33) == 0
    assert default_flow_window("ros2", 10.0, 1, 33) == 0
