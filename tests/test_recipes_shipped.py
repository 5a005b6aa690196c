"""Every recipe shipped in recipes/ plans cleanly against the real stages and task registry."""

from pathlib import Path

import pytest

from craft_cli.pipeline import plan_recipe
from craft_cli.recipe import load_recipe

RECIPES = sorted((Path(__file__).parents[1] / "recipes").glob("*.toml"))


@pytest.mark.parametrize("path", RECIPES, ids=[p.stem for p in RECIPES])
def test_recipe_plans(path):
    plan = plan_recipe(load_recipe(path))
    stages = [step.stage for step in plan.steps]
    assert stages[0] == "collect" and stages[-1] == "report"
    assert len({step.key for step in plan.steps}) == len(plan.steps)  # no two steps share a key


def test_tasks_recipe_covers_every_registered_task():
    from stages.tasks import TASKS

    plan = plan_recipe(load_recipe(Path(__file__).parents[1] / "recipes" / "tasks.toml"))
    collected = {step.config.task for step in plan.steps if step.stage == "collect"}
    assert collected == set(TASKS)
