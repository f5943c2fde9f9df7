"""The Gymnasium envs (the `gym` extra): the API contract, one step being the simulated
platform's, and SupervisedEnv's reformulation (an intervention is -1 and terminal for the
agent's own action; the car drives on and the next reset does not move it)."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import viable  # noqa: E402,F401  (registers the envs)
from gymnasium.utils.env_checker import check_env  # noqa: E402

from shared.builtin_track import builtin_track  # noqa: E402
from shared.errors import InputError  # noqa: E402
from tests.conftest import map_yaml  # noqa: E402
from vehicle.sim import SimCar  # noqa: E402
from vehicle.sim.gym_env import F1TenthEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BARE, SUPERVISED = "viable/F1Tenth-v0", "viable/F1TenthSupervised-v0"


@pytest.fixture(scope="module")
def track():
    return builtin_track()


def _check_env_warnings(env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


def test_importing_viable_registers_both_envs():
    assert BARE in gymnasium.registry and SUPERVISED in gymnasium.registry


def test_check_env_passes_on_the_bare_env_without_a_warning(track):
    assert _check_env_warnings(gymnasium.make(BARE, map=track, render_mode="rgb_array").unwrapped) == []


def test_check_env_passes_on_the_supervised_env(track):
    env = gymnasium.make(SUPERVISED, map=track, render_mode="rgb_array")
    left = [w for w in _check_env_warnings(env) if "different from the unwrapped" not in w]   # it is a wrapper
    assert left == []


@pytest.mark.parametrize("name", ["f1_aut"])
def test_check_env_passes_on_a_public_map(name):
    path = map_yaml(name)
    assert [w for w in _check_env_warnings(gymnasium.make(SUPERVISED, map=str(path)))
            if "different from the unwrapped" not in w] == []
    env = gymnasium.make(BARE, map=str(path))
    assert env.unwrapped.track.name == name


def test_spaces_are_our_agents_observation_and_steering(track):
    env = gymnasium.make(BARE, map=track)
    assert env.observation_space.shape == (20,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (1,)
    assert env.action_space.low[0] == pytest.approx(-0.4) and env.action_space.high[0] == pytest.approx(0.4)
    obs, info = env.reset(seed=3)
    assert set(("pose", "true_pose", "laps", "lap_completed", "progress_m", "collision")) <= set(info)
    assert obs in env.observation_space


def test_one_step_is_the_simulated_platforms_step(track):
    """The env wraps SimPlatform: the same seed and steering give the same scans, rewards
    and poses as SimCar driven directly (its LiDAR noise drawn from the env's seeded generator)."""
    env = gymnasium.make(BARE, map=track)
    obs, _ = env.reset(seed=7)
    car = SimCar(track)
    car.rng = np.random.default_rng(7)          # what Env.reset(seed=7) seeds np_random with
    obs_car, _ = car.reset()
    np.testing.assert_array_equal(obs, obs_car)
    for a in np.linspace(-0.1, 0.1, 30):
        obs, reward, terminated, truncated, info = env.step(np.array([a], np.float32))
        obs_car, reward_car, term_car, _, info_car = car.step(float(np.float32(a)))
        np.testing.assert_array_equal(obs, obs_car)
        assert (reward, terminated, info["true_pose"]) == (reward_car, term_car, info_car["true_pose"])


def test_a_seed_repeats_the_episode_and_another_differs(track):
    def run(seed):
        env = gymnasium.make(SUPERVISED, map=track)
        env.action_space.seed(seed)
        out = [env.reset(seed=seed)[0]]
        for _ in range(60):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            out += [obs, np.array([reward])]
            if terminated or truncated:
                out.append(env.reset()[0])
        return np.concatenate(out)

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def _until_intervention(env, steering: float, limit: int = 200):
    """Steps of `steering` up to the first intervention: (applied actions, true poses, last step)."""
    applied, poses = [], []
    for _ in range(limit):
        obs, reward, terminated, truncated, info = env.step(np.array([steering], np.float32))
        applied.append(info["applied_action"])
        poses.append(info["true_pose"])
        if info["intervened"]:
            return applied, poses, (obs, reward, terminated, truncated, info)
        assert reward == 0.0 and not terminated
    raise AssertionError(f"no intervention in {limit} steps of full lock")


def test_an_intervention_is_the_agents_outcome_and_the_car_drives_on_without_a_teleport(track):
    env = gymnasium.make(SUPERVISED, map=track)
    env.reset(seed=0)
    applied, poses, (obs, reward, terminated, truncated, info) = _until_intervention(env, 0.4)
    # the agent's own action earns -1 and ends its episode...
    assert (reward, terminated, truncated) == (-1.0, True, False)
    assert info["agent_action"] == pytest.approx(0.4) and info["applied_action"] != pytest.approx(0.4)
    assert info["reason"] in ("pure-pursuit", "mode") and not info["collision"]
    # ...while the car drove the supervisor's action: the bare env given the applied actions drives the same path
    bare = gymnasium.make(BARE, map=track)
    bare.reset(seed=0)
    assert [bare.step(np.array([a]))[4]["true_pose"] for a in applied] == poses
    # the next reset continues from where the car is: the true pose does not jump, nor the clock
    where, step_count = info["true_pose"], info["step"]
    obs2, info2 = env.reset()
    assert info2["reset"] == "continued"
    assert info2["true_pose"] == where and env.unwrapped.car.true_pose() == where
    np.testing.assert_array_equal(obs2, obs)
    obs3, _, _, _, info3 = env.step(np.array([0.0], np.float32))
    assert info3["step"] == step_count + 1
    assert np.hypot(info3["true_pose"][0] - where[0], info3["true_pose"][1] - where[1]) < 0.25   # one 0.1 s step


def test_actions_out_of_range_or_broken_drive_what_info_says(track):
    """An action the supervisor lets through goes to the car as the agent gave it: out of
    range, NaN or float64, the car drives what `applied_action` says, as the bare env
    given those does."""
    env = gymnasium.make(SUPERVISED, map=track)
    env.reset(seed=0)
    actions = [np.array([a]) for a in (5.0, -7.0, np.nan, 0.05, -0.02)] * 6
    applied, poses = [], []
    for a in actions:
        info = env.step(a.astype(np.float32) if np.isfinite(a[0]) and abs(a[0]) < 1 else a)[4]
        applied.append(info["applied_action"])
        poses.append(info["true_pose"])
        assert not info["collision"]
    assert any(abs(a) == pytest.approx(0.4) for a in applied)          # clipped, let through
    bare = gymnasium.make(BARE, map=track)
    bare.reset(seed=0)
    assert [bare.step(np.array([a]))[4]["true_pose"] for a in applied] == poses


def test_a_seeded_reset_or_a_pose_starts_over(track):
    env = gymnasium.make(SUPERVISED, map=track)
    _, info = env.reset(seed=0)
    start = info["true_pose"]
    for _ in range(20):
        env.step(np.array([0.0], np.float32))
    assert env.reset(seed=0)[1]["true_pose"] == start
    x, y, yaw = track.centerline[5].tolist() + [start[2]]
    _, info = env.reset(options={"pose": (x, y, yaw)})
    assert info["reset"] == "pose" and info["true_pose"][:2] == pytest.approx((x, y))


def test_the_rewards_under_supervision(track):
    envs = {r: gymnasium.make(SUPERVISED, map=track, reward=r) for r in ("supervised", "conventional", "racing")}
    bare = gymnasium.make(BARE, map=track)
    for env in (*envs.values(), bare):
        env.reset(seed=4)
    last = 0.0
    for _ in range(15):
        a = np.array([0.0], np.float32)
        steps = {r: env.step(a) for r, env in envs.items()}
        _, bare_reward, _, _, info = bare.step(a)
        assert not any(s[4]["intervened"] for s in steps.values())
        assert steps["supervised"][1] == 0.0
        assert steps["conventional"][1] == bare_reward
        assert steps["racing"][1] == pytest.approx(info["progress_m"] - last)
        assert 0.15 < steps["racing"][1] < 0.25                              # ~ 2 m/s x 0.1 s
        last = info["progress_m"]
    with pytest.raises(ValueError, match="reward"):
        gymnasium.make(SUPERVISED, map=track, reward="fastest")


def test_it_composes_with_the_usual_wrappers_and_vector_envs(track):
    from gymnasium.wrappers import RecordEpisodeStatistics, TimeLimit

    env = RecordEpisodeStatistics(TimeLimit(gymnasium.make(SUPERVISED, map=track), max_episode_steps=40))
    env.reset(seed=0)
    ends = []
    for _ in range(120):
        _, _, terminated, truncated, info = env.step(np.array([0.4], np.float32))
        if terminated or truncated:
            ends.append(("terminated" if terminated else "truncated", info["episode"]["l"]))
            env.reset()
    assert ends and all(length <= 40 for _, length in ends)
    vec = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make(SUPERVISED, map=track) for _ in range(2)])
    obs, _ = vec.reset(seed=[0, 1])
    for _ in range(30):
        obs, rewards, terminated, truncated, infos = vec.step(np.full((2, 1), 0.4, np.float32))
    assert obs.shape == (2, 20) and set(np.unique(rewards)) <= {0.0, -1.0}
    vec.close()


