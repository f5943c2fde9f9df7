"""A CleanRL-style TD3 loop (one file, plain torch) on the supervised env.

    pip install -e '.[gym]' && python examples/cleanrl_td3.py [--map M.yaml] [--steps 3000] [--seed 0]

The loop is CleanRL's td3_continuous_action.py cut to one env.  Two lines carry the
supervisor's reformulation, and neither knows about it: the replay stores `terminated`
(an intervention: -1, no bootstrap from the next state), and `env.reset()` after it puts
the car nowhere new, so the next episode starts where the supervisor left the car.
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import viable  # noqa: F401  (registers the envs)


class QNetwork(nn.Module):
    def __init__(self, env):
        super().__init__()
        n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
        self.net = nn.Sequential(nn.Linear(n_obs + n_act, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                                 nn.Linear(256, 1))

    def forward(self, x, a):
        return self.net(torch.cat([x, a], 1))


class Actor(nn.Module):
    def __init__(self, env):
        super().__init__()
        n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
        self.net = nn.Sequential(nn.Linear(n_obs, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                                 nn.Linear(256, n_act), nn.Tanh())
        low, high = env.action_space.low, env.action_space.high
        self.register_buffer("scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        return self.net(x) * self.scale + self.bias


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default=None, help="map_server YAML (default: the built-in track)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--learning-starts", type=int, default=500)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--tau", type=float, default=0.005)
    ap.add_argument("--exploration-noise", type=float, default=0.1)
    ap.add_argument("--policy-noise", type=float, default=0.2)
    ap.add_argument("--noise-clip", type=float, default=0.5)
    ap.add_argument("--policy-frequency", type=int, default=2)
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    env = gymnasium.make("viable/F1TenthSupervised-v0", map=args.map)
    env.action_space.seed(args.seed)
    actor, qf1, qf2 = Actor(env), QNetwork(env), QNetwork(env)
    actor_target, qf1_target, qf2_target = Actor(env), QNetwork(env), QNetwork(env)
    for target, net in ((actor_target, actor), (qf1_target, qf1), (qf2_target, qf2)):
        target.load_state_dict(net.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=3e-4)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4)

    n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
    buf = {"obs": np.zeros((args.steps, n_obs), np.float32), "act": np.zeros((args.steps, n_act), np.float32),
           "rew": np.zeros(args.steps, np.float32), "next": np.zeros((args.steps, n_obs), np.float32),
           "done": np.zeros(args.steps, np.float32)}
    rng = np.random.default_rng(args.seed)
    scale = float(actor.scale[0])

    obs, _ = env.reset(seed=args.seed)
    episodes = 0
    for step in range(args.steps):
        if step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs)[None])[0].numpy()
            action = np.clip(action + rng.normal(0, scale * args.exploration_noise, n_act),
                             env.action_space.low, env.action_space.high).astype(np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        for key, value in (("obs", obs), ("act", action), ("rew", reward), ("next", next_obs),
                           ("done", terminated)):          # terminated, not truncated: a time limit bootstraps
            buf[key][step] = value
        obs = next_obs
        if terminated or truncated:                        # an intervention ends the agent's episode...
            obs, _ = env.reset()                           # ...and the car drives on from where it is
            episodes += 1

        if step >= args.learning_starts:
            i = rng.integers(0, step + 1, args.batch_size)
            b = {k: torch.as_tensor(v[i]) for k, v in buf.items()}
            with torch.no_grad():
                noise = (torch.randn_like(b["act"]) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
                next_act = (actor_target(b["next"]) + noise * scale).clamp(-scale, scale)
                q_next = torch.min(qf1_target(b["next"], next_act), qf2_target(b["next"], next_act)).view(-1)
                target = b["rew"] + (1 - b["done"]) * args.gamma * q_next
            q_loss = (F.mse_loss(qf1(b["obs"], b["act"]).view(-1), target)
                      + F.mse_loss(qf2(b["obs"], b["act"]).view(-1), target))
            q_optimizer.zero_grad()
            q_loss.backward()
            q_optimizer.step()
            if step % args.policy_frequency == 0:
                actor_loss = -qf1(b["obs"], actor(b["obs"])).mean()
                actor_optimizer.zero_grad()
                actor_loss.backward()
                actor_optimizer.step()
                for target_net, net in ((actor_target, actor), (qf1_target, qf1), (qf2_target, qf2)):
                    for tp, p in zip(target_net.parameters(), net.parameters()):
                        tp.data.lerp_(p.data, args.tau)
    print(f"{args.steps} steps: {episodes} episodes (each ended by an intervention), "
          f"{env.get_wrapper_attr('interventions')} interventions, {env.get_wrapper_attr('collisions')} crashes")


if __name__ == "__main__":
    main()
