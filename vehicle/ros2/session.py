"""Reading a car's Zenoh config file: the Zenoh settings and the ROS topics it names.

A config (deploy/car.json5) is a plain Zenoh JSON5 file; what viable adds lives under
`plugins.viable`, which Zenoh itself ignores.  The ROS 2 topics are in
`plugins.viable.ros2` ({namespace, scan, odom, drive}); absent, the F1Tenth defaults.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from shared.errors import InputError
from vehicle.ros2.topics import Ros2Topics


def _one_line(error: Exception) -> str:
    text = re.sub(r"\s+at /\S+:\d+\.?", "", str(error))        # drop the Rust source location
    return " ".join(text.split())


def load_config(path: str | Path) -> zenoh.Config:
    """A Zenoh config from a JSON5 file; a missing or malformed file is an InputError."""
    if not Path(path).is_file():
        raise InputError(path, "no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as e:
        raise InputError(path, _one_line(e)) from None


def topics_from_config(config: zenoh.Config, where: str = "config") -> Ros2Topics:
    try:
        section = json.loads(config.get_json("plugins/viable/ros2"))
    except zenoh.ZError:          # no such section
        return Ros2Topics()
    return Ros2Topics.from_dict(section, where=f"{where}: plugins.viable.ros2")
