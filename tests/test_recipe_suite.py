"""Suites: recipes run as one with the suite's tables laid over each; one report over all."""

from __future__ import annotations

from pathlib import Path

import pytest

from craft_cli import recipe_suite
from craft_cli.planning import plan_recipe
from craft_cli.plans import load_stage
from craft_cli.recipe import load_recipe, parse_recipe
from craft_cli.recipe_suite import Suite, overlay
from stages.common.errors import BadInput

PART = """
name = "{name}"
seed = 0
[collect]
task = "{task}"
episodes = 2
camera_size = 32
[convert]
image_size = 32
[pretrain]
steps = 4
[train]
policies = ["flow", "diffusion"]
variants = ["base", "privileged"]
policies_per_variant = {{ privileged = ["flow"] }}
steps = 8
[train.options]
batch_size = 8
checkpoints = 2
[eval]
trials = 2
[eval.options]
max_duration_s = 1.5
[report]
title = "part {name}"
"""


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


@pytest.fixture
def parts(tmp_path: Path) -> Path:
    write(tmp_path, "a.toml", PART.format(name="a", task="shaft_in_hole"))
    write(tmp_path, "b.toml", PART.format(name="b", task="flip_carton"))
    return tmp_path


def suite(folder: Path, body: str, include: str = '["a.toml", "b.toml"]') -> Suite:
    loaded = recipe_suite.load(write(folder, "s.toml", f'name = "s"\ninclude = {include}\n'
                                                       + body))
    assert isinstance(loaded, Suite)
    return loaded


def error(folder: Path, body: str, include: str = '["a.toml", "b.toml"]') -> str:
    with pytest.raises(BadInput) as info:
        suite(folder, body, include)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_overlay_replaces_a_tables_keys_and_merges_options() -> None:
    part = {"seed": 0, "collect": {"task": "x", "episodes": 50},
            "train": {"variants": ["base", "privileged"], "policies_per_variant": {"p": ["f"]},
                      "options": {"encoder": "frozen", "checkpoints": 6}},
            "report": {"title": "part"}}
    over = {"name": "s", "include": ["a"], "seed": 3,
            "train": {"variants": ["base", "craft"], "policies_per_variant": {},
                      "options": {"checkpoints": 2, "lambda_calibrate": 0.1}},
            "eval": {"trials": 5}, "report": {"title": "suite"}}
    out = overlay(part, over)
    assert out["seed"] == 3 and out["collect"] == part["collect"]
    assert out["train"]["variants"] == ["base", "craft"]  # a list: replaced, not appended
    assert out["train"]["policies_per_variant"] == {}  # an inline table's value: replaced
    assert out["train"]["options"] == {"encoder": "frozen", "checkpoints": 2,
                                       "lambda_calibrate": 0.1}  # options: key by key
    assert out["eval"] == {"trials": 5} and out["report"] == {"title": "part"}
    assert "name" not in out and "include" not in out
    assert part["train"]["variants"] == ["base", "privileged"]  # the part's data untouched


def test_a_suites_plan_is_its_parts_plans_joined_under_one_report(parts: Path) -> None:
    loaded = suite(parts, '[train]\nvariants = ["base", "craft"]\npolicies_per_variant = {}\n'
                          '[report]\ntitle = "both"\n')
    assert [p.name for p in loaded.parts] == ["a", "b"]
    plan = recipe_suite.plan(loaded, loader=load_stage, tasks=None)
    ids = [s.id for s in plan.steps]
    assert len(set(ids)) == len(ids) and len({s.key for s in plan.steps}) == len(ids)
    assert "pretrain flow" in ids and "pretrain flow [b]" in ids  # every part its own base
    trains = {(s.id.split()[1], s.config.policy, s.config.variant) for s in plan.steps
              if s.stage == "train"}
    assert trains == {(t, p, v) for t in ("shaft_in_hole", "flip_carton")
                      for p in ("flow", "diffusion") for v in ("base", "craft")}
    report = plan.final
    assert report.id == "report s" and report.config.title == "both"
    named = {s.part for s in plan.steps if s.stage != "report"}
    assert named == {"a", "b"} and by_id_part(plan, "pretrain flow [b]") == "b"
    evals = [s.id for s in plan.steps if s.stage == "eval"]
    assert report.inputs["results"] == evals
    by_id = {s.id: s for s in plan.steps}
    for step in plan.steps:  # every input is a step of the joined plan, planned before it
        for ref in step.inputs.values():
            for r in [ref] if isinstance(ref, str) else ref:
                assert ids.index(r) < ids.index(step.id)
    # each part's steps are keyed exactly as its recipe with the overlay, planned alone
    alone = plan_recipe(parse_recipe((parts / "b.toml").read_text().replace(
        'variants = ["base", "privileged"]\npolicies_per_variant = { privileged = ["flow"] }',
        'variants = ["base", "craft"]\npolicies_per_variant = {}'), "b.toml", "b"),
        loader=load_stage, tasks=None)
    keys = {s.key for s in plan.steps}
    assert {s.key for s in alone.steps[:-1]} <= keys
    assert by_id["pretrain flow [b]"].key == next(s.key for s in alone.steps
                                                  if s.id == "pretrain flow")