def test_rgb_array_is_a_top_view_with_the_car(track):
    env = gymnasium.make(BARE, map=track, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert max(frame.shape[:2]) <= 640
    car = np.all(frame == (30, 90, 220), axis=2)
    scan = np.all(frame == (220, 40, 40), axis=2)
    assert car.sum() >= 4 and scan.sum() >= 20
    env.step(np.array([0.0], np.float32))
    assert not np.array_equal(env.render(), frame)
    collected = gymnasium.wrappers.RenderCollection(gymnasium.make(SUPERVISED, map=track, render_mode="rgb_array"))
    collected.reset(seed=0)
    for _ in range(3):
        collected.step(np.array([0.0], np.float32))
    assert len(collected.render()) == 4                 # what a video wrapper gathers: a frame per reset and step
    no_render = gymnasium.make(BARE, map=track)
    no_render.reset(seed=0)
    assert no_render.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        F1TenthEnv(track, render_mode="ansi")


def test_a_missing_map_is_one_line_naming_the_file(tmp_path):
    missing = tmp_path / "nowhere.yaml"
    for name in (BARE, SUPERVISED):
        with pytest.raises(InputError) as e:
            gymnasium.make(name, map=str(missing))
        assert "nowhere.yaml" in str(e.value) and "\n" not in str(e.value)


def test_a_kernel_for_another_speed_is_refused(track, tmp_path):
    from kernels.cache import kernel_for
    from kernels.file import save_kernel

    path = tmp_path / "slow.kernel"
    save_kernel(kernel_for(track, speed=1.5), path)
    with pytest.raises(InputError, match="1.5 m/s"):
        gymnasium.make(SUPERVISED, map=track, kernel=str(path))


def test_viable_imports_without_gymnasium():
    code = ("import sys; sys.modules['gymnasium'] = None\n"
            "import viable, viable.cli\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_a_speed_out_of_range_is_refused(track):
    for speed in (0.0, -1.0, 11.0):
        with pytest.raises(InputError, match="speed"):
            gymnasium.make(BARE, map=track, speed=speed)


def test_a_racing_kernel_makes_the_action_steering_and_speed(track, tmp_path):
    """Under a racing kernel the supervised env's action is (steering, speed) over the
    kernel's speed range; the supervisor governs both, and check_env passes (but for its
    advice to rescale an asymmetric space: the action is in rad and m/s)."""
    from kernels import KernelParams, build_kernel, save_kernel

    path = tmp_path / "race.kernel"
    save_kernel(build_kernel(track, KernelParams.race(cells_per_m=20, headings=32, modes=5, speeds=(2.0, 3.5))), path)
    env = gymnasium.make(SUPERVISED, map=track, kernel=str(path), reward="racing")
    assert env.action_space.shape == (2,) and list(env.action_space.low) == [-0.4, 2.0]
    assert list(env.action_space.high) == [pytest.approx(0.4), 3.5]
    assert [w for w in _check_env_warnings(env) if "different from the unwrapped" not in w
            and "symmetric and normalized" not in w] == []
    env.reset(seed=0)
    speeds, collisions = [], 0
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(np.array([0.0, 3.5], np.float32))
        assert len(info["applied_action"]) == 2 and 0.0 <= info["applied_action"][1] <= 3.5
        speeds.append(info["speed"])
        collisions += info["collision"]
        if terminated or truncated:
            env.reset()
    assert collisions == 0 and max(speeds) > 2.5        # it drove faster than the lowest level
    bare = gymnasium.make(BARE, map=track, speeds=(2.0, 3.5))
    assert bare.action_space.shape == (2,)
    bare.reset(seed=0)
    for _ in range(10):
        info = bare.step(np.array([0.0, 3.5], np.float32))[4]
    assert info["speed"] > 3.0
    for _ in range(3):                      # a stop below the space (a supervisor's braking) is driven
        braking = bare.step(np.array([0.0, 0.0], np.float32))[4]
    assert braking["speed"] < 1.5
    with pytest.raises(InputError, match="speeds"):
        gymnasium.make(BARE, map=track, speeds=(3.0, 2.0))
