"""The replay ring buffer: batch insert, overwrite order, seeded sampling, checkpoints."""

from __future__ import annotations

import numpy as np

from learner.replay import ReplayBuffer


def _batch(start, n, obs=3):
    i = np.arange(start, start + n, dtype=np.float32)
    return np.repeat(i[:, None], obs, 1), i / 100, -i, i[:, None].repeat(obs, 1) + 0.5, (i % 2 == 0)


def test_batch_insert_and_ring_overwrite():
    rb = ReplayBuffer(5, 3)
    rb.add_batch(*_batch(0, 4))
    rb.add(*[v[0] for v in _batch(4, 1)])
    rb.add_batch(*_batch(5, 3))                   # wraps: 0..2 overwritten
    assert len(rb) == 5 and rb.added == 8
    np.testing.assert_array_equal(rb.column("obs")[:, 0], [3, 4, 5, 6, 7])
    np.testing.assert_allclose(rb.column("action")[:, 0], [0.03, 0.04, 0.05, 0.06, 0.07])
    np.testing.assert_array_equal(rb.column("terminal")[:, 0], [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(rb.column("next_obs")[:, 2], [3.5, 4.5, 5.5, 6.5, 7.5])


def test_a_batch_larger_than_the_buffer_keeps_the_newest():
    rb = ReplayBuffer(4, 3)
    rb.add_batch(*_batch(0, 10))
    np.testing.assert_array_equal(rb.column("obs")[:, 0], [6, 7, 8, 9])
    assert rb.added == 10


def test_sampling_repeats_for_a_seed_and_covers_the_buffer():
    rb = ReplayBuffer(100, 3)
    rb.add_batch(*_batch(0, 50))
    a = rb.sample(1000, np.random.default_rng(1))
    b = rb.sample(1000, np.random.default_rng(1))
    np.testing.assert_array_equal(a["obs"], b["obs"])
    assert set(a["obs"][:, 0].astype(int)) == set(range(50))       # only filled rows, all of them
    np.testing.assert_allclose(a["reward"][:, 0], -a["obs"][:, 0])   # rows stay whole


def test_state_dict_round_trip_keeps_order():
    rb = ReplayBuffer(6, 3)
    rb.add_batch(*_batch(0, 9))
    other = ReplayBuffer(6, 3)
    other.load_state_dict(rb.state_dict())
    np.testing.assert_array_equal(other.column("obs"), rb.column("obs"))
    other.add(*[v[0] for v in _batch(100, 1)])
    np.testing.assert_array_equal(other.column("obs")[:, 0], [4, 5, 6, 7, 8, 100])