def by_id_part(plan, step_id: str) -> str:
    return next(s.part for s in plan.steps if s.id == step_id)


def test_a_step_two_parts_share_runs_once(parts: Path) -> None:
    write(parts, "c.toml", PART.format(name="c", task="shaft_in_hole").replace(
        "steps = 8", "steps = 10"))  # the same demonstrations and base, a longer fine-tune
    plan = recipe_suite.plan(suite(parts, "", '["a.toml", "c.toml"]'), loader=load_stage,
                             tasks=None)
    stages = [s.stage for s in plan.steps]
    assert stages.count("collect") == 1 and stages.count("pretrain") == 2  # flow, diffusion
    assert stages.count("train") == 6  # a's three and c's three
    train = next(s for s in plan.steps if s.id == "train shaft_in_hole flow/base seed 0 [c]")
    assert train.config.steps == 10 and train.inputs["base"] == "pretrain flow"
    assert by_id_part(plan, "pretrain flow") == "a"  # shared: the part that planned it first


def test_a_suite_within_a_suite_keeps_its_own_tables(parts: Path) -> None:
    write(parts, "grid.toml", 'include = ["a.toml"]\n[train]\nvariants = ["craft"]\n'
                              'policies_per_variant = {}\n'
                              'grid = { t_decay_fraction = [0.1, 0.3] }\n[eval]\n'
                              'splits = ["valid"]\n')
    loaded = suite(parts, '[train]\nvariants = ["base", "craft"]\npolicies_per_variant = {}\n',
                   '["a.toml", "b.toml", "grid.toml"]')
    assert [p.name for p in loaded.parts] == ["a", "b", "grid/a"]
    assert loaded.parts[2].train.variants == ("craft",)  # the inner suite's, not the outer's
    assert loaded.parts[0].train.variants == ("base", "craft")
    plan = recipe_suite.plan(loaded, loader=load_stage, tasks=None)
    stages = [s.stage for s in plan.steps]
    assert stages.count("collect") == 2  # a's demonstrations, shared with grid/a, and b's
    grid = [s for s in plan.steps if s.stage == "train" and "t_decay_fraction" in s.id]
    assert len(grid) == 4  # 2 values x 2 backbones, named as in a's own plan (no clash)
    assert all(s.inputs["base"] in ("pretrain flow", "pretrain diffusion") for s in grid)
    assert {s.config.split for s in plan.steps if s.stage == "eval"
            and plan.steps[[x.id for x in plan.steps].index(s.inputs["checkpoint"])] in grid
            } == {"valid"}


def test_a_part_is_checked_as_a_recipe_and_its_messages_name_both_files(parts: Path) -> None:
    message = error(parts, "[train]\nvariants = [\"base\", \"craft\"]\n")  # privileged kept
    assert "a.toml (in suite" in message and "s.toml" in message
    assert "policies_per_variant" in message and "privileged" in message
    assert "'stepz'" in error(parts, "[train]\nstepz = 3\n")


def test_bad_suites_are_named(parts: Path) -> None:
    assert "no such file" in error(parts, "", '["a.toml", "nope.toml"]')
    assert "'include' must not be empty" in error(parts, "", "[]")
    assert "more than once" in error(parts, "", '["a.toml", "a.toml"]')
    assert "twice" in error(parts, "", '["a.toml", "./a.toml"]')  # the same file
    write(parts, "loop.toml", 'include = ["s.toml"]\n')
    assert "a suite that includes this one" in error(parts, "", '["loop.toml"]')
    write(parts, "a2.toml", (parts / "a.toml").read_text())  # its name is "a" too
    assert "share the name 'a'" in error(parts, "", '["a.toml", "a2.toml"]')
    assert "'train' must be a table" in error(parts, "train = 3\n")
    assert "unknown key 'colect'" in error(parts, "[colect]\n")
    assert "'title'" in error(parts, "[report]\ntitel = 'x'\n")


def test_a_recipe_with_include_is_not_read_as_a_recipe(parts: Path) -> None:
    path = write(parts, "s.toml", 'include = ["a.toml"]\n')
    with pytest.raises(BadInput, match="suite"):
        load_recipe(path)
    assert isinstance(recipe_suite.load(parts / "a.toml"), type(load_recipe(parts / "a.toml")))


# the two settings a protocol over many seeds and variants needs: a variant's own training
# options ([train] options_per_variant) and the seeds rolled out beyond the eval split
# ([eval] diagnostic_seeds)

PROTOCOL = """
[collect]
task = "shaft_in_hole"
[pretrain]
steps = 5
[train]
variants = ["base", "factr"]
seeds = [0, 1]
steps = 30
{train}
[train.options]
encoder = "frozen"
snapshots = true
checkpoints = 3
[eval]
splits = ["eval", "train"]
snapshots = true
{eval}
"""


def _plan(train: str = "", eval: str = ""):
    text = PROTOCOL.format(train=train, eval=eval)
    return planning_of(parse_recipe(text, "r.toml"))


