"""The car's half of each training recipe: how the actor explores and what it labels.

A recipe (learner/inline.py `RECIPES`) sets the learner's TD3 and the actor's per-step
work.  The car runs without torch, so it cannot import the learner's table; this is
the actor's part of it, which the learner's table takes as its own (and a test checks
that both sides build the same ActorConfig).
"""

from __future__ import annotations

from vehicle.actor import ActorConfig

# ActorConfig fields per recipe (supervised training; the rest are ActorConfig's defaults)
ACTOR_RECIPES = {
    "paper": {},
    "fast": {"counterfactuals": 32, "counterfactual_spread": 0.25, "safe_labels": True, "label_margin": 0.1,
             "label_heading_noise": 0.1, "progress_labels": 1.0, "progress_heading_margin": 0.3},
}


def actor_recipe(recipe: str, *, speed: float = 2.0, seed: int | None = None,
                 track_length: float = 0.0) -> ActorConfig:
    """The supervised actor's config for a recipe."""
    if recipe not in ACTOR_RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; choose from {', '.join(ACTOR_RECIPES)}")
    return ActorConfig(speed=speed, seed=seed, track_length=track_length, **ACTOR_RECIPES[recipe])
