"""The replay ring buffer: insert, overwrite order, seeded sampling, checkpoints."""

from __future__ import annotations

import numpy as np

from learner.replay import ReplayBuffer
from shared.policy import ActionRange


def _batch(start, n, obs=3):
    i = np.arange(start, start + n, dtype=np.float32)
    return np.repeat(i[:, None], obs, 1), i / 100, -i, i[:, None].repeat(obs, 1) + 0.5, (i % 2 == 0)


def _add(rb, rows):
    for row in zip(*rows):
        rb.add(*row)


def test_insert_and_ring_overwrite():
    rb = ReplayBuffer(5, 3)
    _add(rb, _batch(0, 5))
    _add(rb, _batch(5, 3))                        # wraps: 0..2 overwritten
    assert len(rb) == 5 and rb.added == 8
    np.testing.assert_array_equal(rb.column("obs")[:, 0], [3, 4, 5, 6, 7])
    np.testing.assert_allclose(rb.column("action")[:, 0], [0.03, 0.04, 0.05, 0.06, 0.07])
    np.testing.assert_array_equal(rb.column("terminal")[:, 0], [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(rb.column("next_obs")[:, 2], [3.5, 4.5, 5.5, 6.5, 7.5])


def test_more_rows_than_the_buffer_holds_keeps_the_newest():
    rb = ReplayBuffer(4, 3)
    _add(rb, _batch(0, 10))
    np.testing.assert_array_equal(rb.column("obs")[:, 0], [6, 7, 8, 9])
    assert rb.added == 10


def test_sampling_repeats_for_a_seed_and_covers_the_buffer():
    rb = ReplayBuffer(100, 3)
    _add(rb, _batch(0, 50))
    a = rb.sample_rows(1000, np.random.default_rng(1))
    b = rb.sample_rows(1000, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    c = rb.cols
    assert set(a[:, c["obs"]][:, 0].astype(int)) == set(range(50))       # only filled rows, all of them
    np.testing.assert_allclose(a[:, c["reward"]][:, 0], -a[:, c["obs"]][:, 0])   # rows stay whole


def test_state_dict_round_trip_keeps_order():
    rb = ReplayBuffer(6, 3)
    _add(rb, _batch(0, 9))
    other = ReplayBuffer(6, 3)
    other.load_state_dict(rb.state_dict())
    np.testing.assert_array_equal(other.column("obs"), rb.column("obs"))
    other.add(*[v[0] for v in _batch(100, 1)])
    np.testing.assert_array_equal(other.column("obs")[:, 0], [4, 5, 6, 7, 8, 100])


def _tr(i, reward=0.0, terminal=False, counterfactual=False):
    from vehicle.actor import Transition

    return Transition(np.full(3, i, np.float32), 0.2, reward, np.full(3, i + 1, np.float32), terminal,
                      terminal, False, 0, counterfactual=counterfactual, applied=0.2)


def test_n_step_adder_folds_rewards_and_flushes_at_the_episode_end():
    from learner.replay import ReplayAdder

    rb = ReplayBuffer(100, 3)
    add = ReplayAdder(rb, ActionRange(0.4), n_step=3, gamma=0.5)
    for i in range(4):
        add(_tr(i))
    add(_tr(99, reward=-1.0, terminal=True, counterfactual=True))    # a label goes straight in
    add(_tr(4, reward=-1.0, terminal=True))
    obs, nxt = rb.column("obs")[:, 0], rb.column("next_obs")[:, 0]
    steps, reward, term = rb.column("steps")[:, 0], rb.column("reward")[:, 0], rb.column("terminal")[:, 0]
    # rows: (0->3), (1->4), label, then the flush at the terminal: (2->5), (3->5), (4->5)
    np.testing.assert_array_equal(obs, [0, 1, 99, 2, 3, 4])
    np.testing.assert_array_equal(nxt, [3, 4, 100, 5, 5, 5])
    np.testing.assert_array_equal(steps, [3, 3, 1, 3, 2, 1])
    np.testing.assert_allclose(reward, [0, 0, -1, -0.25, -0.5, -1])
    np.testing.assert_array_equal(term, [0, 0, 1, 1, 1, 1])
    np.testing.assert_allclose(rb.column("action")[:, 0], 0.5)


def test_one_step_adder_stores_each_transition_once():
    from learner.replay import ReplayAdder

    rb = ReplayBuffer(100, 3)
    add = ReplayAdder(rb, ActionRange(0.4))
    for i in range(3):
        add(_tr(i, terminal=i == 1, reward=-1.0 if i == 1 else 0.0))
    np.testing.assert_array_equal(rb.column("obs")[:, 0], [0, 1, 2])
    np.testing.assert_array_equal(rb.column("steps")[:, 0], [1, 1, 1])
