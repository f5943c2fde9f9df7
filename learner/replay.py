"""The learner's replay buffer: a fixed-size numpy ring of transitions.

Every transition is one float32 row `obs | action | reward | next_obs | terminal | steps`
(`steps`: environment steps from obs to next_obs, 1 unless n-step returns are on), so
a sampled batch is a single fancy-index copy that torch can wrap without another copy.
Sampling draws indices from a numpy Generator the caller seeds, so a run repeats exactly.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from shared.policy import ActionRange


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
        """Insert one transition, over the oldest when the buffer is full."""
        row, c = self.data[self.next], self.cols
        row[c["obs"]] = obs
        row[c["action"]] = np.asarray(action, np.float32).reshape(self.action_size)
        row[c["reward"]] = reward
        row[c["next_obs"]] = next_obs
        row[c["terminal"]] = terminal
        row[c["steps"]] = steps
        self.next = (self.next + 1) % self.capacity
        self.size = min(self.capacity, self.size + 1)
        self.added += 1

    def sample_rows(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """(batch_size, width) float32 rows drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.data[rng.integers(0, self.size, size=batch_size)]

    def column(self, name: str) -> np.ndarray:
        """The stored values of one field, oldest first."""
        order = (self.next - self.size + np.arange(self.size)) % self.capacity
        return self.data[order, self.cols[name]]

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
    """One car's transitions into a replay buffer, each action in the learner's units
    ([-1, 1] per dimension, `ActionRange.to_unit`).

    With n_step > 1, consecutive transitions are folded into n-step ones (reward =
    discounted sum, next_obs n steps on, steps = n), so a terminal -1 reaches the states
    n steps before it in one update.  A window never spans a break: it is flushed (each
    row with the return it has, bootstrapped from the last next_obs, or terminal) at a
    terminal, before an episode's `first` transition, and before a row whose seq does not
    follow the previous one (a drop, a gap pulled back late, another stream).
    Counterfactual labels (terminal by definition) go in as they are; a reference
    transition (the raceline's own action) also goes into `references`, where given.  Values are taken
    as float32, as the wire carries them, so a transition stored in one process and one
    sent over Zenoh give the same rows.
    """

    def __init__(self, replay: ReplayBuffer, actions: ActionRange, n_step: int = 1, gamma: float = 0.99,
                 references: ReplayBuffer | None = None):
        if n_step < 1:
            raise ValueError("n_step must be >= 1")
        if actions.dim != replay.action_size:
            raise ValueError(f"{actions.dim} action dimensions, the replay buffer holds {replay.action_size}")
        self.replay, self.actions, self.n_step, self.gamma = replay, actions, n_step, gamma
        self.references = references
        self._window: deque = deque()
        self._last: tuple[str, int] | None = None       # (stream, seq) of the last row

    def __call__(self, t) -> None:
        """One transition (`shared.messages.Transition`), in the car's order."""
        self.add(np.asarray(t.obs, np.float32), np.asarray(t.action, np.float32), np.float32(t.reward),
                 np.asarray(t.next_obs, np.float32), bool(t.terminal), counterfactual=bool(t.counterfactual),
                 first=bool(t.first), reference=bool(getattr(t, "reference", False)))

    def add_batch(self, b) -> None:
        """A batch of one car (`shared.messages.ExperienceBatch`), its seqs in order."""
        for i in range(b.n):
            self.add(b.obs[i], b.action[i], b.reward[i], b.next_obs[i], bool(b.terminal[i]),
                     counterfactual=bool(b.counterfactual[i]), first=bool(b.first[i]),
                     reference=bool(b.reference[i]), at=(b.stream, b.seq + i))

    def add(self, obs, action, reward, next_obs, terminal: bool, *, counterfactual: bool = False,
            first: bool = False, reference: bool = False, at: tuple[str, int] | None = None) -> None:
        """One row; `at` (stream, seq), where known, must follow the last one's."""
        if at is not None:
            if self._last is not None and at != (self._last[0], self._last[1] + 1):
                first = True
            self._last = at
        row = (obs, self.actions.to_unit(action), float(reward), next_obs, terminal)
        if reference and self.references is not None:
            self.references.add(*row)
        if self.n_step == 1 or counterfactual:
            self.replay.add(*row)
            return
        if first:
            self.flush()
        self._window.append(row)
        if terminal:
            self.flush()
        elif len(self._window) == self.n_step:
            self._emit()

    def flush(self) -> None:
        """End the window: each row in it goes in with the return it has."""
        while self._window:
            self._emit()

    def _emit(self) -> None:
        """The oldest row of the window, folded with the rest, into replay."""
        w = self._window
        reward = sum(self.gamma ** i * r[2] for i, r in enumerate(w))
        first, last = w[0], w[-1]
        self.replay.add(first[0], first[1], reward, last[3], last[4], steps=len(w))
        w.popleft()

    def state_dict(self) -> dict:
        return {"window": [[np.asarray(o).tolist(), np.asarray(a).tolist(), r, np.asarray(n).tolist(), bool(t)]
                           for o, a, r, n, t in self._window],
                "last": list(self._last) if self._last is not None else None}

    def load_state_dict(self, state: dict | list) -> None:
        """`state_dict()`'s (or, from older checkpoints, a bare list of window rows)."""
        rows, last = (state, None) if isinstance(state, list) else (state["window"], state.get("last"))
        self._window = deque((np.asarray(o, np.float32), np.atleast_1d(np.asarray(a, np.float64)), float(r),
                              np.asarray(n, np.float32), bool(t)) for o, a, r, n, t in rows)
        self._last = (str(last[0]), int(last[1])) if last is not None else None
