"""TD3 (Fujimoto et al. 2018) for the policy, in one file, CleanRL-style.

Read top to bottom: the hyperparameters, then `TD3.update`, which is the whole
algorithm.  Actions inside the learner are in units of the action range ([-1, 1],
tanh); the exported `PolicyWeights` carry the range (`shared.policy.ActionRange`), so
`shared.policy.NumpyPolicy` reproduces the torch actor on the car.  The networks are
`learner.nets`' (hand-written backpropagation, for networks this small); more than two
critics make a REDQ-style ensemble, for a higher update-to-data ratio.
"""

from __future__ import annotations

import hashlib
import io
import struct
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from learner.nets import Adam, BatchedMLP
from learner.replay import ReplayBuffer
from shared.atomic import replace_atomic, write_atomic
from shared.errors import InputError
from shared.policy import ActionRange, PolicyWeights, layer_names, mlp_architecture
from shared.recipes import recipe


@dataclass(frozen=True)
class TD3Config:
    """The paper's values (docs/design.md §4) unless noted.  Noise is in units of the action
    range: 0.1 means a standard deviation of 0.1 x 0.4 rad."""

    obs_size: int = 20
    hidden: tuple[int, ...] = (100, 100)
    action_scale: float = 0.4           # rad at tanh = 1
    speeds: tuple[float, ...] = ()      # racing: (low, high) m/s, a second action (the speed target) and
                                        # obs_size 22 (the beams, speed and steering)
    learning_rate: float = 1e-3         # Adam, actor and critics
    batch_size: int = 100
    gamma: float = 0.99
    tau: float = 0.005                  # target network step
    policy_noise: float = 0.2           # target policy smoothing
    noise_clip: float = 0.5
    policy_delay: int = 2               # critic updates per actor update
    buffer_size: int = 100_000
    learning_starts: int = 500          # transitions stored before the first update
    updates_per_step: float = 2.0       # update-to-data ratio (the paper: 2)
    n_step: int = 1                     # n-step returns (the paper: 1)
    policy_average: float = 0.0         # > 0: also keep an average of the actor (Polyak rate per actor
                                        # update) and export that as the trained policy
    n_critics: int = 2                  # > 2: a REDQ-style ensemble
    smooth_temporal: float = 0.0        # > 0: penalise |pi(s) - pi(s')| on the car's own transitions (CAPS)
    smooth_spatial: float = 0.0         # > 0: penalise |pi(s) - pi(s + eps)|, eps ~ N(0, smooth_sigma)
    smooth_sigma: float = 0.02          # the spatial term's observation noise (observation units: 10 m)
    smooth_power: int = 1               # 1: |difference| (CAPS), 2: difference squared
    critic_subset: int = 2              # members whose minimum forms the target
    greedy_weight: float = 0.0          # > 0: where the best of `greedy_grid` actions (by the critics' minimum)
                                        # beats the actor's by > greedy_gap, pull the actor to the nearest
                                        # action within greedy_gap of that best
    greedy_gap: float = 0.05
    greedy_grid: int = 21
    reference_weight: float = 0.0       # > 0: also pull the actor toward the reference actions (the raceline's,
                                        # where the supervisor let it through): this x (pi(s) - a_ref)^2, mean
                                        # over a batch of them, beside ascending Q (TD3+BC's form)
    seed: int = 0
    threads: int = 1                    # torch intra-op threads (small MLPs: 1 is fastest)

    @property
    def action_dim(self) -> int:
        return 2 if self.speeds else 1

    @property
    def action_range(self) -> ActionRange:
        return ActionRange(self.action_scale, tuple(self.speeds) if self.speeds else None)

    @classmethod
    def from_recipe(cls, name: str, **changes) -> "TD3Config":
        """The learner's half of a recipe (shared/recipes.py); `changes` win over it."""
        return cls(**{**recipe(name).td3, **changes})

    def to_dict(self) -> dict:
        return {**asdict(self), "hidden": list(self.hidden), "speeds": list(self.speeds)}

    @classmethod
    def from_dict(cls, d: dict) -> "TD3Config":
        """The inverse of `to_dict` (a missing field takes its default); an unknown field
        or a value of the wrong type is a ValueError."""
        names = {f.name: f for f in fields(cls)}
        d = {k: v for k, v in d.items() if k not in _RETIRED} if isinstance(d, dict) else d
        if not isinstance(d, dict) or not set(d) <= set(names):
            raise ValueError(f"unknown TD3 config fields {sorted(set(d) - set(names)) if isinstance(d, dict) else d!r}")
        for name, value in d.items():
            want = names[name].type
            ok = (isinstance(value, list) if name in ("hidden", "speeds") else
                  type(value) is int if want == "int" else
                  type(value) in (int, float) if want == "float" else True)
            if not ok:
                raise ValueError(f"TD3 config field {name} = {value!r} has the wrong type")
        return cls(**{**d, "hidden": tuple(d.get("hidden", cls.hidden)), "speeds": tuple(d.get("speeds", ()))})


