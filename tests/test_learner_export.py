"""What the distributed run exports: with a clean-lap goal, the weights the car drove."""

import zenoh

from learner.learner_node import SENT_KEPT, LearnerNode, LearnerNodeConfig
from learner.td3 import TD3Config
from shared.keys import FleetKeys
from shared.policy import POLICY_FILE, load_policy
from shared.zenoh_session import make_config


def _node(session, tmp_path, export_average):
    cfg = LearnerNodeConfig(td3=TD3Config(hidden=(8, 8), buffer_size=64), export_average=export_average)
    return LearnerNode(session, FleetKeys("t"), tmp_path, cfg)


def _train_a_little(node):
    node.trainer.agent.actor.params.add_(0.5)            # the actor moves on after each publish


def test_export_is_the_version_the_car_runs_not_the_learners_newest(tmp_path):
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        node = _node(s, tmp_path, export_average=False)
        try:
            node._publish()
            driven = node._sent[node.version]
            node.fleet_version = driven.version          # the car reports running it, and holds it
            for _ in range(SENT_KEPT + 5):               # while the learner publishes newer ones
                _train_a_little(node)
                node._publish()
            _train_a_little(node)
            node.export()
        finally:
            node.receiver.close()
            node.publisher.close()
    exported = load_policy(tmp_path / POLICY_FILE)
    assert node.version > driven.version and len(node._sent) == SENT_KEPT
    assert exported.version == driven.version and exported.digest() == driven.digest()


def test_with_averaging_export_is_the_learners_own_actor(tmp_path):
    with zenoh.open(make_config("peer", listen=[f"unixsock-stream/{tmp_path / 'z.sock'}"])) as s:
        node = _node(s, tmp_path, export_average=True)
        try:
            node._publish()
            node.fleet_version = node.version
            _train_a_little(node)
            node.export()
            expected = node.trainer.agent.policy_weights(node.version, average=True)
        finally:
            node.receiver.close()
            node.publisher.close()
    assert load_policy(tmp_path / POLICY_FILE).digest() == expected.digest()
