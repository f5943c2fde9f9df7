"""TD3: the hand-written backward matches autograd, the numpy policy matches the torch
actor, runs repeat exactly, and a checkpoint resumes exactly where it left off."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.nets import Adam, BatchedMLP
from learner.replay import ReplayBuffer
from learner.td3 import TD3, TD3Config, load_checkpoint, save_checkpoint
from shared.policy import NumpyPolicy, layer_names


def _autograd_mlp(net: BatchedMLP):
    """The same network as autograd sees it: leaf tensors that share no memory with `net`."""
    ws = [w.detach().clone().requires_grad_(True) for w in net.weights]
    bs = [b.detach().clone().requires_grad_(True) for b in net.biases]

    def forward(x, members):
        x = x.expand(members, -1, -1) if x.dim() == 2 else x
        for i, (w, b) in enumerate(zip(ws, bs)):
            x = torch.baddbmm(b[:members], x, w[:members])
            x = torch.relu(x) if i < len(ws) - 1 else x
        return torch.tanh(x) if net.output == "tanh" else x

    return ws, bs, forward


@pytest.mark.parametrize("members,used,output", [(2, 2, "linear"), (2, 1, "linear"), (1, 1, "tanh"),
                                                 (5, 5, "linear")])
def test_backward_matches_autograd(members, used, output):
    gen = torch.Generator().manual_seed(0)
    net = BatchedMLP([7, 16, 16, 1], members, output, gen)
    x = torch.randn(32, 7, generator=gen, requires_grad=True)
    d_out = torch.randn(used, 32, 1, generator=gen)

    y = net.forward(x.detach(), used)
    d_in = net.backward(d_out, weights=True, inputs=True)

    ws, bs, forward = _autograd_mlp(net)
    y_ref = forward(x, used)
    (y_ref * d_out).sum().backward()
    torch.testing.assert_close(y, y_ref.detach())
    for i in range(len(ws)):
        torch.testing.assert_close(net.grad_weights[i], ws[i].grad, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(net.grad_biases[i], bs[i].grad, rtol=1e-5, atol=1e-6)
    # a shared (batch, n_in) input: its gradient is the sum over the members' input gradients
    torch.testing.assert_close(d_in.sum(dim=0), x.grad, rtol=1e-5, atol=1e-6)


def test_adam_matches_torch_optim():
    gen = torch.Generator().manual_seed(1)
    p = torch.randn(50, generator=gen)
    ref = p.clone().requires_grad_(True)
    ours = Adam(p, lr=1e-2)
    theirs = torch.optim.Adam([ref], lr=1e-2)
    for _ in range(20):
        g = torch.randn(50, generator=gen)
        ours.step(g)
        ref.grad = g.clone()
        theirs.step()
    torch.testing.assert_close(p, ref.detach())


def _filled_replay(n=1500, seed=0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    rb = ReplayBuffer(10_000, 20)
    terminal = rng.random(n) < 0.05
    for row in zip(rng.random((n, 20)), rng.uniform(-1, 1, (n, 1)), -terminal.astype(np.float32),
                   rng.random((n, 20)), terminal):
        rb.add(*row)
    return rb


def test_numpy_policy_gives_the_torch_actors_actions():
    agent = TD3(TD3Config(seed=3))
    agent.update_from(_filled_replay(), 20)          # weights away from their initial values
    weights = agent.policy_weights(version=7)
    assert [n for n, _ in layer_names(weights.architecture)] == list(weights.arrays)
    policy = NumpyPolicy(weights)
    rng = np.random.default_rng(0)
    obs = rng.random((200, 20), dtype=np.float32)
    ours = np.array([policy.act(o) for o in obs])
    torch_actions = np.array([agent.act(o) for o in obs])
    np.testing.assert_allclose(ours, torch_actions, atol=1e-6)
    assert np.abs(ours).max() <= 0.4 and np.std(ours) > 1e-3      # scaled by 0.4 rad, not constant


def _run(seed: int, updates: int) -> TD3:
    agent = TD3(TD3Config(seed=seed))
    agent.update_from(_filled_replay(), updates)
    return agent


def test_training_is_reproducible_for_a_seed():
    a, b, c = _run(5, 30), _run(5, 30), _run(6, 30)
    assert torch.equal(a.actor.params, b.actor.params) and torch.equal(a.critic.params, b.critic.params)
    assert not torch.equal(a.actor.params, c.actor.params)


def test_checkpoint_resumes_exactly(tmp_path):
    replay = _filled_replay()
    straight = TD3(TD3Config(seed=2))
    straight.update_from(replay, 40)

    first = TD3(TD3Config(seed=2))
    first.update_from(replay, 20)
    save_checkpoint(tmp_path / "ck.pt", first, replay, {"step": 123})
    ck = load_checkpoint(tmp_path / "ck.pt")
    assert ck.extra == {"step": 123} and len(ck.replay) == len(replay)
    np.testing.assert_array_equal(ck.replay.data[:len(replay)], replay.data[:len(replay)])
    ck.agent.update_from(ck.replay, 20)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(getattr(ck.agent, name).params, getattr(straight, name).params), name


def test_critic_learns_a_terminal_penalty():
    """States whose transitions are terminal with -1 get Q near -1; the others near 0."""
    rng = np.random.default_rng(0)
    n = 2000
    obs = rng.random((n, 20)).astype(np.float32)
    bad = obs[:, 0] > 0.5
    rb = ReplayBuffer(n, 20)
    for row in zip(obs, rng.uniform(-1, 1, (n, 1)), -bad.astype(np.float32), obs, bad):
        rb.add(*row)
    agent = TD3(TD3Config(seed=0))
    agent.update_from(rb, 600)
    q = agent.critic(torch.cat([torch.from_numpy(obs), torch.zeros(n, 1)], 1))[0, :, 0].numpy()
    assert q[bad].mean() < -0.6 and q[~bad].mean() > -0.4


def test_bad_checkpoint_is_a_one_line_input_error(tmp_path):
    from shared.errors import InputError

    path = tmp_path / "ck.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="ck.pt"):
        load_checkpoint(path)


def test_n_step_discount_is_gamma_to_the_steps():
    """steps = 1 is the one-step update; steps = 3 bootstraps with gamma^3."""
    gen = torch.Generator().manual_seed(0)
    obs, nxt = torch.rand(100, 20, generator=gen), torch.rand(100, 20, generator=gen)
    act, rew, term = torch.rand(100, 1, generator=gen) * 2 - 1, torch.zeros(100, 1), torch.zeros(100, 1)
    results = {}
    for name, steps, gamma in (("none", None, 0.99), ("one", torch.ones(100, 1), 0.99),
                               ("three", torch.full((100, 1), 3.0), 0.99), ("cubed", None, 0.99 ** 3)):
        agent = TD3(TD3Config(seed=0, gamma=gamma))
        agent.update(obs, act, rew, nxt, term, steps)
        results[name] = agent.critic.params.clone()
    assert torch.equal(results["none"], results["one"])
    torch.testing.assert_close(results["three"], results["cubed"])
    assert not torch.equal(results["one"], results["three"])


def test_policy_average_is_exported_and_checkpointed(tmp_path):
    replay = _filled_replay()
    agent = TD3(TD3Config(seed=1, policy_average=0.1))
    start = agent.actor.params.clone()
    agent.update_from(replay, 2)                          # one actor update (policy delay 2)
    torch.testing.assert_close(agent.actor_average.params, start + 0.1 * (agent.actor.params - start))
    online, averaged = agent.policy_weights(1), agent.policy_weights(1, average=True)
    assert online.digest() != averaged.digest()
    save_checkpoint(tmp_path / "ck.pt", agent, replay)
    back = load_checkpoint(tmp_path / "ck.pt").agent
    assert back.policy_weights(1, average=True).digest() == averaged.digest()
    assert TD3().policy_weights(0, average=True).digest() == TD3().policy_weights(0).digest()   # off: the actor


@pytest.mark.parametrize("temporal,spatial,power", [(0.5, 0.0, 1), (0.0, 0.7, 1), (0.3, 0.4, 2)])
def test_smoothness_regulariser_gradient_matches_autograd(temporal, spatial, power):
    """The actor's step with the CAPS terms is autograd's gradient of
    -mean Q1(s, pi(s)) + temporal mean(|pi(s) - pi(s')| (1 - terminal)) + spatial mean(|pi(s) - pi(s + eps)|)."""
    gen = torch.Generator().manual_seed(3)
    b = 64
    obs, nxt = torch.rand(b, 20, generator=gen), torch.rand(b, 20, generator=gen)
    act, rew = torch.rand(b, 1, generator=gen) * 2 - 1, torch.zeros(b, 1)
    term = (torch.rand(b, 1, generator=gen) < 0.3).float()
    cfg = TD3Config(seed=0, policy_delay=1, smooth_temporal=temporal, smooth_spatial=spatial, smooth_power=power)
    agent = TD3(cfg)
    noise_gen = torch.Generator().set_state(agent.generator.get_state())
    torch.randn(act.shape, generator=noise_gen)                       # the target-policy noise comes first
    eps = torch.randn(obs.shape, generator=noise_gen) * cfg.smooth_sigma

    ws, bs, actor = _autograd_mlp(agent.actor)
    agent.update(obs, act, rew, nxt, term)                           # critic step, then the actor's
    a = actor(obs, 1)[0]
    _, _, critic = _autograd_mlp(agent.critic)                       # the critic after its step
    norm = (lambda d: d.abs()) if power == 1 else (lambda d: d.square())
    loss = (-critic(torch.cat([obs, a], dim=1), 1).mean()
            + temporal * (norm(a - actor(nxt, 1)[0]) * (1 - term)).mean()
            + spatial * norm(a - actor(obs + eps, 1)[0]).mean())
    loss.backward()
    expected = torch.cat([t.grad.reshape(-1) for pair in zip(ws, bs) for t in pair])
    got = torch.cat([t.reshape(-1) for pair in zip(agent.actor.grad_weights, agent.actor.grad_biases) for t in pair])
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("weight,gap", [(3.0, 0.025), (1.0, 0.035)])
def test_greedy_pull_gradient_matches_autograd(weight, gap):
    """The actor's step with the greedy term is autograd's gradient of
    -mean Q1(s, pi(s)) + weight mean((pi(s) - a*(s))^2 [Q(s, pi(s)) < best - gap]), with Q the
    critics' minimum, best the grid's best, and a* the grid action nearest pi(s) with
    Q >= best - gap (a target: no gradient through it)."""
    gen = torch.Generator().manual_seed(4)
    b = 64
    obs, nxt = torch.rand(b, 20, generator=gen), torch.rand(b, 20, generator=gen)
    act, rew = torch.rand(b, 1, generator=gen) * 2 - 1, -(torch.rand(b, 1, generator=gen) < 0.5).float()
    cfg = TD3Config(seed=0, policy_delay=1, greedy_weight=weight, greedy_gap=gap, greedy_grid=11)
    agent = TD3(cfg)
    ws, bs, actor = _autograd_mlp(agent.actor)
    agent.update(obs, act, rew, nxt, torch.ones(b, 1))
    _, _, critic = _autograd_mlp(agent.critic)
    a = actor(obs, 1)[0]
    with torch.no_grad():
        grid = torch.linspace(-1, 1, 11)
        q_grid = torch.stack([critic(torch.cat([obs, g.expand(b, 1)], dim=1), 2).amin(0)[:, 0] for g in grid], 1)
        floor = q_grid.max(dim=1, keepdim=True).values - gap
        own = critic(torch.cat([obs, a], dim=1), 2).amin(0)
        wrong = (own < floor).float()[:, 0]
        target = torch.tensor([min((g for g, v in zip(grid, row) if v >= f), key=lambda g: abs(g - x))
                               for row, f, x in zip(q_grid, floor[:, 0], a[:, 0])])
    assert 0 < wrong.sum() < b
    loss = -critic(torch.cat([obs, a], dim=1), 1).mean() + weight * (wrong * (a[:, 0] - target) ** 2).mean()
    loss.backward()
    expected = torch.cat([t.grad.reshape(-1) for pair in zip(ws, bs) for t in pair])
    got = torch.cat([t.reshape(-1) for pair in zip(agent.actor.grad_weights, agent.actor.grad_biases) for t in pair])
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-6)
