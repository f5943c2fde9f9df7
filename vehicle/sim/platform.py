"""The simulated car behind the platform interface, for the synchronous loop.

`drive` advances the simulation by one agent step (0.1 s) right away, so an actor that
calls sensors() -> step -> drive() in a plain loop runs as fast as the CPU allows and
repeats exactly for a seed.  `drive` drives the speed it is given (a racing supervisor's
decision); the loop's constant speed is the car's configured one (`SimConfig.speed`).
"""

from __future__ import annotations

from vehicle.platform import Sensors
from vehicle.sim.car import SimCar


class SimPlatform:
    def __init__(self, car: SimCar, seed: int | None = None):
        self.car = car
        self.reset(seed=seed)

    def reset(self, seed: int | None = None, options: dict | None = None) -> Sensors:
        """Put the car back (at the start pose, or options["pose"]); returns the sensors."""
        _, self._info = self.car.reset(seed=seed, options=options)
        self._sensors = None
        return self.sensors()

    def sensors(self) -> Sensors:
        """The readings after the last step, made when first asked for (the Gymnasium env
        steps without asking)."""
        if self._sensors is None:
            info, lidar = self._info, self.car.lidar
            self._sensors = Sensors(self.car.scan, lidar.angle_min, lidar.angle_increment, info["pose"], info["speed"],
                                    info["steering"], yaw_rate=info["yaw_rate"], info=info)
        return self._sensors

    def drive(self, steering: float, speed: float | None = None) -> None:
        self.step(steering, speed)

    def step(self, steering: float, speed: float | None = None):
        """`drive`, returning the car's own (obs, reward, terminated, truncated, info): the
        one step both the actor loop and the Gymnasium env take (vehicle/sim/gym_env.py).
        `speed` None: the car's constant speed (`SimConfig.speed`)."""
        out = self.car.step(steering, speed=speed)
        self._info, self._sensors = out[4], None
        return out

    def close(self) -> None:
        pass