_RETIRED = {"exploration_noise"}       # fields older checkpoints hold: the actor's now (ActorConfig)


@contextmanager
def flush_denormals():
    """Denormal floats (Adam's tiny second moments) make every element-wise call slow;
    flush them to zero while updating, and give the process its floating point state
    back afterwards (other code, e.g. hypothesis, relies on IEEE subnormals)."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


class TD3:
    """Actor, twin critics, their targets and optimisers; `update_from(replay, n)` trains."""

    NETWORKS = ("actor", "critic", "actor_target", "critic_target")     # each checkpointed as its flat parameters

    def __init__(self, config: TD3Config = TD3Config()):
        cfg = self.config = config
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)      # deliberate: see the module docstring
        if not 2 <= cfg.critic_subset <= cfg.n_critics:
            raise ValueError("need 2 <= critic_subset <= n_critics")
        if cfg.speeds and not (len(cfg.speeds) == 2 and 0 <= cfg.speeds[0] < cfg.speeds[1]):
            raise ValueError(f"speeds must be (low, high) m/s with 0 <= low < high, got {cfg.speeds!r}")
        init = torch.Generator().manual_seed(cfg.seed)
        d = cfg.action_dim
        self.actor = BatchedMLP([cfg.obs_size, *cfg.hidden, d], 1, "tanh", init)
        self.critic = BatchedMLP([cfg.obs_size + d, *cfg.hidden, 1], cfg.n_critics, "linear", init)
        self.actor_target, self.critic_target = self.actor.clone(), self.critic.clone()
        self.actor_average = self.actor.clone() if cfg.policy_average > 0 else None
        axis = torch.linspace(-1.0, 1.0, cfg.greedy_grid)                  # the greedy pull's actions:
        self._greedy_grid = torch.cartesian_prod(*[axis] * d).reshape(-1, d)   # (grid^d, d)
        self.actor_opt = Adam(self.actor.params, cfg.learning_rate)
        self.critic_opt = Adam(self.critic.params, cfg.learning_rate)
        self.generator = torch.Generator().manual_seed(cfg.seed + 1)   # target-policy noise
        self.rng = np.random.default_rng(cfg.seed)                    # replay sampling
        self.updates = 0
        self.last_losses = {"critic": float("nan"), "actor": float("nan"), "q": float("nan")}

    def update(self, obs, action, reward, next_obs, terminal, steps=None, reference=None) -> None:
        """One TD3 step on a batch: obs/next_obs (B, obs_size); action (B, action_dim) in [-1, 1];
        reward, terminal (B, 1); steps (B, 1) between obs and next_obs (n-step returns), or
        None for 1; reference: (observations, actions) the actor is pulled toward, or None."""
        cfg, batch = self.config, obs.shape[0]

        # Clipped double-Q target with target policy smoothing.
        noise = torch.randn(action.shape, generator=self.generator).mul_(cfg.policy_noise)
        noise.clamp_(-cfg.noise_clip, cfg.noise_clip)
        next_action = self.actor_target(next_obs)[0].add_(noise).clamp_(-1.0, 1.0)
        q_next = self.critic_target(torch.cat([next_obs, next_action], dim=1))
        if cfg.critic_subset < cfg.n_critics:             # REDQ: min over a random subset
            q_next = q_next[torch.randperm(cfg.n_critics, generator=self.generator)[:cfg.critic_subset]]
        discount = cfg.gamma if steps is None else torch.pow(cfg.gamma, steps)
        target = reward + discount * (1.0 - terminal) * q_next.amin(dim=0)

        # Every critic regresses on the target: loss = sum over critics of the batch MSE.
        q = self.critic(torch.cat([obs, action], dim=1))
        error = q - target
        self.critic.backward(error * (2.0 / batch))
        self.critic_opt.step(self.critic.grad)
        self.updates += 1

        # Delayed policy update: ascend Q1 (an ensemble: the members' mean) through the
        # actor's action, then move the target networks.
        if self.updates % cfg.policy_delay == 0:
            smooth = cfg.smooth_temporal > 0 or cfg.smooth_spatial > 0
            pull = reference is not None and cfg.reference_weight > 0
            inputs = [obs]
            if smooth:      # one actor pass over obs | next_obs | obs + noise (| the reference observations)
                inputs += [next_obs, torch.randn(obs.shape, generator=self.generator).mul_(cfg.smooth_sigma).add_(obs)]
            if pull:
                inputs.append(reference[0])
            actions = self.actor(torch.cat(inputs) if len(inputs) > 1 else obs)[0]
            new_action = actions[:batch]
            members = 1 if cfg.n_critics == 2 else cfg.n_critics
            q_pi = self.critic(torch.cat([obs, new_action], dim=1), members)
            d_input = self.critic.backward(torch.full_like(q_pi, -1.0 / q_pi.numel()), weights=False, inputs=True)
            d_action = d_input[:, :, -cfg.action_dim:].sum(dim=0, keepdim=True)
            if cfg.greedy_weight > 0:
                d_action[0] += self._greedy_grad(obs, new_action)
            if len(inputs) > 1:
                grad = torch.zeros_like(actions)
                grad[:batch] = d_action[0]
                if smooth:
                    grad[:3 * batch] += self._smoothness_grad(actions[:3 * batch], terminal)
                if pull:
                    grad[-len(reference[0]):] = self._reference_grad(actions[-len(reference[0]):], reference[1])
                d_action = grad.unsqueeze(0)
            self.actor.backward(d_action)
            self.actor_opt.step(self.actor.grad)
            self.actor_target.params.lerp_(self.actor.params, cfg.tau)
            self.critic_target.params.lerp_(self.critic.params, cfg.tau)
            if self.actor_average is not None:
                self.actor_average.params.lerp_(self.actor.params, cfg.policy_average)
            if self.updates % (10 * cfg.policy_delay) == 0:      # for the logs; .item() costs
                self.last_losses = {"critic": float(error.square().mean(dim=(1, 2)).sum()),
                                    "actor": float(-q_pi.mean()), "q": float(q.mean())}   # q: the batch's, over critics

    def _greedy_grad(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """dLoss/d(action) of greedy_weight x (pi(s) - a*(s))^2, mean over the batch, where
        a*(s) is the grid action nearest to pi(s) (by the largest coordinate difference)
        whose value (the critics' minimum) is within greedy_gap of the grid's best; 0 where
        pi(s) itself is.  Gradient ascent on Q looks only near the actor's action; a grid
        sees all of them, and pulls the actor as far as it must go (a wall ahead that
        needs a sharp turn), however smooth the rest of its loss wants it."""
        cfg, batch, grid = self.config, obs.shape[0], self._greedy_grid
        n, d = grid.shape
        own = action.detach()
        acts = torch.cat([grid.expand(batch, n, d), own.unsqueeze(1)], dim=1).reshape(-1, d)
        q = self.critic(torch.cat([obs.repeat_interleave(n + 1, dim=0), acts], dim=1)).amin(dim=0).view(batch, n + 1)
        good_enough = q[:, :-1].max(dim=1, keepdim=True).values - cfg.greedy_gap
        gap = (grid.unsqueeze(0) - own.unsqueeze(1)).abs().amax(dim=2)
        far = gap.masked_fill_(q[:, :-1] < good_enough, float("inf"))
        target = grid[far.argmin(dim=1)]
        wrong = q[:, -1:] < good_enough
        return (own - target).mul_(wrong).mul_(2.0 * cfg.greedy_weight / batch)

    def _reference_grad(self, actions: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """dLoss/d(action) of reference_weight x |pi(s) - a_ref|^2, mean over the batch: the
        raceline's action where the supervisor lets it through.  Ascending Q alone finds
        only what is near the actor's action, and a fast line is a narrow ridge (the
        supervisor lets a fast action through near the raceline's steering); the pull
        takes the actor there, and Q moves it from there where the critics see better."""
        return (actions - reference).mul_(2.0 * self.config.reference_weight / actions.shape[0])

    def _smoothness_grad(self, actions: torch.Tensor, terminal: torch.Tensor) -> torch.Tensor:
        """dLoss/d(action) of the CAPS regulariser (Mysore et al. 2021): a term of the
        actor's loss, not of the reward.  actions: the actor's outputs for
        obs | next_obs | obs + eps, (3B, 1).  Loss, mean over the batch:
        smooth_temporal |pi(s) - pi(s')| over the car's own transitions (terminal rows are
        interventions and supervisor labels, whose next observation is not one the car
        reached) + smooth_spatial |pi(s) - pi(s + eps)|."""
        cfg = self.config
        b = actions.shape[0] // 3
        a, a_next, a_noisy = actions[:b], actions[b:2 * b], actions[2 * b:]
        grad = torch.zeros_like(actions)
        if cfg.smooth_temporal > 0:
            g = self._norm_grad(a - a_next).mul_(1.0 - terminal).mul_(cfg.smooth_temporal / b)
            grad[:b] += g
            grad[b:2 * b] -= g
        if cfg.smooth_spatial > 0:
            g = self._norm_grad(a - a_noisy).mul_(cfg.smooth_spatial / b)
            grad[:b] += g
            grad[2 * b:] -= g
        return grad

    def _norm_grad(self, diff: torch.Tensor) -> torch.Tensor:
        return torch.sign(diff) if self.config.smooth_power == 1 else diff * 2.0

    def update_from(self, replay: ReplayBuffer, n: int, references: ReplayBuffer | None = None) -> None:
        """n updates on batches sampled from the replay buffer (and, once `references` holds a
        batch of them, the reference transitions' observations and actions for the pull)."""
        c, multi_step, size = replay.cols, self.config.n_step > 1, self.config.batch_size
        pull = references is not None and self.config.reference_weight > 0 and len(references) >= size
        with flush_denormals():
            for _ in range(n):
                rows = torch.from_numpy(replay.sample_rows(size, self.rng))
                ref = torch.from_numpy(references.sample_rows(size, self.rng)) if pull else None
                self.update(rows[:, c["obs"]], rows[:, c["action"]], rows[:, c["reward"]], rows[:, c["next_obs"]],
                            rows[:, c["terminal"]], rows[:, c["steps"]] if multi_step else None,
                            (ref[:, c["obs"]], ref[:, c["action"]]) if pull else None)

    def act(self, obs: np.ndarray):
        """The deterministic action on the car (for tests and comparison with the numpy policy)."""
        a = self.actor(torch.as_tensor(np.asarray(obs, np.float32)).reshape(1, -1))
        if self.config.action_dim == 1:
            return float(a[0, 0, 0]) * self.config.action_scale
        return self.config.action_range.to_car(a[0, 0].numpy())

    def policy_weights(self, version: int, average: bool = False) -> PolicyWeights:
        """The actor as the car runs it: float32 arrays named by `layer_names`, weights
        in nn.Linear's (out, in) layout.  average: the averaged actor, where kept (the
        trained policy to deploy; exploration drives the current one)."""
        cfg = self.config
        arch = mlp_architecture(cfg.obs_size, cfg.hidden, cfg.action_scale, cfg.action_range.speeds)
        net = self.actor_average if average and self.actor_average is not None else self.actor
        tensors = [t for w, b in zip(net.weights, net.biases) for t in (w[0].T, b[0, 0])]
        arrays = {name: t.numpy().astype(np.float32, copy=True) for (name, _), t in zip(layer_names(arch), tensors)}
        return PolicyWeights(version=version, architecture=arch, arrays=arrays)

    def state_dict(self) -> dict:
        return {
            "config": self.config.to_dict(), **{name: getattr(self, name).params.clone() for name in self.NETWORKS},
            "actor_average": None if self.actor_average is None else self.actor_average.params.clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "generator": self.generator.get_state(), "rng": self.rng.bit_generator.state, "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in self.NETWORKS:
            getattr(self, name).params.copy_(state[name])
        if self.actor_average is not None:
            self.actor_average.params.copy_(state["actor_average"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.generator.set_state(state["generator"])
        self.rng.bit_generator.state = state["rng"]
        self.updates = int(state["updates"])


# ------------------------------------------------------------------ checkpoint files
# A checkpoint is a torch file (tensors and plain values only: loading runs no code from
# it) inside a small envelope that lets a damaged file be refused before anything is
# used: torch itself reads a flipped bit in a tensor without complaint.
#
#     8 bytes   magic b"VIABLECK"
#     4 bytes   envelope version (uint32, 2)
#     8 bytes   payload length (uint64)
#    32 bytes   sha256 of the payload
#     payload   torch.save({"format": "viable-td3-checkpoint", "version": 1, "agent", "replay", "extra"})
#
# Version 1 files (the bare torch file) still load, unverified.
CHECKPOINT_MAGIC = b"VIABLECK"
CHECKPOINT_VERSION = 2
_ENVELOPE = struct.Struct("<8sIQ32s")
MAX_BUFFER = 100_000_000                # replay rows a checkpoint may ask for
MAX_WIDTH = 1 << 16


def previous_checkpoint(path: str | Path) -> Path:
    """Where `save_checkpoint(..., keep_previous=True)` keeps the checkpoint before the
    latest: `checkpoint.pt` -> `checkpoint.prev.pt`."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(path: str | Path, agent: TD3, replay: ReplayBuffer, extra: dict | None = None, *,
                    keep_previous: bool = False, references: ReplayBuffer | None = None) -> None:
    """Networks, optimisers, noise and sampling state, the replay buffer (and the reference
    transitions, where kept) and the caller's own state (`extra`), in one file written
    atomically (write, fsync, rename, fsync the directory) with a sha256 of its contents.
    `keep_previous`: first move the current file to `previous_checkpoint(path)`, so a
    latest file found damaged has a fallback."""
    path = Path(path)

    def buffer_state(b: ReplayBuffer) -> dict:
        r = b.state_dict()
        r["rows"] = torch.from_numpy(r["rows"])      # tensors only, so loading needs no pickle
        return r

    buffer = io.BytesIO()
    torch.save({"format": "viable-td3-checkpoint", "version": 1, "agent": agent.state_dict(),
                "replay": buffer_state(replay), "extra": extra or {},
                **({"references": buffer_state(references)} if references is not None else {})}, buffer)
    payload = buffer.getbuffer()
    head = _ENVELOPE.pack(CHECKPOINT_MAGIC, CHECKPOINT_VERSION, len(payload), hashlib.sha256(payload).digest())
    if keep_previous and path.is_file():
        replace_atomic(path, previous_checkpoint(path))
    write_atomic(path, lambda f: f.writelines((head, payload)))


@dataclass
class Checkpoint:
    agent: TD3
    replay: ReplayBuffer
    extra: dict = field(default_factory=dict)
    references: ReplayBuffer | None = None      # the reference transitions, where the run keeps them


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Rebuild the agent and replay buffer from `save_checkpoint`'s file.  Anything wrong
    with the file (missing, truncated, damaged, not a checkpoint, inconsistent contents)
    is one `InputError` naming it; nothing half-loaded is returned."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read checkpoint: {e.strerror or e}") from None
    if data[:len(CHECKPOINT_MAGIC)] == CHECKPOINT_MAGIC:
        if len(data) < _ENVELOPE.size:
            raise InputError(path, f"truncated checkpoint ({len(data)} bytes)")
        _, version, size, digest = _ENVELOPE.unpack_from(data)
        if version != CHECKPOINT_VERSION:
            raise InputError(path, f"checkpoint format {version}, this viable reads {CHECKPOINT_VERSION}")
        payload = memoryview(data)[_ENVELOPE.size:]
        if len(payload) != size:
            raise InputError(path, f"truncated checkpoint ({len(payload)} of {size} payload bytes)")
        if hashlib.sha256(payload).digest() != digest:
            raise InputError(path, "corrupted checkpoint (sha256 mismatch)")
    elif data[:4] == b"PK\x03\x04":               # a version 1 file: the bare torch file
        payload = memoryview(data)
    else:
        raise InputError(path, "not a viable TD3 checkpoint")
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)   # no code runs
    except Exception as e:      # torch raises pickle, zip, runtime and OS errors alike
        raise InputError(path, f"cannot read checkpoint: {(str(e).splitlines() or [type(e).__name__])[0][:200]}") \
            from None
    if not isinstance(state, dict) or state.get("format") != "viable-td3-checkpoint":
        raise InputError(path, "not a viable TD3 checkpoint")
    try:
        return _restore(state)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError, ArithmeticError) as e:
        raise InputError(path, f"malformed checkpoint ({type(e).__name__}: {(str(e).splitlines() or [''])[0][:200]})") \
            from None


def _restore(state: dict) -> Checkpoint:
    """The checkpoint's objects, every size checked before anything is allocated."""
    cfg = TD3Config.from_dict(state["agent"]["config"])
    if not (1 <= cfg.obs_size <= MAX_WIDTH and 1 <= len(cfg.hidden) <= 16
            and all(type(h) is int and 1 <= h <= MAX_WIDTH for h in cfg.hidden)
            and 1 <= cfg.buffer_size <= MAX_BUFFER and 2 <= cfg.n_critics <= 64 and 0 <= cfg.threads <= 256
            and cfg.policy_delay >= 1 and cfg.n_step >= 1 and cfg.batch_size >= 1):
        raise ValueError("network or buffer sizes out of range")

    def buffer(r: dict, what: str) -> ReplayBuffer:
        capacity, obs_size, action_size = (int(r[k]) for k in ("capacity", "obs_size", "action_size"))
        rows = r["rows"]
        if not (1 <= capacity <= MAX_BUFFER and obs_size == cfg.obs_size and action_size == cfg.action_dim
                and isinstance(rows, torch.Tensor) and rows.dtype == torch.float32 and rows.ndim == 2
                and rows.shape[0] <= capacity and rows.shape[1] == 2 * obs_size + action_size + 3):
            raise ValueError(f"{what} of the wrong size or shape")
        b = ReplayBuffer(capacity, obs_size, action_size)
        b.load_state_dict({**r, "rows": rows.numpy()})
        return b

    if not isinstance(state["extra"], dict):
        raise TypeError("extra is not a map")
    if not all(torch.isfinite(state["agent"][name]).all() for name in TD3.NETWORKS):
        raise ValueError("non-finite network weights")
    replay = buffer(state["replay"], "replay buffer")
    references = buffer(state["references"], "reference transitions") if state.get("references") is not None \
        else None
    agent = TD3(cfg)
    agent.load_state_dict(state["agent"])
    return Checkpoint(agent, replay, state["extra"], references)