def planning_of(recipe):
    return plan_recipe(recipe, loader=load_stage, tasks=None)


def _error(train: str = "", eval: str = "") -> str:
    with pytest.raises(BadInput) as info:
        _plan(train, eval)
    return str(info.value)


def test_a_variant_trains_with_options_of_its_own() -> None:
    plan = _plan(train='options_per_variant = { factr = { encoder = "train" } }')
    trains = {(s.config.variant, s.config.seed): s for s in plan.steps if s.stage == "train"}
    assert trains[("base", 0)].config.encoder == "frozen" and "features" in trains[("base", 0)].inputs
    assert trains[("factr", 0)].config.encoder == "train"  # FACTR blurs images: no cache
    assert "features" not in trains[("factr", 0)].inputs
    assert trains[("factr", 0)].config.snapshots  # the rest of [train.options] still holds
    # without it FACTR cannot read the cached features, and says so
    assert "factr" in _error() and "encoder = 'train'" in _error()
    assert "'nope', not in [train] variants" in _error(
        train='options_per_variant = { nope = { encoder = "train" } }')
    assert "must be a table" in _error(train='options_per_variant = { factr = 3 }')


def test_a_backbones_own_options_leave_the_other_variants_keys_alone() -> None:
    """"policy/variant" keys: the curriculum chosen per backbone for CRAFT only; base's
    trainings keep the keys they had without it (what ran before the choice stays cached)."""
    both = ('policies = ["flow", "diffusion"]\n'
            'variants = ["base", "craft"]\nseeds = [0]\nsteps = 30\n')
    text = PROTOCOL.replace('variants = ["base", "factr"]\nseeds = [0, 1]\nsteps = 30\n', both)
    chosen = text.replace("{train}", 'options_per_variant = { craft = { lambda_calibrate = 0.1 '
                          '}, "diffusion/craft" = { lambda_calibrate = 1.0 } }')
    plan = planning_of(parse_recipe(chosen.replace("{eval}", ""), "r.toml"))
    before = planning_of(parse_recipe(text.format(train="", eval=""), "r.toml"))
    trains = {(s.config.policy, s.config.variant): s for s in plan.steps if s.stage == "train"}
    assert trains[("flow", "craft")].config.lambda_calibrate == 0.1
    assert trains[("diffusion", "craft")].config.lambda_calibrate == 1.0
    keys = {s.id: s.key for s in before.steps if s.stage == "train"}
    for policy in ("flow", "diffusion"):
        step = trains[(policy, "base")]
        assert step.key == keys[step.id]  # base untouched by CRAFT's choice
    with pytest.raises(BadInput, match="'act/craft', not in \\[train\\] variants, or "
                                       "policy/variant"):
        planning_of(parse_recipe(text.format(train='options_per_variant = { "act/craft" = { '
                                             'lambda_calibrate = 1.0 } }', eval=""), "r.toml"))


def _points(plan) -> dict:
    """(variant, seed) -> the (split, snapshot) of each of its run's evaluations."""
    trains = {s.id: s for s in plan.steps if s.stage == "train"}
    points: dict = {}
    for s in plan.steps:
        if s.stage == "eval":
            run = trains[s.inputs["checkpoint"]].config
            points.setdefault((run.variant, run.seed), []).append((s.config.split,
                                                                   s.config.snapshot))
    return points


def test_only_the_diagnostic_seeds_runs_get_the_other_splits_and_the_curve() -> None:
    factr = 'options_per_variant = { factr = { encoder = "train" } }'
    full = [("eval", 0), ("train", 0), ("valid", 0), ("valid", 10), ("valid", 20)]
    every = _points(_plan(train=factr))
    assert all(sorted(p) == sorted(full) for p in every.values()) and len(every) == 4
    points = _points(_plan(train=factr, eval="diagnostic_seeds = [0]"))
    for variant in ("base", "factr"):
        assert sorted(points[(variant, 0)]) == sorted(full)
        assert points[(variant, 1)] == [("eval", 0)]  # seed 1: the held-out figure only
    assert "names seed 2, which no run trains" in _error(train=factr,
                                                         eval="diagnostic_seeds = [2]")
    # filmed: the diagnostic seeds' runs, off the learning curve; the rest unless told
    plan = _plan(train=factr, eval="diagnostic_seeds = [0]")
    runs = {s.id: s.config for s in plan.steps if s.stage == "train"}
    films = {(runs[s.inputs["checkpoint"]].seed, s.config.split): s.config.videos
             for s in plan.steps if s.stage == "eval" and not s.config.snapshot}
    assert films == {(0, "eval"): 2, (0, "train"): 2, (0, "valid"): 0, (1, "eval"): 0}
    told = _plan(train=factr, eval="diagnostic_seeds = [0]\n[eval.options]\nvideos = 1")
    assert {s.config.videos for s in told.steps if s.stage == "eval"} == {1}
    assert {s.config.videos for s in _plan(train=factr).steps  # no diagnostic seeds: as before
            if s.stage == "eval" and s.config.split == "eval"} == {2}
