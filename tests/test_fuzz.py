"""Every decoder of outside input, fuzzed (tests/fuzz_targets.py): mutated good inputs and
random bytes are decoded or refused with the decoder's documented error and a reason --
never another exception, never a hang.  Bounded for CI (~150 inputs a target, a few
seconds each); `benchmarks/fuzz.py --minutes N` runs the same targets for longer.

(The wire codecs' structured cases -- oversize refused before unpacking, NaN weights,
wrong shapes, stale versions, sha256 -- are in tests/test_messages.py.)"""

from __future__ import annotations

import collections
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz_targets import make_targets, mutate

NAMES = ("experience", "policy_weights", "ack", "replay_reply", "telemetry", "cdr_scan", "cdr_odometry", "cdr_drive",
         "zenoh_config", "map_yaml", "map_png", "map_csv", "kernel_file", "kernel_header_resealed", "policy_file",
         "checkpoint", "checkpoint_resealed", "checkpoint_contents")
EXAMPLES = 300


@pytest.fixture(scope="module")
def targets(tmp_path_factory):
    return make_targets(tmp_path_factory.mktemp("fuzz"))


def test_every_decoder_has_a_target(targets):
    assert set(targets) == set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_fuzzed_input_is_decoded_or_refused_with_a_reason(targets, name):
    target = targets[name]
    if target.seeds_decode:
        assert all(target.check(s) is None for s in target.seeds), "the good seeds decode"
    reasons: collections.Counter = collections.Counter()

    @settings(max_examples=EXAMPLES, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
    @given(which=st.integers(0, len(target.seeds) - 1), seed=st.integers(0, 2**32 - 1),
           raw=st.none() | st.binary(max_size=256))
    def fuzz(which, seed, raw):
        data = raw if raw is not None and target.seeds_decode else \
            mutate(target.seeds[which], random.Random(seed), target.seeds)
        reasons[target.check(data)] += 1       # a crash or a hang raises here

    fuzz()
    refused = {r: n for r, n in reasons.items() if r is not None}
    assert refused, "the fuzzer reached no refusal at all"
    assert all(r.startswith(tuple(e.__name__ for e in target.errors)) for r in refused)
