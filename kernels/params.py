"""The parameters of a viability kernel: the discrete state space and how it is stepped.

A state is a cell of the track (`cells_per_m` per metre, aligned with the map's grid), a
heading bin (`headings` bins over the circle, bin h centred on h * 2pi / headings in the
map frame) and, with `steering=True`, the steering angle the car holds (one of the modes).
A mode is a steering target; the car keeps a constant `speed`.

A *racing* kernel (`speeds`: two or more levels, `KernelParams.race()`) also holds a
speed level: a state's (speed, steering) pair is one of the pairs whose steady cornering
uses at most `grip` of the tyres' friction (`kernels/transitions.py: substate_map`), and
a mode is a (steering target, speed level) pair - hold the speed, or one level up or
down, each reached exactly at the end of the period.  A single level is the fixed-speed
kernel at that speed, the same parameters and the same file.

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

import numpy as np

from shared.errors import InputError
from shared.jit import jit
from shared.vehicle_model import INTEGRATORS


_MAX_PHYSICS_STEPS = 10_000     # physics steps a period: beyond, a header is absurd (and a float ratio overflows)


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
    speeds: tuple[float, ...] = ()  # m/s, ascending: a racing kernel's speed levels (empty: fixed `speed`)
    grip: float = 0.9             # racing: a (speed, steering) state corners steadily on at most this share of mu g
    decisions: int = 0            # checked points that must be kernel states (evenly spaced, the last at the
                                  # end); the others need only a clear footprint (K0).  0: every one
    spread: float = 0.0           # also end each transition in kernel states from the headings this share of
                                  # half a bin either side of the bin's centre (0: from the centre only)

    def __post_init__(self):
        problems = []
        speeds = self.speeds
        if isinstance(speeds, (list, tuple)) and len(speeds) == 1 and isinstance(speeds[0], (int, float)):
            # one level is the fixed-speed kernel at that speed: the same parameters, the same file
            object.__setattr__(self, "speed", float(speeds[0]))
            speeds = ()
        if isinstance(speeds, (list, tuple)):
            object.__setattr__(self, "speeds", tuple(float(v) if isinstance(v, (int, float)) else v for v in speeds))
            speeds = self.speeds
        if not (isinstance(speeds, tuple) and all(isinstance(v, float) and math.isfinite(v) and v > 0
                                                  for v in speeds) and list(speeds) == sorted(set(speeds))):
            problems.append(f"speeds must be distinct positive numbers in ascending order, got {self.speeds!r}")
        elif speeds and not self.steering:
            problems.append("a racing kernel (speed levels) tracks the steering angle: steering must be True")
        if not (isinstance(self.grip, (int, float)) and 0 < self.grip <= 1):
            problems.append(f"grip must be a number in (0, 1], got {self.grip!r}")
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
            if self.max_steer == 0 and self.modes > 1:
                problems.append("max_steer must be > 0 with more than one mode")
            ratio = self.period / self.physics_dt
            if not problems and not (1 <= ratio <= _MAX_PHYSICS_STEPS and abs(ratio - round(ratio)) <= 1e-9):
                problems.append(f"period must be a whole multiple of physics_dt, at most {_MAX_PHYSICS_STEPS} of them")
        if not (isinstance(self.checks, int) and 1 <= self.checks <= max(1, self.physics_steps)):
            problems.append(f"checks must be a whole number in 1..{self.physics_steps}, got {self.checks!r}")
        if not problems and not (isinstance(self.decisions, int) and self.decisions >= 0
                                 and int(self.kernel_checks()[:self.checks].sum()) == (self.decisions or self.checks)):
            problems.append(f"decisions must be 0 or a whole number of evenly spaced checked points, got "
                            f"{self.decisions!r} with {self.checks} checks")
        if not (isinstance(self.spread, (int, float)) and 0 <= self.spread <= 1):
            problems.append(f"spread must be a number in [0, 1], got {self.spread!r}")
        if self.integrator not in INTEGRATORS:
            problems.append(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        if problems:
            raise InputError("kernel parameters", "; ".join(problems))

    @classmethod
    def paper(cls, **changes) -> "KernelParams":
        """The paper's kernel: the car takes any mode's angle at once; one 0.1 s period."""
        return cls(**{"period": 0.1, "checks": 2, "steering": False, **changes})

    @classmethod
    def race(cls, **changes) -> "KernelParams":
        """The default racing kernel (docs/kernels.md, "Speed"): five levels 2..8 m/s, 1.5 m/s
        apart (one period of braking at the car's limit sheds 1.9 m/s, so every level can
        brake or accelerate one level per period); 17 steering modes (0.05 rad apart, so
        the gentle curves the car can take at 6.5-8 m/s have a mode); 8 checked points
        (0.2 m apart at 8 m/s, as 0.1 m at 2 m/s today), of which the two at 0.1 and 0.2 s, where
        the supervisor decides, must be kernel states and the others clear of walls."""
        return cls(**{"speeds": RACE_SPEEDS, "modes": 17, "checks": 8, "decisions": 1, "spread": 0.9, **changes})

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

    @property
    def racing(self) -> bool:
        return len(self.speeds) > 1

    def speed_levels(self) -> np.ndarray:
        """The speeds a state can hold (m/s): the racing levels, or the one fixed speed."""
        return np.array(self.speeds if self.racing else (self.speed,), dtype=np.float64)

    @property
    def top_speed(self) -> float:
        return float(self.speed_levels()[-1])

    @property
    def speed_range(self) -> tuple[float, float]:
        """The speeds the kernel holds safe (m/s): its lowest and top level."""
        levels = self.speed_levels()
        return float(levels[0]), float(levels[-1])

    @property
    def check_spacing(self) -> float:
        """The farthest apart (m) checked points need be: the top speed's, `checks` per
        period (`kernels/lattice.py` reads no more of a slower transition's)."""
        return self.top_speed * self.period / self.checks

    @property
    def speed_modes(self) -> int:
        """Speed choices per mode: one level down, hold, one level up (racing), or hold."""
        return 3 if self.racing else 1

    @property
    def table_modes(self) -> int:
        """Modes in the transition table: speed choice x steering target."""
        return self.speed_modes * self.modes

    def mode_angles(self) -> np.ndarray:
        """The modes' steering angles (rad), ascending."""
        if self.modes == 1:
            return np.zeros(1)
        return np.linspace(-self.max_steer, self.max_steer, self.modes)

    def check_steps(self) -> np.ndarray:
        """Physics steps (1-based) after which a transition's position is checked."""
        n = self.physics_steps
        return np.array([int(round((k + 1) * n / self.checks)) for k in range(self.checks)], dtype=np.int64)

    @property
    def table_checks(self) -> int:
        """Checked points per transition in the table: `checks` along it from the bin's
        centre, and with `spread` the ends of the transitions from the two bin edges."""
        return self.checks + (2 if self.spread else 0)

    def kernel_checks(self) -> np.ndarray:
        """bool [check]: the checked points that must be kernel states (the others: K0).
        With `decisions` d, those at multiples of period / d.  A checked point treated as a
        state restarts the discrete model there, rounded to its cell and heading bin, so
        points a few hundredths of a second apart would never let a state turn (the bin
        rounds the turn away): every chain of first checked points runs straight into a
        wall, and the kernel is empty (5 or more checks per 0.2 s at 41 headings)."""
        steps = self.check_steps()
        edges = np.ones(self.table_checks - self.checks, dtype=bool)
        if self.decisions == 0:
            return np.ones(self.table_checks, dtype=bool)
        return np.concatenate([(steps * self.decisions) % self.physics_steps == 0, edges])

    # ---------------------------------------------------------------- record
    def to_dict(self) -> dict:
        """The parameters as a kernel file records them; a fixed-speed kernel's record leaves
        out the racing fields, so it is the record of the kernels before there were any."""
        data = asdict(self)
        if not self.racing:
            for name in _RACING_FIELDS:
                if data[name] == getattr(KernelParams, name):
                    del data[name]
        else:
            data["speeds"] = list(self.speeds)
        return data

    @classmethod
    def from_dict(cls, data: dict, where: str = "kernel parameters") -> "KernelParams":
        names = {f.name for f in fields(cls)}
        if not isinstance(data, dict) or not (names - set(_RACING_FIELDS) <= set(data) <= names):
            raise InputError(where, f"parameters must have exactly the fields {sorted(names)}")
        if isinstance(data.get("speeds"), list):
            data = {**data, "speeds": tuple(data["speeds"])}
        return cls(**data)


def mode_test_order(modes: int, speed_modes: int = 1) -> np.ndarray:
    """The order the fixed point tries a table's modes in (mode = speed choice x modes +
    steering target; the result does not depend on it): the likeliest to keep a state
    alive first - braking, then holding the speed, then speeding up; straight ahead
    before full lock."""
    mid = (modes - 1) / 2
    ranks = [0] if speed_modes == 1 else [0, 1, 2]       # speed choice 0: one level down, 1: hold, 2: up
    return np.array(sorted(range(speed_modes * modes), key=lambda m: (ranks[m // modes], abs(m % modes - mid))),
                    dtype=np.int64)


RACE_SPEEDS = (2.0, 3.5, 5.0, 6.5, 8.0)
# left out of a fixed-speed kernel's record at their defaults (so it is the record from before them)
_RACING_FIELDS = ("speeds", "grip", "decisions", "spread")


@jit
def heading_index(yaw, headings):
    """The heading bin nearest `yaw` (rad, in the map frame): bin h is centred on
    h x the bin width, and a full turn wraps around."""
    return int(math.floor(yaw * headings / (2.0 * math.pi) + 0.5)) % headings


@jit
def speed_level_index(speed, levels):
    """The lowest speed level at or above `speed` (a car between two levels is looked up at
    the faster one), or -1 above the top level; a fixed-speed kernel's one level takes
    every speed."""
    n = levels.shape[0]
    if n == 1:
        return 0
    for i in range(n):
        if speed <= levels[i] + 1e-6:
            return i
    return -1


@jit
def steering_state_index(steer, max_steer, modes):
    """The mode whose angle is nearest to `steer` (angles beyond the modes go to the end ones)."""
    if modes == 1:
        return 0
    s = int(math.floor((steer + max_steer) * (modes - 1) / (2.0 * max_steer) + 0.5))
    return min(modes - 1, max(0, s))
