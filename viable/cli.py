"""`viable <command> ...`: dispatch to one command module, imported only when used.

The car installs without torch or rerun, so a command's module (and what it imports)
is loaded only when that command runs; `viable --help` imports none of them.  Bad input
is one line and exit 2 (`InputError`); a disk that fills up, or a folder that turns
read-only, while a command writes is one line naming the file and exit 1.
"""

from __future__ import annotations

import errno
import importlib
import sys

from shared.errors import EXIT_BAD_INPUT, InputError

# command -> (module with build_parser() and run(args), one-line help)
COMMANDS = {
    "kernel": ("viable.commands.kernel", "build, check or draw a viability kernel"),
    "sim": ("viable.commands.sim", "drive a simulated car with a scripted driver"),
    "train": ("viable.commands.train", "train TD3 on the simulated car (supervised or --baseline)"),
    "eval": ("viable.commands.eval", "evaluate a policy for N laps without the supervisor"),
    "track": ("viable.commands.track", "export the built-in track as map_server files"),
    "learner": ("viable.commands.learner", "the learner for cars over Zenoh: TD3 on their experience, weights back"),
    "actor": ("viable.commands.actor", "drive a car (ros2 or sim) under the supervisor, training with viable learner"),
    "fake-car": ("viable.commands.fake_car", "the simulator as a ROS 2 car behind a stand-in zenoh-bridge-ros2dds"),
    "ros2-check": ("viable.commands.ros2_check", "check the car's ROS 2 path: scans and poses in, /drive out"),
    "view": ("viable.commands.view", "record or view the cars' telemetry in rerun, without the learner"),
}

USAGE = "usage: viable <command> [options]   (viable <command> --help for its options)"

# what the machine, not the input, refuses mid-run (a full disk, a folder made read-only):
# one line naming the file and exit 1, not a traceback
_ENVIRONMENT = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EFBIG}


def _help() -> str:
    width = max(map(len, COMMANDS))
    lines = [USAGE, "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_help())
        return 0 if argv else EXIT_BAD_INPUT
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"viable: error: unknown command {name!r}\n{USAGE}", file=sys.stderr)
        return EXIT_BAD_INPUT
    module = importlib.import_module(COMMANDS[name][0])
    parser = module.build_parser()
    parser.prog = f"viable {name}"
    args = parser.parse_args(rest)
    label = " ".join(["viable", name, *([args.action] if isinstance(getattr(args, "action", None), str) else [])])
    try:
        return int(module.run(args) or 0)
    except InputError as e:
        print(f"{label}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        if e.errno not in _ENVIRONMENT:
            raise
        where = f"{e.filename}: " if e.filename else ""
        print(f"{label}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:                   # before a command's own handling began (it says what it saved)
        print(f"{label}: interrupted", file=sys.stderr)
        return 130
