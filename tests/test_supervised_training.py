"""Training and evaluation under the real supervisor (a kernel built for the ring track)."""

from __future__ import annotations

import time

import pytest

pytest.importorskip("vehicle.supervisor", reason="the supervisor is not in this installation")

from learner.evaluate import evaluate  # noqa: E402
from kernels.cache import kernel_for  # noqa: E402
from learner.config import TrainConfig  # noqa: E402
from learner.inline import train_inline  # noqa: E402
from fakes import constant_policy  # noqa: E402
from vehicle.actor import Actor, ActorConfig  # noqa: E402
from vehicle.sim import SimCar  # noqa: E402
from vehicle.sim.platform import SimPlatform  # noqa: E402
from vehicle.supervisor import supervisor_for  # noqa: E402


@pytest.fixture(scope="module")
def ring_supervisor(tmp_path_factory):
    from conftest import ring_track

    track = ring_track()
    cache = tmp_path_factory.mktemp("kernels")
    return track, cache, supervisor_for(track, cache=cache)


def test_kernels_are_built_once_then_loaded_from_the_cache(ring_supervisor):
    track, cache, _ = ring_supervisor
    files = list(cache.glob("*.kernel"))
    assert len(files) == 1
    start = time.perf_counter()
    kernel = kernel_for(track, cache=cache)
    assert time.perf_counter() - start < 2.0 and kernel.safe_states > 0
    files[0].write_bytes(b"stale")                # a broken cache entry is rebuilt, not fatal
    assert kernel_for(track, cache=cache).safe_states == kernel.safe_states


def test_the_supervisor_stops_a_driver_steering_into_the_wall(ring_supervisor):
    track, _, supervisor = ring_supervisor
    stored = []
    actor = Actor(constant_policy(-0.39), supervisor, stored.append, ActorConfig(exploration_noise=0.0))
    platform = SimPlatform(SimCar(track), seed=0)
    for _ in range(150):                           # full right lock in a left-hand ring
        s = actor.step(platform.sensors())
        assert not s.crashed
        platform.drive(s.steering, 2.0)
    rejected = [t for t in stored if t.intervened]
    assert rejected and all(t.action == pytest.approx(-0.39) and t.reward == -1.0 and t.terminal for t in rejected)
    assert all(t.applied != pytest.approx(-0.39) for t in rejected)


def test_supervised_training_never_crashes_and_evaluates(ring_supervisor, tmp_path):
    track, _, supervisor = ring_supervisor
    cfg = TrainConfig.from_recipe("fast", steps=300, seed=0, td3={"learning_starts": 200})
    s = train_inline(track, cfg, supervisor, tmp_path / "run")
    assert s["crashes"] == 0 and s["counterfactual_labels"] > 300 * 16
    ev = evaluate(track, lambda sensors: 0.0, laps=1, supervisor=supervisor).summary
    assert ev["success_rate"] == 1.0 and ev["interventions_per_lap"] > 0
