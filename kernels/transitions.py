"""The transition table: where one planning period of each mode takes the car, as cell
offsets, from any cell.

The model is translation invariant, so one rollout of the shared vehicle model per
(heading, steering, mode), started at a cell centre, serves every cell.  Each transition
records `checks` points along the way (evenly spaced in time, the last at the end of the
period): a state is safe under a mode only if every checked point is, so a transition
cannot jump a wall thinner than a step.

With `steering=False` (the paper's kernel) the car is assumed to hold the mode's angle
already.  With `steering=True` the state holds the current angle (a mode), a transition
starts from it, and only modes the steering can reach within the period at the model's
rate limit are allowed; the next state holds the mode's angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kernels.params import KernelParams, steering_state_index
from shared.vehicle_model import (INTEGRATORS, STEER, X, Y, YAW, VehicleParams, rollout,
                                  steady_state)


@dataclass
class Transitions:
    """Arrays indexed [heading, steering, mode, check] (steering has size 1 when not tracked)."""

    d_row: np.ndarray        # int16 cell offsets
    d_col: np.ndarray        # int16
    heading: np.ndarray      # int16 heading bin at the checked point
    steer: np.ndarray        # int16 steering state at the checked point
    valid: np.ndarray        # bool [heading, steering, mode]: the mode is reachable

    ARRAYS = ("d_row", "d_col", "heading", "steer", "valid")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.d_row.shape

    def equal(self, other: "Transitions") -> bool:
        return all(np.array_equal(getattr(self, n), getattr(other, n)) for n in self.ARRAYS)


def heading_bin(yaw: float, headings: int) -> int:
    return int(math.floor(yaw * headings / (2.0 * math.pi) + 0.5)) % headings


def steering_state(steer: float, params: KernelParams) -> int:
    """The mode whose angle is nearest to `steer`."""
    return int(steering_state_index(steer, params.max_steer, params.modes))


def transition_table(params: KernelParams, vehicle: VehicleParams = VehicleParams()) -> Transitions:
    H, M, S, C = params.headings, params.modes, params.steering_states, params.checks
    angles = params.mode_angles()
    p = vehicle.array()
    cell, n_steps = params.cell, params.physics_steps
    at = params.check_steps() - 1
    integrator = INTEGRATORS[params.integrator]
    reach = vehicle.sv_max * params.period + 1e-9
    shape = (H, S, M, C)
    d_row, d_col = np.zeros(shape, np.int16), np.zeros(shape, np.int16)
    heading, steer = np.zeros(shape, np.int16), np.zeros(shape, np.int16)
    valid = np.zeros((H, S, M), dtype=bool)
    for h in range(H):
        yaw0 = h * params.heading_bin
        for s in range(S):
            for u in range(M):
                start_angle = angles[s] if params.steering else angles[u]
                if abs(angles[u] - start_angle) > reach:
                    continue
                valid[h, s, u] = True
                state = steady_state(0.5 * cell, 0.5 * cell, yaw0, params.speed, start_angle, p)
                points = rollout(state, angles[u], params.speed, p, params.physics_dt, n_steps, integrator)[at]
                d_col[h, s, u] = np.floor(points[:, X] / cell)
                d_row[h, s, u] = np.floor(points[:, Y] / cell)
                heading[h, s, u] = [heading_bin(y, H) for y in points[:, YAW]]
                if params.steering:
                    steer[h, s, u] = [steering_state(a, params) for a in points[:, STEER]]
    return Transitions(d_row, d_col, heading, steer, valid)
