"""Stable-Baselines3's TD3 under the supervisor, then one lap without it.

    pip install -e '.[gym]' && python examples/sb3_td3.py [--map M.yaml] [--steps 3000]
"""
import argparse

import gymnasium
from stable_baselines3 import TD3

import viable  # noqa: F401  (registers viable/F1Tenth-v0 and viable/F1TenthSupervised-v0)

ap = argparse.ArgumentParser()
ap.add_argument("--map", default=None, help="map_server YAML (default: the built-in track)")
ap.add_argument("--steps", type=int, default=3000)
args = ap.parse_args()

env = gymnasium.make("viable/F1TenthSupervised-v0", map=args.map)     # the map's kernel, built and cached
model = TD3("MlpPolicy", env, seed=0).learn(total_timesteps=args.steps)
print("interventions", env.get_wrapper_attr("interventions"), "crashes", env.get_wrapper_attr("collisions"))

bare = gymnasium.make("viable/F1Tenth-v0", map=args.map, max_episode_steps=3000)   # no supervisor now
obs, info = bare.reset(seed=0)
while not info["laps"]:
    obs, reward, terminated, truncated, info = bare.step(model.predict(obs, deterministic=True)[0])
    if terminated or truncated:
        raise SystemExit(f"no lap: {'crashed' if terminated else 'out of time'} at {info['progress_m']:.1f} m")
print(f"a lap without the supervisor in {info['lap_time_s']:.1f} s")
