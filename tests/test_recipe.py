"""Recipe loading and validation: every error names the key, its table and what is allowed."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from craft_cli.recipe import Recipe, load_recipe, parse_recipe
from craft_cli.recipe_names import check_names
from stages.common.errors import BadInput

QUICKSTART = Path(__file__).resolve().parents[1] / "recipes" / "quickstart.toml"

MINIMAL = """
[collect]
task = "peg"
"""


def parse(text: str) -> Recipe:
    return parse_recipe(text, source="r.toml")


def error(text: str) -> str:
    with pytest.raises(BadInput) as info:
        parse(text)
    message = str(info.value)
    assert message.startswith("recipe r.toml: ") and "\n" not in message
    return message


def test_quickstart_loads_and_has_a_plain_steps_line() -> None:
    recipe = load_recipe(QUICKSTART)
    assert recipe.name == "quickstart"
    assert recipe.collect.tasks == ("shaft_in_hole",)
    assert recipe.train.variants == ("craft", "base") and recipe.train.policies == ("flow",)
    assert recipe.eval.variants == ("nominal",)
    assert re.search(r"^steps = \d+$", QUICKSTART.read_text(), re.MULTILINE)
    assert recipe.train.values["steps"] == int(re.search(r"^steps = (\d+)$",
                                                         QUICKSTART.read_text(),
                                                         re.MULTILINE).group(1))


def test_defaults_are_the_stage_configs() -> None:
    """A recipe holds what it sets; every other field is its config's default (one source)."""
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage
    from stages.collect import CollectConfig
    from stages.convert import ConvertConfig
    from stages.evaluate import EvalConfig
    from stages.train import TrainConfig

    recipe = parse("seed = 3\n" + MINIMAL.replace("peg", "shaft_in_hole"))
    assert recipe.name == "recipe" and recipe.seed == 3
    assert recipe.collect.values == {"seed": 3} and recipe.train.seeds == (3,)
    assert recipe.train.policies == ("flow",) and recipe.train.variants == ("craft",)
    assert recipe.eval.variants == ("nominal",) and recipe.eval.runtime.workers == 1
    plan = plan_recipe(recipe, loader=load_stage, tasks=None)
    config = {s.stage: s.config for s in plan.steps}
    assert config["collect"] == CollectConfig(task="shaft_in_hole", seed=3)
    assert config["convert"] == ConvertConfig(seed=3)
    assert config["train"] == TrainConfig(seed=3)
    assert config["eval"] == EvalConfig(task="shaft_in_hole")
    assert config["eval"].seed == 1000  # held out from the collection seeds
    assert load_recipe(QUICKSTART).name == "quickstart"


def test_plural_forms_and_options() -> None:
    recipe = parse("""
[collect]
tasks = ["peg", "usb"]
[train]
policies = ["flow", "diffusion"]
seeds = [0, 1]
[train.options]
batch_size = 16
[eval]
variant = "ood-object"
""")
    assert recipe.collect.tasks == ("peg", "usb")
    assert recipe.train.policies == ("flow", "diffusion") and recipe.train.seeds == (0, 1)
    assert recipe.train.options == {"batch_size": 16}
    assert recipe.eval.variants == ("ood-object",)


def test_unknown_key_names_the_key_its_table_and_the_allowed_keys() -> None:
    message = error(MINIMAL + "[train]\nstpes = 300\n")
    assert "unknown key 'stpes' in [train]" in message
    assert "did you mean 'steps'?" in message
    assert "allowed: " in message and "steps" in message and "variants" in message


def test_unknown_top_level_key_and_table() -> None:
    assert "unknown key 'sed' at the top level" in error("sed = 1\n" + MINIMAL)
    message = error(MINIMAL + "[trian]\nsteps = 3\n")
    assert "unknown key 'trian' at the top level" in message and "did you mean 'train'?" in message


def test_wrong_type_names_the_key_the_expected_and_the_got_type() -> None:
    message = error(MINIMAL + '[train]\nsteps = "300"\n')
    assert "'steps' in [train] must be an integer in [1, 10000000], got string '300'" in message
    assert "must be an array of strings, got an array of integer" in error(
        MINIMAL + "[train]\nvariants = [1, 2]\n")
    assert "'episodes' in [collect] must be an integer in [1, 10000], got float 2.5" in error(
        MINIMAL + "episodes = 2.5\n")
    assert "'seed' must be an integer in [0, 4294967295], got boolean True" in error("seed = true\n" + MINIMAL)
    assert "'collect' must be a table" in error('collect = "peg"\n')


