"""The agent's policy as the car runs it: a small MLP in numpy, from exported weights.

The learner trains in torch and exports `PolicyWeights` (named float32 arrays plus the
architecture); the car evaluates them with numpy alone.  Architecture (docs/design.md §4):
20 -> 100 -> 100 -> 1, ReLU hidden layers, tanh output scaled to ±0.4 rad.

A *racing* policy (architecture `speeds`: [low, high] m/s) picks steering and speed:
22 inputs (the 20 beams, then the car's speed and steering angle, `racing_observation`)
and two tanh outputs, the second mapped onto [low, high] (`ActionRange`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

OBS_SIZE = 20
RACE_OBS_SIZE = OBS_SIZE + 2        # and the car's speed and steering angle
HIDDEN = (100, 100)
ACTION_SCALE = 0.4   # rad


@dataclass(frozen=True)
class ActionRange:
    """What a policy's tanh outputs u in [-1, 1] mean on the car: steering u0 x `scale`
    rad, and for a racing policy a speed target u1 mapped linearly onto `speeds`.  A
    steering policy's action on the car is a float (rad), a racing one's an array
    (steering rad, speed m/s)."""

    scale: float = ACTION_SCALE
    speeds: tuple[float, float] | None = None

    @property
    def dim(self) -> int:
        return 1 if self.speeds is None else 2

    def to_car(self, u):
        """One action (steering float, or a (steering, speed) array); a racing policy's
        rows of u give rows of actions."""
        if self.speeds is None:
            return float(self.scale * np.asarray(u).reshape(-1)[0])      # (in u's precision, as the car always has)
        lo, hi = self.speeds
        u = np.asarray(u, np.float64)
        return np.stack([self.scale * u[..., 0], lo + (hi - lo) * (u[..., 1] + 1.0) / 2.0], axis=-1)

    def to_unit(self, action) -> np.ndarray:
        """The inverse of `to_car`: (dim,) float64."""
        a = np.asarray(action, np.float64).reshape(-1)
        u = np.empty(self.dim)
        u[0] = a[0] / self.scale
        if self.speeds is not None:
            lo, hi = self.speeds
            u[1] = 2.0 * (a[1] - lo) / (hi - lo) - 1.0
        return u


def racing_observation(beams: np.ndarray, speed: float, steering: float, top_speed: float,
                       scale: float = ACTION_SCALE) -> np.ndarray:
    """A racing policy's input: the beams, then speed / top speed and steering / scale."""
    return np.concatenate([beams, np.array([speed / top_speed, steering / scale], np.float32)]).astype(np.float32)


def mlp_architecture(obs_size: int = OBS_SIZE, hidden: tuple[int, ...] = HIDDEN,
                     action_scale: float = ACTION_SCALE, speeds: tuple[float, float] | None = None) -> dict:
    arch = {"kind": "mlp", "layers": [obs_size, *hidden, 1 if speeds is None else 2], "activation": "relu",
            "output": "tanh", "scale": float(action_scale)}
    if speeds is not None:
        arch["speeds"] = [float(speeds[0]), float(speeds[1])]
    return arch


def policy_kind(weights: "PolicyWeights") -> str:
    """"racing" (steering and speed within its speeds) or "steering"."""
    speeds = weights.architecture.get("speeds")
    return "steering" if speeds is None else f"racing ({speeds[0]:g}-{speeds[1]:g} m/s)"


def action_range(architecture: dict) -> ActionRange:
    speeds = architecture.get("speeds")
    return ActionRange(float(architecture["scale"]), None if speeds is None else (float(speeds[0]), float(speeds[1])))


def layer_names(architecture: dict) -> list[tuple[str, tuple[int, int]]]:
    """(array name, shape) for each weight and bias, in evaluation order."""
    sizes = architecture["layers"]
    names = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        names += [(f"l{i}.weight", (n_out, n_in)), (f"l{i}.bias", (n_out,))]
    return names


# Above any policy version a learner gives out: a larger one (a car's report, a record on
# disk) is bogus, not a newer policy
MAX_POLICY_VERSION = 1 << 62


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
        scale = arch.get("scale")
        if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
            raise ValueError(f"architecture scale {scale!r}, expected a positive number")
        speeds = arch.get("speeds")
        if speeds is not None and not (isinstance(speeds, list) and len(speeds) == 2
                                       and all(isinstance(v, (int, float)) and np.isfinite(v) for v in speeds)
                                       and 0 <= speeds[0] < speeds[1]):
            raise ValueError(f"architecture speeds {speeds!r}, expected [low, high] m/s, 0 <= low < high")
        outputs = 1 if speeds is None else 2
        if arch["layers"][-1] != outputs:
            raise ValueError(f"{arch['layers'][-1]} outputs, expected {outputs} for a "
                             f"{'racing' if speeds is not None else 'steering'} policy")
        expected = dict(layer_names(arch))
        if set(self.arrays) != set(expected):
            raise ValueError(f"arrays {sorted(self.arrays)} do not match the architecture {sorted(expected)}")
        for name, shape in expected.items():
            a = self.arrays[name]
            if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
                raise ValueError(f"{name}: {a.dtype} values, expected numbers")
            if tuple(a.shape) != shape:
                raise ValueError(f"{name}: shape {tuple(a.shape)}, expected {shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{name}: non-finite values")


