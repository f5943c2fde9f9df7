"""The agent's policy as the car runs it: a small MLP in numpy, from exported weights.

The learner trains in torch and exports `PolicyWeights` (named float32 arrays plus the
architecture); the car evaluates them with numpy alone.  Architecture (DESIGN.md §4):
20 -> 100 -> 100 -> 1, ReLU hidden layers, tanh output scaled to ±0.4 rad.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

OBS_SIZE = 20
HIDDEN = (100, 100)
ACTION_SCALE = 0.4   # rad


def mlp_architecture(obs_size: int = OBS_SIZE, hidden: tuple[int, ...] = HIDDEN,
                     action_scale: float = ACTION_SCALE) -> dict:
    return {"kind": "mlp", "layers": [obs_size, *hidden, 1], "activation": "relu",
            "output": "tanh", "scale": float(action_scale)}


def layer_names(architecture: dict) -> list[tuple[str, tuple[int, int]]]:
    """(array name, shape) for each weight and bias, in evaluation order."""
    sizes = architecture["layers"]
    names = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        names += [(f"l{i}.weight", (n_out, n_in)), (f"l{i}.bias", (n_out,))]
    return names


@dataclass(frozen=True)
class PolicyWeights:
    """One version of the policy: what the learner publishes and the actor runs."""

    version: int
    architecture: dict
    arrays: dict[str, np.ndarray] = field(repr=False)

    def digest(self) -> str:
        """sha256 over the architecture and the arrays' bytes, in layer order."""
        h = hashlib.sha256(repr(sorted(self.architecture.items())).encode())
        for name, _ in layer_names(self.architecture):
            h.update(name.encode())
            h.update(np.ascontiguousarray(self.arrays[name], dtype=np.float32).tobytes())
        return h.hexdigest()

    def validate(self) -> None:
        """Raise ValueError unless every array is present, float32-castable, right-shaped
        and finite."""
        arch = self.architecture
        if arch.get("kind") != "mlp" or arch.get("activation") != "relu" or arch.get("output") != "tanh":
            raise ValueError(f"unsupported architecture {arch!r}")
        expected = dict(layer_names(arch))
        if set(self.arrays) != set(expected):
            raise ValueError(f"arrays {sorted(self.arrays)} do not match the architecture {sorted(expected)}")
        for name, shape in expected.items():
            a = self.arrays[name]
            if tuple(a.shape) != shape:
                raise ValueError(f"{name}: shape {tuple(a.shape)}, expected {shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{name}: non-finite values")


class NumpyPolicy:
    """Deterministic action (rad) from an observation, numpy only."""

    def __init__(self, weights: PolicyWeights):
        weights.validate()
        self.version = weights.version
        self.scale = float(weights.architecture["scale"])
        names = layer_names(weights.architecture)
        self._layers = [(np.asarray(weights.arrays[w], np.float32), np.asarray(weights.arrays[b], np.float32))
                        for (w, _), (b, _) in zip(names[0::2], names[1::2])]

    def act(self, obs: np.ndarray) -> float:
        h = np.asarray(obs, dtype=np.float32)
        last = len(self._layers) - 1
        for i, (w, b) in enumerate(self._layers):
            h = w @ h + b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return float(self.scale * np.tanh(h[0]))
