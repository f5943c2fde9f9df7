"""Stand-ins for the learning tests: a fixed policy, and a supervisor with the interface
of `vehicle.supervisor.Supervisor` that needs no kernel.

`LookaheadSupervisor` calls the agent's action safe when, holding it for one 0.1 s step
and then following pure pursuit for `horizon` more steps, the car's footprint (plus
`margin`) never touches a wall; otherwise pure pursuit's action replaces it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.policy import PolicyWeights, layer_names, mlp_architecture
from shared.vehicle_model import RK4, VehicleParams, advance, steady_state
from vehicle.pure_pursuit import PurePursuit
from shared.collision import footprint_collides


def constant_policy(action_rad: float, version: int = 0) -> PolicyWeights:
    """A policy whose action is `action_rad` whatever it sees."""
    arch = mlp_architecture()
    arrays = {name: np.zeros(shape, np.float32) for name, shape in layer_names(arch)}
    arrays["l2.bias"][0] = np.arctanh(action_rad / arch["scale"])
    return PolicyWeights(version, arch, arrays)


@dataclass(frozen=True)
class Decision:
    action: float
    intervened: bool
    emergency: bool
    reason: str


class LookaheadSupervisor:
    def __init__(self, track, horizon: int = 8, margin: float = 0.05, speed: float = 2.0):
        self.track, self.horizon, self.speed = track, horizon, speed
        self.params = VehicleParams().array()
        self.pp = PurePursuit(track)
        self.half_len, self.half_wid = 0.29 + margin, 0.155 + margin
        self.checks = 0

    def reset(self) -> None:
        self.pp.reset()

    def _collides(self, state) -> bool:
        t = self.track
        mx, my = t.world_to_map(state[0], state[1])
        return bool(footprint_collides(t.distance, t.resolution, float(mx), float(my),
                                       float(state[4] - t.origin[2]), self.half_len, self.half_wid))

    def _safe(self, pose, speed, steering, action) -> bool:
        # from steady cornering, as the real supervisor predicts: a state at full lock with no
        # yaw rate asks the front tyres for more than their grip
        state = steady_state(*(float(v) for v in pose), float(speed), float(steering), self.params)
        follow = PurePursuit(self.track)
        follow.hint = self.pp.hint
        u = action
        for _ in range(self.horizon + 1):
            advance(state, np.full(10, u), self.speed, self.params, 0.01, RK4)
            if self._collides(state):
                return False
            u = follow.steer(state[0], state[1], state[4])
        return True

    def check(self, pose, speed, steering, action, yaw_rate=None) -> Decision:
        self.checks += 1
        fallback = self.pp.steer(*pose)
        if self._safe(pose, speed, steering, action):
            return Decision(float(action), False, False, "safe")
        return Decision(float(fallback), True, False, "pure-pursuit")

    def accepts(self, pose, speed, steering, actions, yaw_offsets=None) -> np.ndarray:
        offsets = np.zeros(len(actions)) if yaw_offsets is None else yaw_offsets
        self.checks += len(actions)
        return np.array([self._safe((pose[0], pose[1], pose[2] + e), speed, steering, a)
                         for a, e in zip(actions, offsets)], dtype=bool)