class NumpyPolicy:
    """Deterministic action from an observation, numpy only: steering (rad), or for a
    racing policy (steering rad, speed m/s)."""

    def __init__(self, weights: PolicyWeights):
        weights.validate()
        self.weights = weights
        self.version = weights.version
        self.obs_size = int(weights.architecture["layers"][0])
        self.range = action_range(weights.architecture)
        self.scale = self.range.scale
        names = layer_names(weights.architecture)
        self._layers = [(np.asarray(weights.arrays[w], np.float32), np.asarray(weights.arrays[b], np.float32))
                        for (w, _), (b, _) in zip(names[0::2], names[1::2])]

    @property
    def racing(self) -> bool:
        return self.range.speeds is not None

    def observation(self, sensors) -> np.ndarray:
        """What this policy takes from the car's sensors (`vehicle.platform.Sensors`)."""
        beams = sensors.observation()
        if not self.racing:
            return beams
        return racing_observation(beams, sensors.speed, sensors.steering, self.range.speeds[1], self.scale)

    def act(self, obs: np.ndarray):
        h = np.asarray(obs, dtype=np.float32)
        last = len(self._layers) - 1
        for i, (w, b) in enumerate(self._layers):
            h = w @ h + b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return self.range.to_car(np.tanh(h))


# ---------------------------------------------------------------------- files
POLICY_FILE = "policy.npz"
_FILE_FORMAT = "viable-policy"
_FILE_VERSION = 1


def save_policy(path, weights: PolicyWeights) -> None:
    """Write weights as an .npz: one float32 array per layer name plus a JSON header
    (format, version, policy version, architecture, sha256), atomically (write, fsync,
    rename).  No pickle either way; `load_policy` verifies the sha256."""
    import json
    from pathlib import Path

    from shared.atomic import write_atomic

    weights.validate()
    header = json.dumps({"format": _FILE_FORMAT, "format_version": _FILE_VERSION, "version": weights.version,
                         "architecture": weights.architecture, "sha256": weights.digest()})
    arrays = {name: np.asarray(weights.arrays[name], np.float32) for name, _ in layer_names(weights.architecture)}
    write_atomic(Path(path), lambda f: np.savez(f, header=np.array(header), **arrays))


_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")      # an .npz is a zip archive (or an empty one)
_NOT_A_POLICY = "not a policy file (an .npz archive written by viable train)"


def load_policy(path) -> PolicyWeights:
    """Read `save_policy`'s file (or a run directory holding policy.npz); a missing,
    malformed, tampered or wrongly shaped file raises InputError naming it and saying
    what it is not.  Nothing is ever unpickled."""
    import json
    import tokenize
    import zipfile
    import zlib
    from pathlib import Path

    from shared.errors import InputError

    path = Path(path)
    if path.is_dir():
        if not (path / POLICY_FILE).is_file():
            raise InputError(path, f"no {POLICY_FILE} in this folder (is it a run directory with a saved policy?)")
        path = path / POLICY_FILE
    if not path.is_file():
        raise InputError(path, "no such policy file")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise InputError(path, f"cannot read policy: {e.strerror or e}") from None
    if magic not in _ZIP_MAGIC:
        raise InputError(path, _NOT_A_POLICY + ("" if magic else ": the file is empty"))
    try:
        with np.load(path, allow_pickle=False) as f:
            if "header" not in f.files:
                raise InputError(path, "an .npz archive, but not a policy file: no policy header (viable train writes "
                                       "RUN_DIR/policy.npz)")
            try:
                header = json.loads(str(f["header"]))
            except json.JSONDecodeError:
                raise InputError(path, "damaged policy file: its header is not JSON") from None
            if not isinstance(header, dict) or header.get("format") != _FILE_FORMAT:
                raise InputError(path, "not a viable policy file (its header names another format)")
            if header.get("format_version") != _FILE_VERSION:
                raise InputError(path, f"policy file format {header.get('format_version')!r}, expected {_FILE_VERSION}")
            arch = header.get("architecture")
            if not isinstance(arch, dict) or not isinstance(arch.get("layers"), list) or not all(
                    type(n) is int and n > 0 for n in arch["layers"]):
                raise InputError(path, "damaged policy header: no valid architecture")
            missing = [name for name, _ in layer_names(arch) if name not in f.files]
            if missing:
                raise InputError(path, f"damaged policy file: no array {', '.join(missing)}")
            arrays = {name: f[name] for name, _ in layer_names(arch)}
            weights = PolicyWeights(int(header["version"]), arch, arrays)
    except InputError:
        raise
    except (OSError, ValueError, KeyError, TypeError, AttributeError, EOFError, NotImplementedError,
            ArithmeticError, SyntaxError, RecursionError, tokenize.TokenError, zipfile.BadZipFile,
            zlib.error) as e:   # what numpy (it parses each array's header as Python) and zipfile raise
        text = " ".join(str(e).split()).strip("'\"") or type(e).__name__
        if "pickle" in text:        # numpy's advice to unpickle: never for a policy
            raise InputError(path, "not a policy file: an array holds Python objects (not loaded)") from None
        raise InputError(path, f"cannot read policy: a truncated or damaged archive ({text})") from None
    try:
        weights.validate()
    except ValueError as e:
        raise InputError(path, str(e)) from None
    if weights.digest() != header.get("sha256"):
        raise InputError(path, "sha256 does not match the weights (corrupted or edited file)")
    return weights

