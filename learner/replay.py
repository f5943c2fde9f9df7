"""The learner's replay buffer: a fixed-size numpy ring of transitions.

Every transition is one float32 row `obs | action | reward | next_obs | terminal | steps`
(`steps`: environment steps from obs to next_obs, 1 unless n-step returns are on), so
a sampled batch is a single fancy-index copy that torch can wrap without another copy.
Sampling draws indices from a numpy Generator the caller seeds, so a run repeats exactly.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ReplayBuffer:
    """Ring buffer of (obs, action, reward, next_obs, terminal, steps); oldest rows are overwritten."""

    def __init__(self, capacity: int, obs_size: int, action_size: int = 1):
        if capacity <= 0:
            raise ValueError("capacity must be > 0")
        self.capacity, self.obs_size, self.action_size = capacity, obs_size, action_size
        o, a = obs_size, action_size
        # column slices of one row
        self.cols = {"obs": slice(0, o), "action": slice(o, o + a), "reward": slice(o + a, o + a + 1),
                     "next_obs": slice(o + a + 1, 2 * o + a + 1), "terminal": slice(2 * o + a + 1, 2 * o + a + 2),
                     "steps": slice(2 * o + a + 2, 2 * o + a + 3)}
        self.width = 2 * o + a + 3
        self.data = np.zeros((capacity, self.width), dtype=np.float32)
        self.next = 0      # row the next insert goes to
        self.size = 0
        self.added = 0     # transitions ever added

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward, next_obs, terminal, steps: int = 1) -> None:
        """Insert one transition."""
        self.add_batch(np.asarray(obs, np.float32)[None], np.asarray(action, np.float32).reshape(1, -1),
                       np.asarray([reward], np.float32), np.asarray(next_obs, np.float32)[None],
                       np.asarray([terminal], np.float32), np.asarray([steps], np.float32))

    def add_batch(self, obs, action, reward, next_obs, terminal, steps=None) -> None:
        """Insert n transitions: obs/next_obs (n, obs_size), action (n, action_size) or (n,),
        reward, terminal and steps (n,); steps defaults to 1."""
        obs = np.asarray(obs, np.float32)
        n = obs.shape[0]
        if n == 0:
            return
        if steps is None:
            steps = np.ones(n, np.float32)
        if n > self.capacity:           # only the newest `capacity` rows can survive
            keep = slice(n - self.capacity, n)
            self.added += n - self.capacity
            obs, action, reward, next_obs, terminal, steps = (np.asarray(v)[keep] for v in
                                                              (obs, action, reward, next_obs, terminal, steps))
            n = self.capacity
        rows = (self.next + np.arange(n)) % self.capacity
        c = self.cols
        self.data[rows, c["obs"]] = obs
        self.data[rows, c["action"]] = np.asarray(action, np.float32).reshape(n, self.action_size)
        self.data[rows, c["reward"]] = np.asarray(reward, np.float32).reshape(n, 1)
        self.data[rows, c["next_obs"]] = np.asarray(next_obs, np.float32)
        self.data[rows, c["terminal"]] = np.asarray(terminal, np.float32).reshape(n, 1)
        self.data[rows, c["steps"]] = np.asarray(steps, np.float32).reshape(n, 1)
        self.next = int((self.next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)
        self.added += n

    def sample_rows(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """(batch_size, width) float32 rows drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.data[rng.integers(0, self.size, size=batch_size)]

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A batch as named column views of one array."""
        rows = self.sample_rows(batch_size, rng)
        return {name: rows[:, s] for name, s in self.cols.items()}

    def column(self, name: str) -> np.ndarray:
        """The stored values of one field, oldest first."""
        order = (self.next - self.size + np.arange(self.size)) % self.capacity
        return self.data[order, self.cols[name]]

    # ------------------------------------------------------------ checkpoint
    def state_dict(self) -> dict:
        """Only the filled rows, oldest first, so a checkpoint is as small as the data."""
        order = (self.next - self.size + np.arange(self.size)) % self.capacity
        return {"capacity": self.capacity, "obs_size": self.obs_size, "action_size": self.action_size,
                "rows": self.data[order].copy(), "added": self.added}

    def load_state_dict(self, state: dict) -> None:
        if (state["obs_size"], state["action_size"]) != (self.obs_size, self.action_size):
            raise ValueError("replay checkpoint has other observation or action sizes")
        rows = np.asarray(state["rows"], np.float32)[-self.capacity:]
        self.data[:] = 0
        self.data[:len(rows)] = rows
        self.size = len(rows)
        self.next = self.size % self.capacity
        self.added = int(state["added"])


class ReplayAdder:
    """The actor's transitions into a replay buffer, the steering action divided by the
    action scale (the learner works in [-1, 1]).

    With n_step > 1, consecutive transitions of one car are folded into n-step ones
    (reward = discounted sum, next_obs n steps on, steps = n), so a terminal -1 reaches
    the states n steps before it in one update; an episode's end flushes the window.
    Counterfactual labels (terminal by definition) go in as they are.  Transitions must
    arrive in order, as one car produces them (one adder per car).
    """

    def __init__(self, replay: ReplayBuffer, action_scale: float, n_step: int = 1, gamma: float = 0.99):
        if n_step < 1:
            raise ValueError("n_step must be >= 1")
        self.replay, self.action_scale, self.n_step, self.gamma = replay, action_scale, n_step, gamma
        self._window: deque = deque()

    def __call__(self, transition) -> None:
        t = transition
        row = (t.obs, t.action / self.action_scale, t.reward, t.next_obs, t.terminal)
        if self.n_step == 1 or getattr(t, "counterfactual", False):
            self.replay.add(*row)
            return
        w = self._window
        w.append(row)
        if t.terminal:
            while w:
                self._emit()
                w.popleft()
        elif len(w) == self.n_step:
            self._emit()
            w.popleft()

    def _emit(self) -> None:
        w = self._window
        reward = sum(self.gamma ** i * r[2] for i, r in enumerate(w))
        first, last = w[0], w[-1]
        self.replay.add(first[0], first[1], reward, last[3], last[4], steps=len(w))
