"""The parameters of a viability kernel: the discrete state space and how it is stepped.

A state is a cell of the track (`cells_per_m` per metre, aligned with the map's grid), a
heading bin (`headings` bins over the circle, bin h centred on h * 2pi / headings in the
map frame) and, with `steering=True`, the steering angle the car holds (one of the modes).
A mode is a steering target; the car keeps a constant `speed`.

The defaults are the paper's resolution (40 cells/m, 41 headings, 9 modes over +-0.4 rad,
2 m/s) with two changes that make the discrete model a safe promise for the real car
(docs/safety.md): the steering angle is part of the state, so a mode change respects the
3.2 rad/s steering rate, and a transition holds its mode for 0.2 s, so that rounding to a
heading bin does not make the car turn faster than it can.  `KernelParams.paper()` is
the paper's kernel exactly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numba
import numpy as np

from shared.errors import InputError
from shared.vehicle_model import INTEGRATORS


@dataclass(frozen=True)
class KernelParams:
    cells_per_m: int = 40
    headings: int = 41
    modes: int = 9
    max_steer: float = 0.4        # rad: modes spread evenly over [-max_steer, max_steer]
    speed: float = 2.0            # m/s
    margin: float = 0.0           # m added around the car's footprint in K0 (beyond the cell's own)
    period: float = 0.2           # s: how long a transition holds its mode (two planning periods)
    physics_dt: float = 0.01      # s: the vehicle model's step
    checks: int = 4               # checked points per transition, evenly spaced, the last at the end
    integrator: str = "rk4"
    steering: bool = True         # track the steering angle in the state (rate-limited modes)

    def __post_init__(self):
        problems = []
        if not (isinstance(self.cells_per_m, int) and 1 <= self.cells_per_m <= 1000):
            problems.append(f"cells_per_m must be a whole number in 1..1000, got {self.cells_per_m!r}")
        if not (isinstance(self.headings, int) and 4 <= self.headings <= 1024):
            problems.append(f"headings must be a whole number in 4..1024, got {self.headings!r}")
        if not (isinstance(self.modes, int) and 1 <= self.modes <= 64):
            problems.append(f"modes must be a whole number in 1..64, got {self.modes!r}")
        for name in ("max_steer", "speed", "margin", "period", "physics_dt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                problems.append(f"{name} must be a finite number, got {value!r}")
        if not problems:
            if self.speed <= 0 or self.period <= 0 or self.physics_dt <= 0:
                problems.append("speed, period and physics_dt must be positive")
            if self.margin < 0 or self.max_steer < 0:
                problems.append("margin and max_steer must be >= 0")
            ratio = self.period / self.physics_dt
            if not problems and (ratio < 1 or abs(ratio - round(ratio)) > 1e-9):
                problems.append("period must be a whole multiple of physics_dt")
        if not (isinstance(self.checks, int) and 1 <= self.checks <= max(1, self.physics_steps)):
            problems.append(f"checks must be a whole number in 1..{self.physics_steps}, got {self.checks!r}")
        if self.integrator not in INTEGRATORS:
            problems.append(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        if problems:
            raise InputError("kernel parameters", "; ".join(problems))

    @classmethod
    def paper(cls, **changes) -> "KernelParams":
        """The paper's kernel: the car takes any mode's angle at once; one 0.1 s period."""
        return cls(**{"period": 0.1, "checks": 2, "steering": False, **changes})

    # ------------------------------------------------------------ derived sizes
    @property
    def cell(self) -> float:
        """Cell side (m)."""
        return 1.0 / self.cells_per_m

    @property
    def heading_bin(self) -> float:
        """Heading bin width (rad)."""
        return 2.0 * math.pi / self.headings

    @property
    def physics_steps(self) -> int:
        try:
            return max(1, int(round(self.period / self.physics_dt)))
        except (TypeError, ValueError, ZeroDivisionError, OverflowError):
            return 1

    @property
    def steering_states(self) -> int:
        """How many steering angles a state can hold: the modes, or 1 (steering not tracked)."""
        return self.modes if self.steering else 1

    def mode_angles(self) -> np.ndarray:
        """The modes' steering angles (rad), ascending."""
        if self.modes == 1:
            return np.zeros(1)
        return np.linspace(-self.max_steer, self.max_steer, self.modes)

    def check_steps(self) -> np.ndarray:
        """Physics steps (1-based) after which a transition's position is checked."""
        n = self.physics_steps
        return np.array([int(round((k + 1) * n / self.checks)) for k in range(self.checks)], dtype=np.int64)

    # ---------------------------------------------------------------- record
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "kernel parameters") -> "KernelParams":
        names = {f.name for f in fields(cls)}
        if not isinstance(data, dict) or set(data) != names:
            raise InputError(where, f"parameters must have exactly the fields {sorted(names)}")
        return cls(**data)


@numba.njit(cache=True)
def heading_index(yaw, headings):
    """The heading bin nearest `yaw` (rad, in the map frame): bin h is centred on
    h x the bin width, and a full turn wraps around."""
    return int(math.floor(yaw * headings / (2.0 * math.pi) + 0.5)) % headings


@numba.njit(cache=True)
def steering_state_index(steer, max_steer, modes):
    """The mode whose angle is nearest to `steer` (angles beyond the modes go to the end ones)."""
    if modes == 1:
        return 0
    s = int(math.floor((steer + max_steer) * (modes - 1) / (2.0 * max_steer) + 0.5))
    return min(modes - 1, max(0, s))
