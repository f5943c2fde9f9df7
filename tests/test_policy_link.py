"""Weights over Zenoh: validated, newest-only, swapped between steps; a late actor gets
`policy/latest`; no learner means the actor keeps what it has."""

import time

import numpy as np
import zenoh

from learner.policy_publisher import PolicyPublisher
from shared.keys import FleetKeys
from shared.messages import encode_policy
from shared.presence import Presence
from shared.policy import NumpyPolicy
from vehicle.policy_subscriber import PolicySubscriber

from wire_util import make_weights, sessions, wait_until

FLEET = FleetKeys("lab")
CAR = FLEET.car("car1")


def test_published_weights_are_taken_between_steps(tmp_path):
    with sessions(tmp_path) as (learner_s, actor_s):
        with PolicyPublisher(learner_s, FLEET) as pub, PolicySubscriber(actor_s, CAR) as sub:
            wait_until(lambda: pub.listening, what="the actor's subscriber")
            assert sub.take() is None
            w = make_weights(1)
            pub.publish(w)
            wait_until(lambda: sub.gate.current == 1, what="version 1")
            policy = sub.take()
            assert isinstance(policy, NumpyPolicy) and policy.version == 1 and sub.version == 1
            obs = np.linspace(0, 1, 20, dtype=np.float32)
            assert policy.act(obs) == NumpyPolicy(w).act(obs)
            assert sub.take() is None                        # nothing newer
            assert len(sub.in_use_latency_ms) == 1 and 0 <= sub.in_use_latency_ms[0] < 2000


def test_bad_stale_and_replayed_weights_are_refused_and_counted(tmp_path):
    with sessions(tmp_path) as (learner_s, actor_s):
        with PolicySubscriber(actor_s, CAR, current=make_weights(5)) as sub:
            pub = learner_s.declare_publisher(CAR.policy, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: pub.matching_status.matching, what="the subscriber")
            good = make_weights(6)
            nan = make_weights(7)
            nan.arrays["l0.bias"][3] = np.inf
            pub.put(encode_policy(make_weights(4)))          # older than what the car runs
            pub.put(b"\x93\x01\x02")                         # not a policy message
            pub.put(encode_policy(nan))                      # non-finite
            pub.put(encode_policy(good))
            pub.put(encode_policy(good))                     # replayed
            # (`received` counts a message before it is decoded: wait for the last one's outcome)
            wait_until(lambda: sub.rejected.as_dict().get("stale version") == 2, what="5 messages")
            assert sub.received == 5
            assert sub.rejected.as_dict() == {"stale version": 2, "malformed": 1, "non-finite": 1}
            assert sub.take().version == 6
            pub.undeclare()


def test_a_late_actor_gets_policy_latest_and_no_learner_keeps_what_it_has(tmp_path):
    with sessions(tmp_path) as (learner_s, actor_s):
        with PolicySubscriber(actor_s, CAR) as alone:
            start = time.monotonic()
            assert alone.fetch_latest(timeout=2.0) is False  # no learner: an answer at once
            assert time.monotonic() - start < 1.0 and alone.take() is None
        with PolicyPublisher(learner_s, FLEET) as pub:
            learner_seen = Presence(actor_s, CAR.alive_learner)
            wait_until(lambda: bool(learner_seen), what="the learner's liveliness")
            with PolicySubscriber(actor_s, CAR) as early:
                assert early.fetch_latest(timeout=2.0) is False      # a learner with nothing yet
            pub.publish(make_weights(3))
            wait_until(lambda: pub.latest_version == 3, what="version 3 to go out")
            with PolicySubscriber(actor_s, CAR) as late:
                assert late.fetch_latest(timeout=2.0) is True
                assert late.take().version == 3
                assert not late.in_use_latency_ms              # fetched, not pushed: no latency sample
            with PolicySubscriber(actor_s, CAR, current=make_weights(9)) as ahead:
                assert ahead.fetch_latest(timeout=2.0) is False       # older than what it runs
                assert ahead.rejected.as_dict() == {"stale version": 1}
            learner_seen.close()


def test_newest_version_wins_when_publishing_faster_than_the_link(tmp_path):
    with sessions(tmp_path, n_connecting=2) as (learner_s, car1_s, car2_s):
        with PolicyPublisher(learner_s, FLEET) as pub, PolicySubscriber(car1_s, CAR) as s1, \
                PolicySubscriber(car2_s, FLEET.car("car2")) as s2:
            wait_until(lambda: pub.listening, what="subscribers")
            time.sleep(0.1)
            for v in range(1, 31):
                pub.publish(make_weights(v, seed=v))
            wait_until(lambda: s1.gate.current == 30 and s2.gate.current == 30, what="version 30 on both cars")
            assert s1.take().version == 30 and s2.take().version == 30
            assert pub.published + pub.superseded == 30
            assert not s1.rejected.as_dict() and not s2.rejected.as_dict()


def test_a_steering_car_refuses_a_racing_policy_and_a_racing_car_takes_one(tmp_path):
    from vehicle.actor_node import untrained_policy

    steering, racing = NumpyPolicy(make_weights(0)), NumpyPolicy(untrained_policy((2.0, 8.0)))
    with sessions(tmp_path) as (learner_s, actor_s):
        with PolicySubscriber(actor_s, CAR, like=steering) as plain, \
                PolicySubscriber(actor_s, FLEET.car("car2"), like=racing) as fast:
            pub = learner_s.declare_publisher(CAR.policy, congestion_control=zenoh.CongestionControl.BLOCK)
            pub2 = learner_s.declare_publisher(FLEET.car("car2").policy, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: pub.matching_status.matching and pub2.matching_status.matching, what="the subscribers")
            race = untrained_policy((2.0, 8.0))
            race = type(race)(3, race.architecture, race.arrays)
            pub.put(encode_policy(race))                     # a racing policy for a steering car
            pub2.put(encode_policy(race))
            # (`received` counts a message before it is decoded: wait for the outcomes themselves)
            wait_until(lambda: plain.rejected.as_dict() == {"shape": 1}, what="the steering car's refusal")
            taken = []
            wait_until(lambda: taken.append(fast.take()) or taken[-1] is not None, what="the racing car's policy")
            assert plain.received == 1 and plain.take() is None
            assert fast.received == 1 and fast.rejected.as_dict() == {} and taken[-1].racing
            pub.undeclare()
            pub2.undeclare()
