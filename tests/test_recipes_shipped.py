"""Every recipe shipped in recipes/ plans cleanly against the real stages and task registry."""

from pathlib import Path

import pytest

from craft_cli import recipe_suite
from craft_cli.planning import plan_recipe
from craft_cli.recipe import load_recipe

RECIPES = sorted((Path(__file__).parents[1] / "recipes").glob("*.toml"))


@pytest.mark.parametrize("path", RECIPES, ids=[p.stem for p in RECIPES])
def test_recipe_plans(path):
    plan = recipe_suite.plan(recipe_suite.load(path))  # a recipe, or a suite of them
    stages = [step.stage for step in plan.steps]
    assert stages[0] == "collect" and stages[-1] == "report"
    assert len({step.key for step in plan.steps}) == len(plan.steps)  # no two steps share a key


def test_tasks_recipe_covers_every_registered_task():
    from stages.tasks import TASKS

    plan = plan_recipe(load_recipe(Path(__file__).parents[1] / "recipes" / "tasks.toml"))
    collected = {step.config.task for step in plan.steps if step.stage == "collect"}
    assert collected == set(TASKS)


def test_paper_recipe_evaluates_each_task_only_on_its_variants():
    from stages.tasks import TASKS

    plan = plan_recipe(load_recipe(Path(__file__).parents[1] / "recipes" / "paper.toml"))
    evals = [s for s in plan.steps if s.stage == "eval"]
    pairs = {(s.config.task, s.config.variant) for s in evals}
    expected = {(name, v) for name, task in TASKS.items() for v in task.variants}
    assert pairs == expected  # nominal everywhere, each task's own OOD variant, none invented
    assert not any(task == "shaft_in_hole" and v != "nominal" for task, v in pairs)
    assert all(s.config.trials == TASKS[s.config.task].trials[s.config.variant] for s in evals)
    trains = [s for s in plan.steps if s.stage == "train"]
    assert {s.config.policy for s in trains} == {"flow", "diffusion"}
    assert {s.config.variant for s in trains} == {"base", "vib", "craft"}
    assert {s.config.seed for s in trains} == {0, 1, 2}
    seeds = {(s.config.policy, s.config.variant): set() for s in trains}
    for s in trains:
        seeds[(s.config.policy, s.config.variant)].add(s.config.seed)
    assert seeds == {("flow", "base"): {0, 1, 2}, ("flow", "craft"): {0, 1, 2},
                     ("diffusion", "base"): {0, 1, 2}, ("diffusion", "craft"): {0, 1, 2},
                     ("flow", "vib"): {0}}  # 3 seeds for the headline; +VIB on π0 only
    by_id = {s.id: s for s in trains}
    ood = [by_id[s.inputs["checkpoint"]] for s in evals if s.config.variant != "nominal"]
    assert ood and {t.config.policy for t in ood} == {"flow"}  # Table II: π0-style only
    assert all(s.config.episodes == 50 for s in plan.steps if s.stage == "collect")
    skipped = " ".join(plan.skipped)
    assert "eval shaft_in_hole @ ood-task" in skipped and "eval usb_insertion @ ood-object" in skipped
    assert "usb_insertion @ ood-task" not in skipped


def test_dry_run_lists_the_skipped_evaluations(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "CRAFT_CACHE_DIR": str(tmp_path / "cache")}
    recipe = Path(__file__).parents[1] / "recipes" / "generalization.toml"
    out = subprocess.run([sys.executable, "-m", "craft_cli", "run", str(recipe), "--dry-run"],
                         check=False, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "skipped: eval flip_carton @ ood-task: task flip_carton has no 'ood-task'" in out.stdout


def test_pretrained_recipe_fine_tunes_every_variant_from_one_base_on_cached_features():
    plan = plan_recipe(load_recipe(Path(__file__).parents[1] / "recipes" / "pretrained_cpu.toml"))
    by_stage: dict[str, list] = {}
    for s in plan.steps:
        by_stage.setdefault(s.stage, []).append(s)
    demos = {s.config.task: range(s.config.seed, s.config.seed + s.config.episodes)
             for s in by_stage["collect"] if s.config.seed < 100_000}
    corpus = [s for s in by_stage["collect"] if s.config.seed >= 100_000]
    rigid = {"usb_insertion", "shaft_in_hole", "flip_carton", "wipe_whiteboard"}
    assert set(demos) == rigid | {"roll_plasticine"}
    assert all(len(r) == 50 for r in demos.values())
    assert {(s.config.task, s.config.variant) for s in corpus} >= {
        (t, "nominal") for t in rigid}  # every rigid task's corpus, its variants too
    assert {s.config.task for s in corpus} == rigid  # roll_plasticine: new to the base
    roll = {(s.config.policy, s.config.variant, s.config.seed) for s in by_stage["train"]
            if s.config.seed is not None and "roll_plasticine" in s.id}
    assert roll == {("flow", "base", 0), ("flow", "vib", 0), ("flow", "craft", 0),
                    ("diffusion", "base", 0), ("diffusion", "craft", 0)}
    pretrains = {s.config.policy: s for s in by_stage["pretrain"]}
    assert set(pretrains) == {"flow", "diffusion"}
    for s in by_stage["train"]:
        assert s.config.encoder == "frozen" and "features" in s.inputs
        base = pretrains[s.config.policy].config
        assert (s.config.cnn_width, s.config.keypoint_stride) == (base.cnn_width,
                                                                    base.keypoint_stride)
        assert s.config.lambda_calibrate > 0  # λ(0) calibrated against the task loss
    seeds: dict[tuple, set] = {}
    for s in by_stage["train"]:
        seeds.setdefault((s.config.policy, s.config.variant), set()).add(s.config.seed)
    for policy in ("flow", "diffusion"):
        assert seeds[(policy, "base")] == seeds[(policy, "craft")] == {0, 1, 2}
    evals = by_stage["eval"]
    trial_seeds = set()
    for s in evals:
        trial_seeds |= set(range(s.config.seed, s.config.seed + s.config.trials))
    collected = set().union(*map(set, demos.values()),
                            *(range(s.config.seed, s.config.seed + s.config.episodes) for s in corpus))
    assert trial_seeds and not trial_seeds & collected  # held-out scenes only
