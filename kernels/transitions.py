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

import numba
import numpy as np

from kernels.params import KernelParams, heading_index, steering_state_index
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


def steering_state(steer: float, params: KernelParams) -> int:
    """The mode whose angle is nearest to `steer`."""
    return int(steering_state_index(steer, params.max_steer, params.modes))


def transition_table(params: KernelParams, vehicle: VehicleParams = VehicleParams()) -> Transitions:
    H, M, S, C = params.headings, params.modes, params.steering_states, params.checks
    shape = (H, S, M, C)
    d_row, d_col = np.zeros(shape, np.int16), np.zeros(shape, np.int16)
    heading, steer = np.zeros(shape, np.int16), np.zeros(shape, np.int16)
    valid = np.zeros((H, S, M), dtype=bool)
    _rollouts(params.mode_angles(), params.steering, params.heading_bin, params.speed, params.cell,
              vehicle.sv_max * params.period + 1e-9, vehicle.array(), params.physics_dt, params.physics_steps,
              INTEGRATORS[params.integrator], params.check_steps() - 1, params.max_steer,
              d_row, d_col, heading, steer, valid)
    return Transitions(d_row, d_col, heading, steer, valid)


@numba.njit(cache=True)
def _rollouts(angles, steering, heading_bin, speed, cell, reach, p, dt, n_steps, integrator, at, max_steer,
              d_row, d_col, heading, steer, valid):
    """One rollout per (heading, steering, mode), in compiled code: the table in
    milliseconds rather than a Python loop's tenth of a second."""
    H, S, M, C = d_row.shape
    for h in range(H):
        yaw0 = h * heading_bin
        for s in range(S):
            for u in range(M):
                start_angle = angles[s] if steering else angles[u]
                if abs(angles[u] - start_angle) > reach:
                    continue
                valid[h, s, u] = True
                state = steady_state(0.5 * cell, 0.5 * cell, yaw0, speed, start_angle, p)
                points = rollout(state, angles[u], speed, p, dt, n_steps, integrator)
                for k in range(C):
                    point = points[at[k]]
                    d_col[h, s, u, k] = math.floor(point[X] / cell)
                    d_row[h, s, u, k] = math.floor(point[Y] / cell)
                    heading[h, s, u, k] = heading_index(point[YAW], H)
                    if steering:
                        steer[h, s, u, k] = steering_state_index(point[STEER], max_steer, M)
