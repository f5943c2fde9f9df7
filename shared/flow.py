"""Flow control's one size, shared by the car and the learner side.

A flow-controlled simulated car (`LoopConfig.flow_window` > 0) pauses while more
than its window of transitions is not yet stored at the learner, so everything between
the two -- its sender queue, the wire, the learner's receiver queue and inbox -- holds
at most a window per car.  The window below keeps the receiver's queue (a batch an
entry) from overflowing however small the batches are.  `default_flow_window` is the
one place that decides which cars get it when none is asked for.
"""

from __future__ import annotations

RECEIVER_QUEUE_BATCHES = 4096           # experience batches the learner's receiver queues


def flow_window(cars: int, step_transitions: int) -> int:
    """Transitions each of `cars` cars may have in flight so that, even at one transition
    a batch, the learner's receiver queue cannot overflow.  A car looks after each step,
    so it can be one step's transitions (`step_transitions`: the driven one plus its
    counterfactual labels) past its window: cars x (window + step_transitions) <= the
    queue."""
    return max(1, RECEIVER_QUEUE_BATCHES // max(1, cars) - step_transitions)


def default_flow_window(platform: str, speedup: float, cars: int, step_transitions: int) -> int:
    """The window a car gets when none is asked for: `flow_window` for a simulated car
    (`platform` "sim") faster than real time, whose clock may wait; 0 (never pause) in
    real time, and always for a real car ("ros2"), whose clock does not stop."""
    return flow_window(cars, step_transitions) if platform == "sim" and speedup > 1 else 0