def test_values_out_of_range_are_named() -> None:
    assert "'episodes' in [collect] must be in [1, 10000], got 0" in error(MINIMAL + "episodes = 0\n")
    assert "'rate' in [convert] must be in [0.1, 500] Hz, got 0" in error(
        MINIMAL + "[convert]\nrate = 0\n")
    assert "'seeds' in [train] must hold integers in [0, 4294967295], got [-1]" in error(
        MINIMAL + "[train]\nseeds = [-1]\n")
    assert "'variants' in [train] must not be empty" in error(MINIMAL + "[train]\nvariants = []\n")
    assert "lists craft more than once" in error(MINIMAL + '[train]\nvariants = ["craft", "craft"]\n')


def test_missing_required_fields_are_named() -> None:
    assert "missing table [collect]" in error('name = "x"\n')
    assert "missing key 'task' (or 'tasks') in [collect]" in error("[collect]\nepisodes = 3\n")
    assert "sets both 'task' and 'tasks'" in error('[collect]\ntask = "a"\ntasks = ["b"]\n')


def test_bad_toml_and_missing_files(tmp_path: Path) -> None:
    assert "not valid TOML" in error("[collect\ntask = 1\n")
    with pytest.raises(BadInput, match="no such file"):
        load_recipe(tmp_path / "nope.toml")
    with pytest.raises(BadInput, match="is a directory"):
        load_recipe(tmp_path)


def test_check_names_against_a_registry() -> None:
    registry = {"peg": SimpleNamespace(name="peg", variants=("nominal", "ood-object"),
                                       trials={"nominal": 20})}
    check_names(parse(MINIMAL), registry)
    check_names(parse(MINIMAL), None)  # no registry: nothing to check against
    with pytest.raises(BadInput, match=r"unknown task 'usb' in \[collect\]; known: peg"):
        check_names(parse('[collect]\ntask = "usb"\n'), registry)
    with pytest.raises(BadInput, match=r"unknown variant 'ood-task' in \[eval\] for task 'peg'"):
        check_names(parse(MINIMAL + '[eval]\nvariant = "ood-task"\n'), registry)


def test_per_variant_overrides_of_the_grid() -> None:
    recipe = parse(MINIMAL + """
[train]
policies = ["flow", "diffusion"]
variants = ["base", "vib", "craft"]
seeds_per_variant = {base = [0, 1, 2], craft = [0, 1, 2]}
policies_per_variant = {vib = ["flow"]}
[eval]
variants = ["nominal", "ood-task"]
policies_per_variant = {ood-task = ["flow"]}
""")
    t, e = recipe.train, recipe.eval
    assert t.seeds_for("craft") == (0, 1, 2) and t.seeds_for("vib") == (0,)
    assert t.trains("flow", "vib") and not t.trains("diffusion", "vib")
    assert t.trains("diffusion", "craft")
    assert e.evaluates("ood-task", "flow") and not e.evaluates("ood-task", "diffusion")
    assert e.evaluates("nominal", "diffusion")


@pytest.mark.parametrize("body, expected", [
    ('[train]\nvariants = ["base"]\nseeds_per_variant = {craft = [1]}\n',
     "'seeds_per_variant' in [train] names 'craft', not in [train] variants (base)"),
    ('[train]\nvariants = ["base"]\nseeds_per_variant = {base = []}\n',
     "'seeds_per_variant' in [train]: 'base' must not be empty"),
    ('[train]\nvariants = ["base"]\nseeds_per_variant = {base = ["a"]}\n',
     "'seeds_per_variant' in [train] must be a table of integer arrays"),
    ('[train]\npolicy = "flow"\nvariants = ["vib"]\npolicies_per_variant = {vib = ["rdt"]}\n',
     "'policies_per_variant' in [train]: 'vib' names rdt, not in [train] policies (flow)"),
    ('[eval]\nvariants = ["nominal"]\npolicies_per_variant = {ood-task = ["flow"]}\n',
     "'policies_per_variant' in [eval] names 'ood-task', not in [eval] variants (nominal)"),
])
def test_per_variant_tables_name_the_bad_entry(body: str, expected: str) -> None:
    assert expected in error(MINIMAL + body)


