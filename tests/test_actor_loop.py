"""The actor loop's clean-lap goal: the policy the car stops on drove the goal's last lap whole."""

from __future__ import annotations

from types import SimpleNamespace

from vehicle.actor import ActorStats, ActorStep
from vehicle.actor_loop import LatestPolicy, LoopConfig, run_actor

LAP = 5         # steps a lap


class ScriptedActor:
    """Counts a lap every LAP steps and intervenes at the steps in `interventions`;
    records which step each new policy was set before."""

    def __init__(self, interventions=()):
        self.interventions, self.stats, self.adder = set(interventions), ActorStats(), None
        self.policy_version, self.swaps_before = 0, []

    def warm_up(self, sensors):
        pass

    def end_episode(self):
        pass

    def set_policy(self, weights):
        self.policy_version = weights
        self.swaps_before.append(self.stats.steps + 1)

    def step(self, sensors) -> ActorStep:
        self.stats.steps += 1
        n = self.stats.steps
        lap = n % LAP == 0
        self.stats.laps += lap
        self.stats.interventions += n in self.interventions
        return ActorStep(0.0, 0.0, n in self.interventions, False, SimpleNamespace(lap=lap), speed=2.0)


class Platform:
    def sensors(self):
        return SimpleNamespace(info={})

    def drive(self, steering, speed):
        pass


def drive(goal: int, interventions=(), arrivals=None, steps=100):
    """Drive under the loop's own policy source, new weights put before each step in
    `arrivals` (None: every step), numbered by that step."""
    actor, policies = ScriptedActor(interventions), LatestPolicy()

    def arrive(step, _s, _sensors):
        if arrivals is None or step + 1 in arrivals:
            policies.put(step + 1)

    result = run_actor(Platform(), actor, lambda t: None, policies,
                       LoopConfig(period_s=0.0, steps=steps, stop_after_clean_laps=goal), on_step=arrive)
    return result, actor


def test_the_last_clean_lap_is_driven_by_one_policy():
    result, actor = drive(goal=2)
    assert result["steps"] == 2 * LAP and result["clean_laps"] == 2      # no lap more than before
    assert max(actor.swaps_before) == LAP                # the weights the first lap ended on...
    assert actor.policy_version == LAP                   # ...drove the whole second one


def test_an_intervention_lets_new_weights_in_and_starts_the_count_again():
    # lap 2 (steps 6-10) has an intervention at step 7; laps 3 and 4 are clean
    result, actor = drive(goal=2, interventions=(7,))
    assert result["steps"] == 4 * LAP and result["clean_laps"] == 2
    assert {8, 9, 10} <= set(actor.swaps_before)          # taken again right after the intervention
    assert max(actor.swaps_before) == 3 * LAP and actor.policy_version == 3 * LAP


def test_a_goal_of_one_lap_holds_the_policy_for_a_second():
    result, actor = drive(goal=1)
    assert result["steps"] == 2 * LAP and max(actor.swaps_before) == LAP


def test_weights_that_arrive_in_a_held_lap_are_taken_once_it_is_released():
    # held from step 6 (lap 1 was clean); weights arrive before step 7, then step 9 intervenes
    _, actor = drive(goal=2, interventions=(9,), arrivals={7}, steps=12)
    assert actor.swaps_before == [10] and actor.policy_version == 7
