"""The real car through ROS 2: raw CDR over zenoh-bridge-ros2dds, no rclpy.

`Ros2Platform` is the actor's platform on the car; `FakeCar` is the simulator behind
the same keys, for tests and for trying the whole path on one machine.
"""

from vehicle.ros2.platform import Ros2Platform
from vehicle.ros2.config import Ros2Config, bridge_key

__all__ = ["Ros2Platform", "Ros2Config", "bridge_key"]
