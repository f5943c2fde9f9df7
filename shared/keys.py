"""Zenoh key expressions of the wire contract (docs/design.md §5), under `<root>/<fleet>/<car>/`.

Every key the actor and the learner use is built here, so the key space is written
down once and ACLs can be checked against it.  Fleet and car ids are plain names: a
`*`, `/`, `$`, `?`, `#` or space in an id would change what a key expression matches.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from shared.errors import InputError

DEFAULT_ROOT = "viable"
DEFAULT_FLEET = "local"
DEFAULT_CAR = "car0"

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")


def is_valid_name(name) -> bool:
    return isinstance(name, str) and _NAME.fullmatch(name) is not None


def check_name(name: str, what: str = "name") -> str:
    """`name` if it is a valid fleet/car id (1-64 of A-Z a-z 0-9 _ . -, not starting
    with . or -), else InputError naming `what`."""
    if not is_valid_name(name):
        raise InputError(what, f"{name!r} is not a valid id: use 1-64 letters, digits, '_', '.', '-' "
                               "(no '*', '/', '$', '?', '#' or spaces)")
    return name


def check_root(root: str) -> str:
    """A key prefix of one or more '/'-separated valid names, e.g. "viable" or "lab/viable"."""
    if not isinstance(root, str) or not root:
        raise InputError("root", "the key prefix is empty")
    for part in root.split("/"):
        check_name(part, "root")
    return root


@dataclass(frozen=True)
class CarKeys:
    """The keys of one car: what its actor publishes and serves, and what it subscribes to."""

    fleet: str = DEFAULT_FLEET
    car: str = DEFAULT_CAR
    root: str = DEFAULT_ROOT

    def __post_init__(self):
        check_root(self.root)
        check_name(self.fleet, "fleet")
        check_name(self.car, "car")

    @property
    def prefix(self) -> str:
        return f"{self.root}/{self.fleet}/{self.car}"

    @property
    def experience(self) -> str:
        """actor → learner: experience batches."""
        return f"{self.prefix}/experience"

    @property
    def experience_replay(self) -> str:
        """queryable on the actor: re-sends a seq range from its spool."""
        return f"{self.prefix}/experience/replay"

    @property
    def ack(self) -> str:
        """learner → actor: highest contiguous seq stored."""
        return f"{self.prefix}/ack"

    @property
    def policy(self) -> str:
        """learner → actor: policy weights."""
        return f"{self.prefix}/policy"

    @property
    def policy_latest(self) -> str:
        """queryable on the learner: the current policy."""
        return f"{self.prefix}/policy/latest"

    @property
    def telemetry(self) -> str:
        """actor → viewers."""
        return f"{self.prefix}/telemetry"

    @property
    def alive_actor(self) -> str:
        """liveliness token of this car's actor."""
        return f"{self.prefix}/alive/actor"

    @property
    def alive_learner(self) -> str:
        """liveliness of a learner serving this car (the learner declares the fleet-wide form)."""
        return f"{self.prefix}/alive/learner"

    @property
    def alive_recorder(self) -> str:
        """liveliness of a recorder of this car's telemetry (one of the whole fleet declares the fleet-wide form)."""
        return f"{self.prefix}/alive/recorder"


@dataclass(frozen=True)
class FleetKeys:
    """The learner's view: every car of a fleet, through `*` in the car position."""

    fleet: str = DEFAULT_FLEET
    root: str = DEFAULT_ROOT

    def __post_init__(self):
        check_root(self.root)
        check_name(self.fleet, "fleet")

    @property
    def prefix(self) -> str:
        return f"{self.root}/{self.fleet}"

    def car(self, car: str) -> CarKeys:
        return CarKeys(self.fleet, car, self.root)

    @property
    def all_experience(self) -> str:
        """The learner's subscription: `<root>/<fleet>/*/experience`."""
        return f"{self.prefix}/*/experience"

    @property
    def all_policy(self) -> str:
        """One put here reaches every car's `policy` subscriber."""
        return f"{self.prefix}/*/policy"

    @property
    def all_policy_latest(self) -> str:
        """The learner's queryable, answering any car's `policy/latest`."""
        return f"{self.prefix}/*/policy/latest"

    @property
    def all_telemetry(self) -> str:
        return f"{self.prefix}/*/telemetry"

    @property
    def learner_stats(self) -> str:
        """learner → viewers: its statistics, about once a second."""
        return f"{self.prefix}/learner/stats"

    @property
    def all_alive_actors(self) -> str:
        return f"{self.prefix}/*/alive/actor"

    @property
    def all_alive_learner(self) -> str:
        """The learner's liveliness token: matches every car's `alive/learner`."""
        return f"{self.prefix}/*/alive/learner"

    @property
    def all_alive_recorder(self) -> str:
        """A recorder's liveliness token: matches every car's `alive/recorder`."""
        return f"{self.prefix}/*/alive/recorder"

    def car_of(self, key: str) -> str | None:
        """The car id in a concrete key under this fleet (e.g. a sample's key), or None
        if the key is not a valid car key of this fleet."""
        head = self.prefix + "/"
        if not key.startswith(head):
            return None
        car = key[len(head):].split("/", 1)[0]
        return car if is_valid_name(car) else None