def test_per_task_overrides_of_seeds_and_corpus() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    text = """
[collect]
tasks = ["usb_insertion", "roll_plasticine"]
episodes = 4
[pretrain]
steps = 5
episodes = 10
episodes_per_task = {roll_plasticine = 3}
[train]
variants = ["base", "craft"]
seeds_per_variant = {base = [0, 1, 2], craft = [0, 1, 2]}
seeds_per_task = {roll_plasticine = [0]}
variants_per_task = {usb_insertion = ["base", "craft"], roll_plasticine = ["craft"]}
steps = 5
"""
    recipe = parse(text)
    assert recipe.train.seeds_for("craft", "usb_insertion") == (0, 1, 2)
    # the corpus's tasks, apart from the fine-tuning tasks: a task new to the base
    only_usb = plan_recipe(parse(text.replace("[pretrain]\n", '[pretrain]\ntasks = ["usb_insertion"]\n')
                                 .replace("episodes_per_task = {roll_plasticine = 3}\n", "")),
                           loader=load_stage, tasks={
                               "usb_insertion": SimpleNamespace(variants=("nominal",)),
                               "roll_plasticine": SimpleNamespace(variants=("nominal",))})
    assert [s.config.task for s in only_usb.steps if "corpus" in s.id and s.stage == "collect"] \
        == ["usb_insertion"]
    assert any(s.stage == "train" and "roll_plasticine" in s.id for s in only_usb.steps)
    assert recipe.train.seeds_for("craft", "roll_plasticine") == (0,)
    assert recipe.pretrain.episodes_for("roll_plasticine") == 3
    assert recipe.pretrain.episodes_for("usb_insertion") == 10
    registry = {"usb_insertion": SimpleNamespace(variants=("nominal",)),
                "roll_plasticine": SimpleNamespace(variants=("nominal", "ood-object"))}
    plan = plan_recipe(recipe, loader=load_stage, tasks=registry)
    trains = [(s.id.split()[1], s.config.seed) for s in plan.steps if s.stage == "train"]
    assert [s.config.variant for s in plan.steps if s.stage == "train" and "roll" in s.id] == [
        "craft"]  # variants_per_task: roll_plasticine's craft only, one seed
    assert sorted(seed for name, seed in trains if "usb" in name) == [0, 0, 1, 1, 2, 2]
    corpus = {(s.config.task, s.config.variant): s.config.episodes for s in plan.steps
              if s.stage == "collect" and "corpus" in s.id}
    assert corpus == {("usb_insertion", "nominal"): 10, ("roll_plasticine", "nominal"): 3,
                      ("roll_plasticine", "ood-object"): 3}


@pytest.mark.parametrize("body, expected", [
    ('[train]\nseeds_per_task = {wipe_whiteboard = [0]}\n',
     "'seeds_per_task' in [train] names 'wipe_whiteboard', not in [collect] tasks"),
    ('[train]\nvariants_per_task = {wipe_whiteboard = ["base"]}\n',
     "'variants_per_task' in [train] names 'wipe_whiteboard', not in [collect] tasks"),
    ('[train]\nvariants = ["base", "craft"]\nvariants_per_task = {peg = ["vib"]}\n',
     "'variants_per_task' in [train]: 'peg' names vib, not in [train] variants (base, craft)"),
    ('[train]\nvariants_per_task = {peg = []}\n',
     "'variants_per_task' in [train]: 'peg' must not be empty"),
    ('[pretrain]\nepisodes = 5\nepisodes_per_task = {wipe_whiteboard = 2}\n',
     "'episodes_per_task' in [pretrain] names 'wipe_whiteboard', not in the corpus's tasks"),
    ('[pretrain]\ntasks = ["hole"]\n',
     "'tasks' in [pretrain] names 'hole', not in [collect] tasks (without 'episodes'"),
    ('[pretrain]\nepisodes_per_task = {peg = 2}\n',
     "'episodes_per_task' in [pretrain] needs a corpus of its own: set 'episodes'"),
    ('[pretrain]\nepisodes = 5\nepisodes_per_task = {peg = 0}\n',
     "'episodes_per_task' in [pretrain]: 'peg' must be an integer >= 1, got 0"),
    ('[pretrain]\nepisodes = 5\nepisodes_per_task = {peg = "many"}\n',
     "'episodes_per_task' in [pretrain]: 'peg' must be an integer >= 1, got 'many'"),
])
def test_per_task_tables_name_the_bad_entry(body: str, expected: str) -> None:
    assert expected in error(MINIMAL + body)


def test_a_recipe_nested_thousands_deep_is_named_not_a_crash() -> None:
    deep = MINIMAL + "[train]\nsteps = " + "[" * 3000 + "]" * 3000 + "\n"
    assert "nested too deeply to be a recipe" in error(deep)
