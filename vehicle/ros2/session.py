"""Reading a car's Zenoh config file: the Zenoh settings and the car's ROS side.

A config (deploy/car.json5) is a plain Zenoh JSON5 file; what viable adds lives under
`plugins.viable`, which Zenoh itself ignores.  The ROS side is `plugins.viable.ros2`
({namespace, scan, odom, drive, pose_offset}; see Ros2Config); absent, the F1Tenth
defaults.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from shared.errors import InputError
from vehicle.ros2.config import Ros2Config


def _one_line(error: Exception) -> str:
    text = re.sub(r"\s+at /\S+:\d+\.?", "", str(error))        # drop the Rust source location
    return " ".join(text.split())


def plain_config(mode: str, listen: list[str] = (), connect: list[str] = ()) -> zenoh.Config:
    """A Zenoh config without a file: explicit endpoints, no scouting, no shared memory
    (for the fake car, tests and benchmarks; the car and laptop use deploy/*.json5)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    if mode == "router":
        c.insert_json5("scouting/delay", "0")      # nothing to scout for: open at once
    return c


def load_config(path: str | Path) -> zenoh.Config:
    """A Zenoh config from a JSON5 file; a missing or malformed file is an InputError."""
    if not Path(path).is_file():
        raise InputError(path, "no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as e:
        raise InputError(path, _one_line(e)) from None


def ros2_config_from(config: zenoh.Config, where: str = "config") -> Ros2Config:
    try:
        section = json.loads(config.get_json("plugins/viable/ros2"))
    except zenoh.ZError:          # no such section
        return Ros2Config()
    return Ros2Config.from_dict(section, where=f"{where}: plugins.viable.ros2")
