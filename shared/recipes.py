"""Training recipes: the one table both sides build their settings from.

A recipe names changes to two configs' defaults: the actor's (`vehicle.actor.ActorConfig`:
exploration and the supervisor labels it asks for each step, on the car) and the
learner's (`learner.config.TD3Config`: how it trains).  The car has no torch, so the
table is plain field names and values here, torch-free; each side composes its own
config from its half (`ActorConfig.from_recipe`, `TD3Config.from_recipe`), and the
commands' help text is written from the table (`describe`).  docs/learning.md has the
ablation behind `fast`.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Recipe:
    summary: str                                    # one line for --help
    actor: dict = field(default_factory=dict)       # ActorConfig fields (supervised training)
    td3: dict = field(default_factory=dict)         # TD3Config fields


RECIPES: dict[str, Recipe] = {
    "fast": Recipe(
        "the learner's spare compute and the supervisor's free labels",
        actor={"counterfactuals": 32, "counterfactual_spread": 0.25, "safe_labels": True, "label_margin": 0.1,
               "label_heading_noise": 0.1, "progress_labels": 1.0, "progress_heading_margin": 0.3},
        td3={"updates_per_step": 4.0, "n_step": 10, "policy_average": 0.001, "smooth_spatial": 3.0,
             "greedy_weight": 1.0}),
    "paper": Recipe("the paper's settings"),
    "race": Recipe(
        "steering and speed under a racing kernel: progress above the lowest level's as the reward, the "
        "supervisor's rejections as labels (each asked with the heading a little off), its own action after an "
        "intervention, predicted transitions for the candidates it accepts, a pull toward the raceline's steering "
        "at the fastest speed it accepts with a margin, and one-step returns",
        actor={"progress_per_m": 1.25, "progress_floor_m": 0.2, "counterfactuals": 32, "counterfactual_spread": 0.25,
               "label_heading_noise": 0.1, "supervisor_transitions": True, "predicted_labels": True,
               "reference_labels": True, "reference_margin": 0.1, "reference_faster": 20, "reference_slower": 1,
               "reference_step": 0.05, "reference_speed_margin": 0.3},
        # one-step returns (TD3's own): the predicted transitions are one step each, and n-step returns on the
        # driven ones alone valued the agent's own speed above every other (docs/racing.md)
        td3={"speeds": (2.0, 8.0), "obs_size": 22, "updates_per_step": 4.0, "policy_average": 0.001,
             "smooth_spatial": 3.0, "reference_weight": 5.0}),
}
RACING = "race"         # the recipe whose policy picks speed too (a racing kernel's supervisor)

DEFAULT = "fast"


def recipe(name: str) -> Recipe:
    """The named recipe; ValueError naming the choices for any other name."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose from {', '.join(RECIPES)}")
    return RECIPES[name]


def describe(default: str = DEFAULT) -> str:
    """The recipes for --help: each one's summary and its changes to the defaults."""
    def changes(r: Recipe) -> str:
        parts = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in {**r.td3, **r.actor}.items()]
        return ", ".join(parts) or "the defaults"

    return "; ".join(f"{name}: {r.summary} ({changes(r)})" + (" [default]" if name == default else "")
                     for name, r in RECIPES.items())
